"""The layout's promises, checked on the source: the stages are pure and the package cites docs, not issues."""

from __future__ import annotations

import ast
import re
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "soundservo"


def _imports(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def test_the_stages_and_the_model_import_no_driver_file_terminal_or_simulator() -> None:
    """stages/ and model.py are pure computations: no robot, CLI, simulator, analysis, click or devices."""
    banned = ("soundservo.robot", "soundservo.cli", "soundservo.sim", "soundservo.analysis", "soundservo.view",
              "click", "sounddevice", "serial", "rich")  # fmt: skip
    for path in [*sorted((PACKAGE / "stages").rglob("*.py")), PACKAGE / "model.py"]:
        bad = {m for m in _imports(path) if m.startswith(banned)}
        assert not bad, f"{path.relative_to(PACKAGE)} imports {sorted(bad)}"


def test_the_package_cites_docs_not_issues_nor_the_spec() -> None:
    pattern = re.compile(r"issue [0-9]|SPEC section|_Writer__")
    hits = [f"{p.relative_to(PACKAGE)}:{i}" for p in sorted(PACKAGE.rglob("*")) if p.suffix in (".py", ".msg")
            for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]  # fmt: skip
    assert hits == []


def test_no_other_library_is_patched_from_the_package() -> None:
    """No assignment into another library's module (e.g. `mcap.writer.x = ...`)."""
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(
                node, ast.AugAssign | ast.AnnAssign) else []  # fmt: skip
            for target in targets:
                if not isinstance(target, ast.Attribute):
                    continue  # a plain name is the module's own
                base = target
                while isinstance(base, ast.Attribute):
                    base = base.value
                libraries = ("mcap", "zstandard", "lz4", "numpy", "np", "scipy", "serial")
                assert not (isinstance(base, ast.Name) and base.id in libraries), f"{path}:{node.lineno}"
