"""Dense float64 reference computations the tests compare against (never used by the library), and a
scripted walk."""

import itertools

import jax
import numpy as np

from gsljax.env import EnvConfig
from gsljax.inverse import SBLConfig
from gsljax.physics import forward
from gsljax.physics.scenario import ScenarioConfig

# The paper's constant noise: the noise terms the default learns from the innovations off (docs/model.md §5k).
CONSTANT_NOISE = dict(learn_relative_noise=False, learn_shot_noise=False, learn_additive_noise=False)


def dense_posterior(
    cells,
    values,
    wind,
    shape,
    gamma,
    tau_s,
    tau_m,
    *,
    boundary="dirichlet",
    mask=None,
    overrelax=SBLConfig.overrelax,
    obstacles=None,
):
    """Gaussian posterior over z = [f; u] from the joint precision of docs/model.md §5a (O(C³)), with ``gamma``
    the γ update from it (:func:`dense_gamma`, the library's default ``overrelax`` unless told). With
    ``obstacles`` the operator has their walls and a blocked cell has no ``u`` variable at all (``u = 0``)."""
    nx, ny = shape
    c = nx * ny
    a = forward.operator_dense(wind, shape, boundary=boundary, obstacles=obstacles)
    if obstacles is not None:
        return _dense_posterior_blocked(cells, values, a, shape, gamma, tau_s, tau_m, mask, overrelax, obstacles)
    n = np.zeros(c)
    b = np.zeros(c)
    for t, (x, y) in enumerate(np.asarray(cells)):
        if mask is None or mask[t]:
            n[x * ny + y] += 1
            b[x * ny + y] += values[t]
    g = np.broadcast_to(np.asarray(gamma, np.float64), shape).ravel()
    tau_m = np.broadcast_to(np.asarray(tau_m, np.float64), shape).ravel()  # a number, or per cell (§5k)
    lam = np.block(
        [
            [tau_s * a.T @ a + np.diag(tau_m * n), -tau_s * a.T],
            [-tau_s * a, tau_s * np.eye(c) + np.diag(1.0 / g)],
        ]
    )
    cov = np.linalg.inv(lam)
    mu = cov @ np.concatenate([tau_m * b, np.zeros(c)])
    var = np.diag(cov)
    post = {
        "f_mean": mu[:c].reshape(shape),
        "u_mean": mu[c:].reshape(shape),
        "f_var": var[:c].reshape(shape),
        "u_var": var[c:].reshape(shape),
    }
    post["gamma"] = dense_gamma(g.reshape(shape), post, overrelax)
    return post


def _dense_posterior_blocked(cells, values, a, shape, gamma, tau_s, tau_m, mask, overrelax, obstacles):
    """:func:`dense_posterior` over ``[f; u_open]``: the blocked cells' ``u`` left out of the joint."""
    nx, ny = shape
    c = nx * ny
    open_ = ~np.asarray(obstacles.blocked, bool).ravel()
    p = np.eye(c)[:, open_]  # C x C_open: u = P u_open
    n, b = np.zeros(c), np.zeros(c)
    for t, (x, y) in enumerate(np.asarray(cells)):
        if mask is None or mask[t]:
            n[x * ny + y] += 1
            b[x * ny + y] += values[t]
    g = np.broadcast_to(np.asarray(gamma, np.float64), shape).ravel()[open_]
    tau_m = np.broadcast_to(np.asarray(tau_m, np.float64), shape).ravel()
    lam = np.block(
        [
            [tau_s * a.T @ a + np.diag(tau_m * n), -tau_s * a.T @ p],
            [-tau_s * p.T @ a, tau_s * np.eye(open_.sum()) + np.diag(1.0 / g)],
        ]
    )
    cov = np.linalg.inv(lam)
    mu = cov @ np.concatenate([tau_m * b, np.zeros(open_.sum())])
    var = np.diag(cov)
    u_mean, u_var = np.zeros(c), np.zeros(c)
    u_mean[open_], u_var[open_] = mu[c:], var[c:]
    post = {
        "f_mean": mu[:c].reshape(shape),
        "u_mean": u_mean.reshape(shape),
        "f_var": var[:c].reshape(shape),
        "u_var": u_var.reshape(shape),
    }
    full = np.zeros(c)
    full[open_] = g
    post["gamma"] = dense_gamma(full.reshape(shape), post, overrelax)
    return post


def dense_log_evidence(cells, values, wind, gamma, tau, shape, tau_s, obstacles=None):
    """``log N(o; 0, S A⁻¹ D A⁻ᵀ Sᵀ + diag(1/τ_{c_t}))`` in float64, by slogdet and solve (``D = diag(γ + 1/τs)``,
    ``tau`` per cell)."""
    a = forward.operator_dense(wind, shape, obstacles=obstacles)
    d = np.asarray(gamma, np.float64).ravel() + 1.0 / tau_s
    ainv = np.linalg.inv(a)
    cov_f = ainv @ np.diag(d) @ ainv.T
    idx = cells[:, 0] * shape[1] + cells[:, 1]
    cov = cov_f[np.ix_(idx, idx)] + np.diag(1.0 / np.asarray(tau, np.float64).ravel()[idx])
    _, logdet = np.linalg.slogdet(cov)
    return -0.5 * (values @ np.linalg.solve(cov, values) + logdet + len(values) * np.log(2 * np.pi))


def data_scale(values, mask=None):
    """The measurement unit of docs/model.md §5f, by hand: the largest |o| used, 1 if none is non-zero."""
    a = np.abs(np.asarray(values, np.float64))
    if mask is not None:
        a = a[np.asarray(mask)]
    m = a.max() if a.size else 0.0
    return m if m > 0 else 1.0


def dense_tau(cells, values, post, mask=None):
    """The EM update of the measurement precision (docs/model.md §5h), measurement by measurement, in the
    units of ``values``: ``N / Σ_t ((o_t − μ_{c_t})² + h_{c_t})`` (unclipped; the callers clip it)."""
    c = np.asarray(cells)
    keep = np.ones(len(c), bool) if mask is None else np.asarray(mask)
    mu, h = post["f_mean"][c[:, 0], c[:, 1]], post["f_var"][c[:, 0], c[:, 1]]
    return keep.sum() / np.sum(((np.asarray(values, np.float64) - mu) ** 2 + h)[keep])


def dense_gamma(gamma, post, overrelax=1.0, cap=1e3):
    """The γ update of docs/model.md §5d by hand from the posterior for ``gamma``: ``E[u²] = û² + Var(u)``
    (EM), over-relaxed ``γ (E[u²]/γ)^ω`` with the extra factor ``(E[u²]/γ)^(ω-1)`` kept in ``[1e-2, 1e2]`` and
    the result at most ``cap`` (GAMMA_MAX, 1e3 in the model's unit: pass ``1e3 s²`` for
    a ``gamma`` in the measurements' units)."""
    em = post["u_mean"] ** 2 + post["u_var"]
    if overrelax == 1.0:
        return em
    gamma = np.asarray(gamma, np.float64)
    ratio = np.divide(em, gamma, out=np.zeros_like(em), where=gamma > 0)  # γ = 0: a blocked cell, kept at 0
    return np.minimum(em * np.clip(ratio ** (overrelax - 1.0), 1e-2, 1e2), cap)


def dense_sbl(
    cells,
    values,
    wind,
    shape,
    gamma0,
    tau_s,
    tau_m,
    iterations,
    *,
    scale=1.0,
    learn_tau_m=False,
    overrelax=SBLConfig.overrelax,
    relative_noise=0.0,
    shot_noise=0.0,
    **kw,
):
    """``iterations`` SBL iterations with the dense oracle; returns the last posterior dict (with
    ``tau_m``, the precision after the last update, in the measurements' units).

    ``scale``: the unit the hyperparameters are in (``"auto"``: :func:`data_scale`). A model normalised
    by ``s`` is the model in the measurements' units with ``τs/s²``, ``τm/s²`` and ``γ0·s²``.
    ``learn_tau_m``: with each γ update, τm's EM update (:func:`dense_tau`), in ``[10, τm]`` normalised;
    ``overrelax``: the γ update's ω (:func:`dense_gamma`); ``relative_noise`` σr, ``shot_noise`` q (in the
    measurements' unit): each iteration's readings at cell c have variance ``1/τm + q |f̂_c| + (σr f̂_c)²`` with the
    previous iteration's ``f̂`` (0 before the first)."""
    s = data_scale(values, kw.get("mask")) if scale == "auto" else float(scale)
    g = np.broadcast_to(np.asarray(gamma0, np.float64), shape) * s**2
    tau = tau_m / s**2
    f_prev = np.zeros(shape)
    for _ in range(iterations):
        taus = 1.0 / (1.0 / tau + shot_noise * np.abs(f_prev) + (relative_noise * f_prev) ** 2)
        post = dense_posterior(cells, values, wind, shape, g, tau_s / s**2, taus, **kw)
        f_prev = post["f_mean"]
        g = post["gamma"] = dense_gamma(g, post, overrelax, cap=1e3 * s**2)
        if learn_tau_m:
            tau = float(np.clip(dense_tau(cells, values, post, kw.get("mask")), 10.0 / s**2, tau_m / s**2))
    post["tau_m"] = tau
    return post


def rel_err(a, b):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.abs(a - b).max() / max(np.abs(b).max(), 1e-12)


def dense_incremental(
    cells,
    values,
    wind,
    shape,
    gamma0,
    tau_s,
    tau_m,
    prior_every,
    *,
    scale=1.0,
    boundary="dirichlet",
    learn_tau_m=False,
    refresh_iterations=SBLConfig.refresh_iterations,
    overrelax=SBLConfig.overrelax,
    relative_noise=0.0,
    learn_relative_noise=False,
    shot_noise=0.0,
    learn_shot_noise=False,
    learn_additive_noise=False,
    noise_temper=1.0,
):
    """The environment's inverse-model schedule with the dense oracle: after each measurement the
    Gaussian posterior for the current γ, then γ <- E[u²] on every ``prior_every``-th measurement.
    ``refresh_iterations`` k: at a refresh k SBL iterations in all — the posterior of each refreshed γ
    (and τm) and the EM step from it, k - 1 times, before the last refresh (the step's posterior is the
    last of them). ``overrelax``: the γ update's ω (:func:`dense_gamma`).

    ``scale="auto"``: the unit is the largest |o| so far (docs/model.md §5f) and γ is held in units of
    it: the posterior after measurement t is that of ``τs/s_t²``, ``τm/s_t²``, ``γ'·s_t²``.
    ``learn_tau_m``: τm too is refreshed with γ (:func:`dense_tau`), held normalised like γ; each
    posterior dict then has ``tau_m`` (after the update, in the measurements' units).
    ``relative_noise`` σr, ``shot_noise`` q (in the measurements' unit): a cell's readings have variance
    ``s²/τm + a + q |f̂_c| + (σr f̂_c)²`` (in the measurements' units, a = 0 unless learnt) with ``f̂`` the
    posterior of the last refresh (0 before the first), §5k. ``learn_additive_noise`` / ``learn_shot_noise`` /
    ``learn_relative_noise``: a / q / σr² refitted at each refresh to the innovations so far — each reading
    against the previous step's posterior at its cell (from the second reading on; its mean in the model's unit
    at the reading, its variance as held before it): ``x = (1, |f̂|, f̂²)``, ``y = (o − f̂)² − h − 1/τm``,
    weights ``1/(h + 1/τm + θ·x)²`` (θ the current estimates) — ``y ≈ θ·x`` by
    non-negative least squares over the learnt terms (the told ones' part moved into y), each with one prior
    reading ``(x_k = 1, y = told value, w = 1)``: the subset of least squares among those whose normal equations
    give no negative term (:func:`_noise_fit`). Sums carried to a new unit exactly as the terms of a reading of
    that unit would be (``x_k`` ∝ the unit to the power 0, 1, 2, ``y`` and ``1/√w`` to 2). θ in ``[0, 100]``
    normalised; ``tau_m`` reported as ``1/(1/τm + a)``. ``noise_temper``: the learnt terms weigh the readings times
    it (the reported ones as learnt)."""
    g = np.full(shape, float(gamma0))  # in units of the scale²
    tau = float(tau_m)  # normalised
    rel = np.zeros(shape)  # q |f̂| + (σr f̂)² in the measurements' units
    a_meas, q_meas, sigma = 0.0, float(shot_noise), float(relative_noise)  # in the measurements' units
    learn = (learn_additive_noise, learn_shot_noise, learn_relative_noise)
    ys, grams = np.zeros(3), np.zeros((3, 3))  # Σ w x y, Σ w x xᵀ, in the unit of the step
    posts = []
    s_prev = None
    for t in range(len(cells)):
        s = data_scale(values[: t + 1]) if scale == "auto" else float(scale)
        c, v = cells[: t + 1], values[: t + 1]
        if s_prev is not None and s != s_prev:
            # x_k is r^k times smaller in the new unit, y and the variance r² times (w r⁴ times larger).
            r = s / s_prev
            p = np.array([0.0, 1.0, 2.0])
            ys = ys * r ** (4 - 2 - p)
            grams = grams * r ** (4 - p[:, None] - p[None, :])
        if any(learn) and posts:
            x_, y_ = cells[t]
            f_c = posts[-1]["f_mean"][x_, y_] / s  # the previous posterior's mean, in the new unit
            h_c = posts[-1]["f_var"][x_, y_] / s_prev**2  # its variance, normalised (held as it is)
            x = np.array([1.0, abs(f_c), f_c**2])
            theta = np.array([a_meas / s**2, q_meas / s, sigma**2])
            w = 1.0 / (h_c + 1.0 / tau + theta @ x) ** 2
            y = (values[t] / s - f_c) ** 2 - h_c - 1.0 / tau
            ys, grams = ys + w * x * y, grams + w * np.outer(x, x)
        s_prev = s

        def solve(g, rel, tau, c=c, v=v, s=s):
            taus = 1.0 / (s**2 / tau + rel)
            return dense_posterior(c, v, wind, shape, g * s**2, tau_s / s**2, taus, boundary=boundary)

        post = solve(g, rel, tau)
        if (t + 1) % prior_every == 0:
            for i in range(refresh_iterations):
                if i:
                    post = solve(g, rel, tau)
                post["gamma"] = dense_gamma(g * s**2, post, overrelax, cap=1e3 * s**2)
                g = post["gamma"] / s**2
                if any(learn):
                    a, q, s2 = _noise_fit(ys, grams, np.array([0.0, shot_noise / s, relative_noise**2]), learn)
                    a_meas, q_meas, sigma = a * s**2, q * s, float(np.sqrt(s2))
                t_a, t_q, t_s = (noise_temper if k else 1.0 for k in learn)  # the learnt terms tempered
                rel = t_a * a_meas + t_q * q_meas * np.abs(post["f_mean"]) + t_s * (sigma * post["f_mean"]) ** 2
                if learn_tau_m:
                    tau = float(np.clip(dense_tau(c, v, post) * s**2, 10.0, tau_m))
        post["tau_m"] = 1.0 / (s**2 / tau + a_meas)
        post["relative_noise"] = sigma
        post["shot_noise"] = q_meas
        posts.append(post)
    return posts


def _noise_fit(ys, grams, told, learn):
    """θ of :func:`dense_incremental`'s fit: over every subset of the learnt terms (the others 0, the told ones
    fixed), the least-squares solution with the prior readings; the feasible one (no negative term) of least
    weighted squares, each evaluated directly as ``θᵀ(G + I_L)θ − 2 θᵀ(Σ w x y + told_L)`` restricted to the
    learnt terms."""
    free = [k for k in range(3) if learn[k]]
    fixed = [k for k in range(3) if not learn[k]]
    r = ys - grams[:, fixed] @ told[fixed] + told
    a = grams + np.eye(3)
    best, best_loss = np.where(learn, 0.0, told), 0.0
    for size in range(1, len(free) + 1):
        for sub in itertools.combinations(free, size):
            idx = list(sub)
            th = np.linalg.solve(a[np.ix_(idx, idx)], r[idx])
            full = np.zeros(len(free))
            full[[free.index(k) for k in idx]] = th
            loss = full @ a[np.ix_(free, free)] @ full - 2.0 * full @ r[free]
            if (th >= 0).all() and loss < best_loss:
                best = np.where(learn, 0.0, told)
                best[idx] = th
                best_loss = loss
    return tuple(float(v) for v in np.where(learn, np.clip(best, 0.0, 100.0), told))


# A 3 x 3 grid the snake covers in a few moves (termination by coverage; the eager environment check).
SNAKE = EnvConfig(scenario=ScenarioConfig(shape=(3, 3), border=1, max_sources=1), t_max=100, reward="concentration")


def snake(env, key, steps=None):
    """Walk to (0, 0), then snake over the 3 x 3 grid: every cell visited, never leaving. Returns the moves
    (the first ``steps`` of them) and ``[(obs, state, reward, terminated, truncated, info)]`` from the reset on."""
    obs, state = env.reset(key)
    x, y = np.asarray(state.pos)
    moves = ([1] * x + [3] * y + [2, 2, 0, 3, 3, 0, 2, 2])[:steps]
    out = [(obs, state, None, None, None, None)]
    for a in moves:
        obs, state, r, term, trunc, info = env.step(jax.random.PRNGKey(a), state, a)
        out.append((obs, state, r, term, trunc, info))
    return moves, out


def assert_same_training(got, want, start) -> None:
    """Two programs' float32 runs of the same training (parameter trees ``got``, ``want`` from ``start``) agree as
    far as round-off lets them, on any CPU.

    Adam's step is ~lr·m̂/√v̂ in every coordinate whatever the gradient's scale, so a rounding difference in a
    near-zero gradient moves that coordinate by a fraction of lr, and such differences compound update by update:
    no elementwise tolerance tuned on one machine holds on another. A different update (another key, batch, seed
    or loss) instead moves most coordinates by ~lr. So the check is on what round-off cannot grow: the runs differ
    by at most 1 % of how far training moved the parameters, and at most 1 % of the coordinates differ by more
    than float32 round-off (1e-5 relative)."""
    g, w, s = (
        np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in jax.tree.leaves(t)]) for t in (got, want, start)
    )
    moved, diff = np.linalg.norm(w - s), np.linalg.norm(g - w)
    assert moved > 0, "the training did not move the parameters"
    assert diff <= 1e-2 * moved, f"the runs differ by {diff:.3g}, {diff / moved:.2%} of training's move {moved:.3g}"
    off = np.abs(g - w) > 1e-5 * np.abs(w) + 1e-6
    assert off.mean() <= 1e-2, f"{off.sum()} of {off.size} parameters differ beyond round-off"


def random_batch(rng, b, steps, shape):
    """``b`` scenarios' random logs for vmap-vs-loop checks: winds ``(b, 2)``, cells ``(b, steps, 2)``, values
    ``(b, steps)`` in [0, 1) and ``valid`` ``(b, steps)`` (70 % of the measurements), so that the scenarios'
    γ refreshes fall out of phase."""
    winds = rng.uniform(-1, 1, (b, 2))
    cells = rng.integers(0, shape, (b, steps, 2))
    vals = rng.uniform(0, 1, (b, steps))
    return winds, cells, vals, rng.uniform(size=(b, steps)) < 0.7


def dense_covariance(config, state) -> np.ndarray:
    """``(n, n)`` the dense float64 posterior covariance of ``f`` (normalised units, the cells row-major) of one
    environment ``state`` of ``config`` (an :class:`gsljax.env.EnvConfig`) for its ``γ`` and read counts:
    ``(Aᵀ D⁻¹ A + τm diag(counts))⁻¹``, ``D = γ + 1/τs`` (docs/model.md §5a)."""
    sbl = state.sbl
    a = forward.operator_dense(np.asarray(state.scenario.wind, np.float64), config.shape,
                               boundary=config.scenario.boundary)  # fmt: skip
    d = np.asarray(sbl.gamma, np.float64).ravel() + 1.0 / config.inverse.tau_s
    q = a.T @ np.diag(1.0 / d) @ a + config.inverse.tau_m * np.diag(np.asarray(sbl.counts, np.float64).ravel())
    return np.linalg.inv(q)


def benchmark(name: str):
    """The script ``benchmarks/<name>.py`` as a module (its yardsticks checked by the tests)."""
    import importlib
    import os
    import sys
    from pathlib import Path

    path = str(Path(__file__).resolve().parents[1] / "benchmarks")
    sys.path.insert(0, path)  # the scripts import each other as top-level modules
    env = dict(os.environ)  # and may set variables for their own process (inverse.py: OpenBLAS threads)
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(path)
        os.environ.clear()
        os.environ.update(env)
