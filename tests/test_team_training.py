"""A team trained (IPPO: one network shared by the robots, each robot's observation one sample, the team reward
every robot's; MAPPO: a critic on the team's observations): the collected batch, the shared network's per-robot
outputs, the centralised critic, the trainer and evaluator CLIs."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax.evaluation import evaluate
from gsljax.field.mission import Mission
from gsljax.rl import actor_critic, agent, networks
from gsljax.training import run as train
from tests.conftest import TINY

TEAM = TINY + ["env.robots=2"]


@pytest.fixture(scope="module")
def team_update():
    cfg = train.load_config(None, TEAM + ["total_env_steps=256"])
    init, update = actor_critic.make_update(cfg)
    runner = jax.jit(init)(jax.random.PRNGKey(0))
    return cfg, runner, update


def test_a_team_batch_has_one_sample_per_robot_with_the_team_reward(team_update):
    cfg, runner, update = team_update
    _, _, _, traj = jax.jit(update.collect)(runner.train_state.params, runner.env_state, runner.obs, runner.key)
    n, r = cfg.num_envs, 2
    assert traj.obs.shape[:3] == (cfg.num_steps, n, r) and traj.action.shape == (cfg.num_steps, n, r)
    for field in (traj.reward, traj.terminated, traj.truncated):
        np.testing.assert_array_equal(field[..., 0], field[..., 1])  # the team's, every robot's
    assert traj.ep_return.shape == (cfg.num_steps, n)
    # The shared network on a team's observations is the network on each robot's alone (vmap-vs-loop).
    net, ndim = actor_critic.network(cfg)
    logits, value = actor_critic.apply_network(net, runner.train_state.params, traj.obs[0], ndim)
    for k in range(r):
        want_l, want_v = net.apply(runner.train_state.params, traj.obs[0][:, k])
        np.testing.assert_allclose(logits[:, k], want_l, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(value[:, k], want_v, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(traj.value, jnp.stack([traj.value[..., 0], traj.value[..., 1]], -1))
    # The agent acts for every robot: the argmax of each robot's logits.
    act = agent.policy(cfg)
    state = jax.tree.map(lambda x: x[0], runner.env_state)
    a = act(jax.random.PRNGKey(1), runner.obs[0], state, runner.train_state.params)
    want = jnp.argmax(net.apply(runner.train_state.params, runner.obs[0])[0], -1)
    np.testing.assert_array_equal(a, want)


def test_a_team_update_steps_finitely(team_update):
    cfg, runner, update = team_update
    runner, m = jax.jit(lambda r: update(r, None, total_updates=4))(runner)
    assert int(runner.update) == 1 and all(np.isfinite(float(v)) for v in m.values())
    assert float(m["entropy"]) > 1.0  # four moves, barely trained


@pytest.mark.slow
def test_the_cli_trains_and_scores_a_team(tmp_path, tiny_run):
    out = tmp_path / "team"
    sets = sum((["--set", s] for s in TEAM + ["total_env_steps=1000", "eval_episodes=4"]), [])
    train.main(sets + ["--out", str(out), "--quiet", "--eval-episodes", "6"])
    summary = json.loads((out / "eval.json").read_text())
    for name in ("agent", "greedy", "random", "coordinated_greedy", "joint_lookahead"):
        assert np.isfinite(summary[name]["E_source"]["mean"]), name
    assert "vs_coordinated_greedy" in summary["agent"] and "vs_joint_lookahead" in summary["agent"]
    res = evaluate.main(["--checkpoint", str(out), "--episodes", "6", "--policy", "coordinated_greedy",
                         "--out", str(tmp_path / "a.json"), "--no-figures", "--quiet"])  # fmt: skip
    agent_res = next(r for r in res["runs"] if r["policy"] == "agent")
    np.testing.assert_allclose(agent_res["E_source"]["mean"], summary["agent"]["E_source"]["mean"], rtol=1e-5)
    # Beside one trained robot (the same world, TINY) in the team evaluator: each agent at its own team size.
    one = str(tiny_run[2])
    flags = ["--episodes", "6", "--seed", "0", "--no-figures", "--quiet"]
    teams = evaluate.main(["--robots", "2", "--checkpoint", one, str(out), "--policy", "greedy",
                           "--out", str(tmp_path / "t.json"), *flags])  # fmt: skip
    assert set(teams["teams"][1]) == set(teams["teams"][2]) == {"greedy", "agent"}
    np.testing.assert_allclose(teams["teams"][2]["agent"]["scores"]["E_source"], summary["agent"]["scores"]["E_source"],
                               rtol=1e-5)  # fmt: skip
    # The one robot in the team evaluator (TeamEnv at R = 1) as the one-robot evaluator (GasSourceEnv) scores it.
    alone = evaluate.main(["--checkpoint", one, "--out", str(tmp_path / "o.json"), *flags])
    np.testing.assert_allclose(teams["teams"][1]["agent"]["scores"]["E_source"], alone["scores"]["E_source"], rtol=1e-5)
    # The trained team's time to a quarter is compared with the trained robot's, episode by episode.
    t1, t2 = (
        np.array([np.inf if t is None else t for t in teams["teams"][r]["agent"]["time_to_quarter"]["per_episode"]])
        for r in (1, 2)
    )
    q = teams["teams"][2]["agent"]["time_to_quarter"]["ratio_to_one"]["mean"]
    m1, m2 = np.median(t1), np.median(t2)
    assert (q == m2 / m1) if np.isfinite(m1 * m2) and m1 > 0 else np.isnan(q)
    assert teams["checkpoints"] == {"1": {"run": one, "actions": "argmax"}, "2": {"run": str(out), "actions": "argmax"}}
    # The trained team flies as a fleet: each robot's move among the free ones, never into another's cell.
    fleet = Mission(area=(5, 5), grid=(5, 5), wind=(0.2, 0.0), diffusivity=1.0, policy=str(out), max_rate=1.0,
                    robots=2, start=[(0.5, 0.5), (4.5, 4.5)])  # fmt: skip
    fleet.observe(0.5, 0.5, 0.1, robot=0)
    fleet.observe(4.5, 4.5, 0.2, robot=1)
    a, b = (fleet.area.cell_of(p) for p in fleet.next_waypoints())
    assert tuple(a) != tuple(b) and tuple(a) not in fleet.cells and tuple(b) not in fleet.cells
    with pytest.raises(ValueError, match="team of 2"):
        Mission(area=(5, 5), grid=(5, 5), wind=(0.2, 0.0), diffusivity=1.0, policy=str(out), max_rate=1.0)


def test_mappo_critic_sees_the_team_and_its_actor_acts_alone():
    cfg = train.load_config(None, TEAM + ["algorithm=mappo", "total_env_steps=256"])
    net, ndim = actor_critic.network(cfg)
    assert isinstance(net, networks.CentralisedCritic)
    obs = jax.random.normal(jax.random.PRNGKey(0), (3, 2, 5, 5, 4))  # 3 teams of 2 robots, compact + others
    params = net.init(jax.random.PRNGKey(1), obs[:1])
    logits, value = actor_critic.apply_network(net, params, obs, ndim)
    assert logits.shape == (3, 2, 4) and value.shape == (3, 2)
    # Robot 0's value changes with robot 1's observation; its logits do not (the actor sees its own only).
    other = obs.at[:, 1].add(1.0)
    l2, v2 = actor_critic.apply_network(net, params, other, ndim)
    np.testing.assert_allclose(l2[:, 0], logits[:, 0], rtol=1e-6)
    assert np.all(np.abs(np.asarray(v2[:, 0] - value[:, 0])) > 1e-6)
    # The critic's input is the team's observations, robot r's own first: swapping the robots swaps the values.
    swapped = actor_critic.apply_network(net, params, obs[:, ::-1], ndim)[1]
    np.testing.assert_allclose(swapped[:, ::-1], value, rtol=1e-5, atol=1e-6)
    # Deployed on one robot's observation, the actor alone: the same logits.
    one, _ = actor_critic.apply_network(net, params, obs[0, 1], ndim)
    np.testing.assert_allclose(one, logits[0, 1], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="env.robots > 1"):
        train.load_config(None, TINY + ["algorithm=mappo"])


@pytest.mark.slow
def test_mappo_updates_and_acts():
    cfg = train.load_config(None, TEAM + ["algorithm=mappo", "total_env_steps=256"])
    init, update = actor_critic.make_update(cfg)
    runner, m = jax.jit(lambda k: update(init(k), None, total_updates=4))(jax.random.PRNGKey(2))
    assert all(np.isfinite(float(v)) for v in m.values())
    a = agent.policy(cfg)(jax.random.PRNGKey(3), runner.obs[0], jax.tree.map(lambda x: x[0], runner.env_state),
                          runner.train_state.params)  # fmt: skip
    assert a.shape == (2,)
