"""Loading frozen config dataclasses from YAML/dicts, rejecting unknown keys."""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from pathlib import Path

import yaml


def from_dict(cls, data: Mapping, *, where: str = ""):
    """Builds the frozen dataclass ``cls`` from a mapping; unknown keys raise ``ValueError``.

    Nested dataclass fields are built recursively; tuples are converted from YAML lists.
    """
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ValueError(f"{where or cls.__name__}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ValueError(
            f"{where or cls.__name__}: unknown key(s) {sorted(unknown)}; allowed keys are {sorted(fields)}"
        )
    hints = typing.get_type_hints(cls)
    kw = {}
    for name, value in data.items():
        hint = hints.get(name)
        if dataclasses.is_dataclass(hint) and not isinstance(value, hint):
            # A nested section overrides the field's own default instance key by key.
            default = fields[name].default
            base = _shallow(default) if dataclasses.is_dataclass(default) else {}
            merged = {**base, **value} if isinstance(value, Mapping) else value
            value = from_dict(hint, merged, where=f"{where}.{name}" if where else name)
        elif isinstance(value, list):
            value = tuple(value)
        kw[name] = value
    return cls(**kw)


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
    from gsljax.grid import Boundary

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


def load_yaml(cls, path: str | Path):
    """Reads ``path`` and builds ``cls`` from it with :func:`from_dict`."""
    with open(path) as fh:
        data = yaml.safe_load(fh)
    return from_dict(cls, data, where=str(path))
