"""Every package soundservo imports is declared in pyproject.toml: in [project.dependencies], or in an
optional extra (directly, or as what an extra of a declared package brings: dask[distributed])."""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from importlib.metadata import packages_distributions, requires
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_NAME = re.compile(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(?:\[([^\]]*)\])?")


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _imported() -> dict[str, set[str]]:
    """Top-level module name -> the soundservo files that import it (absolute imports only)."""
    out: dict[str, set[str]] = {}
    for path in sorted((ROOT / "soundservo").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                out.setdefault(name.split(".")[0], set()).add(str(path.relative_to(ROOT)))
    return out


def _declared() -> set[str]:
    """The distributions pyproject.toml declares, with those the extras it names bring."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    lines = list(project["dependencies"])
    for extra in project.get("optional-dependencies", {}).values():
        lines += extra
    out: set[str] = set()
    for line in lines:
        match = _NAME.match(line)
        assert match, line
        name, extras = match.group(1), match.group(2)
        out.add(_canonical(name))
        for extra in filter(None, (e.strip() for e in (extras or "").split(","))):
            marker = re.compile(rf"extra\s*==\s*['\"]{re.escape(extra)}['\"]")
            brought = [r for r in requires(name) or [] if marker.search(r)]
            out |= {_canonical(_NAME.match(r).group(1)) for r in brought}  # type: ignore[union-attr]
    return out


def test_every_imported_package_is_declared():
    distributions = packages_distributions()
    declared = _declared()
    imported = _imported()
    third_party = {n: imported[n] for n in imported.keys() - sys.stdlib_module_names - {"soundservo"}}
    assert {"mcap", "zstandard", "lz4", "numpy"} <= third_party.keys()
    missing = {
        name: sorted(files)
        for name, files in third_party.items()
        if not {_canonical(d) for d in distributions.get(name, [name])} & declared
    }
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"
