"""Every core path once with ``jax.disable_jit()`` (each op eager), against its oracle and its jitted self.

One file, so that one test process runs them all: eager execution compiles each primitive for each shape
it meets, and these checks share most of theirs (3 x 3 grids).
"""

import jax
import jax.numpy as jnp
import numpy as np
import ot
import pytest

from gsljax import inverse, metrics
from gsljax.env import GasSourceEnv
from gsljax.physics import forward
from tests.helpers import CONSTANT_NOISE, SNAKE, dense_incremental, dense_sbl, rel_err, snake

FIELDS = ("f_mean", "f_var", "u_mean", "u_var", "gamma")


def _log(rng, shape, t):
    nx, ny = shape
    cells = np.stack([rng.integers(0, nx, t), rng.integers(0, ny, t)], -1)
    cells[t // 2] = cells[0]  # at least one revisit
    return cells, rng.uniform(0, 1, t)


def test_forward_solve_without_jit():
    u = jnp.zeros((3, 4)).at[1, 2].set(1.0)
    with jax.disable_jit():
        f = forward.solve(u, jnp.array([0.5, 0.5]))
    a = forward.operator_dense([0.5, 0.5], (3, 4))
    np.testing.assert_allclose(np.asarray(f).ravel(), np.linalg.solve(a, np.asarray(u).ravel()), atol=1e-6)
    np.testing.assert_allclose(f, forward.solve(u, jnp.array([0.5, 0.5])), rtol=1e-5, atol=1e-7)


def test_emd_dual_without_jit_on_a_tiny_grid():
    est = np.random.default_rng(0).uniform(-0.1, 1, (5, 4))
    true = np.zeros((5, 4))
    true[1, 1], true[3, 2] = 0.3, 0.9
    coords = np.indices((5, 4)).reshape(2, -1).T.astype(float)
    a = np.maximum(est, 0).ravel()
    ref = ot.emd2(a / a.sum(), true.ravel() / true.sum(), ot.dist(coords, coords, metric="euclidean"))
    with jax.disable_jit():
        got = float(metrics.emd(jnp.asarray(est), jnp.asarray(true), solver="dual", iterations=8))
    assert got == pytest.approx(ref, rel=1e-3, abs=1e-4)
    jitted = float(metrics.emd(jnp.asarray(est), jnp.asarray(true), solver="dual", iterations=8))
    assert got == pytest.approx(jitted, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("learn", [False, True])
def test_inverse_without_jit_tiny_grid(learn):
    """Every op eager (``jax.disable_jit()``): the one-shot estimate against the dense SBL oracle, and the
    incremental model measurement by measurement against the oracle's schedule and the jitted update; with
    the measurement precision fixed and learnt (docs/model.md §5h)."""
    rng = np.random.default_rng(2)
    shape = (3, 3)
    cells, vals = _log(rng, shape, 4)
    wind = np.array([0.3, -0.4])
    cfg = inverse.SBLConfig(
        **CONSTANT_NOISE,
        tau_s=10.0,
        tau_m=100.0,
        gamma0=1.0,
        iterations=2,
        prior_every=2,
        learn_tau_m=learn,
    )
    eager = []
    with jax.disable_jit():
        post = inverse.estimate(jnp.asarray(cells), jnp.asarray(vals), jnp.asarray(wind), shape, config=cfg)
        state = inverse.init(jnp.asarray(wind), shape, config=cfg)
        for t in range(4):
            state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
            eager.append(state.post)
    ref = dense_sbl(cells, vals, wind, shape, 1.0, 10.0, 100.0, 2, scale="auto", learn_tau_m=learn)  # data's unit
    for k in FIELDS + ("tau_m",):
        assert rel_err(getattr(post, k), ref[k]) < 1e-3, k
    refs = dense_incremental(cells, vals, wind, shape, 1.0, 10.0, 100.0, 2, scale="auto", learn_tau_m=learn)
    state = inverse.init(jnp.asarray(wind), shape, config=cfg)
    for t in range(4):
        state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
        for k in FIELDS + ("tau_m",):
            if k != "gamma":  # the state's γ is refreshed only on every prior_every-th measurement
                assert rel_err(getattr(eager[t], k), refs[t][k]) < 1e-3, (t, k)
            np.testing.assert_allclose(getattr(eager[t], k), getattr(state.post, k), rtol=1e-4, atol=1e-7)
    if learn:
        assert float(state.post.tau_m) * float(state.unit) ** 2 < 50.0  # learnt: half the cap or less


def test_covering_the_grid_ends_the_episode():
    """The snake visits every cell of the 3 x 3 grid without leaving: the move onto the last cell is a
    termination (not a truncation) with its usual reward, and the same step starts the next episode, the
    covered grid kept in ``info["final_state"]`` / ``info["final_observation"]``."""
    env = GasSourceEnv(SNAKE)
    _, out = snake(env, jax.random.PRNGKey(0))
    assert not any(bool(term) or bool(trunc) for *_, term, trunc, _ in out[1:-1])
    obs, state, r, term, trunc, info = out[-1]
    assert bool(term) and not bool(trunc) and not bool(info["left_grid"])
    assert float(r) >= env.default_params.lower_bound - 1e-6  # a fresh cell: eq. (11)'s lower bound at least
    final = info["final_state"]
    assert bool(final.visited.all()) and int(final.t) == len(out) - 1 == int(info["episode_length"])
    np.testing.assert_array_equal(np.asarray(info["final_observation"]), np.asarray(env.get_obs(final)))
    assert int(state.t) == 0 and int(state.visited.sum()) == 1  # the next episode's start
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(env.get_obs(state)))


def test_one_episode_without_jit_equals_the_jitted_one():
    """The reset and the first three moves of the 3 x 3 snake again under ``jax.disable_jit()`` (every op
    eager; a reset costs ~20 s so, a move ~1 s): the same observations, rewards and posteriors as the
    compiled environment."""
    env = GasSourceEnv(SNAKE)
    moves, jitted = snake(env, jax.random.PRNGKey(0), 3)
    with jax.disable_jit():
        _, eager = snake(env, jax.random.PRNGKey(0), 3)
    assert len(eager) == len(moves) + 1 == 4
    for (o1, s1, r1, d1, t1, _), (o2, s2, r2, d2, t2, _) in zip(jitted, eager, strict=True):
        np.testing.assert_allclose(np.asarray(o2), np.asarray(o1), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(np.asarray(s2.sbl.post.f_var), np.asarray(s1.sbl.post.f_var), rtol=1e-3, atol=1e-8)
        np.testing.assert_allclose(np.asarray(s2.sbl.post.u_mean), np.asarray(s1.sbl.post.u_mean), rtol=1e-3, atol=1e-6)
        if r1 is not None:
            np.testing.assert_allclose(float(r2), float(r1), rtol=1e-3, atol=1e-6)
            assert (bool(d1), bool(t1)) == (bool(d2), bool(t2))
