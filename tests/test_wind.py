"""The learnt wind (gsljax.inverse.wind, ``SBLConfig.learn_wind``; docs/model.md §5m): the stencil affine in the
wind (walls and sides included), the prior's precision the inverse of its covariance, a step Newton's on the
dense float64 log posterior's quadratic through the probes and uphill on it (jitted as eager), steps converging to
its maximum, both routes learning it (the incremental one batched as one at a time, the one-shot jitted as eager),
and a wrong told wind recovered from synthetic logs (slow tier)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from gsljax import inverse, metrics
from gsljax.grid import Boundary
from gsljax.inverse import wind as learnt
from gsljax.physics import forward, scenario
from gsljax.physics.obstacles import Obstacles
from tests.helpers import CONSTANT_NOISE, dense_log_evidence

SHAPE = (5, 4)
TAU_S = 50.0


def _walls():
    wx = np.zeros((4, 4), bool)
    wx[2, :3] = True
    blocked = np.zeros(SHAPE, bool)
    blocked[0, 3] = True
    return Obstacles(jnp.asarray(blocked), jnp.asarray(wx), jnp.zeros((5, 3), bool))


def test_the_stencil_is_affine_in_the_wind_with_walls_and_sides():
    rng = np.random.default_rng(0)
    boundary = Boundary.parse({"x_lo": "neumann", "y_hi": "neumann"})
    with jax.enable_x64(True):
        b = learnt.basis(SHAPE, boundary, _walls(), jnp.float64)
        c0 = forward.stencil(jnp.zeros(2), SHAPE, boundary, obstacles=_walls())
        for _ in range(3):
            v = rng.uniform(-1.5, 1.5, 2)
            want = forward.stencil(jnp.asarray(v), SHAPE, boundary, obstacles=_walls())
            np.testing.assert_allclose(learnt.moved(c0, b, jnp.asarray(v)), want, atol=1e-14)


def test_the_prior_precision_inverts_the_along_and_across_covariance():
    told = np.array([0.6, 0.8])  # speed 1, along (0.6, 0.8)
    prec = np.asarray(learnt.prior_precision(jnp.asarray(told), 20.0, 0.3, 0.05), np.float64)
    along, across = told, np.array([-0.8, 0.6])
    cov = (0.3**2 + 0.05**2) * np.outer(along, along) + (np.deg2rad(20.0) ** 2 + 0.05**2) * np.outer(across, across)
    np.testing.assert_allclose(prec @ cov, np.eye(2), atol=1e-5)
    # Nothing told: the isotropic part alone.
    np.testing.assert_allclose(learnt.prior_precision(jnp.zeros(2), 20.0, 0.3, 0.5), np.eye(2) / 0.25, rtol=1e-6)


def _problem(seed):
    rng = np.random.default_rng(seed)
    wind = np.array([0.5, -0.3])
    u = np.zeros(SHAPE)
    u[1, 2], u[3, 1] = 1.0, 0.6
    f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(wind)), np.float64)
    cells = np.array([[x, y] for x in range(SHAPE[0]) for y in range(SHAPE[1])] * 2)
    values = f[cells[:, 0], cells[:, 1]] + 0.01 * rng.standard_normal(len(cells))
    gamma = np.where(u > 0, 1.0, 1e-3)
    tau = rng.uniform(5e3, 2e4, SHAPE)
    return cells, values, wind, gamma, tau


def _log_post(v, cells, values, gamma, tau, told, prec):
    d = v - told
    return dense_log_evidence(cells, values, v, gamma, tau, SHAPE, TAU_S) - 0.5 * d @ prec @ d


def _step(v, cells, values, gamma, tau, told, prec, eager=False):
    """wind.step on the tallies, in float64, jitted (and with ``eager`` the same without jit)."""
    counts = np.zeros(SHAPE)
    sums = np.zeros(SHAPE)
    sumsq = np.zeros(SHAPE)
    np.add.at(counts, (cells[:, 0], cells[:, 1]), 1.0)
    np.add.at(sums, (cells[:, 0], cells[:, 1]), values)
    np.add.at(sumsq, (cells[:, 0], cells[:, 1]), values**2)
    coef = forward.stencil(jnp.asarray(v), SHAPE)
    b = learnt.basis(SHAPE, Boundary(), None, jnp.float64)
    args = (coef, b, jnp.asarray(v), jnp.asarray(told), jnp.asarray(prec), *map(jnp.asarray, (counts, sums, sumsq)))
    args = args + (jnp.asarray(gamma), jnp.asarray(tau))
    new, new_coef = jax.jit(functools.partial(learnt.step, tau_s=TAU_S))(*args)
    np.testing.assert_allclose(new_coef, forward.stencil(new, SHAPE), atol=1e-12)  # the stencil of the new wind
    if eager:
        with jax.disable_jit():
            np.testing.assert_allclose(learnt.step(*args, tau_s=TAU_S)[0], new, atol=1e-12)
    return np.asarray(new)


def test_a_step_is_newtons_on_the_dense_quadratic_through_the_probes():
    cells, values, wind, gamma, tau = _problem(0)
    told = wind + np.array([0.15, 0.1])
    prec = np.asarray(learnt.prior_precision(jnp.asarray(told), 20.0, 0.3, 0.05))
    with jax.enable_x64(True):
        got = _step(told, cells, values, gamma, tau, told, prec, eager=True)
    # The same step from the dense float64 log posterior at the six probes, fitted by least squares to a quadratic.
    h = learnt.PROBE
    probes = h * np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1], [1, 1]], float)
    j = np.array([_log_post(told + p, cells, values, gamma, tau, told, prec) for p in probes])
    design = np.array([[1, x, y, x * x / 2, y * y / 2, x * y] for x, y in probes])
    c = np.linalg.solve(design, j)  # six points, six coefficients
    g, hess = c[1:3], np.array([[c[3], c[5]], [c[5], c[4]]])
    assert np.all(np.linalg.eigvalsh(hess) < 0)  # concave here: the Newton step
    step = -np.linalg.solve(hess, g)
    step *= min(1.0, learnt.RADIUS / np.linalg.norm(step))
    np.testing.assert_allclose(got, told + step, atol=1e-9)
    assert _log_post(got, cells, values, gamma, tau, told, prec) > j[0]  # uphill


def test_steps_reach_the_dense_log_posteriors_maximum():
    cells, values, wind, gamma, tau = _problem(1)
    told = wind + np.array([-0.25, 0.2])  # 0.32 away: two steps at least
    prec = np.asarray(learnt.prior_precision(jnp.asarray(told), 30.0, 0.5, 0.1))
    best = scipy.optimize.minimize(lambda v: -_log_post(v, cells, values, gamma, tau, told, prec), told).x
    v = told
    with jax.enable_x64(True):
        for _ in range(6):
            v = _step(v, cells, values, gamma, tau, told, prec)
    # The probes' central differences (0.1 apart) put the fixed point off the exact maximum by O(PROBE²).
    np.testing.assert_allclose(v, best, atol=5e-3)
    assert np.linalg.norm(best - wind) < np.linalg.norm(told - wind)  # the data pull it towards the truth


def _log(n_scen=2, steps=12, seed=0):
    rng = np.random.default_rng(seed)
    shape = (6, 6)
    u = np.zeros((n_scen,) + shape)
    u[:, 2, 3] = 1.0
    u[:, 4, 1] = 0.5
    wind = np.array([[0.6, 0.2], [-0.3, 0.5]])[:n_scen]
    f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(wind)))
    cells = rng.integers(0, 6, (n_scen, steps, 2))
    values = np.stack([f[i, cells[i, :, 0], cells[i, :, 1]] for i in range(n_scen)])
    told = 0.94 * _rotate(wind, 32.0)  # a told wind 32° off and 6 % slow
    return shape, jnp.asarray(cells), jnp.asarray(values, jnp.float32), jnp.asarray(told, jnp.float32)


CFG = inverse.SBLConfig(learn_wind=True, wind_start=6, wind_every=3, iterations=7, **CONSTANT_NOISE)


def test_the_incremental_model_learns_the_wind_batched_as_one_at_a_time():
    shape, cells, values, told = _log()

    def run(state, cs, vs):
        winds = []
        for t in range(cs.shape[-2]):
            state = inverse.update(state, cs[..., t, :], vs[..., t])
            winds.append(np.asarray(state.wind))
        return state, np.stack(winds, -2)

    state, winds = run(inverse.init(told, shape, config=CFG, scale=1.0), cells, values)
    # winds[:, t]: after t + 1 readings. Before the 6th the told wind; it moves at the 6th, 9th and 12th only.
    np.testing.assert_array_equal(winds[:, :5], np.broadcast_to(np.asarray(told)[:, None], (2, 5, 2)))
    assert np.all(np.linalg.norm(winds[:, 5] - np.asarray(told), axis=-1) > 1e-3)
    np.testing.assert_array_equal(winds[:, 5], winds[:, 7])
    assert np.all(np.linalg.norm(winds[:, 8] - winds[:, 7], axis=-1) > 1e-4)
    np.testing.assert_array_equal(np.asarray(state.post.wind), winds[:, -1])  # the posterior reports it
    for i in range(2):  # one at a time, and eagerly
        one, w1 = run(inverse.init(told[i], shape, config=CFG, scale=1.0), cells[i], values[i])
        np.testing.assert_allclose(w1, winds[i], atol=5e-4)  # float32: the probes divide round-off by 0.01
        np.testing.assert_allclose(one.post.u_mean, state.post.u_mean[i], atol=2e-4)


def test_the_one_shot_model_learns_the_wind_jitted_as_eager():
    shape, cells, values, told = _log(steps=12)
    post = inverse.estimate(cells, values, told, shape, config=CFG, scale=1.0)
    assert np.all(np.linalg.norm(np.asarray(post.wind) - np.asarray(told), axis=-1) > 1e-3)
    with jax.disable_jit():
        eager = inverse.estimate(cells[1], values[1], told[1], shape, config=CFG, scale=1.0)
    np.testing.assert_allclose(eager.wind, post.wind[1], atol=5e-4)
    np.testing.assert_allclose(eager.u_mean, post.u_mean[1], atol=2e-4)
    # Fewer readings than wind_start: the told wind, and the estimate without learning.
    five = jnp.broadcast_to(jnp.arange(12) < 5, (2, 12))
    short = inverse.estimate(cells, values, told, shape, config=CFG, scale=1.0, mask=five)
    fixed = dataclasses.replace(CFG, learn_wind=False)
    fixed = inverse.estimate(cells, values, told, shape, config=fixed, scale=1.0, mask=five)
    np.testing.assert_array_equal(short.wind, told)
    np.testing.assert_allclose(short.u_mean, fixed.u_mean, atol=1e-6)


def test_a_wind_prior_that_pins_it_is_refused():
    with pytest.raises(ValueError, match="pins the wind"):
        inverse.SBLConfig(learn_wind=True, wind_sd=0.0, wind_direction_sd=0.0)
    with pytest.raises(ValueError, match="wind_direction_sd"):
        inverse.SBLConfig(wind_direction_sd=-1.0)
    with pytest.raises(ValueError, match="wind_every"):
        inverse.SBLConfig(wind_every=0)
    with pytest.raises(ValueError, match="wind_tau_s"):
        inverse.SBLConfig(wind_tau_s=1e9)


def _rotate(w, deg):
    a = np.deg2rad(deg)
    return np.stack([np.cos(a) * w[..., 0] - np.sin(a) * w[..., 1], np.sin(a) * w[..., 0] + np.cos(a) * w[..., 1]], -1)


@pytest.mark.slow
def test_a_told_wind_30_degrees_off_is_recovered_from_200_readings():
    """32 scenarios of the default distribution, 200 random-walk readings with noise of 1 % of the strongest
    source, told the wind turned 30° either way: the one-shot model's learnt direction is within 15° of the truth
    for the median scenario (measured 12°) and its map closer to the truth than the told wind's by 2 standard
    errors (docs/model.md §5m); told the true wind, learning costs under 0.1 cells."""
    n, t = 32, 200
    sc = scenario.ScenarioConfig()
    scen = jax.vmap(lambda k: scenario.sample_unchecked(k, sc))(jax.random.split(jax.random.PRNGKey(1), n))
    rng = np.random.default_rng(1)
    true_w = np.asarray(scen.wind, np.float64)
    told = jnp.asarray(_rotate(true_w, rng.choice([-30.0, 30.0], n)), jnp.float32)
    walks = jax.vmap(scenario.random_walk, in_axes=(0, 0, None, None))(
        jax.random.split(jax.random.PRNGKey(5), n), scen.start, t, sc.shape
    )
    values = scen.f[jnp.arange(n)[:, None], walks[..., 0], walks[..., 1]]
    values = values + 0.01 * jnp.asarray(rng.standard_normal(values.shape), values.dtype)
    cfg = inverse.SBLConfig(**CONSTANT_NOISE)
    learn = dataclasses.replace(cfg, learn_wind=True)

    def emd(config, w):
        post = inverse.estimate(walks, values, w, sc.shape, config=config, scale=sc.max_strength)
        return np.asarray(metrics.emd(post.u_mean, scen.u)), np.asarray(post.wind, np.float64)

    e_told, _ = emd(cfg, told)
    e_learnt, v = emd(learn, told)
    angle = np.degrees(np.abs(np.arctan2(v[:, 0] * true_w[:, 1] - v[:, 1] * true_w[:, 0], np.sum(v * true_w, -1))))
    assert np.median(angle) < 15.0
    d = e_learnt - e_told
    assert d.mean() < -2 * d.std(ddof=1) / np.sqrt(n)
    e_matched, _ = emd(cfg, scen.wind)
    e_matched_learnt, _ = emd(learn, scen.wind)
    assert (e_matched_learnt - e_matched).mean() < 0.1


@pytest.mark.slow  # an integration check (the environment learning the wind, open and in rooms): the slow tier
@pytest.mark.parametrize("layout", ["open", "rooms"])
def test_the_environment_learns_the_wind_as_the_incremental_model_does(layout):
    """The environment with ``env.inverse.learn_wind``: its model's wind is the told one until the 6th reading,
    then moves on the schedule, and equals the incremental model's fed the same readings (told the floor in rooms)."""
    from gsljax import policies
    from gsljax.env import GasSourceEnv
    from tests.conftest import small_config

    base = small_config()
    cfg = dataclasses.replace(
        base,
        scenario=dataclasses.replace(base.scenario, layout=layout, max_wind=0.2 if layout == "rooms" else 1.0),
        inverse=dataclasses.replace(base.inverse, learn_wind=True, wind_start=6, wind_every=3),
    )
    env = GasSourceEnv(cfg)
    obs, state = env.reset(jax.random.PRNGKey(4))
    floor = state.scenario.obstacles
    told = state.scenario.wind
    ref = inverse.init(told, cfg.shape, config=cfg.inverse, scale=cfg.scenario.max_strength, obstacles=floor)
    ref = inverse.update(ref, state.pos, state.reading)
    step = jax.jit(env.step)
    for t in range(1, 13):
        _, inside = policies.neighbours(state.pos, cfg.shape, floor)
        action = int(np.argmax(np.asarray(inside)[[(t // 2) % 4, 0, 1, 2, 3]]))
        action = [(t // 2) % 4, 0, 1, 2, 3][action]
        obs, state, *_ = step(jax.random.PRNGKey(t), state, action)
        ref = inverse.update(ref, state.pos, state.reading)
        if t + 1 < 6:
            np.testing.assert_array_equal(state.sbl.wind, told)
    assert float(jnp.linalg.norm(state.sbl.wind - told)) > 1e-4
    np.testing.assert_allclose(state.sbl.wind, ref.wind, atol=5e-3)
