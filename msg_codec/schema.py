"""ros2msg schema text for MCAP channels (docs/architecture.md#files; docs/architecture.md#mcap).

MCAP's `ros2msg` schema encoding is the root type's .msg text followed by every type it depends on,
recursively, each as "=" * 80 + "\\nMSG: pkg/Type\\n" + its .msg text, each type once. There is no
rosidl_runtime_py on PyPI, so this resolver reads the .msg files the message wheels ship under
`<venv>/share/<pkg>/msg/<Type>.msg` (found via sys.prefix, then AMENT_PREFIX_PATH).

Grammar handled (enough for the common_interfaces .msg files): `#` comments, blank lines, builtin types
(bool byte char float32/64 int8..uint64 string wstring, bounded strings `string<=N`), arrays `T[]`, fixed
`T[N]` and bounded `T[<=N]`, default values, constants `TYPE NAME=VALUE`, and type names `pkg/Type`,
`pkg/msg/Type` or a bare `Type` of the same package (`Header` alone means std_msgs/Header, as in ROS 1 files).
"""
from __future__ import annotations

import os
import re
import sys
from functools import lru_cache
from pathlib import Path

from msg_codec.errors import SchemaError

SEPARATOR = "=" * 80
BUILTINS = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
                      "int32", "uint32", "int64", "uint64", "string", "wstring"})
_PKG = r"[a-z][a-z0-9_]*"
_TYPE = r"[A-Z][A-Za-z0-9]*"
_NAME_RE = re.compile(rf"^({_PKG})/(?:msg/)?({_TYPE})$")


def _share_dirs() -> list[Path]:
    dirs = [Path(sys.prefix) / "share"]
    dirs += [Path(p) / "share" for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return dirs


def _split_name(type_name: str) -> tuple[str, str]:
    m = _NAME_RE.match(type_name)
    if not m:
        raise SchemaError(f"type name {type_name!r}: expected 'pkg/msg/Type' or 'pkg/Type'")
    return m.group(1), m.group(2)


# Definitions of types whose package is not on PyPI but whose messages the project writes (msg_codec/tf.py):
# tf2_msgs/msg/TFMessage as released in ros2/geometry2 (one field).
NOT_ON_PYPI = {("tf2_msgs", "TFMessage"): "geometry_msgs/TransformStamped[] transforms\n"}


@lru_cache(maxsize=None)
def msg_text(pkg: str, name: str) -> str:
    """The .msg definition of pkg/Type as shipped (or from NOT_ON_PYPI)."""
    for share in _share_dirs():
        path = share / pkg / "msg" / f"{name}.msg"
        if path.is_file():
            return path.read_text(encoding="utf-8")
    if (pkg, name) in NOT_ON_PYPI:
        return NOT_ON_PYPI[(pkg, name)]
    raise SchemaError(f"no {pkg}/msg/{name}.msg under {[str(d) for d in _share_dirs()]}")


def _has_msg(pkg: str, name: str) -> bool:
    return (pkg, name) in NOT_ON_PYPI or any((share / pkg / "msg" / f"{name}.msg").is_file() for share in _share_dirs())


def dependencies(pkg: str, text: str) -> list[tuple[str, str]]:
    """The (pkg, Type) of every non-builtin field of one .msg text, in order, without repeats."""
    out: list[tuple[str, str]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if len(tokens) < 2:
            raise SchemaError(f"{pkg} line {lineno} {line!r}: expected 'TYPE NAME [DEFAULT]' or 'TYPE NAME=VALUE'")
        base = re.sub(r"\[(<=)?\d*\]$", "", tokens[0])       # T[], T[N], T[<=N] -> T
        base = re.sub(r"<=\d+$", "", base)                    # string<=N -> string
        if base in BUILTINS:
            continue
        if "/" in base:
            dep = _split_name(base)
        elif base == "Header" and not _has_msg(pkg, "Header"):
            dep = ("std_msgs", "Header")
        elif re.fullmatch(_TYPE, base):
            dep = (pkg, base)
        else:
            raise SchemaError(f"{pkg} line {lineno}: field type {tokens[0]!r} is neither builtin nor a message")
        if dep not in out:
            out.append(dep)
    return out


def schema_text(type_name: str = "sensor_msgs/msg/CompressedImage") -> str:
    """The ros2msg schema of `type_name` ('pkg/msg/Type'): root text, then each dependency once (breadth first)."""
    root = _split_name(type_name)
    sections = [msg_text(*root).rstrip("\n")]
    seen, queue = {root}, [root]
    while queue:
        pkg, name = queue.pop(0)
        for dep in dependencies(pkg, msg_text(pkg, name)):
            if dep in seen:
                continue
            seen.add(dep)
            queue.append(dep)
            sections.append(f"{SEPARATOR}\nMSG: {dep[0]}/{dep[1]}\n{msg_text(*dep).rstrip(chr(10))}")
    return "\n".join(sections) + "\n"
