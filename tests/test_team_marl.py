"""The team's multi-agent faces: JaxMARL's dict interface (under JaxMARL's own LogWrapper) and PettingZoo's
ParallelEnv (its API test)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax.env import EnvConfig, TeamEnv
from gsljax.env.marl import GasSourceMARL, agent_names
from gsljax.grid import MOVES
from gsljax.physics.scenario import ScenarioConfig

CFG = EnvConfig(ScenarioConfig(shape=(6, 5), border=1, max_sources=2), robots=3, observation="compact", t_max=6)


@pytest.fixture(scope="module")
def marl():
    return GasSourceMARL(CFG)


def test_dict_interface_matches_the_team_environment(marl):
    key = jax.random.PRNGKey(0)
    obs, state = marl.reset(key)
    assert marl.agents == agent_names(3) == ["robot_0", "robot_1", "robot_2"] and marl.num_agents == 3
    want_obs, want_state = TeamEnv(CFG).reset(key)
    for i, a in enumerate(marl.agents):
        np.testing.assert_array_equal(obs[a], want_obs[i])
        assert obs[a].shape == marl.observation_space(a).shape and marl.action_space(a).n == 4
    episode_return, ended = 0.0, False
    for t in range(8):  # through one episode's end (T_max 6) and the auto-reset
        avail = marl.get_avail_actions(state)
        actions = {a: jnp.argmax(avail[a]) for a in marl.agents}
        k = jax.random.fold_in(key, t)
        obs, new, rewards, dones, infos = marl.step(k, state, actions)
        ref = TeamEnv(CFG).step(k, state, jnp.stack([actions[a] for a in marl.agents]))
        for i, a in enumerate(marl.agents):
            np.testing.assert_allclose(obs[a], ref[0][i], rtol=1e-6)
            assert float(rewards[a]) == pytest.approx(float(ref[2]), rel=1e-6)
            assert bool(dones[a]) == bool(dones["__all__"]) == bool(ref[3] | ref[4])
        assert set(infos) == {"robot_rewards", "blocked", "left_grid", "terminated", "truncated"}
        assert all(v.shape == (3,) for v in infos.values())
        assert not np.asarray(infos["left_grid"]).any()  # (a cell claimed this step may still block: the rule)
        np.testing.assert_allclose(np.asarray(infos["robot_rewards"]).sum(), float(rewards["robot_0"]), rtol=1e-5)
        episode_return += float(rewards["robot_0"])
        if bool(dones["__all__"]):
            ended = True
            assert float(ref[5]["episode_return"]) == pytest.approx(episode_return, rel=1e-5)
            assert int(new.t) == 0
        state = new
    assert ended


def test_avail_actions_are_the_moves_that_neither_leave_nor_collide(marl):
    _, state = marl.reset(jax.random.PRNGKey(3))
    state = state.replace(pos=jnp.array([[0, 0], [1, 0], [5, 4]], jnp.int32))
    avail = marl.get_avail_actions(state)
    # robot_0 in the corner: +x is robot_1's cell, -x and -y leave; only +y.
    np.testing.assert_array_equal(avail["robot_0"], [False, False, True, False])
    np.testing.assert_array_equal(avail["robot_1"], [True, False, True, False])
    np.testing.assert_array_equal(avail["robot_2"], [False, True, False, True])
    assert MOVES.tolist() == [[1, 0], [-1, 0], [0, 1], [0, -1]]


def test_reset_state_is_where_an_ended_episode_goes(marl):
    key = jax.random.PRNGKey(5)
    _, state = marl.reset(key)
    _, other = marl.reset(jax.random.PRNGKey(6))
    actions = {"robot_0": 1, "robot_1": 1, "robot_2": 1}  # -x: some robot is likely at x = 0 ...
    state = state.replace(pos=jnp.array([[0, 0], [2, 2], [4, 4]], jnp.int32))  # ... and robot_0 is
    obs, new, _, dones, _ = marl.step(key, state, actions, reset_state=other)
    assert bool(dones["__all__"])
    np.testing.assert_array_equal(new.pos, other.pos)
    np.testing.assert_array_equal(obs["robot_2"], marl.get_obs(other)["robot_2"])


def test_bad_actions_are_refused(marl):
    _, state = marl.reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="robot_2"):
        marl.step(jax.random.PRNGKey(1), state, {"robot_0": 0, "robot_1": 0})
    with pytest.raises(ValueError, match=r"actions\[1\]"):
        marl.step(jax.random.PRNGKey(1), state, {"robot_0": 0, "robot_1": 9, "robot_2": 0})
    with pytest.raises(ValueError, match="robot_1.*one move"):
        marl.step(jax.random.PRNGKey(1), state, {"robot_0": 0, "robot_1": [0, 1], "robot_2": 0})


def test_jaxmarl_log_wrapper_counts_the_team_episodes(marl):
    baselines = pytest.importorskip("jaxmarl.wrappers.baselines")
    env = baselines.LogWrapper(marl)
    obs, state = env.reset(jax.random.PRNGKey(0))
    total = 0.0
    for t in range(6):
        avail = env.get_avail_actions(state.env_state)
        actions = {a: jnp.argmax(avail[a]) for a in env.agents}
        obs, state, rewards, dones, info = env.step(jax.random.PRNGKey(10 + t), state, actions)
        total += float(rewards["robot_0"])
    assert bool(dones["__all__"])  # T_max 6
    np.testing.assert_allclose(info["returned_episode_returns"], total, rtol=1e-5)
    np.testing.assert_array_equal(info["returned_episode_lengths"], 6)


def test_pettingzoo_parallel_api():
    pytest.importorskip("pettingzoo")
    from pettingzoo.test import parallel_api_test

    from gsljax.env.parallel import GasSourceParallelEnv

    env = GasSourceParallelEnv(config=CFG)
    parallel_api_test(env, num_cycles=20)
    obs, infos = env.reset(seed=4)
    again, _ = env.reset(seed=4)
    for a in env.possible_agents:  # a seed is an episode
        np.testing.assert_array_equal(obs[a], again[a])
    with pytest.raises(ValueError, match="one move for each"):
        env.step({"robot_0": 0})
    steps = 0
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step({a: 2 for a in env.agents})
        steps += 1
    assert steps <= CFG.t_max and (any(terms.values()) or all(truncs.values()))
    with pytest.raises(RuntimeError, match="call reset"):
        env.step({a: 0 for a in env.possible_agents})
    with pytest.raises(ValueError, match="robots"):
        GasSourceParallelEnv(robots=0)
