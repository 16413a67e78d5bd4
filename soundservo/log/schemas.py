"""The ROS 2 message definitions soundservo writes, loaded from the `.msg` files shipped in `msg/`.

The `.msg` files are the single source: they build the CDR type store and the `ros2msg` schema text
written into each MCAP file (the main definition, then each dependency after a line of 80 '=' and
`MSG: pkg/Name`, as rosbag2 and Foxglove expect).
"""

from __future__ import annotations

import re
from functools import cache
from importlib import resources
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

__all__ = ["PREVIOUS", "msg_text", "previous_version", "schema_text", "typestore"]

_SEPARATOR = "=" * 80
_BUILTIN = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
}  # fmt: skip


def _msg_files() -> dict[str, str]:
    """Map 'pkg/msg/Name' -> definition text for every shipped .msg file."""
    root = resources.files("soundservo.log") / "msg"
    out: dict[str, str] = {}
    for pkg in root.iterdir():
        if not pkg.is_dir():
            continue
        for f in (pkg / "msg").iterdir():
            if f.name.endswith(".msg"):
                out[f"{pkg.name}/msg/{f.name[:-4]}"] = f.read_text()
    return out


@cache
def _definitions() -> dict[str, str]:
    return _msg_files()


def msg_text(typename: str) -> str:
    """The .msg text of `typename` ('pkg/msg/Name')."""
    return _definitions()[typename]


def _dependencies(typename: str) -> list[str]:
    """Types `typename` uses, depth first, each once, in the order rosbag2 writes them."""
    pkg = typename.split("/", maxsplit=1)[0]
    found: list[str] = []
    for raw in msg_text(typename).splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        field_type = re.sub(r"\[.*\]$", "", line.split()[0])
        if field_type in _BUILTIN or "=" in line.split()[1:2]:
            continue
        dep_pkg, _, name = field_type.rpartition("/")
        dep = f"{dep_pkg or pkg}/msg/{name}"
        for d in [dep, *_dependencies(dep)]:
            if d not in found:
                found.append(d)
    return found


@cache
def schema_text(typename: str) -> bytes:
    """The `ros2msg` schema of `typename`, with its dependencies appended."""
    parts = [msg_text(typename).rstrip("\n")]
    for dep in _dependencies(typename):
        short = dep.replace("/msg/", "/")
        parts.append(f"{_SEPARATOR}\nMSG: {short}\n{msg_text(dep).rstrip(chr(10))}")
    return ("\n".join(parts) + "\n").encode()


# Earlier definitions of our types, oldest first, that logs written before a change hold; the reader
# reads them (codec.decode_previous) and the fields added since come back as NaN.
PREVIOUS: dict[str, tuple[str, ...]] = {
    "soundservo_msgs/msg/TdoaPeaks": (
        "std_msgs/Header header\nfloat64[] tdoa\nfloat64[] score\nfloat64 a\nfloat64 energy\n",  # before confidence
    ),
}


def _normalise(schema: bytes) -> tuple[str, ...]:
    """The definition without comments, blank lines or repeated spaces (what two equal schemas share)."""
    lines = (ln.split("#", 1)[0].strip() for ln in schema.decode(errors="replace").splitlines())
    return tuple(" ".join(ln.split()) for ln in lines if ln)


@cache
def previous_version(typename: str, schema: bytes) -> int | None:
    """Which earlier definition (an index into PREVIOUS[typename]) a schema's text is: None when it is
    none of them. The dependencies after the main definition must be ours."""
    main, sep, deps = schema.partition(_SEPARATOR.encode())
    ours = schema_text(typename).partition(_SEPARATOR.encode())[2]
    if sep and _normalise(deps) != _normalise(ours):
        return None
    for i, text in enumerate(PREVIOUS.get(typename, ())):
        if _normalise(main) == _normalise(text.encode()):
            return i
    return None


@cache
def typestore() -> Typestore:
    """A rosbags type store holding exactly the shipped definitions (CDR serialisation).

    rosbags is imported here, on first use (its import is not free): the fast CDR paths of the hot topics need no
    type store, so `capture` and `tdoa` never load it."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    types = {}
    for name, text in _definitions().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store
