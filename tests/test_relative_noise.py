"""A noise that grows with the concentration (``SBLConfig.relative_noise``, docs/model.md §5k): both routes and
the planners' downdates against the dense float64 oracle with the same per-cell precisions (tests/helpers.py),
jitted, eager and vmapped."""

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


def _config(sigma, learn=False, **kw):
    return inverse.SBLConfig(
        tau_s=30.0, tau_m=300.0, prior_every=3, relative_noise=sigma, learn_relative_noise=learn, **kw
    )


def _oracle(cells, vals, cfg, **kw):
    """The dense oracle's incremental schedule for ``cfg``'s hyperparameters, in the data's own unit."""
    return dense_incremental(
        cells, vals, WIND, SHAPE, cfg.gamma0, cfg.tau_s, cfg.tau_m, cfg.prior_every, scale="auto", **kw
    )


def test_relative_precision_is_the_inverse_of_the_summed_variances():
    tau, f = 300.0, np.array([0.0, 0.1, 1.0, -2.0])
    got = np.asarray(sensor.relative_precision(tau, sensor.relative_variance(jnp.asarray(f), 0.4)))
    np.testing.assert_allclose(got, 1.0 / (1.0 / tau + (0.4 * f) ** 2), rtol=1e-6)
    assert got[0] == pytest.approx(tau) and (got <= tau).all() and (got > 0).all()


@pytest.mark.parametrize("masked", [False, True])
def test_one_shot_matches_dense_oracle(masked):
    # Every iteration's readings weighed by the previous iteration's f̂, in the data's own unit.
    cells, vals = _walk(1, 14)
    mask = np.arange(14) % 5 != 2 if masked else None
    cfg = _config(0.3, iterations=6)
    post = inverse.estimate(cells, vals, jnp.asarray(WIND), SHAPE, config=cfg, mask=None if mask is None else mask)
    ref = dense_sbl(
        cells, vals, WIND, SHAPE, cfg.gamma0, cfg.tau_s, cfg.tau_m, 6, scale="auto", relative_noise=0.3, mask=mask
    )
    for name in FIELDS + ("gamma",):
        assert rel_err(getattr(post, name), ref[name]) < 2e-3, name
    # The noise model matters (the test could fail): a constant noise ends elsewhere.
    plain = dense_sbl(cells, vals, WIND, SHAPE, cfg.gamma0, cfg.tau_s, cfg.tau_m, 6, scale="auto", mask=mask)
    assert rel_err(plain["u_mean"], ref["u_mean"]) > 0.05


@pytest.mark.parametrize("k", [1, 2])
def test_incremental_matches_dense_oracle_schedule(k):
    # Each step's posterior with the per-cell precisions of the last refresh, in a unit that grows along the walk.
    cells, vals = _walk(4, 10)
    cfg = _config(0.5, refresh_iterations=k)
    refs = _oracle(cells, vals, cfg, refresh_iterations=k, relative_noise=0.5)
    state = inverse.init(jnp.asarray(WIND), SHAPE, config=cfg)
    for t in range(10):
        state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
        for name in FIELDS + (("gamma",) if (t + 1) % 3 == 0 else ()):
            assert rel_err(getattr(state.post, name), refs[t][name]) < 2e-3, (t, name)
    plain = _oracle(cells, vals, cfg, refresh_iterations=k)
    assert rel_err(plain[-1]["u_mean"], refs[-1]["u_mean"]) > 0.05


@pytest.mark.parametrize("prior", [0.0, 0.3])
def test_learnt_relative_noise_matches_dense_oracle_schedule(prior):
    # σr refitted at each refresh to the innovations, every step's posterior with it, the unit growing.
    cells, vals = _walk(7, 12)
    vals = vals * np.exp(0.4 * np.random.default_rng(1).normal(size=12))  # a gain error
    cfg = _config(prior, learn=True)
    refs = _oracle(cells, vals, cfg, relative_noise=prior, learn_relative_noise=True)
    assert refs[-1]["relative_noise"] > 0.05  # the fit is in play
    state = inverse.init(jnp.asarray(WIND), SHAPE, config=cfg)
    for t in range(12):
        state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
        for name in FIELDS:
            assert rel_err(getattr(state.post, name), refs[t][name]) < 3e-3, (t, name)
        assert float(state.rel_noise) == pytest.approx(refs[t]["relative_noise"], rel=3e-3, abs=1e-4), t


def test_learnt_relative_noise_recovers_a_gain_error():
    # A log-normal gain error of σ 0.3 (a relative std √(e^0.09 − 1) = 0.31) on 300 readings of a known plume:
    # learnt within 25 %; without one, 0 (no reading departs from the model).
    shape, wind = (8, 8), jnp.array([0.5, 0.2])
    f = np.asarray(forward.solve(jnp.zeros(shape).at[3, 4].set(1.0), wind))
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 8, (300, 2))
    clean = f[cells[:, 0], cells[:, 1]]
    cfg = inverse.SBLConfig(learn_relative_noise=True)
    walk = jax.jit(lambda st, c, v: jax.lax.scan(lambda s, x: (inverse.update_unchecked(s, *x), None), st, (c, v))[0])
    for sigma, lo, hi in [(0.0, 0.0, 0.01), (0.3, 0.23, 0.39)]:
        vals = clean * np.exp(sigma * rng.normal(size=300) - sigma**2 / 2)
        state = walk(inverse.init(wind, shape, config=cfg), jnp.asarray(cells), jnp.asarray(vals, jnp.float32))
        assert lo <= float(state.rel_noise) <= hi, sigma
        # The one-shot route learns it by the same pass over the log (in the log's unit, its largest value),
        # then weighs the readings with it.
        fixed = inverse.init(wind, shape, config=cfg, scale=float(np.abs(vals).max()))
        fixed = walk(fixed, jnp.asarray(cells), jnp.asarray(vals, jnp.float32))
        post = inverse.estimate(cells, vals, wind, shape, config=cfg)
        told = inverse.estimate(
            cells, vals, wind, shape, config=inverse.SBLConfig(relative_noise=float(fixed.rel_noise))
        )
        for name in FIELDS:
            assert rel_err(getattr(post, name), getattr(told, name)) < 1e-4, (sigma, name)
        if sigma:
            plain = inverse.estimate(cells, vals, wind, shape, config=inverse.SBLConfig(learn_relative_noise=False))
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
        (dict(relative_noise=0.2, learn_tau_m=True, learn_relative_noise=False), "set one of them"),
        (dict(learn_tau_m=True), "set one of them"),
        (dict(relative_noise="x"), "relative_noise"),
    ],
)
def test_config_refuses_bad_relative_noise(kw, match):
    with pytest.raises(ValueError, match=match):
        inverse.SBLConfig(**kw)
    assert inverse.SBLConfig(relative_noise="0.3").relative_noise == 0.3
