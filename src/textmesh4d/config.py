"""Typed configuration: range-checked fields, dotted overrides, resolved-config files.

Every component has a config dataclass beside it whose fields carry a docstring (the
attribute docstring below the field) and, where it matters, a range declared with
:func:`param`. This module turns such dataclasses into JSON and back, applies overrides
of the form ``dynamic.steps=200`` with the field's own type, and rejects unknown keys and
out-of-range values with a :class:`~textmesh4d.errors.ConfigError` before any work.

Example::

    @dataclass
    class AdamConfig:
        lr: float = param(0.01, gt=0)
        \"\"\"Learning rate.\"\"\"

    cfg = apply_overrides(AdamConfig(), ["lr=0.1"])
"""

from __future__ import annotations

import ast
import dataclasses
import enum
import inspect
import json
import textwrap
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

from textmesh4d.errors import ConfigError

T = TypeVar("T")


def param(
    default: Any = dataclasses.MISSING,
    *,
    default_factory: Any = dataclasses.MISSING,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
) -> Any:
    """A dataclass field with an allowed range, checked by :func:`validate`."""
    meta = {k: v for k, v in dict(ge=ge, gt=gt, le=le, lt=lt).items() if v is not None}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass (and its bases), by field name."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, nxt in zip(body, body[1:]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(getattr(nxt, "value", None), ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[node.target.id] = inspect.cleandoc(nxt.value.value)
    return docs


def to_dict(cfg: Any) -> Any:
    """A JSON-ready view of a config dataclass (nested dataclasses become dicts)."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, enum.Enum):
        return cfg.value
    if isinstance(cfg, Path):
        return str(cfg)
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    return cfg


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Convert ``value`` (a JSON value or a CLI string) to the annotated type ``tp``."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is typing.Union or origin is types.UnionType:
        args = get_args(tp)
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{where}: {value!r} is not a {_type_name(tp)}")
    if origin is Literal:
        choices = get_args(tp)
        for choice in choices:
            if value == choice or (isinstance(value, str) and str(choice) == value):
                return choice
        raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(str, choices))}")
    if origin in (tuple, list):
        args = get_args(tp)
        if isinstance(value, str):
            text = value.strip()
            if text.startswith(("[", "(")):
                text = text[1:-1]
            value = [v.strip() for v in text.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: {value!r} is not a list")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, where) for v, a in zip(value, args))
        item = args[0] if args else Any
        out = [_coerce(v, item, where) for v in value]
        return tuple(out) if origin is tuple else out
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            names = ", ".join(str(m.value) for m in tp)
            raise ConfigError(f"{where}: {value!r} is not one of {names}") from None
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{where}: {value!r} is not true or false")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: {value!r} is not an integer")
        try:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            return int(value) if not isinstance(value, str) else int(value.strip())
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: {value!r} is not an integer") from None
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: {value!r} is not a number")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: {value!r} is not a number") from None
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {value!r} is not a string")
        return value
    if tp is Path:
        return Path(value)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping of {tp.__name__} fields")
        return from_dict(tp, value, _prefix=f"{where}.")
    return value


def from_dict(cls: type[T], data: dict, _prefix: str = "") -> T:
    """Build config ``cls`` from a (nested) dict; unknown keys are an error."""
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    data = _resolve_aliases(cls, data, names)
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"unknown config key {_prefix}{unknown[0]} (known: {', '.join(sorted(names))})"
        )
    kwargs = {k: _coerce(v, hints[k], f"{_prefix}{k}") for k, v in data.items()}
    cfg = cls(**kwargs)
    validate(cfg, _prefix)
    return cfg


def _aliases(cls: type) -> dict[str, str]:
    """Old key → dotted new key, declared by a config class as ``__config_aliases__``
    (for fields that moved into a section; the old keys keep working)."""
    return dict(getattr(cls, "__config_aliases__", {}))


def _resolve_aliases(cls: type, data: dict, names: set[str]) -> dict:
    """``data`` with the keys of ``cls``'s aliases moved to the nested places they name."""
    aliases = {k: v for k, v in _aliases(cls).items() if k in data and k not in names}
    if not aliases:
        return data
    data = dict(data)
    for old, new in aliases.items():
        *sections, last = new.split(".")
        node = data
        for section in sections:
            node[section] = dict(node.get(section) or {})
            node = node[section]
        node[last] = data.pop(old)
    return data


def validate(cfg: Any, _prefix: str = "") -> None:
    """Check every field's declared range, recursively; raise ConfigError on the first miss."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        where = f"{_prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            validate(value, f"{where}.")
            continue
        if not f.metadata or value is None:
            continue
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            if not isinstance(v, (int, float)):
                continue
            m = f.metadata
            if ("ge" in m and v < m["ge"]) or ("gt" in m and v <= m["gt"]):
                bound = f">= {m['ge']}" if "ge" in m else f"> {m['gt']}"
                raise ConfigError(f"{where}={v} is out of range (must be {bound})")
            if ("le" in m and v > m["le"]) or ("lt" in m and v >= m["lt"]):
                bound = f"<= {m['le']}" if "le" in m else f"< {m['lt']}"
                raise ConfigError(f"{where}={v} is out of range (must be {bound})")
    check = getattr(cfg, "check", None)
    if callable(check):
        check()


def apply_overrides(cfg: T, overrides: list[str] | tuple[str, ...]) -> T:
    """Return a copy of ``cfg`` with ``key.sub=value`` overrides applied and validated."""
    data = to_dict(cfg)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value")
        key, raw = item.split("=", 1)
        key = key.strip().lstrip("-")
        parts = key.split(".")
        node, klass = data, type(cfg)
        i = 0
        while i < len(parts):
            part = parts[i]
            names = {f.name for f in dataclasses.fields(klass)}
            if part not in names and part in _aliases(klass):
                parts[i : i + 1] = _aliases(klass)[part].split(".")
                continue
            if part not in names:
                where = ".".join(parts[:i]) or type(cfg).__name__
                raise ConfigError(f"unknown config key {key} ({part!r} is not a field of {where})")
            hint = get_type_hints(klass)[part]
            if i == len(parts) - 1:
                if dataclasses.is_dataclass(hint) and not isinstance(raw, dict):
                    raise ConfigError(
                        f"{key} is a section; set one of its fields, e.g. {key}.<field>=..."
                    )
                node[part] = _coerce(raw, hint, key)
                node[part] = to_dict(node[part])
            else:
                if not dataclasses.is_dataclass(hint):
                    raise ConfigError(f"unknown config key {key} ({part!r} has no fields)")
                node, klass = node[part], hint
            i += 1
    return from_dict(type(cfg), data)


def save_config(cfg: Any, path: str | Path) -> Path:
    """Write the resolved config as JSON, atomically."""
    from textmesh4d.fileio import write_json

    return write_json(path, {"_type": type(cfg).__name__, **to_dict(cfg)})


def load_config(cls: type[T], path: str | Path) -> T:
    """Read a config written by :func:`save_config`."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot read config {path}: {exc}") from None
    data.pop("_type", None)
    return from_dict(cls, data)


def describe(cls: type, _prefix: str = "") -> list[tuple[str, str, Any, str]]:
    """(key, type, default, doc) for every field of ``cls``, nested keys dotted."""
    rows = []
    docs = field_docs(cls)
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        key = f"{_prefix}{f.name}"
        if dataclasses.is_dataclass(hint):
            rows += describe(hint, f"{key}.")
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = f.default_factory()  # type: ignore[misc]
        else:
            default = None
        rows.append((key, _type_name(hint), to_dict(default), docs.get(f.name, "")))
    return rows
