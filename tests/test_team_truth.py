"""A team in a world that is not its model (``EnvConfig.truth``, docs/model.md §10-11): one robot is the one-robot
environment's episode in that world; the robots read one plume that moves on once per team step, and each
sensor keeps its own lag."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import truth
from gsljax.env import EnvConfig, GasSourceEnv, TeamEnv
from gsljax.physics.scenario import ScenarioConfig
from gsljax.truth import TruthConfig

SMALL = ScenarioConfig(shape=(6, 5), border=1, max_sources=2)
PLUME = TruthConfig(plume="filaments", meander=10.0, dwell=0.5, noise=0.01, gain_noise=0.1, lag=1.0)


def _cfg(robots, world):
    return EnvConfig(SMALL, robots=robots, observation="compact_model", t_max=6, truth=world)


def test_one_robot_in_a_plume_with_a_lagging_noisy_sensor_is_the_one_robot_environment():
    cfg = _cfg(1, PLUME)
    single, one = GasSourceEnv(cfg), TeamEnv(cfg)
    s_step, t_step = jax.jit(single.step), jax.jit(one.step)
    for seed in range(2):
        key = jax.random.PRNGKey(seed)
        _, s1 = jax.jit(single.reset)(key)
        _, s2 = jax.jit(one.reset)(key)
        for t in range(5):
            k = jax.random.fold_in(key, t)
            a = int(jax.random.randint(k, (), 0, 4))
            _, s1, r1, d1, _, _ = s_step(k, s1, a)
            _, s2, r2, d2, _, _ = t_step(k, s2, jnp.array([a]))
            assert bool(d1) == bool(d2)
            np.testing.assert_allclose(s2.reading[0], s1.reading, rtol=1e-5, atol=1e-7)
            np.testing.assert_allclose(s2.truth.lagged[0], s1.truth.lagged, rtol=1e-5, atol=1e-7)
            np.testing.assert_allclose(s2.sbl.post.u_mean, s1.sbl.post.u_mean, rtol=1e-4, atol=1e-6)
            np.testing.assert_allclose(r2, r1, rtol=1e-4, atol=1e-6)
            if bool(d1):
                break


def test_each_robot_keeps_its_own_lag_and_the_plume_moves_once_per_team_step():
    # A steady truth behind a lagging sensor, no noise: every robot's reading relaxes from its own last one toward
    # the concentration of the cell it stands in, keep = exp(-(move + dwell) / lag).
    lag = TruthConfig(lag=1.5)
    env = TeamEnv(_cfg(3, lag))
    keep = math.exp(-(lag.move_time + lag.dwell) / lag.lag)
    _, state = env.reset(jax.random.PRNGKey(2))
    f = np.asarray(state.scenario.f)
    pos = np.asarray(state.pos)
    np.testing.assert_allclose(state.reading, f[pos[:, 0], pos[:, 1]], rtol=1e-6)  # each settled at its start
    step = jax.jit(env.step)
    for t in range(4):
        before = np.asarray(state.reading)
        _, state, _, done, _, info = step(jax.random.PRNGKey(10 + t), state, jnp.array([0, 2, 3]))
        if bool(done):
            break
        pos = np.asarray(state.pos)
        want = f[pos[:, 0], pos[:, 1]] + (before - f[pos[:, 0], pos[:, 1]]) * keep
        np.testing.assert_allclose(state.reading, want, rtol=1e-5, atol=1e-8)
        assert state.truth.lagged.shape == (3,)
    # The filament plume: one team step moves it on once, robot 0's key (truth.read_plume with it), and every
    # robot reads that plume at its own cell.
    cfg = _cfg(2, dataclasses.replace(PLUME, noise=0.0, gain_noise=0.0, lag=0.0))
    env = TeamEnv(cfg)
    _, state = env.reset(jax.random.PRNGKey(4))
    key = jax.random.PRNGKey(7)
    _, after, _, done, _, _ = jax.jit(env.step)(key, state, jnp.array([0, 3]))
    assert not bool(done)
    k_meas = jax.random.split(key)[0]
    k_plume = jax.random.split(jax.random.fold_in(k_meas, 1))[0]
    plume, c = truth.read_plume(k_plume, state.truth.plume, state.truth.mismatch, after.pos, cfg.truth,
                                cfg.shape)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(after.truth.plume.cells), np.asarray(plume.cells))
    np.testing.assert_allclose(after.reading, c, rtol=1e-6, atol=1e-9)


@pytest.mark.slow  # another world's programs
def test_teams_run_in_mismatched_worlds_under_vmap():
    env = TeamEnv(_cfg(2, TruthConfig(noise=0.03, wind_direction=30.0)))
    obs, state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 4))
    step = jax.jit(jax.vmap(env.step))
    obs, state, reward, *_ = step(jax.random.split(jax.random.PRNGKey(1), 4), state, jnp.zeros((4, 2), jnp.int32))
    assert np.isfinite(np.asarray(reward)).all() and np.isfinite(np.asarray(state.reading)).all()
