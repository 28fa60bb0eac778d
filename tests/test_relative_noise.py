"""A noise that grows with the concentration (``SBLConfig.shot_noise``, ``relative_noise``, docs/model.md §5k):
both routes and the planners' downdates against the dense float64 oracle with the same per-cell precisions and
the same innovation fit (tests/helpers.py), jitted, eager and vmapped; the learnt terms recover a sensor's."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import inverse
from gsljax.inverse import sensor
from gsljax.physics import forward
from gsljax.policies import planners
from tests.helpers import (
    CONSTANT_NOISE,
    data_scale,
    dense_incremental,
    dense_posterior,
    dense_sbl,
    random_batch,
    rel_err,
)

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
    kw.setdefault("learn_additive_noise", False)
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
    theta = jnp.array([0.01, 0.2, 0.16])
    got = np.asarray(sensor.relative_precision(tau, sensor.concentration_variance(jnp.asarray(f), theta)))
    np.testing.assert_allclose(got, 1.0 / (1.0 / tau + 0.01 + 0.2 * np.abs(f) + (0.4 * f) ** 2), rtol=1e-6)
    plain = sensor.relative_precision(tau, sensor.concentration_variance(jnp.asarray(f), jnp.zeros(3)))
    np.testing.assert_allclose(plain, tau)
    assert (got <= tau).all() and (got > 0).all()


def _sums(x, y, n=1):
    """The nine summed moments of readings with regressors ``x`` ``(N, 3)``, excess ``y``, weight 1 (each ``n``
    times, ``y`` already summed by the caller)."""
    pairs = [n * np.sum(x[:, i] * x[:, j]) for i, j in sensor.PAIRS]
    return jnp.asarray(np.concatenate([x.T @ y, pairs]))


def test_noise_fit_is_the_nonnegative_least_squares_solution():
    # Readings whose excess variance is exactly θ · x, x = (1, |f|, f²), weight 1 each, against a brute-force
    # minimum of the squares plus the prior readings' (x_k = 1, y = 0, w = 1 per learnt term) over a θ grid.
    f = np.linspace(0.2, 3.0, 40)
    x = np.stack([np.ones_like(f), f, f * f], -1)
    grid = np.stack(np.meshgrid(*[np.linspace(0, hi, n) for hi, n in [(0.4, 81), (1.0, 101), (0.4, 81)]]), -1)

    def fit(y, told=(0.0, 0.0, 0.0), learn=(True, True, True), n=1):
        return np.asarray(sensor.learnt_noise(_sums(x, y, n), jnp.asarray(told), learn, 10.0), np.float64)

    def brute(y):
        loss = ((y - grid @ x.T) ** 2).sum(-1) + (grid**2).sum(-1)
        return grid.reshape(-1, 3)[loss.argmin()]

    cases = [0.1 + 0.5 * f + 0.09 * f * f, 0.05 - 0.3 * f + 0.2 * f * f, 0.4 * f - 0.05 * f * f, -0.2 + 0 * f]
    for y in cases:
        np.testing.assert_allclose(fit(y), brute(y), atol=0.03)  # the grid's spacing along a collinear valley
        # The fit is optimal: no grid point has smaller squares (a strict check, beyond the grid's resolution).
        loss = lambda t, y=y: ((y - x @ t) ** 2).sum() + (t**2).sum()  # noqa: E731
        assert loss(fit(y)) <= loss(brute(y)) + 1e-6
    assert fit(cases[1])[1] == 0.0 and (fit(cases[3]) == 0.0).all()  # on the boundary
    # Inside the feasible set the minimum is the normal equations' solution, to round-off.
    a = x.T @ x + np.eye(3)
    np.testing.assert_allclose(fit(cases[0]), np.linalg.solve(a, x.T @ cases[0]), rtol=1e-3)
    # Many readings outweigh the prior: the terms themselves.
    np.testing.assert_allclose(fit(100 * cases[0], n=100), [0.1, 0.5, 0.09], rtol=0.02)
    # Terms told: the others alone, the told ones' part taken out of y.
    got = fit(cases[0], told=(0.1, 0.5, 0.0), learn=(False, False, True))
    np.testing.assert_allclose(got[:2], [0.1, 0.5])
    np.testing.assert_allclose(got[2], 0.09, rtol=1e-2)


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
    ("prior", "shot", "learn", "learn_shot", "additive", "temper"),
    [
        (0.0, 0.0, True, True, False, 1.0),
        (0.3, 0.0, True, False, False, 1.0),
        (0.0, 1.0, False, True, False, 1.0),
        (0.2, 0.5, True, True, True, 1.0),
        (0.0, 0.0, False, False, True, 1.0),
        (0.2, 0.5, True, True, True, 4.0),  # tempered (SBLConfig.noise_temper)
    ],
)
def test_learnt_noise_matches_dense_oracle_schedule(prior, shot, learn, learn_shot, additive, temper):
    # θ refitted at each refresh to the innovations, every step's posterior with it, the unit growing.
    cells, vals = _walk(7, 12)
    rng = np.random.default_rng(1)
    vals = vals * np.exp(0.4 * rng.normal(size=12)) + 3.0 * rng.normal(size=12) * additive  # gain, additive noise
    cfg = _config(
        prior, learn=learn, shot=shot, learn_shot=learn_shot, learn_additive_noise=additive, noise_temper=temper
    )
    kw = dict(relative_noise=prior, learn_relative_noise=learn, shot_noise=shot, learn_shot_noise=learn_shot)
    refs = _oracle(cells, vals, cfg, learn_additive_noise=additive, noise_temper=temper, **kw)
    if temper != 1.0:  # the tempered weights change the maps
        plain = _oracle(cells, vals, cfg, learn_additive_noise=additive, **kw)
        assert rel_err(plain[-1]["u_mean"], refs[-1]["u_mean"]) > 0.01
    # The fit is in play: a learnt term moved off its prior.
    last = refs[-1]
    moved = [
        abs(last["relative_noise"] - prior) * learn,
        abs(last["shot_noise"] - shot) * learn_shot,
        abs(1.0 / last["tau_m"] - data_scale(vals) ** 2 / cfg.tau_m) * additive,
    ]
    assert max(moved) > 0.05
    state = inverse.init(jnp.asarray(WIND), SHAPE, config=cfg)
    for t in range(12):
        state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
        for name in FIELDS:
            assert rel_err(getattr(state.post, name), refs[t][name]) < 3e-3, (t, name)
        assert float(state.post.relative_noise) == pytest.approx(refs[t]["relative_noise"], rel=3e-3, abs=1e-4), t
        assert float(state.post.shot_noise) == pytest.approx(refs[t]["shot_noise"], rel=3e-3, abs=1e-4), t
        assert float(state.post.tau_m) == pytest.approx(refs[t]["tau_m"], rel=3e-3), t


def test_learnt_noise_recovers_the_sensors():
    # 300 readings of a known plume (its peak f_max), the default model (all three terms learnt). A log-normal gain
    # error of σ 0.3 (a relative std √(e^0.09 − 1) = 0.31): σr within 25 %, no other term. Additive noise of std
    # 0.05 f_max: the constant noise within 15 % (with the floor 1/τm, 1 % of the unit), nothing relative. An
    # exact sensor: nothing beyond the floor. A shot noise (variance q c, q = 0.05 f_max): the three terms
    # overlap for it, so the fitted variance at the readings' concentrations within 20 % of q c on average; with
    # the additive term off, q itself within 25 %.
    shape, wind = (8, 8), jnp.array([0.5, 0.2])
    f = np.asarray(forward.solve(jnp.zeros(shape).at[3, 4].set(1.0), wind))
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 8, (300, 2))
    clean = f[cells[:, 0], cells[:, 1]]
    q, sd = 0.05 * f.max(), 0.05 * f.max()
    cfg = inverse.SBLConfig(noise_temper=1.0)  # every term learnt (the default), weighing as learnt
    walk = jax.jit(lambda st, c, v: jax.lax.scan(lambda s, x: (inverse.update_unchecked(s, *x), None), st, (c, v))[0])
    gain = clean * np.exp(0.3 * rng.normal(size=300) - 0.045)
    shot = clean + np.sqrt(q * clean) * rng.normal(size=300)
    additive = clean + sd * rng.normal(size=300)
    for name, vals in [("exact", clean), ("gain", gain), ("additive", additive), ("shot", shot)]:
        state = walk(inverse.init(wind, shape, config=cfg), jnp.asarray(cells), jnp.asarray(vals, jnp.float32))
        post = state.post
        floor = (0.01 * np.abs(vals).max()) ** 2  # 1/τm in the data's unit
        extra = 1.0 / float(post.tau_m) - floor  # the learnt additive variance
        q_fit, s_fit = float(post.shot_noise), float(post.relative_noise)
        if name == "exact":
            assert abs(extra) <= 1e-3 * floor and q_fit == 0.0 and s_fit <= 0.01
        if name == "gain":
            assert 0.23 <= s_fit <= 0.39 and q_fit <= 0.01 * q and extra <= 0.1 * floor
        if name == "additive":
            assert float(post.tau_m) ** -0.5 == pytest.approx(np.sqrt(sd**2 + floor), rel=0.15)
            assert s_fit <= 0.05 and q_fit <= 0.1 * q
        if name == "shot":
            fitted = extra + q_fit * clean + (s_fit * clean) ** 2
            assert np.mean(fitted) == pytest.approx(np.mean(q * clean), rel=0.2)
            two = dataclasses.replace(cfg, learn_additive_noise=False)
            alone = walk(inverse.init(wind, shape, config=two), jnp.asarray(cells), jnp.asarray(vals, jnp.float32))
            assert 0.75 * q <= float(alone.post.shot_noise) <= 1.25 * q
            assert float(alone.post.relative_noise) <= 0.01
        # The one-shot route learns them by the same pass over the log (in the log's unit, its largest value),
        # then weighs the readings with them.
        unit = float(np.abs(vals).max())
        fixed = inverse.init(wind, shape, config=cfg, scale=unit)
        fixed = walk(fixed, jnp.asarray(cells), jnp.asarray(vals, jnp.float32)).post
        one = inverse.estimate(cells, vals, wind, shape, config=cfg)
        # The same pass, by full factorisations: float32 round-off apart (which moves a learnt q by ~0.5 %).
        for k in ("relative_noise", "shot_noise", "tau_m"):
            assert float(getattr(one, k)) == pytest.approx(float(getattr(fixed, k)), rel=2e-2, abs=1e-6), (name, k)
        told = inverse.SBLConfig(
            relative_noise=float(one.relative_noise),
            shot_noise=float(one.shot_noise),
            tau_m=float(one.tau_m) * unit**2,  # with the learnt additive term, in the unit
            **CONSTANT_NOISE,
        )
        want = inverse.estimate(cells, vals, wind, shape, config=told)
        for k in FIELDS:
            assert rel_err(getattr(one, k), getattr(want, k)) < 1e-4, (name, k)
        # Tempered by 4 (the default): the readings weighed as if told 4× the variances it reports (learnt by a
        # pass that weighs them so too).
        hot = inverse.estimate(cells, vals, wind, shape, config=dataclasses.replace(cfg, noise_temper=4.0))
        extra = 1.0 / float(hot.tau_m) - 1.0 / (cfg.tau_m / unit**2)  # the learnt additive variance
        told4 = inverse.SBLConfig(
            relative_noise=2.0 * float(hot.relative_noise),
            shot_noise=4.0 * float(hot.shot_noise),
            tau_m=unit**2 / (unit**2 / cfg.tau_m + 4.0 * extra),
            **CONSTANT_NOISE,
        )
        want4 = inverse.estimate(cells, vals, wind, shape, config=told4)
        for k in FIELDS:
            assert rel_err(getattr(hot, k), getattr(want4, k)) < 1e-3, (name, k)
        if name != "exact":
            plain = inverse.estimate(cells, vals, wind, shape, config=inverse.SBLConfig(**CONSTANT_NOISE))
            assert rel_err(plain.u_mean, one.u_mean) > 1e-2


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
        (
            dict(
                relative_noise=0.2,
                learn_tau_m=True,
                learn_relative_noise=False,
                learn_shot_noise=False,
                learn_additive_noise=False,
            ),
            "set one",
        ),
        (
            dict(
                shot_noise=0.2,
                learn_tau_m=True,
                learn_relative_noise=False,
                learn_shot_noise=False,
                learn_additive_noise=False,
            ),
            "set one",
        ),
        (dict(learn_tau_m=True, learn_relative_noise=False), "set one of them"),
        (dict(shot_noise=-0.1), "shot_noise: must be finite and >= 0"),
        (dict(shot_noise=float("nan")), "shot_noise: must be finite"),
        (dict(noise_temper=0.5), "noise_temper: must be in"),
        (dict(noise_temper=float("inf")), "noise_temper: must be in"),
        (dict(learn_tau_m=True), "set one of them"),
        (dict(relative_noise="x"), "relative_noise"),
    ],
)
def test_config_refuses_bad_relative_noise(kw, match):
    with pytest.raises(ValueError, match=match):
        inverse.SBLConfig(**kw)
    assert inverse.SBLConfig(relative_noise="0.3").relative_noise == 0.3
