"""Scores of an estimate: EMD of source maps (OTT Sinkhorn or exact dual), L1/L2 errors, episode scores (eqs. 17-18)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from gsljax.config import convert_fields
from gsljax.grid import broadcast_batch, check_field, check_positive, is_concrete
from gsljax.linalg import solve_spd_unrolled

# Sinkhorn settings, chosen against POT's exact solver (benchmarks/emd.py, docs/inverse.md "Model choices"):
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

# The "dual" solver (a truth with at most TRUTH_SUPPORT cells): damped Newton on the entropic semi-dual in
# the truth's k potentials, ε down a geometric ladder from DUAL_EPS_INIT to DUAL_EPSILON (DUAL_ITERATIONS
# rungs of one Newton and one chord step), then the exact (unregularised) dual value of the last potentials.
# Chosen against POT on the estimates episodes produce (Greedy episodes; SBL along random walks): the ladder
# 1 -> 1/32 in 6 rungs gives p99 relative error 1.3 % / 0.5 % (floor 0.1 cell), 2 -> 1/64 gave 2.3 % /
# 2.1 % with some pairs far from converged; OTT Sinkhorn at its defaults: 30 % / 10 % (its ~0.1-cell blur).
DUAL_EPSILON = 1.0 / 32
DUAL_ITERATIONS = 6
DUAL_EPS_INIT = 1.0
DUAL_STEP = 2.0  # largest potential change per Newton step, in units of the current ε
DUAL_DAMPING = 1e-3  # Levenberg term (relative to 1/ε) on the Newton matrix
SOLVERS = ("sinkhorn", "dual")
_DEFAULTS = {"sinkhorn": (EPSILON, ITERATIONS), "dual": (DUAL_EPSILON, DUAL_ITERATIONS)}


@dataclasses.dataclass(frozen=True)
class EMDOptions:
    """How an EMD is computed (docs/model.md §6): the solver and its settings, validated at construction.

    Attributes:
        solver: ``"sinkhorn"`` (OTT's entropic Sinkhorn with a rounded plan: an upper bound with ~0.1 cell
            of entropic blur; the convention of the scores) or ``"dual"`` (damped Newton on the semi-dual of
            a truth with few cells: a lower bound, exact at the maximiser, ~6x faster).
        epsilon: entropic regularisation in cell units; ``None`` for the solver's default (Sinkhorn 0.05,
            the dual's last rung 1/32).
        iterations: Sinkhorn iterations, or the dual's ε rungs; ``None`` for the default (100; 6).

    Example:
        >>> EMDOptions("dual").resolved()
        ('dual', 0.03125, 6)
    """

    solver: str = "sinkhorn"
    epsilon: float | None = None
    iterations: int | None = None

    def __post_init__(self):
        convert_fields(self)
        if self.solver not in SOLVERS:
            raise ValueError(f"EMDOptions.solver: unknown EMD solver {self.solver!r}; choose one of {list(SOLVERS)}")
        if self.iterations is not None and self.iterations < 1:
            raise ValueError(f"EMDOptions.iterations: must be an integer >= 1, got {self.iterations!r}")
        if self.epsilon is not None:
            check_positive("EMDOptions.epsilon", self.epsilon)

    def resolved(self) -> tuple[str, float, int]:
        """``(solver, epsilon, iterations)`` with the solver's defaults filled in."""
        eps0, it0 = _DEFAULTS[self.solver]
        eps = eps0 if self.epsilon is None else self.epsilon
        return self.solver, float(eps), int(it0 if self.iterations is None else self.iterations)


SCORES = EMDOptions()  # the scores' EMD (eqs. 17-18): OTT Sinkhorn at its defaults


def _normalise(u: jax.Array) -> jax.Array:
    """Non-negative part of ``u`` as a probability vector over cells; uniform when it has no mass."""
    pos = jnp.maximum(u, 0.0)
    total = jnp.sum(pos, axis=-1, keepdims=True)
    uniform = jnp.full_like(pos, 1.0 / pos.shape[-1])
    return jnp.where(total > 0, pos / jnp.where(total > 0, total, 1.0), uniform)


def _sinkhorn_cost(x, a, y, b, epsilon, iterations):
    # OTT is imported here, when a Sinkhorn EMD is first traced: `import gsljax` stays light.
    from ott.geometry import epsilon_scheduler, geometry
    from ott.problems.linear import linear_problem
    from ott.solvers.linear import acceleration, sinkhorn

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


def _dual_schedule(epsilon, levels):
    """ε of each rung: a geometric ladder from ``DUAL_EPS_INIT`` down to ``epsilon``."""
    return np.geomspace(max(DUAL_EPS_INIT, epsilon), epsilon, levels)


def _dual_cost(w, cost, a, epsilon, iterations):
    """Exact-dual EMD of a truth with few cells: ``max_g Σ_i w_i g_i + Σ_j a_j min_i (c_ij - g_i)``.

    The transport problem's dual with the estimate's potentials eliminated (the c-transform) has one
    variable per truth cell (k ≤ 5). Its entropic smoothing (a log-sum-exp in place of the min) is smooth
    and concave; damped Newton steps on it, with ε shrinking, bring ``g`` close to the maximiser. The value
    returned is the *unregularised* dual at that ``g``: a lower bound on the exact EMD for any ``g`` (weak
    duality), equal to it at the maximiser, so there is no entropic blur.

    Args:
        w: ``(k,)`` truth weights (sum 1; zeros for unused slots).
        cost: ``(k, C)`` distances from the truth cells to every cell.
        a: ``(C,)`` estimate weights (sum 1).
    """
    k = w.shape[0]
    act = w > 0
    logw = jnp.where(act, jnp.log(jnp.where(act, w, 1.0)), -1e9)
    m = act.astype(a.dtype)
    # The dual is invariant to adding a constant to every active g: this rank-one term fixes that
    # direction without changing the step within the others (the gradient sums to zero over them).
    gauge = m[:, None] * m[None, :] / jnp.sum(m)

    def pieces(g, eps):
        pi = jax.nn.softmax((g[:, None] - cost) / eps + logw[:, None], axis=0)  # (k, C) share of cell j
        pa = pi * a[None, :]  # the plan with the estimate's marginal exact
        rows = jnp.sum(pa, axis=1)
        return pi, pa, rows, w - rows

    def damped(g, dg, eps):
        # A step changes no potential by more than DUAL_STEP·ε (the scale on which π moves).
        big = jnp.max(jnp.abs(dg))
        return g + dg * jnp.minimum(1.0, DUAL_STEP * eps / jnp.maximum(big, 1e-30))

    def level(g, eps):
        pi, pa, rows, grad = pieces(g, eps)
        hess = (jnp.diag(rows) - pa @ pi.T) / eps  # minus the Hessian (positive semi-definite)
        hess = hess + jnp.diag(jnp.where(act, DUAL_DAMPING / eps, 1.0)) + gauge
        g = damped(g, solve_spd_unrolled(hess, grad), eps)
        # Second step of the rung: the same matrix (a chord step), new gradient; saves the k×k×C product.
        _, _, _, grad = pieces(g, eps)
        return damped(g, solve_spd_unrolled(hess, grad), eps), None

    sched = jnp.asarray(_dual_schedule(epsilon, iterations), a.dtype)
    g, _ = jax.lax.scan(level, jnp.zeros(k, a.dtype), sched)
    hard = jnp.min(jnp.where(act[:, None], cost - g[:, None], jnp.inf), axis=0)
    return jnp.sum(w * g) + jnp.sum(a * hard)


def emd_unchecked(u_est, u_true, support: int | None, options: EMDOptions = SCORES) -> jax.Array:
    """:func:`emd` without the checks, for traced callers (the environment's reward, the evaluator).

    Args:
        u_est: ``(..., nx, ny)`` estimated sources.
        u_true: ``(..., nx, ny)`` true sources, the same shape; at most ``support`` cells with mass.
        support: the truth's most cells with mass (``None``: the general ``C x C`` Sinkhorn problem).
        options: the solver (static).
    """
    solver, epsilon, iterations = options.resolved()
    return _emd(u_est, u_true, support, epsilon, iterations, solver)


@functools.partial(jax.jit, static_argnames=("support", "epsilon", "iterations", "solver"))
def _emd(u_est, u_true, support, epsilon, iterations, solver="sinkhorn"):
    nx, ny = u_est.shape[-2:]
    coords = jnp.stack(jnp.meshgrid(jnp.arange(nx), jnp.arange(ny), indexing="ij"), -1)
    coords = coords.reshape(nx * ny, 2).astype(u_est.dtype)
    est = _normalise(u_est.reshape(u_est.shape[:-2] + (nx * ny,)))
    true = _normalise(u_true.reshape(u_true.shape[:-2] + (nx * ny,)))
    if support is None:

        def one(a, b):
            return _sinkhorn_cost(coords, b, coords, a, epsilon, iterations)

    elif solver == "sinkhorn":

        def one(a, b):
            # The truth has at most `support` cells with mass: a (support × C) cost matrix suffices.
            w, idx = jax.lax.top_k(b, support)
            return _sinkhorn_cost(coords[idx], w, coords, a, epsilon, iterations)

    else:
        # Cell-to-cell distances as a compile-time constant (C × C): gathering the truth's rows is cheaper
        # than recomputing them from the coordinates (measured 3.8 µs per pair).
        xy = np.indices((nx, ny)).reshape(2, -1)
        dist = jnp.asarray(np.hypot(*(xy[:, :, None] - xy[:, None, :])), u_est.dtype)

        def one(a, b):
            w, idx = jax.lax.top_k(b, support)
            return _dual_cost(w, dist[idx], a, epsilon, iterations)

    batch = est.shape[:-1]
    # NaN never hides: _normalise would read a non-finite map as "no mass" (uniform) and score it finite.
    broken = ~jnp.all(jnp.isfinite(u_est), axis=(-2, -1)) | ~jnp.all(jnp.isfinite(u_true), axis=(-2, -1))
    if not batch:
        # One pair (e.g. under the caller's vmap): no inner vmap over a batch of one, whose extra unit
        # axis made the dual solver ~3x slower under an outer vmap.
        return jnp.where(broken, jnp.nan, one(est, true))
    flat = jax.vmap(one)(est.reshape(-1, nx * ny), true.reshape(-1, nx * ny))
    return jnp.where(broken, jnp.nan, flat.reshape(batch))


def emd(
    u_est,
    u_true,
    *,
    truth_support: int | None = TRUTH_SUPPORT,
    options: EMDOptions | None = None,
    solver: str | None = None,
    epsilon: float | None = None,
    iterations: int | None = None,
) -> jax.Array:
    """Earth mover's distance between two source maps (paper Sec. II-B, docs/model.md §6).

    The 1-Wasserstein distance, in cell units, between the non-negative parts of ``u_est`` and ``u_true``
    normalised to unit mass (a map with no positive mass counts as uniform over the grid; a map holding
    NaN or inf gives NaN, also inside ``jit``). Both solvers run a fixed number of iterations, so they vmap
    as a scan:

    - ``"sinkhorn"`` (the scores' convention, docs/model.md §6): OTT's entropic Sinkhorn and the cost of its
      rounded plan, an upper bound that carries an entropic blur of ~0.1 cell at the default ε.
    - ``"dual"``: for a truth with at most ``truth_support`` cells, damped Newton on the k-variable
      semi-dual and its exact dual value (a lower bound, no blur): ~6× faster than Sinkhorn and ~10×
      closer to the exact EMD on the estimates episodes produce.

    Args:
        u_est: ``(..., nx, ny)`` estimated sources.
        u_true: ``(..., nx, ny)`` true sources; broadcast against ``u_est``.
        truth_support: the most cells with positive mass in ``u_true``; the transport problem is then
            ``truth_support × C`` instead of ``C × C``. ``None`` for the general ``C × C`` problem
            (``"sinkhorn"`` only).
        options: an :class:`EMDOptions`; or give its fields as the shorthands below (not both).
        solver: ``"sinkhorn"`` (default) or ``"dual"``.
        epsilon: entropic regularisation in cell units (Sinkhorn: its ε, default 0.05; dual: the last
            rung of its ε ladder, default 1/32). Smaller is closer to exact and needs more iterations.
        iterations: Sinkhorn iterations (default 100), or the dual's ε rungs (default 6; two Newton-type
            steps each).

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
    batch = broadcast_batch(("u_est", u_est.shape, 2), ("u_true", u_true.shape, 2))
    u_est = jnp.broadcast_to(u_est, batch + u_est.shape[-2:])
    u_true = jnp.broadcast_to(u_true, batch + u_est.shape[-2:]).astype(u_est.dtype)
    shorthand = {"solver": solver, "epsilon": epsilon, "iterations": iterations}
    if options is None:
        options = EMDOptions(**{k: v for k, v in shorthand.items() if v is not None})
    elif not isinstance(options, EMDOptions):
        raise ValueError(f"options: expected an EMDOptions, got {type(options).__name__}")
    elif any(v is not None for v in shorthand.values()):
        raise ValueError("emd: give the solver settings as options=EMDOptions(...) or as keywords, not both")
    solver = options.solver
    c = u_est.shape[-1] * u_est.shape[-2]
    if truth_support is None and solver == "dual":
        raise ValueError("solver='dual' needs a truth_support (the truth's most cells with mass); use 'sinkhorn'")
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
            if n_pos.size and n_pos.min() == 0:
                raise ValueError(
                    "u_true: a map with no positive mass (uniform over the grid) does not fit truth_support; "
                    "pass truth_support=None"
                )
    return emd_unchecked(u_est, u_true, truth_support, options)


def standard_error(a) -> float:
    """Standard error of the mean of a 1-D sample (``std(ddof=1) / sqrt(n)``; NaN for fewer than 2)."""
    a = np.asarray(a, np.float64).ravel()
    return float(a.std(ddof=1) / np.sqrt(a.size)) if a.size > 1 else float("nan")


def paired(a, b) -> dict:
    """Policy ``a`` against policy ``b`` scored on the *same* episodes (``a[i]``, ``b[i]``: episode ``i``'s
    scores, 1-D, equal length).

    ``difference``: mean of ``a - b`` with the standard error of those per-episode differences — the
    episodes' own difficulty cancels, so it is smaller than the two scores' standard errors combined
    when the scores are correlated (they are: a hard scenario is hard for every policy). ``ratio``:
    ``mean(a) / mean(b)`` with its delta-method standard error ``se(a - r b) / |mean(b)|`` (first order in
    the sample means' errors; docs/model.md §7). Episodes where either score is not finite (a non-finite
    model state) are left out of both and counted in ``excluded``."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.ndim != 1 or a.shape != b.shape:
        raise ValueError(f"paired: need two 1-D score arrays of the same length, got shapes {a.shape} and {b.shape}")
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    nan = float("nan")
    if a.size == 0:
        diff = {"mean": nan, "se": nan}
        ratio = {"mean": nan, "se": nan}
    else:
        r = float(a.mean() / b.mean()) if b.mean() != 0 else nan
        diff = {"mean": float((a - b).mean()), "se": standard_error(a - b)}
        ratio = {"mean": r, "se": standard_error(a - r * b) / abs(float(b.mean())) if np.isfinite(r) else nan}
    return {"difference": diff, "ratio": ratio, "episodes": int(a.size), "excluded": int((~ok).sum())}


def l1_error(f_est, f_true) -> jax.Array:
    """``‖f_est - f_true‖₁`` over the grid, shape ``(...)`` (eq. 10)."""
    return jnp.sum(jnp.abs(jnp.asarray(f_est) - jnp.asarray(f_true)), axis=(-2, -1))


def l2_error(f_est, f_true) -> jax.Array:
    """``‖f_est - f_true‖₂`` over the grid, shape ``(...)`` (docs/model.md §7, ``e_con``)."""
    return jnp.sqrt(jnp.sum((jnp.asarray(f_est) - jnp.asarray(f_true)) ** 2, axis=(-2, -1)))


def episode_score(errors, t_end, t_max: int) -> jax.Array:
    """Episode score of eqs. (17)-(18): the summed errors, extrapolated to ``t_max``, over the first error.

    ``E = (Σ_{i=0}^{t'} e[i] + e[t'] · (T_max - t')) / e[0]``.

    Args:
        errors: ``(..., L)`` per-step errors ``e[0..L-1]``, ``L >= t_end + 1``; entries after ``t_end``
            are ignored.
        t_end: ``(...)`` integer last valid step ``t'`` (``0 <= t' <= t_max``, ``t' < L``).
        t_max: ``T_max``.

    Concrete inputs are checked: errors must be finite (a non-finite model state must not be averaged
    into a score) and ``e[0] > 0``, ``t_end`` integers in range.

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
    if not (isinstance(t_max, int | np.integer) and not isinstance(t_max, bool) and t_max >= 0):
        raise ValueError(f"t_max: must be an integer >= 0, got {t_max!r}")
    if e.ndim < 1:
        raise ValueError(f"errors: expected shape (..., L), got {e.shape}")
    if not jnp.issubdtype(t_end.dtype, jnp.integer):
        raise ValueError(f"t_end: must be integers (the last valid step), got {t_end.dtype}")
    try:
        jnp.broadcast_shapes(t_end.shape, e.shape[:-1])
    except ValueError:
        raise ValueError(
            f"t_end: shape {t_end.shape} does not match errors {e.shape} (expected {e.shape[:-1]})"
        ) from None
    if is_concrete(t_end) and is_concrete(e):
        te = np.asarray(t_end)
        if te.size and (te.min() < 0 or te.max() > t_max or te.max() >= e.shape[-1]):
            raise ValueError(f"t_end: must be in [0, min(t_max, L - 1)] = [0, {min(t_max, e.shape[-1] - 1)}]")
        used = np.arange(e.shape[-1]) <= te[..., None]
        broken = np.any(used & ~np.isfinite(np.asarray(e)), axis=-1)
        if broken.any():
            raise ValueError(
                f"errors: {int(broken.sum())} episode(s) hold NaN or inf up to t_end (a broken model state); "
                "a score would hide it"
            )
        if e.size and np.any(np.asarray(e[..., 0]) <= 0):
            raise ValueError("errors: the first error e[0] must be > 0 to normalise the score")
    steps = jnp.arange(e.shape[-1])
    valid = steps <= t_end[..., None]
    total = jnp.sum(jnp.where(valid, e, 0.0), axis=-1)
    last = jnp.take_along_axis(e, t_end[..., None].astype(jnp.int32), axis=-1)[..., 0]
    return (total + last * (t_max - t_end)) / e[..., 0]
