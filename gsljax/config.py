"""Config dataclasses: typed fields that convert, one loader for YAML files and ``--set`` overrides.

Every static config of the package (``ScenarioConfig``, ``SBLConfig``, ``EMDOptions``, ``EnvConfig``,
``TrainConfig``) is a frozen dataclass whose ``__post_init__`` first calls :func:`convert_fields`: each
field is converted to its declared type (``"1e-4"`` -> ``1e-4`` for a ``float``, ``[5, 5]`` -> ``(5, 5)``
for a ``tuple[int, int]``) or refused with a ``ValueError`` naming the field. PyYAML reads ``1e-4``
(no dot) as a string, so without this a YAML ``lr: 1e-4`` would reach optax as text.

:func:`load` builds one dataclass from a YAML file whose top-level keys are its fields (the trainer's
configs); :func:`load_sections` builds several from the sections of one file (``env:`` for the evaluator,
``scenario:`` and ``inverse:`` for the demo). Both apply ``KEY=VALUE`` overrides with dotted keys.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path

import yaml

from gsljax.grid import Boundary, check_positive


@functools.cache
def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _describe(tp) -> str:
    if isinstance(tp, type):
        return {"float": "a number", "int": "an integer", "bool": "true or false", "str": "a string"}.get(
            tp.__name__, tp.__name__
        )
    return str(tp).replace("typing.", "")


def _to_float(v):
    if isinstance(v, bool):
        raise TypeError
    if isinstance(v, str):
        return float(v.strip())
    if isinstance(v, int | float) or hasattr(v, "__float__") and getattr(v, "shape", ()) == ():
        return float(v)
    raise TypeError


def _to_int(v):
    if isinstance(v, bool):
        raise TypeError
    if isinstance(v, str):
        s = v.strip().replace("_", "")
        try:
            return int(s)
        except ValueError:
            v = float(s)
    if isinstance(v, int):
        return int(v)
    if hasattr(v, "__index__"):
        return v.__index__()
    f = _to_float(v)
    if math.isfinite(f) and f.is_integer():
        return int(f)
    raise TypeError


def _to_bool(v):
    if isinstance(v, bool):
        return v
    if hasattr(v, "dtype") and getattr(v, "shape", None) == () and str(v.dtype) == "bool":
        return bool(v)
    if isinstance(v, str) and v.strip().lower() in ("true", "false", "yes", "no", "on", "off"):
        return v.strip().lower() in ("true", "yes", "on")
    raise TypeError


def _to_str(v):
    if isinstance(v, str):
        return v
    raise TypeError


_SCALARS = {float: _to_float, int: _to_int, bool: _to_bool, str: _to_str}


def convert(value, tp):
    """``value`` converted to the type ``tp`` (``float``, ``int``, ``bool``, ``str``, ``X | None``,
    ``tuple[X, ...]``, ``tuple[X, Y]``); other types pass through. Raises ``TypeError`` or
    ``ValueError`` when the value does not convert."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return convert(value, inner[0])
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if isinstance(value, str | bytes) or not isinstance(value, Sequence):
            raise TypeError
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert(v, args[0]) for v in value)
        if len(value) != len(args):
            raise ValueError(f"expected {len(args)} entries, got {len(value)}")
        return tuple(convert(v, a) for v, a in zip(value, args, strict=True))
    if tp in _SCALARS:
        return _SCALARS[tp](value)
    return value


def convert_fields(instance, *, positive=(), non_negative=(), at_least: Mapping[str, int] | None = None) -> None:
    """Converts every field of the frozen dataclass ``instance`` to its declared type, in place, then checks
    the fields' ranges: the one prologue of every config class's ``__post_init__``.

    Nested config dataclasses are left to their own checks; a value that does not convert raises
    ``ValueError("Class.field: expected ..., got ...")``, and one out of its range names its field too.

    Args:
        instance: the frozen dataclass.
        positive: names of fields that must be finite numbers ``> 0``.
        non_negative: names of fields that must be finite numbers ``>= 0``.
        at_least: integer fields and their smallest allowed value (``{"t_max": 1}``).
    """
    cls = type(instance)
    hints = _hints(cls)
    for f in dataclasses.fields(instance):
        tp = hints.get(f.name)
        value = getattr(instance, f.name)
        try:
            new = convert(value, tp)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"{cls.__name__}.{f.name}: expected {_describe(tp)}, got {value!r}") from None
        if new is not value:
            object.__setattr__(instance, f.name, new)
    for name in positive:
        check_positive(f"{cls.__name__}.{name}", getattr(instance, name))
    for name in non_negative:
        v = getattr(instance, name)
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{cls.__name__}.{name}: must be a finite number >= 0, got {v!r}")
    for name, lo in (at_least or {}).items():
        if getattr(instance, name) < lo:  # an int: the conversion refused anything else
            raise ValueError(f"{cls.__name__}.{name}: must be an integer >= {lo}, got {getattr(instance, name)!r}")


def from_dict(cls, data: Mapping | None, *, where: str = ""):
    """Builds the frozen dataclass ``cls`` from a mapping; unknown keys raise ``ValueError``.

    Nested dataclass fields are built recursively from sub-mappings, over the field's own default instance
    key by key. A class may map retired keys to their new place with a class attribute
    ``RENAMED = {"old_key": "section.key"}`` (old run directories keep loading).
    """
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ValueError(f"{where or cls.__name__}: expected a mapping, got {type(data).__name__}")
    data = _renamed(cls, data)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ValueError(
            f"{where or cls.__name__}: unknown key(s) {sorted(unknown)}; allowed keys are {sorted(fields)}"
        )
    hints = _hints(cls)
    kw = {}
    for name, value in data.items():
        hint = hints.get(name)
        if dataclasses.is_dataclass(hint) and not isinstance(value, hint):
            default = fields[name].default
            base = _shallow(default) if dataclasses.is_dataclass(default) else {}
            merged = {**base, **value} if isinstance(value, Mapping) else value
            value = from_dict(hint, merged, where=f"{where}.{name}" if where else name)
        kw[name] = value
    return cls(**kw)


def _renamed(cls, data: Mapping) -> dict:
    renamed = getattr(cls, "RENAMED", {})
    out = dict(data)
    for old, new in renamed.items():
        if old in out:
            value = out.pop(old)
            section, key = new.split(".", 1)
            sub = dict(out.get(section) or {})
            sub.setdefault(key, value)
            out[section] = sub
    return out


def _shallow(instance) -> dict:
    """Field values of a dataclass instance whose differences from the class defaults matter."""
    out = {}
    for f in dataclasses.fields(instance):
        v = getattr(instance, f.name)
        if f.default is dataclasses.MISSING or v != f.default:
            out[f.name] = v
    return out


def to_dict(instance) -> dict:
    """A config dataclass as plain YAML/JSON data that :func:`from_dict` reads back (tuples as lists,
    a :class:`gsljax.grid.Boundary` as ``"dirichlet"`` or its mapping of wall sides)."""

    def conv(x):
        if isinstance(x, Boundary):
            walls = {f.name: "neumann" for f in dataclasses.fields(x) if getattr(x, f.name)}
            return walls or "dirichlet"
        if dataclasses.is_dataclass(x):
            return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, tuple | list):
            return [conv(v) for v in x]
        return x

    return conv(instance)


def read(path: str | Path | None = None, overrides: Sequence[str] = ()) -> dict:
    """The plain data of a YAML mapping (empty without a file) with ``KEY=VALUE`` overrides applied.

    Dotted keys reach nested sections (``env.reward=sources``); a value is read as YAML (``[20, 20]`` a
    list, ``ppo`` a string; numbers are converted by the dataclass)."""
    data = {}
    if path:
        try:
            with open(path) as fh:
                data = yaml.safe_load(fh)
        except OSError as err:
            raise ValueError(f"{path}: cannot read the config ({err.strerror})") from None
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
            what = getattr(err, "problem", None) or " ".join(str(err).split())
            raise ValueError(f"{path}: not valid YAML{where}: {what}") from None
        data = {} if data is None else data
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping of config keys, got {type(data).__name__}")
    for item in overrides:
        if not isinstance(item, str) or "=" not in item:
            raise ValueError(f"--set: expected KEY=VALUE, got {item!r}")
        key, text = item.split("=", 1)
        parts = key.strip().split(".")
        node = data
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"--set {key}: {p} is not a section")
        try:
            node[parts[-1]] = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise ValueError(f"--set {key}: the value {text!r} is not valid YAML ({err})") from None
    return data


def load(cls, path: str | Path | None = None, overrides: Sequence[str] = ()):
    """``cls`` from a YAML file whose top-level keys are its fields, plus ``KEY=VALUE`` overrides.

    Without ``path`` the fields start from the class defaults. Unknown keys and values that do
    not convert raise ``ValueError`` naming the file or section and the field.
    """
    data = read(path, overrides)
    return from_dict(cls, data, where=str(path) if path else "config")


def load_sections(sections: Mapping[str, type], path: str | Path | None = None, overrides: Sequence[str] = ()) -> dict:
    """One dataclass per section of a YAML file (``{"env": EnvConfig}`` reads an ``env:`` section), each
    from its class defaults where the section is absent; overrides are ``section.key=value``.

    Returns:
        ``{section: instance}``.
    """
    data = read(path, overrides)
    unknown = set(data) - set(sections)
    if unknown:
        where = path or "--set"
        raise ValueError(f"{where}: unknown section(s) {sorted(unknown)}; allowed: {list(sections)}")
    return {name: from_dict(cls, data.get(name) or {}, where=name) for name, cls in sections.items()}


def check_output_dir(path: str | Path, flag: str) -> Path:
    """Creates the directory ``path`` (with its parents) and checks that files can be written in it, before
    any work is done; a ``ValueError`` naming ``flag`` otherwise."""
    import tempfile

    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".gsljax-write-test-"):
            pass
    except OSError as err:
        raise ValueError(f"{flag}: cannot write to {path} ({err.strerror or err})") from None
    return path
