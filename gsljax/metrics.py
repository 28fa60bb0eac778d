"""Scores of an estimate: EMD of source maps (OTT Sinkhorn), L1/L2 errors, episode scores (eqs. 17-18)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from ott.geometry import epsilon_scheduler, geometry
from ott.problems.linear import linear_problem
from ott.solvers.linear import acceleration, sinkhorn

from gsljax.grid import check_field, is_concrete

# Sinkhorn settings, chosen against POT's exact solver (benchmarks/emd.py, README "Model choices"):
# ε-scaling from 100 ε down to ε, over-relaxation (momentum 1.5) from the first iteration, and 100
# iterations reach p99 relative error < 3 %; without momentum 80 iterations left 5 %.
# ε is in cell units of the Euclidean cost; a fixed iteration count keeps Sinkhorn a scan under vmap.
EPSILON = 0.05
ITERATIONS = 100
TRUTH_SUPPORT = 5
EPS_INIT = 100.0
EPS_DECAY = 0.8
MOMENTUM = 1.5
MOMENTUM_START = 0


def _normalise(u: jax.Array) -> jax.Array:
    """Non-negative part of ``u`` as a probability vector over cells; uniform when it has no mass."""
    pos = jnp.maximum(u, 0.0)
    total = jnp.sum(pos, axis=-1, keepdims=True)
    uniform = jnp.full_like(pos, 1.0 / pos.shape[-1])
    return jnp.where(total > 0, pos / jnp.where(total > 0, total, 1.0), uniform)


def _sinkhorn_cost(x, a, y, b, epsilon, iterations):
    # ε-scaling: start at EPS_INIT × ε and decay geometrically to ε, which converges in far fewer
    # iterations than running at the small target ε from the start.
    eps = epsilon_scheduler.Epsilon(target=epsilon, init=EPS_INIT, decay=EPS_DECAY)
    cost = jnp.sqrt(jnp.maximum(jnp.sum((x[:, None, :] - y[None, :, :]) ** 2, -1), 0.0))
    geom = geometry.Geometry(cost_matrix=cost, epsilon=eps)
    prob = linear_problem.LinearProblem(geom, a=a, b=b)
    solver = sinkhorn.Sinkhorn(
        min_iterations=iterations,
        max_iterations=iterations,
        inner_iterations=iterations,
        implicit_diff=None,
        momentum=acceleration.Momentum(start=MOMENTUM_START, value=MOMENTUM),
    )
    out = solver(prob)
    return jnp.sum(_round_to_feasible(out.matrix, a, b) * cost)


def _round_to_feasible(p, a, b):
    """Altschuler-Weed-Rigollet rounding: the nearest feasible coupling of marginals ``a``, ``b``.

    A finite Sinkhorn run leaves one marginal off; the cost of the rounded plan is an upper bound on
    the exact EMD that is much tighter than the cost of the unrounded plan.
    """
    x = jnp.minimum(a / jnp.maximum(p.sum(1), 1e-30), 1.0)
    p = p * x[:, None]
    y = jnp.minimum(b / jnp.maximum(p.sum(0), 1e-30), 1.0)
    p = p * y[None, :]
    # Clipped at 0: rounding error must not turn the correction negative (it would blow up below).
    err_a = jnp.maximum(a - p.sum(1), 0.0)
    err_b = jnp.maximum(b - p.sum(0), 0.0)
    return p + err_a[:, None] * err_b[None, :] / jnp.maximum(err_a.sum(), 1e-30)


@functools.partial(jax.jit, static_argnames=("support", "epsilon", "iterations"))
def _emd(u_est, u_true, support, epsilon, iterations):
    nx, ny = u_est.shape[-2:]
    coords = jnp.stack(jnp.meshgrid(jnp.arange(nx), jnp.arange(ny), indexing="ij"), -1)
    coords = coords.reshape(nx * ny, 2).astype(u_est.dtype)
    est = _normalise(u_est.reshape(u_est.shape[:-2] + (nx * ny,)))
    true = _normalise(u_true.reshape(u_true.shape[:-2] + (nx * ny,)))
    if support is None:

        def one(a, b):
            return _sinkhorn_cost(coords, b, coords, a, epsilon, iterations)

    else:

        def one(a, b):
            # The truth has at most `support` cells with mass: a (support × C) cost matrix suffices.
            w, idx = jax.lax.top_k(b, support)
            return _sinkhorn_cost(coords[idx], w, coords, a, epsilon, iterations)

    batch = est.shape[:-1]
    flat = jax.vmap(one)(est.reshape(-1, nx * ny), true.reshape(-1, nx * ny))
    return flat.reshape(batch)


def emd(
    u_est,
    u_true,
    *,
    truth_support: int | None = TRUTH_SUPPORT,
    epsilon: float = EPSILON,
    iterations: int = ITERATIONS,
) -> jax.Array:
    """Earth mover's distance between two source maps (paper Sec. II-B, MODEL.md §6).

    The 1-Wasserstein distance, in cell units, between the non-negative parts of ``u_est`` and ``u_true``
    normalised to unit mass (a map with no positive mass counts as uniform over the grid). Computed by
    OTT's entropic Sinkhorn at a fixed iteration count, so it vmaps as a scan.

    Args:
        u_est: ``(..., nx, ny)`` estimated sources.
        u_true: ``(..., nx, ny)`` true sources; broadcast against ``u_est``.
        truth_support: the most cells with positive mass in ``u_true``; the transport problem is then
            ``truth_support × C`` instead of ``C × C``. ``None`` for the general ``C × C`` problem.
        epsilon: entropic regularisation in cell units (smaller is closer to exact and needs more
            iterations).
        iterations: Sinkhorn iterations.

    Returns:
        ``(...)`` distances.

    Example:
        >>> import jax.numpy as jnp
        >>> a = jnp.zeros((10, 10)).at[2, 2].set(1.0)
        >>> b = jnp.zeros((10, 10)).at[2, 5].set(0.5)
        >>> round(float(emd(a, b)), 2)
        3.0
    """
    u_est = check_field("u_est", u_est)
    u_true = check_field("u_true", u_true, u_est.shape[-2:])
    batch = jnp.broadcast_shapes(u_est.shape[:-2], u_true.shape[:-2])
    u_est = jnp.broadcast_to(u_est, batch + u_est.shape[-2:])
    u_true = jnp.broadcast_to(u_true, batch + u_est.shape[-2:]).astype(u_est.dtype)
    if not (isinstance(iterations, int) and iterations >= 1):
        raise ValueError(f"iterations: must be an integer >= 1, got {iterations!r}")
    if not (float(epsilon) > 0):
        raise ValueError(f"epsilon: must be > 0, got {epsilon!r}")
    c = u_est.shape[-1] * u_est.shape[-2]
    if truth_support is not None:
        if not (isinstance(truth_support, int) and truth_support >= 1):
            raise ValueError(f"truth_support: must be an integer >= 1 or None, got {truth_support!r}")
        truth_support = min(truth_support, c)
        if is_concrete(u_true):
            n_pos = np.asarray(jnp.sum(u_true > 0, axis=(-2, -1)))
            if n_pos.size and n_pos.max() > truth_support:
                raise ValueError(
                    f"u_true: has {int(n_pos.max())} cells with positive mass, more than "
                    f"truth_support={truth_support}; raise truth_support or pass None"
                )
    return _emd(u_est, u_true, truth_support, float(epsilon), iterations)


def standard_error(a) -> float:
    """Standard error of the mean of a 1-D sample (``std(ddof=1) / sqrt(n)``; NaN for fewer than 2)."""
    a = np.asarray(a, np.float64).ravel()
    return float(a.std(ddof=1) / np.sqrt(a.size)) if a.size > 1 else float("nan")


def l1_error(f_est, f_true) -> jax.Array:
    """``‖f_est - f_true‖₁`` over the grid, shape ``(...)`` (eq. 10)."""
    return jnp.sum(jnp.abs(jnp.asarray(f_est) - jnp.asarray(f_true)), axis=(-2, -1))


def l2_error(f_est, f_true) -> jax.Array:
    """``‖f_est - f_true‖₂`` over the grid, shape ``(...)`` (MODEL.md §7, ``e_con``)."""
    return jnp.sqrt(jnp.sum((jnp.asarray(f_est) - jnp.asarray(f_true)) ** 2, axis=(-2, -1)))


def episode_score(errors, t_end, t_max: int) -> jax.Array:
    """Episode score of eqs. (17)-(18): the summed errors, extrapolated to ``t_max``, over the first error.

    ``E = (Σ_{i=0}^{t'} e[i] + e[t'] · (T_max - t')) / e[0]``.

    Args:
        errors: ``(..., L)`` per-step errors ``e[0..L-1]``, ``L >= t_end + 1``; entries after ``t_end``
            are ignored.
        t_end: ``(...)`` integer last valid step ``t'`` (``0 <= t' <= t_max``, ``t' < L``).
        t_max: ``T_max``.

    Returns:
        ``(...)`` scores.

    Example:
        >>> episode_score(jnp.array([2.0, 1.0, 0.5, 9.0]), 2, 4)
        Array(2.25, dtype=float32)
    """
    e = jnp.asarray(errors)
    if not jnp.issubdtype(e.dtype, jnp.floating):
        e = e.astype(jnp.result_type(float))
    t_end = jnp.asarray(t_end)
    if not (isinstance(t_max, int | np.integer) and t_max >= 0):
        raise ValueError(f"t_max: must be an integer >= 0, got {t_max!r}")
    if e.ndim < 1:
        raise ValueError(f"errors: expected shape (..., L), got {e.shape}")
    if is_concrete(t_end) and is_concrete(e):
        te = np.asarray(t_end)
        if te.size and (te.min() < 0 or te.max() > t_max or te.max() >= e.shape[-1]):
            raise ValueError(f"t_end: must be in [0, min(t_max, L - 1)] = [0, {min(t_max, e.shape[-1] - 1)}]")
        if e.size and np.any(np.asarray(e[..., 0]) <= 0):
            raise ValueError("errors: the first error e[0] must be > 0 to normalise the score")
    steps = jnp.arange(e.shape[-1])
    valid = steps <= t_end[..., None]
    total = jnp.sum(jnp.where(valid, e, 0.0), axis=-1)
    last = jnp.take_along_axis(e, t_end[..., None].astype(jnp.int32), axis=-1)[..., 0]
    return (total + last * (t_max - t_end)) / e[..., 0]
