"""The one strict loader of TOML files into frozen dataclasses: dataset specs (:mod:`covpr_sim.spec`),
training configs (:mod:`covpr.config`) and benchmark presets (:mod:`covpr.bench`) all go through it.

- Files are read by :func:`read_text_file` (a missing file, a folder, a binary file: one ConfigError line).
- Unknown keys are errors that list the valid keys; values are checked against the field's annotation
  (bool, int, float, str, tuples, ``Literal``, nested dataclasses, ``X | None``).
- ``--set a.b=value`` overrides (:func:`apply_overrides`) are parsed as TOML values, bare words as strings.
- Field meaning and ranges live in each dataclass (docstrings and ``__post_init__``).

Standard library only.
"""

from __future__ import annotations

import dataclasses as _dc
import json
import math
import os
import types as _types
import typing as _typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

try:  # Python 3.11+
    import tomllib as _toml
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as _toml  # type: ignore[no-redef]

MAX_CONFIG_BYTES = 1 << 20  # a config, spec or preset is a few KB; a bigger file is not one
MAX_NESTING = 32
"""Deepest nesting of tables and arrays in a config, spec, preset or ``--set`` value (ours nest 4 deep); a
deeper one is refused with this limit named, never parsed into a RecursionError."""
MAX_SET_VALUE_CHARS = 10_000
"""Longest ``--set key=value`` (characters): a method list or a path is well under this."""


class ConfigError(ValueError):
    """A bad config or spec value; the message names the key (``a.b``) and what is allowed."""


def nesting_depth(value: Any, limit: int = MAX_NESTING) -> int:
    """How deeply tables and arrays nest in plain data (a scalar: 0, ``[[1]]``: 2), counted without
    recursion; the count stops once past ``limit``."""
    deepest, stack = 0, [(value, 0)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, Mapping):
            children = v.values()
        elif isinstance(v, (list, tuple)):
            children = v
        else:
            continue
        deepest = max(deepest, d + 1)
        if deepest > limit:
            return deepest
        stack.extend((c, d + 1) for c in children)
    return deepest


def check_nesting(value: Any, where: str) -> None:
    """ConfigError naming ``where`` when tables and arrays nest deeper than :data:`MAX_NESTING`."""
    if nesting_depth(value) > MAX_NESTING:
        raise ConfigError(_too_deep(where))


def _too_deep(where: str) -> str:
    return f"{where}: tables and arrays nest deeper than {MAX_NESTING} levels (at most {MAX_NESTING} allowed)"


def parse_toml(text: str, where: str) -> dict[str, Any]:
    """TOML text -> data, its nesting checked (:func:`check_nesting`); malformed or too deeply nested text is
    a ConfigError naming ``where``."""
    try:
        data = _toml.loads(text)
    except _toml.TOMLDecodeError as e:
        raise ConfigError(f"{where}: not valid TOML ({e})") from None
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise ConfigError(_too_deep(where)) from None
    check_nesting(data, where)
    return data


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = _typing.get_origin(tp)
    if origin in (_typing.Union, _types.UnionType):
        args = _typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{key}: bad value {value!r}")
    if origin is _typing.Literal:
        allowed = _typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{key}: expected one of {', '.join(map(repr, allowed))}, got {value!r}")
        return value
    if origin is tuple:
        args = _typing.get_args(tp)
        if isinstance(value, str) and args[0] is str:
            value = [v.strip() for v in value.split(",") if v.strip()]  # --set eval.methods=single,srf
        elif not isinstance(value, (list, tuple)):
            value = [value]  # a scalar where a list is expected: a one-element list
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if origin is dict or tp is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a table, got {value!r}")
        return dict(value)
    if _dc.is_dataclass(tp):
        return from_mapping(tp, value, key)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    return value


def from_mapping(cls: type, data: Any, where: str = "") -> Any:
    """Build dataclass ``cls`` from a mapping, strictly. Missing keys take the field defaults."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where or 'config'}: expected a table, got {data!r}")
    hints = _typing.get_type_hints(cls)
    fields = {f.name: f for f in _dc.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(
            f"{prefix}{unknown[0]}: unknown key; valid keys{(' in ' + where) if where else ''}: {', '.join(fields)}"
        )
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(value, hints[name], f"{where}.{name}" if where else name)
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"{where or cls.__name__}: {e}") from None


def to_mapping(obj: Any) -> Any:
    """Dataclass -> plain JSON/TOML data (tuples become lists)."""
    if _dc.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in _dc.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_mapping(v) for v in obj]
    if isinstance(obj, Mapping):
        return {k: to_mapping(v) for k, v in obj.items()}
    return obj


def apply_overrides(data: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply ``a.b=value`` overrides (value parsed as TOML, else taken as a string) to nested data."""
    out = json.loads(json.dumps(data))  # deep copy of plain data
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set: expected key=value, got {item!r}")
        key, raw = item.split("=", 1)
        key = key.strip()
        if len(item) > MAX_SET_VALUE_CHARS:
            raise ConfigError(f"--set {key[:60]}: {len(item)} characters; a --set key=value is at most "
                              f"{MAX_SET_VALUE_CHARS} characters")
        try:
            value = _toml.loads(f"v = {raw}")["v"]
        except _toml.TOMLDecodeError:
            value = raw
        except RecursionError:
            raise ConfigError(_too_deep(f"--set {key}")) from None
        check_nesting(value, f"--set {key}")
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {key}: {p!r} is not a table")
            node = nxt
        node[parts[-1]] = value
    return out


def read_text_file(path: str | os.PathLike, what: str = "config") -> str:
    """The UTF-8 text of a small regular file; anything else is a ConfigError naming the file: missing, a
    folder or a device, unreadable, larger than ``MAX_CONFIG_BYTES``, or not UTF-8 text (a binary file)."""
    p = Path(path)
    try:
        if p.is_dir():
            raise ConfigError(f"{path}: is a folder, expected a {what} file (TOML)")
        if not p.exists():  # a symbolic-link loop is no "no such file": say why it cannot be opened
            from .errors import why_missing

            raise ConfigError(f"{path}: {why_missing(p) or 'no such file'}")
        if not p.is_file():
            raise ConfigError(f"{path}: not a regular file, expected a {what} file (TOML)")
        if p.stat().st_size > MAX_CONFIG_BYTES:
            raise ConfigError(f"{path}: {p.stat().st_size} bytes; a {what} file is at most {MAX_CONFIG_BYTES} bytes")
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError(f"{path}: cannot be read ({e.strerror or type(e).__name__})") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (not UTF-8); expected a {what} file (TOML)") from None


def load_toml(path: str | os.PathLike, what: str = "config") -> dict[str, Any]:
    """Read a TOML file through :func:`read_text_file`; malformed TOML is a ConfigError naming the file."""
    return parse_toml(read_text_file(path, what), str(path))


def dumps_toml(data: Mapping[str, Any]) -> str:
    """Plain data -> TOML text (tables for nested mappings; enough for our configs). None is omitted."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, Mapping):
            return "{" + ", ".join(f"{json.dumps(k)} = {value(x)}" for k, x in v.items() if x is not None) + "}"
        raise TypeError(f"cannot write {v!r} as TOML")

    lines: list[str] = []

    def table(prefix: str, d: Mapping[str, Any]) -> None:
        scalars = [(k, v) for k, v in d.items() if not isinstance(v, Mapping) and v is not None]
        subs = [(k, v) for k, v in d.items() if isinstance(v, Mapping) and v]
        if prefix and scalars:
            lines.append(f"[{prefix}]")
        lines.extend(f"{k} = {value(v)}" for k, v in scalars)
        if scalars:
            lines.append("")
        for k, v in subs:
            table(f"{prefix}.{k}" if prefix else k, v)

    table("", data)
    return "\n".join(lines).rstrip() + "\n"
