"""The inverse model's input checks, in one place: the prologue every public entry runs before tracing
(:func:`check_model`, then :func:`check_prior`), and the limits of float32 (the grid sides it solves, the
measurement units it carries; docs/model.md §5f)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gsljax.grid import (
    Boundary,
    broadcast_batch,
    check_cells,
    check_field,
    check_finite,
    check_shape,
    check_wind,
    flat_index,
    is_concrete,
)
from gsljax.inverse.banded import scale_range
from gsljax.inverse.config import SBLConfig
from gsljax.physics.obstacles import check_obstacles


def check_model(wind, shape, config, boundary):
    """The model's own inputs checked and converted, as :func:`gsljax.inverse.estimate` and
    :func:`gsljax.inverse.init` take them: ``(wind (..., 2), (nx, ny), Boundary)``.

    Raises:
        ValueError: ``config`` is not an :class:`SBLConfig`; the shape, the boundary or the wind is invalid
            (non-finite, wrong shape, ``|v| > 2`` where the central scheme stops being monotone).
    """
    if not isinstance(config, SBLConfig):
        raise ValueError(f"config: expected an SBLConfig, got {type(config).__name__}")
    shape = check_shape(shape)
    b = Boundary.parse(boundary)
    return check_wind(wind, b), shape, b


def check_prior(gamma, scale, shape, dtype, batch):
    """``(gamma, scale)`` checked for ``batch`` models of grid ``shape`` in ``dtype``, after the grid itself
    against ``dtype``'s precision (:func:`check_precision`): ``gamma`` broadcast to ``batch + shape`` or
    ``None``, ``scale`` broadcast to ``batch`` or ``None`` (the data's own unit)."""
    check_precision(shape, dtype)
    return check_gamma(gamma, shape, dtype, batch), check_scale(scale, batch, dtype)


# Largest grid side the float32 posterior is accurate on. The banded form factorises Q = Aᵀ D⁻¹ A + M,
# whose condition number grows like side⁴ · max(d)/min(d); measured against float64 on one-shot estimates
# from random walks (30 SBL iterations): worst-case-of-90 % relative error of f_mean 1e-4 at 14 × 14, 8e-3 at
# 16 × 16, 0.12 at 18 × 18, NaN posteriors at 20 × 20 (docs/inverse.md "Model choices").
FLOAT32_MAX_SIDE = 15


def check_precision(shape: tuple[int, int], dtype) -> None:
    """Raises ``ValueError`` when ``dtype`` is too coarse for an accurate posterior on ``shape``."""
    if jnp.dtype(dtype) != jnp.float64 and max(shape) > FLOAT32_MAX_SIDE:
        raise ValueError(
            f"shape {tuple(shape)}: the {jnp.dtype(dtype).name} inverse model is ill-conditioned beyond "
            f"{FLOAT32_MAX_SIDE} cells a side (its posterior goes wrong, then NaN, at 18-20); run in float64: "
            "set JAX_ENABLE_X64=1 in the environment (or jax.config.update('jax_enable_x64', True) before "
            "creating arrays) and pass float64 inputs"
        )


def enable_float64_if_needed(shape: tuple[int, int], announce: bool = False) -> bool:
    """For command-line entry points: turns on float64 (``jax_enable_x64``) when float32 cannot solve ``shape``.

    Call before creating arrays; returns whether it switched, and with ``announce`` (the CLIs) says so on stdout.
    Library code instead raises (see :func:`check_precision`), leaving the choice to the caller.
    """
    if max(shape) > FLOAT32_MAX_SIDE and not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)
        if announce:
            print(f"note: {shape[0]}x{shape[1]} needs the inverse model in float64; running in float64")
        return True
    return False


def check_gamma(gamma, shape, dtype, batch):
    if gamma is None:
        return None
    g = check_field("gamma", gamma, shape)
    if is_concrete(g) and bool(jnp.any(g <= 0)):
        raise ValueError("gamma: prior variances must be > 0 everywhere")
    try:
        return jnp.broadcast_to(g.astype(dtype), batch + shape)
    except ValueError:
        raise ValueError(f"gamma: shape {g.shape} does not broadcast to the batch {batch + tuple(shape)}") from None


def check_measurement_scale(name: str, magnitude, dtype, lower: bool = True) -> None:
    """Raises ``ValueError`` when a concrete measurement scale (largest ``|o|``, 0 for none) is one
    ``dtype`` cannot carry: its variances would overflow or (``lower``) underflow."""
    if not is_concrete(magnitude):
        return
    m = np.asarray(magnitude, np.float64)
    lo, hi = scale_range(dtype)
    bad = (m > hi) | ((m > 0) & (m < lo) & lower)
    if m.size and bad.any():
        worst = float(m[bad].flat[0])
        raise ValueError(
            f"{name}: measurements of magnitude {worst:.3g} are outside what {jnp.dtype(dtype).name} can carry "
            f"({lo:.1e} to {hi:.1e}; their variances, ~value², would {'overflow' if worst > hi else 'underflow'}): "
            "express them in another unit, or run in float64 (JAX_ENABLE_X64=1)"
        )


def check_scale(scale, batch: tuple[int, ...], dtype):
    """``None`` (the data's own scale) or a finite ``> 0`` unit broadcast to ``batch``, within
    :func:`scale_range`."""
    if scale is None:
        return None
    s = jnp.asarray(scale)
    if not (jnp.issubdtype(s.dtype, jnp.floating) or jnp.issubdtype(s.dtype, jnp.integer)):
        raise ValueError(f"scale: expected a number or an array of numbers, got {s.dtype}")
    try:
        s = jnp.broadcast_to(s.astype(dtype), batch)
    except ValueError:
        raise ValueError(f"scale: shape {s.shape} does not broadcast to the batch shape {batch}") from None
    if is_concrete(s) and not bool(jnp.all(jnp.isfinite(s) & (s > 0))):
        raise ValueError("scale: the measurement unit must be finite and > 0")
    check_measurement_scale("scale", s, dtype)
    return s


def check_measurements(cells, values, mask, shape):
    """A log's ``(cells (..., T, 2), values (..., T), mask (..., T))`` checked and converted (the masked-out
    values zeroed), as :func:`gsljax.inverse.estimate` and :func:`gsljax.inverse.log_evidence` take them."""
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


def check_unblocked(cells, mask, blocked, batch, shape) -> None:
    """A ``ValueError`` naming the first used reading (``cells`` ``(*batch, T, 2)``, ``mask``) that lies in a
    ``blocked`` cell (broadcast to ``batch + shape``): no sensor inside an obstacle (docs/model.md §2)."""
    at = jnp.take_along_axis(
        jnp.broadcast_to(blocked, batch + shape).reshape(batch + (-1,)), flat_index(cells, shape), -1
    )
    if bool(jnp.any(at & mask)):
        bad = jnp.argwhere(at & mask)[0].tolist()
        raise ValueError(
            f"cells: reading {bad} lies in a blocked cell (an obstacle: no gas and no sensor there, docs/model.md §2)"
        )


def check_log(cells, values, mask, wind, shape, config, boundary, obstacles):
    """The prologue of the one-shot entries (:func:`gsljax.inverse.estimate`, :func:`gsljax.inverse.log_evidence`):
    the model's inputs (:func:`check_model`), the log (:func:`check_measurements`) and the obstacles checked, all
    broadcast to one batch in one float dtype, a reading in a blocked cell refused (:func:`check_unblocked`).

    Returns:
        ``(cells (*batch, T, 2), values (*batch, T), mask (*batch, T), wind (*batch, 2), shape, Boundary,
        obstacles or None, batch)``.
    """
    w, shape, b = check_model(wind, shape, config, boundary)
    cells, values, mask = check_measurements(cells, values, mask, shape)
    batch = broadcast_batch(("cells", cells.shape, 2), ("wind", w.shape, 1))
    obs = None
    if obstacles is not None:
        obs = check_obstacles(obstacles, shape, b)
        batch = broadcast_batch(("cells and wind", batch + shape, 2), ("obstacles.blocked", obs.blocked.shape, 2))
    dtype = jnp.result_type(values.dtype, w.dtype)
    t = cells.shape[-2]
    cells = jnp.broadcast_to(cells, batch + (t, 2))
    values = jnp.broadcast_to(values, batch + (t,)).astype(dtype)
    mask = jnp.broadcast_to(mask, batch + (t,))
    w = jnp.broadcast_to(w, batch + (2,)).astype(dtype)
    if obs is not None:
        check_unblocked(cells, mask, obs.blocked, batch, shape)
    return cells, values, mask, w, shape, b, obs, batch
