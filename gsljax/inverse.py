"""Sparse Bayesian learning inverse model: source maps with uncertainty from measurements (eqs. 4-7).

One-shot :func:`estimate` for a log of measurements (``config.iterations`` full SBL iterations, each a
Gaussian posterior for fixed γ then ``γ <- E[u²]``; docs/model.md §5), and, re-exported from
:mod:`gsljax.incremental`, the incremental model ``init`` / ``update`` / ``posterior`` that the environment
and the Greedy policy run. The Gaussian posterior itself is :mod:`gsljax.sbl` (banded, ``O(nx · ny³)``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from gsljax.forward import stencil
from gsljax.grid import (
    Boundary,
    check_cells,
    check_finite,
    check_shape,
    check_wind,
    flat_index,
)
from gsljax.incremental import (
    SBLState,
    empty_unchecked,
    init,
    posterior,
    recompute_unchecked,
    record_unchecked,
    update,
    update_unchecked,
)
from gsljax.sbl import (
    FLOAT32_MAX_SIDE,
    Posterior,
    SBLConfig,
    check_gamma,
    check_precision,
    enable_float64_if_needed,
    sbl_iteration,
)

__all__ = [
    "FLOAT32_MAX_SIDE",
    "Posterior",
    "SBLConfig",
    "SBLState",
    "check_precision",
    "empty_unchecked",
    "enable_float64_if_needed",
    "estimate",
    "init",
    "posterior",
    "record_unchecked",
    "recompute_unchecked",
    "update",
    "update_unchecked",
]


@functools.partial(jax.jit, static_argnames=("shape", "boundary", "config"))
def _estimate(cells, values, mask, wind, gamma, shape, boundary, config):
    nx, ny = shape
    coef = stencil(wind, shape, boundary)
    flat = flat_index(cells, shape)
    onehot = jax.nn.one_hot(flat, nx * ny, dtype=values.dtype) * mask[..., None]
    counts = jnp.sum(onehot, axis=-2).reshape(onehot.shape[:-2] + shape)
    sums = jnp.einsum("...tc,...t->...c", onehot, values).reshape(counts.shape)

    def body(g, _):
        post = sbl_iteration(coef, counts, sums, g, config.tau_s, config.tau_m)
        return post.gamma, post

    _, posts = jax.lax.scan(body, gamma, None, length=config.iterations)
    return jax.tree.map(lambda a: a[-1], posts)


def _check_measurements(cells, values, mask, shape):
    cells = check_cells("cells", cells, shape)
    if cells.ndim < 2:
        raise ValueError(f"cells: expected shape (..., T, 2), got {cells.shape}")
    values = jnp.asarray(values)
    if values.shape != cells.shape[:-1]:
        raise ValueError(f"values: expected shape {cells.shape[:-1]} to match cells {cells.shape}, got {values.shape}")
    if not jnp.issubdtype(values.dtype, jnp.floating):
        values = values.astype(jnp.result_type(float))
    if mask is None:
        mask = jnp.ones(values.shape, bool)
    else:
        mask = jnp.asarray(mask)
        if mask.shape != values.shape or mask.dtype != bool:
            raise ValueError(f"mask: expected a boolean array of shape {values.shape}, got {mask.dtype}{mask.shape}")
    # Masked-out slots may hold anything (e.g. padding); only the used values must be finite.
    check_finite("values", jnp.where(mask, values, 0.0))
    return cells, jnp.where(mask, values, 0.0), mask


def estimate(
    cells,
    values,
    wind,
    shape,
    *,
    mask=None,
    config: SBLConfig = SBLConfig(),
    gamma=None,
    boundary="dirichlet",
) -> Posterior:
    """Source and concentration maps with uncertainty from a log of measurements (one-shot SBL).

    Runs ``config.iterations`` full iterations from ``γ = gamma0`` (or ``gamma``) with all measurements at
    once and returns the last Gaussian posterior and the updated ``γ``. Batched over leading dimensions.

    Args:
        cells: ``(..., T, 2)`` integer cells ``(x, y)`` where measurement ``t`` was taken; revisits allowed.
        values: ``(..., T)`` measured concentrations ``o_t``.
        wind: ``(..., 2)`` wind ``(vx, vy)`` known to the model, ``|v| <= 2``.
        shape: grid ``(nx, ny)``.
        mask: optional ``(..., T)`` booleans; ``False`` slots are ignored (their values may be anything).
        config: :class:`SBLConfig`.
        gamma: optional ``(..., nx, ny)`` initial prior variances (warm start), ``> 0``.
        boundary: ``"dirichlet"`` or a mapping of sides to ``"neumann"``, as in :func:`gsljax.forward.solve`.

    Returns:
        :class:`Posterior` with fields of shape ``(..., nx, ny)``.

    Example:
        >>> import jax.numpy as jnp
        >>> from gsljax import forward, inverse
        >>> wind = jnp.array([0.5, 0.2])
        >>> f = forward.solve(jnp.zeros((6, 6)).at[2, 3].set(1.0), wind)
        >>> cells = jnp.array([[x, y] for x in range(6) for y in range(6)])
        >>> post = inverse.estimate(cells, f[cells[:, 0], cells[:, 1]], wind, (6, 6))
        >>> tuple(int(i) for i in jnp.unravel_index(post.u_mean.argmax(), (6, 6)))
        (2, 3)
    """
    if not isinstance(config, SBLConfig):
        raise ValueError(f"config: expected an SBLConfig, got {type(config).__name__}")
    shape = check_shape(shape)
    b = Boundary.parse(boundary)
    cells, values, mask = _check_measurements(cells, values, mask, shape)
    w = check_wind(wind, b)
    batch = jnp.broadcast_shapes(cells.shape[:-2], w.shape[:-1])
    dtype = jnp.result_type(values.dtype, w.dtype)
    t = cells.shape[-2]
    cells = jnp.broadcast_to(cells, batch + (t, 2))
    values = jnp.broadcast_to(values, batch + (t,)).astype(dtype)
    mask = jnp.broadcast_to(mask, batch + (t,))
    w = jnp.broadcast_to(w, batch + (2,)).astype(dtype)
    check_precision(shape, dtype)
    g = check_gamma(gamma, shape, dtype, batch)
    if g is None:
        g = jnp.full(batch + shape, config.gamma0, dtype)
    return _estimate(cells, values, mask, w, g, shape, b, config)
