"""A noise that grows with the concentration (``SBLConfig.shot_noise``, ``relative_noise``, docs/model.md §5k):
both routes and the planners' downdates against the dense float64 oracle with the same per-cell precisions and
the same innovation fit (tests/helpers.py), jitted, eager and vmapped; the learnt terms recover a sensor's."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import inverse
from gsljax.inverse import sensor
from gsljax.physics import forward
from gsljax.policies import planners
from tests.helpers import dense_incremental, dense_posterior, dense_sbl, random_batch, rel_err

FIELDS = ("f_mean", "f_var", "u_mean", "u_var")
SHAPE = (5, 6)
WIND = np.array([0.6, 0.3])


def _walk(seed, steps, shape=SHAPE):
    """A random log on ``shape`` with a revisit, plume-like values (0 … 30): the relative term dominates
    where the values are large."""
    rng = np.random.default_rng(seed)
    cells = np.stack([rng.integers(0, shape[0], steps), rng.integers(0, shape[1], steps)], -1)
    cells[steps // 2] = cells[0]
    return cells, 30.0 * rng.uniform(0, 1, steps) ** 2


def _config(sigma, learn=False, shot=0.0, learn_shot=False, **kw):
    return inverse.SBLConfig(
        tau_s=30.0,
        tau_m=300.0,
        prior_every=3,
        relative_noise=sigma,
        learn_relative_noise=learn,
        shot_noise=shot,
        learn_shot_noise=learn_shot,
        **kw,
    )


def _oracle(cells, vals, cfg, **kw):
    """The dense oracle's incremental schedule for ``cfg``'s hyperparameters, in the data's own unit."""
    return dense_incremental(
        cells, vals, WIND, SHAPE, cfg.gamma0, cfg.tau_s, cfg.tau_m, cfg.prior_every, scale="auto", **kw
    )


def test_relative_precision_is_the_inverse_of_the_summed_variances():
    tau, f = 300.0, np.array([0.0, 0.1, 1.0, -2.0])
    got = np.asarray(sensor.relative_precision(tau, sensor.concentration_variance(jnp.asarray(f), 0.2, 0.4)))
    np.testing.assert_allclose(got, 1.0 / (1.0 / tau + 0.2 * np.abs(f) + (0.4 * f) ** 2), rtol=1e-6)
    assert got[0] == pytest.approx(tau) and (got <= tau).all() and (got > 0).all()


def test_noise_fit_is_the_nonnegative_least_squares_solution():
    # Readings whose excess variance is exactly q |f| + σr² f², weight 1 each, against a brute-force minimum of
    # the weighted squares plus the prior readings' (x = 1, y = 0, w = 1 per learnt term) over a (q, σr²) grid.
    f = np.linspace(0.2, 3.0, 40)
    x1, x2 = f, f * f
    q, s2 = np.meshgrid(np.linspace(0, 1, 501), np.linspace(0, 0.4, 401), indexing="ij")

    def fit(y, *told_learn, n=1):
        # n copies of each reading: y summed n times (the caller's), the squares of x n times.
        sums = [np.sum(x1 * y), np.sum(x2 * y), n * np.sum(x1 * x1), n * np.sum(x1 * x2), n * np.sum(x2 * x2)]
        got = np.asarray(sensor.learnt_noise(jnp.asarray(sums), *told_learn, 10.0), np.float64)
        return got[0], got[1] ** 2

    def brute(y):
        loss = ((y - q[..., None] * x1 - s2[..., None] * x2) ** 2).sum(-1) + q**2 + s2**2
        i = np.unravel_index(loss.argmin(), loss.shape)
        return q[i], s2[i]

    for y in (0.5 * x1 + 0.09 * x2, -0.3 * x1 + 0.2 * x2, 0.4 * x1 - 0.05 * x2):
        np.testing.assert_allclose(fit(y, 0.0, 0.0, True, True), brute(y), atol=5e-3)  # the grid's valley
    # Inside the feasible set the minimum is the normal equations' solution, to round-off.
    y = 0.5 * x1 + 0.09 * x2
    a = np.array([[x1 @ x1 + 1.0, x1 @ x2], [x1 @ x2, x2 @ x2 + 1.0]])
    np.testing.assert_allclose(fit(y, 0.0, 0.0, True, True), np.linalg.solve(a, [x1 @ y, x2 @ y]), rtol=1e-4)
    assert fit(-0.3 * x1 + 0.2 * x2, 0.0, 0.0, True, True)[0] == 0.0  # on the boundary
    # Many readings outweigh the prior: the coefficients themselves.
    np.testing.assert_allclose(fit(100 * (0.5 * x1 + 0.09 * x2), 0.0, 0.0, True, True, n=100), [0.5, 0.09], rtol=0.02)
    # One coefficient told: the other alone, the told one's term taken out of y.
    got = fit(0.5 * x1 + 0.09 * x2, 0.5, 0.0, False, True)
    assert got[0] == pytest.approx(0.5) and got[1] == pytest.approx(0.09, rel=1e-2)


@pytest.mark.parametrize(("masked", "shot"), [(False, 0.0), (True, 0.0), (False, 2.0)])
def test_one_shot_matches_dense_oracle(masked, shot):
    # Every iteration's readings weighed by the previous iteration's f̂, in the data's own unit.
    cells, vals = _walk(1, 14)
    mask = np.arange(14) % 5 != 2 if masked else None
    cfg = _config(0.3, shot=shot, iterations=6)
    post = inverse.estimate(cells, vals, jnp.asarray(WIND), SHAPE, config=cfg, mask=None if mask is None else mask)
    ref = dense_sbl(
        cells,
        vals,
        WIND,
        SHAPE,
        cfg.gamma0,
        cfg.tau_s,
        cfg.tau_m,
        6,
        scale="auto",
        relative_noise=0.3,
        shot_noise=shot,
        mask=mask,
    )
    for name in FIELDS + ("gamma",):
        assert rel_err(getattr(post, name), ref[name]) < 2e-3, name
    # The noise model matters (the test could fail): a constant noise ends elsewhere.
    plain = dense_sbl(cells, vals, WIND, SHAPE, cfg.gamma0, cfg.tau_s, cfg.tau_m, 6, scale="auto", mask=mask)
    assert rel_err(plain["u_mean"], ref["u_mean"]) > 0.05


@pytest.mark.parametrize(("k", "shot"), [(1, 0.0), (2, 0.0), (1, 3.0)])
def test_incremental_matches_dense_oracle_schedule(k, shot):
    # Each step's posterior with the per-cell precisions of the last refresh, in a unit that grows along the walk.
    cells, vals = _walk(4, 10)
    cfg = _config(0.5, shot=shot, refresh_iterations=k)
    refs = _oracle(cells, vals, cfg, refresh_iterations=k, relative_noise=0.5, shot_noise=shot)
    state = inverse.init(jnp.asarray(WIND), SHAPE, config=cfg)
    for t in range(10):
        state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
        for name in FIELDS + (("gamma",) if (t + 1) % 3 == 0 else ()):
            assert rel_err(getattr(state.post, name), refs[t][name]) < 2e-3, (t, name)
    plain = _oracle(cells, vals, cfg, refresh_iterations=k)
    assert rel_err(plain[-1]["u_mean"], refs[-1]["u_mean"]) > 0.05


@pytest.mark.parametrize(
    ("prior", "shot", "learn", "learn_shot"),
    [(0.0, 0.0, True, True), (0.3, 0.0, True, False), (0.0, 1.0, False, True), (0.2, 0.5, True, True)],
)
def test_learnt_noise_matches_dense_oracle_schedule(prior, shot, learn, learn_shot):
    # (q, σr) refitted at each refresh to the innovations, every step's posterior with them, the unit growing.
    cells, vals = _walk(7, 12)
    vals = vals * np.exp(0.4 * np.random.default_rng(1).normal(size=12))  # a gain error
    cfg = _config(prior, learn=learn, shot=shot, learn_shot=learn_shot)
    kw = dict(relative_noise=prior, learn_relative_noise=learn, shot_noise=shot, learn_shot_noise=learn_shot)
    refs = _oracle(cells, vals, cfg, **kw)
    # The fit is in play: a learnt term moved off its prior.
    moved = [abs(refs[-1]["relative_noise"] - prior) if learn else 0.0, abs(refs[-1]["shot_noise"] - shot) * learn_shot]
    assert max(moved) > 0.05
    state = inverse.init(jnp.asarray(WIND), SHAPE, config=cfg)
    for t in range(12):
        state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
        for name in FIELDS:
            assert rel_err(getattr(state.post, name), refs[t][name]) < 3e-3, (t, name)
        assert float(state.post.relative_noise) == pytest.approx(refs[t]["relative_noise"], rel=3e-3, abs=1e-4), t
        assert float(state.post.shot_noise) == pytest.approx(refs[t]["shot_noise"], rel=3e-3, abs=1e-4), t


def test_learnt_noise_recovers_a_gain_error_and_a_shot_noise():
    # 300 readings of a known plume (its peak f_max). A log-normal gain error of σ 0.3 (a relative std
    # √(e^0.09 − 1) = 0.31): σr learnt within 25 %, no shot term; a shot noise of variance q c, q = 0.05 f_max:
    # q learnt within 25 %, no relative term; an exact sensor: both 0 (no reading departs from the model).
    shape, wind = (8, 8), jnp.array([0.5, 0.2])
    f = np.asarray(forward.solve(jnp.zeros(shape).at[3, 4].set(1.0), wind))
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 8, (300, 2))
    clean = f[cells[:, 0], cells[:, 1]]
    q = 0.05 * f.max()
    cfg = inverse.SBLConfig()  # the default: both learnt
    walk = jax.jit(lambda st, c, v: jax.lax.scan(lambda s, x: (inverse.update_unchecked(s, *x), None), st, (c, v))[0])
    sensors = [
        ("exact", clean, (0.0, 0.0), (0.0, 0.01)),
        ("gain", clean * np.exp(0.3 * rng.normal(size=300) - 0.045), (0.0, 0.01 * q), (0.23, 0.39)),
        ("shot", clean + np.sqrt(q * clean) * rng.normal(size=300), (0.75 * q, 1.25 * q), (0.0, 0.01)),
    ]
    for name, vals, (q_lo, q_hi), (s_lo, s_hi) in sensors:
        state = walk(inverse.init(wind, shape, config=cfg), jnp.asarray(cells), jnp.asarray(vals, jnp.float32))
        assert q_lo <= float(state.post.shot_noise) <= q_hi, name
        assert s_lo <= float(state.post.relative_noise) <= s_hi, name
        # The one-shot route learns them by the same pass over the log (in the log's unit, its largest value),
        # then weighs the readings with them.
        fixed = inverse.init(wind, shape, config=cfg, scale=float(np.abs(vals).max()))
        fixed = walk(fixed, jnp.asarray(cells), jnp.asarray(vals, jnp.float32)).post
        post = inverse.estimate(cells, vals, wind, shape, config=cfg)
        # The same pass, by full factorisations: float32 round-off apart (which moves a learnt q by ~0.5 %).
        assert float(post.relative_noise) == pytest.approx(float(fixed.relative_noise), rel=1e-2, abs=1e-6)
        assert float(post.shot_noise) == pytest.approx(float(fixed.shot_noise), rel=1e-2, abs=1e-9)
        told = inverse.SBLConfig(
            relative_noise=float(post.relative_noise),
            shot_noise=float(post.shot_noise),
            learn_relative_noise=False,
            learn_shot_noise=False,
        )
        want = inverse.estimate(cells, vals, wind, shape, config=told)
        for k in FIELDS:
            assert rel_err(getattr(post, k), getattr(want, k)) < 1e-4, (name, k)
        if name != "exact":
            constant = inverse.SBLConfig(learn_relative_noise=False, learn_shot_noise=False)
            plain = inverse.estimate(cells, vals, wind, shape, config=constant)
            assert rel_err(plain.u_mean, post.u_mean) > 1e-2


def test_incremental_vmap_equals_a_loop():
    cfg = _config(0.4)
    winds, cells, vals, valid = random_batch(np.random.default_rng(3), 3, 7, SHAPE)
    vals = 10.0 * vals
    batch = inverse.init(jnp.asarray(winds), SHAPE, config=cfg)
    for t in range(7):
        batch = inverse.update(batch, jnp.asarray(cells[:, t]), jnp.asarray(vals[:, t]), jnp.asarray(valid[:, t]))
    for i in range(3):
        one = inverse.init(jnp.asarray(winds[i]), SHAPE, config=cfg)
        for t in range(7):
            one = inverse.update(one, jnp.asarray(cells[i, t]), vals[i, t], bool(valid[i, t]))
        for name in FIELDS:
            np.testing.assert_allclose(getattr(one.post, name), getattr(batch.post, name)[i], rtol=1e-4, atol=1e-6)


@pytest.mark.slow  # eager where_apply: ~11 s for four updates on a 3 x 4 grid
def test_incremental_eager_equals_jitted():
    cfg = _config(0.4, learn=True)  # the innovations' fit too
    winds, cells, vals, _ = random_batch(np.random.default_rng(3), 1, 4, SHAPE)
    vals = 10.0 * vals
    small = (3, 4)  # four updates, a refresh and a refactorisation among them
    with jax.disable_jit():
        eager = inverse.init(jnp.asarray(winds[0]), small, config=cfg)
        for t in range(4):
            eager = inverse.update(eager, jnp.asarray(cells[0, t] % small), vals[0, t])
    jitted = inverse.init(jnp.asarray(winds[0]), small, config=cfg)
    for t in range(4):
        jitted = inverse.update(jitted, jnp.asarray(cells[0, t] % small), vals[0, t])
    for name in FIELDS:
        np.testing.assert_allclose(getattr(eager.post, name), getattr(jitted.post, name), rtol=1e-4, atol=1e-6)


def test_planner_downdates_use_each_cells_precision():
    # After 7 readings (the 7th not a refresh) the posterior's Q = AᵀD⁻¹A + diag(τ_c N_c); three planned
    # readings, one a repeat, downdate h as the dense posterior with those readings at their cells' precisions.
    cells, vals = _walk(6, 7)
    cfg = _config(0.5)
    state = inverse.init(jnp.asarray(WIND), SHAPE, config=cfg)
    for t in range(7):
        state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
    sbl = state
    taus = np.asarray(sbl.cell_precision, np.float64)
    assert taus.min() < 0.5 * cfg.tau_m  # the relative term is in play
    a = forward.operator_dense(WIND, SHAPE)
    d = np.asarray(sbl.gamma, np.float64).ravel() + 1.0 / cfg.tau_s
    counts = np.asarray(sbl.counts, np.float64).ravel()
    q = a.T @ np.diag(1.0 / d) @ a + np.diag(taus.ravel() * counts)
    plan = np.array([[3, 2], [3, 2], [0, 0]])
    cols = planners.columns(sbl, jnp.array([[0, 0], [3, 2]]))
    h = np.asarray(sbl.norm.f_var, np.float64)
    for j, cell in zip([1, 1, 0], plan, strict=True):
        beta, w, cols = planners.measure(cols, j, jnp.asarray(cell), sbl.cell_precision)
        h = h - float(beta) * np.asarray(w, np.float64) ** 2
    for x, y in plan:
        q[x * SHAPE[1] + y, x * SHAPE[1] + y] += taus[x, y]
    want = np.diag(np.linalg.inv(q)).reshape(SHAPE)
    np.testing.assert_allclose(h, want, rtol=5e-3, atol=1e-6 * want.max())
    # And the state's own posterior is the dense one with the per-cell precisions.
    cur = np.diag(
        np.linalg.inv(q - np.diag(np.bincount([x * SHAPE[1] + y for x, y in plan], minlength=30) * taus.ravel()))
    )
    np.testing.assert_allclose(np.asarray(sbl.norm.f_var), cur.reshape(SHAPE), rtol=2e-3)


def test_dense_posterior_takes_per_cell_precisions():
    # The oracle itself: a per-cell τ equal everywhere is the scalar one.
    cells, vals = _walk(2, 6)
    a = dense_posterior(cells, vals, WIND, SHAPE, 0.5, 30.0, 300.0)
    b = dense_posterior(cells, vals, WIND, SHAPE, 0.5, 30.0, np.full(SHAPE, 300.0))
    for name in FIELDS:
        np.testing.assert_allclose(a[name], b[name])


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        (dict(relative_noise=-0.1), "relative_noise: must be in"),
        (dict(relative_noise=11.0), "relative_noise: must be in"),
        (dict(relative_noise=0.2, learn_tau_m=True, learn_relative_noise=False, learn_shot_noise=False), "set one"),
        (dict(shot_noise=0.2, learn_tau_m=True, learn_relative_noise=False, learn_shot_noise=False), "set one"),
        (dict(learn_tau_m=True, learn_relative_noise=False), "set one of them"),
        (dict(shot_noise=-0.1), "shot_noise: must be finite and >= 0"),
        (dict(shot_noise=float("nan")), "shot_noise: must be finite"),
        (dict(learn_tau_m=True), "set one of them"),
        (dict(relative_noise="x"), "relative_noise"),
    ],
)
def test_config_refuses_bad_relative_noise(kw, match):
    with pytest.raises(ValueError, match=match):
        inverse.SBLConfig(**kw)
    assert inverse.SBLConfig(relative_noise="0.3").relative_noise == 0.3
