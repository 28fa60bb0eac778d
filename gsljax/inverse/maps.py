"""The maps an estimate reports (docs/model.md §5j): the source map, the posterior mean of the emission rates kept
only where the posterior is sure of it.

The scores (§6–7) and the sources reward compare the *non-negative part* of a map, normalised, with the true
sources. The posterior mean puts small positive rates on many cells the data say little about; under a noisy
sensor those add up to spurious mass far from any source, which the EMD charges by its distance. A cell's
rate is kept when it is at least ``significance`` posterior standard deviations above zero, ``û_c >
significance · sd(u_c)`` (its marginal's z-score); a map left with no cell falls back to the non-negative part
of the mean. ``significance`` 0 is the paper's map (the mean's non-negative part) exactly.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

# The largest significance the configs accept: beyond 3 posterior sds almost every map is empty and falls back.
SIGNIFICANCE_MAX = 3.0


def check_significance(name: str, value) -> float:
    """``value`` as a float in ``[0, SIGNIFICANCE_MAX]``, else a ``ValueError`` naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number of posterior standard deviations, got {value!r}") from None
    if not (math.isfinite(v) and 0.0 <= v <= SIGNIFICANCE_MAX):
        raise ValueError(
            f"{name}: must be in [0, {SIGNIFICANCE_MAX:g}] posterior standard deviations (0: the mean's "
            f"non-negative part, the paper's map), got {value!r}"
        )
    return v


def source_map(u_mean, u_var, significance: float = 0.0):
    """The reported source map ``(..., nx, ny)`` of a posterior's ``u_mean`` and ``u_var`` (the same shape):
    ``û`` where ``û > significance · √Var(u)``, else 0; a map with no such cell is ``max(û, 0)``. Traceable
    (``significance`` static), unit-free (``c`` times the rates gives ``c`` times the map)."""
    u = jnp.asarray(u_mean)
    positive = jnp.maximum(u, 0.0)
    if significance == 0:
        return positive
    sd = jnp.sqrt(jnp.maximum(jnp.asarray(u_var, u.dtype), 0.0))
    kept = jnp.where(u > significance * sd, u, 0.0)
    empty = ~jnp.any(kept > 0, axis=(-2, -1), keepdims=True)
    return jnp.where(empty, positive, kept)
