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
        if dataclasses.is_dataclass(hint):
            value = from_dict(hint, value, where=f"{where}.{name}" if where else name)
        elif isinstance(value, list):
            value = tuple(value)
        kw[name] = value
    return cls(**kw)


def load_yaml(cls, path: str | Path):
    """Reads ``path`` and builds ``cls`` from it with :func:`from_dict`."""
    with open(path) as fh:
        data = yaml.safe_load(fh)
    return from_dict(cls, data, where=str(path))
