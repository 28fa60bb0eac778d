"""Observation and action spaces in gymnax's form (``Discrete``, ``Box``): ``sample(key)``, ``contains(x)``.

:func:`discrete` and :func:`box` (what ``GasSourceEnv.action_space`` / ``observation_space`` return) give
gymnax's own classes where gymnax is installed — its wrappers check ``isinstance`` against them (e.g.
``FlattenObservationWrapper``) — and otherwise the classes here, with the same attributes and methods
(``n``, ``shape``, ``dtype``, ``low``, ``high``, ``sample``, ``contains``). :mod:`gsljax.gym` converts either to
Gymnasium's spaces.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np


@functools.cache
def _gymnax_spaces():
    try:
        from gymnax.environments import spaces
    except ImportError:
        return None
    return spaces


def discrete(n: int):
    """``Discrete(n)``: gymnax's where installed, else :class:`Discrete`."""
    gx = _gymnax_spaces()
    return (gx.Discrete if gx is not None else Discrete)(n)


def box(low, high, shape: tuple[int, ...], dtype=jnp.float32):
    """``Box(low, high, shape, dtype)``: gymnax's where installed, else :class:`Box`."""
    gx = _gymnax_spaces()
    return (gx.Box if gx is not None else Box)(low, high, shape, dtype)


class Discrete:
    """The integers ``0 … n-1`` (a scalar)."""

    def __init__(self, num_categories: int, dtype=jnp.int32):
        if not (isinstance(num_categories, int) and num_categories >= 1):
            raise ValueError(f"num_categories: must be an integer >= 1, got {num_categories!r}")
        self.n = num_categories
        self.shape = ()
        self.dtype = dtype

    def __repr__(self) -> str:
        return f"Discrete({self.n})"

    def sample(self, key: jax.Array) -> jax.Array:
        return jax.random.randint(key, (), 0, self.n).astype(self.dtype)

    def contains(self, x) -> jax.Array:
        x = jnp.asarray(x)
        return (x.shape == ()) & jnp.issubdtype(x.dtype, jnp.integer) & (x >= 0) & (x < self.n)


class Box:
    """Arrays of ``shape`` with every entry in ``[low, high]`` (bounds may be ``±inf``)."""

    def __init__(self, low, high, shape: tuple[int, ...], dtype=jnp.float32):
        self.shape = tuple(int(s) for s in shape)
        self.dtype = dtype
        self.low = np.broadcast_to(np.asarray(low, np.float64), self.shape).astype(dtype)
        self.high = np.broadcast_to(np.asarray(high, np.float64), self.shape).astype(dtype)
        if np.any(self.low > self.high):
            raise ValueError("Box: low must be <= high")

    def __repr__(self) -> str:
        return f"Box(shape={self.shape}, low={float(self.low.min())}, high={float(self.high.max())})"

    def sample(self, key: jax.Array) -> jax.Array:
        """Uniform within finite bounds; a standard normal shifted onto the finite bound where one is infinite."""
        lo, hi = jnp.asarray(self.low), jnp.asarray(self.high)
        k_u, k_n = jax.random.split(key)
        u = jax.random.uniform(k_u, self.shape, self.dtype)
        n = jax.random.normal(k_n, self.shape, self.dtype)
        both = jnp.isfinite(lo) & jnp.isfinite(hi)
        x = jnp.where(both, lo + u * (hi - lo), n)
        x = jnp.where(jnp.isfinite(lo) & ~jnp.isfinite(hi), lo + jnp.abs(n), x)
        return jnp.where(~jnp.isfinite(lo) & jnp.isfinite(hi), hi - jnp.abs(n), x).astype(self.dtype)

    def contains(self, x) -> jax.Array:
        x = jnp.asarray(x)
        if x.shape != self.shape:
            return jnp.asarray(False)
        return jnp.all((x >= self.low) & (x <= self.high))
