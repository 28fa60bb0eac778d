"""The agent on a building's floor is trained as it is deployed, among the moves through no wall
(gsljax.rl.moves): the masked policy is the softmax renormalised over the allowed moves, the masked moves get no
gradient, and what the trainer collects on a floor never crosses a wall (read from the observation's floor)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax.rl import actor_critic
from gsljax.rl.moves import allowed_moves, mask_walls
from gsljax.training import run as train
from tests.conftest import TINY


def test_masked_policy_is_the_softmax_over_the_allowed_moves_and_masked_moves_get_no_gradient():
    logits = jnp.array([[0.3, 1.0, -2.0, 0.5], [3.0, -1.0, 2.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    allowed = jnp.array([[True, False, True, True], [False, True, True, False], [True, True, True, True]])
    logp, ent = actor_critic.categorical(mask_walls(logits, allowed))
    z, a = np.asarray(logits, np.float64), np.asarray(allowed)
    p = np.where(a, np.exp(z), 0.0)
    p /= p.sum(-1, keepdims=True)
    np.testing.assert_allclose(np.exp(np.asarray(logp)), p, atol=1e-7)
    np.testing.assert_allclose(np.asarray(ent), -(p * np.log(np.where(a, p, 1.0))).sum(-1), rtol=1e-5)
    np.testing.assert_allclose(float(ent[2]), np.log(4), rtol=1e-6)  # nothing masked: the plain policy
    # The loss's parts through the masked logits: no gradient reaches a masked move's logit.
    action = jnp.array([2, 1, 0])

    def loss(z):
        lp, en = actor_critic.categorical(mask_walls(z, allowed))
        return jnp.sum(jnp.take_along_axis(lp, action[:, None], -1)) + jnp.sum(en)

    g = np.asarray(jax.grad(loss)(logits))
    assert np.all(np.isfinite(g)) and np.all(g[~a] == 0.0) and np.abs(g[a]).max() > 1e-3
    assert mask_walls(logits, None) is logits


@pytest.mark.slow  # compiles a trainer's collection on a floor of its own (~13 s): the slow tier
def test_what_the_trainer_collects_on_a_floor_never_crosses_a_wall():
    """A tiny run's first collection in a building (5 x 5 rooms, 32 environments x 8 steps, the untrained
    policy near uniform): every move taken is open in the observation's floor channels at the robot's cell, the
    moves recorded as allowed are exactly those, and walls were there to refuse (without the mask about a quarter
    of the closed faces' moves would have been taken)."""
    cfg = train.load_config(None, TINY + ["env.scenario.layout=rooms", "env.scenario.max_wind=0.2"])
    init, update = actor_critic.make_update(cfg)
    runner = jax.jit(init)(jax.random.PRNGKey(0))
    collect = jax.jit(update.collect)
    _, _, _, traj = collect(runner.train_state.params, runner.env_state, runner.obs, runner.key)
    obs, action, allowed = np.asarray(traj.obs), np.asarray(traj.action), np.asarray(traj.allowed)
    t_len, n = action.shape
    # The compact observation: value, visited, position, then blocked and the four moves' faces closed.
    flat = obs[..., 2].reshape(t_len, n, -1).argmax(-1)
    px, py = np.unravel_index(flat, obs.shape[2:4])
    tt, nn = np.meshgrid(np.arange(t_len), np.arange(n), indexing="ij")
    closed = obs[tt, nn, px, py, 4:8] > 0.5  # (T, N, 4)
    np.testing.assert_array_equal(allowed, ~closed)
    assert closed.sum() >= 20  # the walls were in the way often enough to matter
    assert not closed[tt, nn, action].any()
    assert np.all(np.isfinite(np.asarray(traj.log_prob)))
    # One state alone: the batch's first robot at its first step.
    first = jax.tree.map(lambda x: x[0], runner.env_state)
    np.testing.assert_array_equal(np.asarray(allowed_moves(first)), ~closed[0, 0])
