"""The inverse model with walls and blocked cells: both routes against the dense float64 oracle of the same
model (the operator with the walls, no source variable in a blocked cell), batched against one at a time, and
readings in a blocked cell refused."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import inverse
from gsljax.inverse import SBLConfig
from gsljax.physics import forward
from gsljax.physics.obstacles import Obstacles, check_obstacles
from tests.helpers import dense_posterior, dense_sbl

SHAPE = (6, 5)
# The paper's constant noise (no learnt term), so the dense oracle is the plain joint Gaussian.
PLAIN = SBLConfig(learn_additive_noise=False, learn_shot_noise=False, learn_relative_noise=False, iterations=4)


def _rooms():
    """A wall across x = 2|3 with a door at y = 1, a wall along y = 2|3 for x >= 3, one blocked cell."""
    wx = np.zeros((SHAPE[0] - 1, SHAPE[1]), bool)
    wx[2, :] = True
    wx[2, 1] = False
    wy = np.zeros((SHAPE[0], SHAPE[1] - 1), bool)
    wy[3:, 2] = True
    blocked = np.zeros(SHAPE, bool)
    blocked[1, 3] = True
    return check_obstacles(Obstacles(jnp.asarray(blocked), jnp.asarray(wx), jnp.asarray(wy)), SHAPE)


def _readings(obs, wind, n=40, seed=0):
    rng = np.random.default_rng(seed)
    u = np.zeros(SHAPE)
    u[4, 4], u[0, 1] = 1.0, 0.6
    f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(wind), obstacles=obs))
    free = np.argwhere(~np.asarray(obs.blocked))
    cells = free[rng.integers(0, len(free), n)]
    return cells, f[cells[:, 0], cells[:, 1]] * (1 + 0.01 * rng.standard_normal(n))


def test_one_shot_estimate_with_obstacles_is_the_dense_oracle():
    obs, wind = _rooms(), np.array([0.6, -0.3])
    cells, values = _readings(obs, wind)
    with jax.enable_x64(True):
        post = inverse.estimate(
            jnp.asarray(cells), jnp.asarray(values), jnp.asarray(wind), SHAPE, config=PLAIN, obstacles=obs, scale=1.0
        )
        ref = dense_sbl(cells, values, wind, SHAPE, PLAIN.gamma0, PLAIN.tau_s, PLAIN.tau_m, PLAIN.iterations,
                        obstacles=obs)  # fmt: skip
    for k in ("f_mean", "f_var", "u_mean", "u_var"):
        np.testing.assert_allclose(np.asarray(getattr(post, k)), ref[k], rtol=1e-7, atol=1e-10, err_msg=k)
    blocked = np.asarray(obs.blocked)
    assert (np.asarray(post.u_mean)[blocked] == 0).all() and (np.asarray(post.u_var)[blocked] == 0).all()
    # The walls matter: the map-blind model's estimate of the same readings is another one.
    blind = inverse.estimate(jnp.asarray(cells), jnp.asarray(values), jnp.asarray(wind), SHAPE, config=PLAIN)
    assert np.abs(np.asarray(blind.f_mean) - np.asarray(post.f_mean)).max() > 1e-2


def test_incremental_model_with_obstacles_is_the_dense_oracle_and_refuses_blocked_readings():
    obs, wind = _rooms(), np.array([-0.4, 0.5])
    cells, values = _readings(obs, wind, n=12, seed=1)
    config = dataclasses.replace(PLAIN, prior_every=100)  # no γ refresh: the posterior at γ0 after each reading
    with jax.enable_x64(True):
        state = inverse.init(jnp.asarray(wind), SHAPE, config=config, obstacles=obs, scale=1.0)
        for c, v in zip(cells, values, strict=True):
            state = inverse.update(state, jnp.asarray(c), v)
        ref = dense_posterior(cells, values, wind, SHAPE, config.gamma0, config.tau_s, config.tau_m, obstacles=obs)
        post = inverse.posterior(state)
        for k in ("f_mean", "f_var", "u_mean", "u_var"):
            np.testing.assert_allclose(np.asarray(getattr(post, k)), ref[k], rtol=1e-7, atol=1e-10, err_msg=k)
        with pytest.raises(ValueError, match=r"blocked cell \[1, 3\]"):
            inverse.update(state, jnp.array([1, 3]), 0.1)
        inverse.update(state, jnp.array([1, 3]), 0.1, valid=False)  # a slot not used: accepted
    with pytest.raises(ValueError, match=r"reading \[2\] lies in a blocked cell"):
        bad = np.array(cells)
        bad[2] = [1, 3]
        inverse.estimate(jnp.asarray(bad), jnp.asarray(values), jnp.asarray(wind), SHAPE, obstacles=obs)


def test_default_estimate_batched_over_obstacles_equals_each_alone():
    """The default model (learnt noise, the significance map) over a batch of two floor plans, one open."""
    obs = _rooms()
    both = jax.tree.map(lambda a: jnp.stack([a, jnp.zeros_like(a)]), obs)
    wind = np.array([0.3, 0.2])
    cells, values = _readings(obs, wind, n=30, seed=2)
    cfg = dataclasses.replace(SBLConfig(), iterations=5)
    together = inverse.estimate(jnp.asarray(cells), jnp.asarray(values), jnp.asarray(wind), SHAPE, config=cfg,
                                obstacles=both, mask=None, gamma=None)  # fmt: skip
    one = inverse.estimate(jnp.asarray(cells), jnp.asarray(values), jnp.asarray(wind), SHAPE, config=cfg, obstacles=obs)
    open_ = inverse.estimate(
        jnp.asarray(cells), jnp.asarray(values), jnp.asarray(wind), SHAPE, config=cfg, obstacles=Obstacles.open(SHAPE)
    )  # fmt: skip  (one's program: no second compile)
    for k in ("f_mean", "u_mean", "u_var"):
        np.testing.assert_allclose(getattr(together, k)[0], getattr(one, k), rtol=2e-4, atol=1e-6, err_msg=k)
        np.testing.assert_allclose(getattr(together, k)[1], getattr(open_, k), rtol=2e-4, atol=1e-6, err_msg=k)
    assert np.isfinite(np.asarray(together.f_mean)).all()
    assert (np.asarray(one.u_mean)[np.asarray(obs.blocked)] == 0).all()
