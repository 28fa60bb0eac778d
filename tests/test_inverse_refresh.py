"""The γ update and its schedule (docs/model.md §5d): several SBL iterations per refresh
(``SBLConfig.refresh_iterations``) and the over-relaxed update (``SBLConfig.overrelax``), against the dense
float64 oracle's schedule (tests/helpers.py), jitted, eager and vmapped."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import inverse
from gsljax.inverse import banded
from tests.helpers import CONSTANT_NOISE, dense_gamma, dense_incremental, dense_sbl, random_batch, rel_err

FIELDS = ("f_mean", "f_var", "u_mean", "u_var")
SHAPE = (5, 6)


def _walk(seed, steps, shape=SHAPE):
    """A random log on ``shape`` with a revisit, values of a plume-like spread (0 … 30)."""
    rng = np.random.default_rng(seed)
    cells = np.stack([rng.integers(0, shape[0], steps), rng.integers(0, shape[1], steps)], -1)
    cells[steps // 2] = cells[0]
    return cells, 30.0 * rng.uniform(0, 1, steps) ** 2


def _config(k, omega, learn, **kw):
    return inverse.SBLConfig(
        **CONSTANT_NOISE,
        tau_s=30.0,
        tau_m=300.0,
        prior_every=3,
        refresh_iterations=k,
        overrelax=omega,
        learn_tau_m=learn,
        **kw,
    )


@pytest.mark.parametrize(("k", "omega", "learn"), [(3, 1.0, False), (2, 1.8, True)])
def test_refresh_schedule_matches_dense_oracle(k, omega, learn):
    # Every step's posterior, and γ (and a learnt τm) after each refresh, as the dense oracle's schedule gives
    # them — in the data's own unit, which grows along the walk.
    cells, vals = _walk(4, 10)
    wind = np.array([0.6, 0.3])
    cfg = _config(k, omega, learn)
    kw = dict(scale="auto", learn_tau_m=learn, refresh_iterations=k, overrelax=omega)
    refs = dense_incremental(cells, vals, wind, SHAPE, cfg.gamma0, cfg.tau_s, cfg.tau_m, cfg.prior_every, **kw)
    state = inverse.init(jnp.asarray(wind), SHAPE, config=cfg)
    for t in range(10):
        state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
        for name in FIELDS + ("tau_m",) + (("gamma",) if (t + 1) % 3 == 0 else ()):
            assert rel_err(getattr(state.post, name), refs[t][name]) < 2e-3, (t, name)
    # The schedule matters (the test could fail): the paper's one iteration per refresh ends elsewhere.
    paper = dense_incremental(
        cells, vals, wind, SHAPE, cfg.gamma0, cfg.tau_s, cfg.tau_m, 3, scale="auto", overrelax=1.0
    )
    assert rel_err(paper[-1]["u_mean"], refs[-1]["u_mean"]) > 0.02


def test_refresh_schedule_eager_equals_jitted():
    cells, vals = _walk(5, 4, (3, 3))
    wind = jnp.array([0.3, -0.4])
    cfg = _config(2, 1.5, True)
    state = inverse.init(wind, (3, 3), config=cfg)
    with jax.disable_jit():
        eager = inverse.init(wind, (3, 3), config=cfg)
        for t in range(4):
            eager = inverse.update(eager, jnp.asarray(cells[t]), vals[t])
    for t in range(4):
        state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
    for name in FIELDS + ("gamma", "tau_m"):
        np.testing.assert_allclose(getattr(eager.post, name), getattr(state.post, name), rtol=1e-4, atol=1e-7)


def test_refresh_schedule_vmapped_with_mixed_phases_equals_loop():
    # Scenarios skip measurements at random, so on one call some are due for a refresh (its extra
    # iterations) and others take a rank-one update: the where_apply rule must run each its own route.
    rng = np.random.default_rng(9)
    b, steps = 6, 10
    cfg = _config(3, 1.0, False)
    winds, cells, vals, valid = random_batch(rng, b, steps, SHAPE)
    states = jax.vmap(lambda w: inverse.init(w, SHAPE, config=cfg))(jnp.asarray(winds))
    upd = jax.jit(jax.vmap(inverse.update_unchecked))
    mixed = 0
    for t in range(steps):
        due = (np.asarray(states.n_updates) + 1) % 3 == 0
        mixed += len(set(due[valid[:, t]].tolist())) > 1
        states = upd(states, jnp.asarray(cells[:, t]), jnp.asarray(vals[:, t]), jnp.asarray(valid[:, t]))
    assert mixed >= 2
    for i in range(b):
        s = inverse.init(jnp.asarray(winds[i]), SHAPE, config=cfg)
        for t in range(steps):
            s = inverse.update(s, jnp.asarray(cells[i, t]), vals[i, t], valid=bool(valid[i, t]))
        for name in FIELDS + ("gamma",):
            np.testing.assert_allclose(getattr(states.post, name)[i], getattr(s.post, name), rtol=2e-4, atol=1e-6)


def test_overrelaxed_one_shot_matches_dense_sbl():
    cells, vals = _walk(6, 15)
    wind = np.array([-0.7, 0.3])
    cfg = inverse.SBLConfig(
        **CONSTANT_NOISE,
        tau_s=20.0,
        tau_m=200.0,
        gamma0=1.0,
        iterations=6,
        overrelax=1.7,
    )
    post = inverse.estimate(jnp.asarray(cells), jnp.asarray(vals), jnp.asarray(wind), SHAPE, config=cfg)
    ref = dense_sbl(cells, vals, wind, SHAPE, 1.0, 20.0, 200.0, 6, scale="auto", overrelax=1.7)
    em = dense_sbl(cells, vals, wind, SHAPE, 1.0, 20.0, 200.0, 6, scale="auto")
    for name in FIELDS + ("gamma",):
        assert rel_err(getattr(post, name), ref[name]) < 2e-3, name
    assert rel_err(em["gamma"], ref["gamma"]) > 0.05  # over-relaxation changed the iterate


def test_overrelaxed_update_by_hand():
    # γ (E[u²]/γ)^ω with the extra factor clipped to [1e-2, 1e2]; a fixed point of EM is one of every ω.
    gamma = jnp.array([1.0, 1e-3, 1e-3, 2.0, 0.5])
    u_mean = jnp.array([0.5, 1.0, 0.0, 1.0, 0.5])
    u_var = jnp.array([0.1, 1e-4, 1e-9, 1.0, 0.25])
    post = {"u_mean": np.asarray(u_mean, np.float64), "u_var": np.asarray(u_var, np.float64)}
    for omega in (1.0, 1.5, 2.0):
        got = banded.gamma_update(gamma, u_mean, u_var, omega)
        np.testing.assert_allclose(got, dense_gamma(np.asarray(gamma, np.float64), post, omega), rtol=1e-5)
    # The last cell is at EM's fixed point (E[u²] = γ): every ω leaves it there.
    np.testing.assert_allclose(banded.gamma_update(gamma, u_mean, u_var, 2.0)[-1], 0.5, rtol=1e-6)
    np.testing.assert_allclose(banded.gamma_update(gamma, u_mean, u_var, 2.0)[1], 1.0001 * 1e2, rtol=1e-5)
    assert float(banded.gamma_update(jnp.array([1.0]), jnp.array([0.0]), jnp.array([0.0]), 2.0)[0]) > 0  # no 0
    # An over-relaxed step is kept at most GAMMA_MAX (E[u²] = 9e4 over γ = 1e4: 8.1e5 unclipped); EM is not.
    # Without it, benchmarks/soak.py's three walls in still air ran γ to float32's largest value.
    big = (jnp.array([1e4]), jnp.array([300.0]), jnp.array([0.0]))
    assert float(banded.gamma_update(*big, 2.0)[0]) == banded.GAMMA_MAX
    np.testing.assert_allclose(banded.gamma_update(*big, 1.0), 9e4, rtol=1e-6)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [("refresh_iterations", 0, "integer >= 1"), ("overrelax", 2.5, r"\[1, 2\]"), ("overrelax", 0.5, r"\[1, 2\]")],
)
def test_config_refuses_bad_schedules(field, value, match):
    with pytest.raises(ValueError, match=match):
        inverse.SBLConfig(**CONSTANT_NOISE, **{field: value})
