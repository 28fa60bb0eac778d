"""The SBL model's evidence (gsljax.inverse.log_evidence) against the dense float64 Gaussian of the readings,
its unit, its gradient in the wind against finite differences of the dense one, and its use: the told wind
of the data scores best."""

import jax
import jax.numpy as jnp
import numpy as np

from gsljax import inverse
from gsljax.inverse.evidence import log_evidence_unchecked
from gsljax.physics import forward
from gsljax.physics.obstacles import Obstacles
from tests.helpers import dense_log_evidence

SHAPE = (5, 4)
CFG = inverse.SBLConfig(tau_s=50.0)


def _dense(cells, values, wind, gamma, tau, obstacles=None):
    return dense_log_evidence(cells, values, wind, gamma, tau, SHAPE, CFG.tau_s, obstacles)


def _data(seed, n=14):
    rng = np.random.default_rng(seed)
    cells = np.stack([rng.integers(0, SHAPE[0], n), rng.integers(0, SHAPE[1], n)], -1)
    cells[3] = cells[0]  # a revisit
    values = rng.uniform(0.0, 1.0, n)
    gamma = rng.uniform(0.05, 0.5, SHAPE)
    tau = rng.uniform(50.0, 400.0, SHAPE)
    return cells, values, gamma, tau


def test_log_evidence_is_the_dense_gaussian_with_walls_and_in_any_unit():
    wx = np.zeros((4, 4), bool)
    wx[2, :3] = True
    walls = Obstacles(jnp.zeros(SHAPE, bool), jnp.asarray(wx), jnp.zeros((5, 3), bool))
    with jax.enable_x64(True):
        for seed, obstacles in ((0, None), (1, walls)):
            cells, values, gamma, tau = _data(seed)
            wind = np.array([0.7, -0.4])
            got = inverse.log_evidence(jnp.asarray(cells), jnp.asarray(values), jnp.asarray(wind), SHAPE,
                                       config=CFG, gamma=jnp.asarray(gamma), tau_m=jnp.asarray(tau), scale=1.0,
                                       obstacles=obstacles)  # fmt: skip
            ref = _dense(cells, values, wind, gamma, tau, obstacles)
            np.testing.assert_allclose(float(got), ref, rtol=1e-10)
            # In another unit (c·o, γ c², τ / c², the model's unit c): the density of c·o, log p(o) − T log c.
            c = 37.0
            other = inverse.log_evidence(jnp.asarray(cells), jnp.asarray(c * values), jnp.asarray(wind), SHAPE,
                                         config=CFG, gamma=jnp.asarray(gamma * c**2), tau_m=jnp.asarray(tau / c**2),
                                         scale=c, obstacles=obstacles)  # fmt: skip
            np.testing.assert_allclose(float(other), ref - len(values) * np.log(c), rtol=1e-10)
        # A mask drops readings: the dense Gaussian of the rest; a batch of two winds is each alone.
        cells, values, gamma, tau = _data(2)
        mask = np.arange(len(values)) % 3 != 1
        winds = np.array([[0.3, 0.2], [-1.1, 0.6]])
        got = inverse.log_evidence(jnp.asarray(cells), jnp.asarray(values), jnp.asarray(winds), SHAPE, config=CFG,
                                   gamma=jnp.asarray(gamma), tau_m=jnp.asarray(tau), scale=1.0,
                                   mask=jnp.asarray(mask))  # fmt: skip
        for i in range(2):
            np.testing.assert_allclose(
                float(got[i]), _dense(cells[mask], values[mask], winds[i], gamma, tau), rtol=1e-10
            )


def test_the_evidence_gradient_in_the_wind_is_the_dense_ones():
    cells, values, gamma, tau = _data(3)
    wind = np.array([0.4, 0.9])
    with jax.enable_x64(True):
        mask = jnp.ones(len(values), bool)

        def f(w):
            return log_evidence_unchecked(jnp.asarray(cells), jnp.asarray(values), mask, w, jnp.asarray(gamma),
                                          jnp.asarray(tau), jnp.ones(()), SHAPE, forward.Boundary(), CFG)  # fmt: skip

        grad = np.asarray(jax.grad(f)(jnp.asarray(wind)))
    eps = 1e-5
    fd = [(_dense(cells, values, wind + eps * e, gamma, tau) - _dense(cells, values, wind - eps * e, gamma, tau))
          / (2 * eps) for e in np.eye(2)]  # fmt: skip
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


def test_the_true_wind_has_the_most_evidence():
    """Readings of two sources in a known wind on every other cell: over winds turned by -180..165° in 15° steps,
    the evidence at each wind's own learnt γ (type-II maximum likelihood, the constant noise) peaks at 0°; at
    the prior's γ0 it does not (15° off here, 30° on every cell): the evidence selects parameters only with γ fitted."""
    shape = (10, 10)
    wind = np.array([0.8, 0.3])
    u = jnp.zeros(shape).at[4, 5].set(1.0).at[6, 2].set(0.5)
    f = np.asarray(forward.solve(u, jnp.asarray(wind)))
    cells = np.array([[x, y] for x in range(0, 10, 2) for y in range(0, 10, 2)])
    values = f[cells[:, 0], cells[:, 1]] + 0.002 * np.random.default_rng(0).standard_normal(len(cells))
    angles = np.deg2rad(np.arange(-180, 180, 15))
    rot = np.stack([np.cos(angles), -np.sin(angles), np.sin(angles), np.cos(angles)], -1).reshape(-1, 2, 2)
    winds = jnp.asarray(rot @ wind)
    cfg = inverse.SBLConfig(tau_m=1e5, learn_additive_noise=False, learn_shot_noise=False, learn_relative_noise=False)
    c = jnp.broadcast_to(jnp.asarray(cells), (len(angles),) + cells.shape)
    v = jnp.broadcast_to(jnp.asarray(values), (len(angles), len(values)))
    post = inverse.estimate(c, v, winds, shape, config=cfg, scale=1.0)
    ev = np.asarray(inverse.log_evidence(c, v, winds, shape, config=cfg, scale=1.0, gamma=post.gamma))
    assert angles[int(np.argmax(ev))] == 0 and ev.max() - np.sort(ev)[-2] > 1.0  # nats over the next best


def test_a_reading_inside_an_obstacle_is_refused():
    import pytest

    blocked = Obstacles.from_blocked(np.eye(*SHAPE, dtype=bool)[:, ::-1])  # (0, 3), (1, 2), (2, 1), (3, 0)
    cells, values, _, _ = _data(4)
    cells[5] = (1, 2)
    with pytest.raises(ValueError, match=r"reading \[5\] lies in a blocked cell"):
        inverse.log_evidence(jnp.asarray(cells), jnp.asarray(values), jnp.zeros(2), SHAPE, obstacles=blocked)
