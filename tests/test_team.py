"""The team environment (``EnvConfig.robots``): one robot is the paper's environment bit for bit, the shared
posterior is the inverse model's own on the team's readings in order, robots never share a cell, and the team
baselines (coordinated Greedy's planned readings are the posterior's exact conditioning)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import grid, inverse, policies
from gsljax.env import EnvConfig, GasSourceEnv, TeamEnv, make
from gsljax.env.marl import avail_actions
from gsljax.env.team import others, robot_state
from gsljax.inverse import SBLConfig
from gsljax.physics.scenario import ScenarioConfig
from gsljax.policies import team
from gsljax.truth import TruthConfig

MOVES = np.asarray(grid.MOVES)
SMALL = ScenarioConfig(shape=(6, 5), border=1, max_sources=2)


def _config(robots, **kw):
    kw = {"observation": "egocentric_model", "t_max": 9, **kw}
    return EnvConfig(SMALL, robots=robots, **kw)


def _leaves_equal(a, b, rtol=0.0):
    """Equal leaves: integers and booleans exactly, floats to ``rtol`` (0: bit for bit)."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x).reshape(-1), np.asarray(y).reshape(-1)
        if rtol and np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=rtol, atol=rtol * max(1e-3, float(np.abs(y).max(initial=0))))
        else:
            np.testing.assert_array_equal(x, y)


@functools.partial(jax.jit, static_argnums=1)
def _random_moves(key, n):
    return jax.random.randint(key, (n,), 0, 4)


def test_one_robot_is_the_paper_environment():
    # Random moves (episodes end by leaving the grid and by T_max): the same episodes, cells, visits, ends and
    # steps exactly, the same observations, posteriors and rewards to float32 round-off (another compiled
    # program: XLA may order a sum otherwise). robots=1 itself is GasSourceEnv (gsljax.env.make).
    cfg = _config(1, observation="compact_model", reward="concentration")
    single, one = GasSourceEnv(cfg), TeamEnv(cfg)
    key = jax.random.PRNGKey(4)
    o1, s1 = single.reset(key)
    o2, s2 = one.reset(key)
    _leaves_equal(s1, s2, 1e-5)
    _leaves_equal(o1, o2[0], 1e-5)
    ends = 0
    for t in range(30):
        k = jax.random.fold_in(key, t)
        a = _random_moves(k, 1)
        r1 = single.step(k, s1, a[0])
        r2 = one.step(k, s2, a)
        for i in (0, 1, 2, 3, 4):
            _leaves_equal(r1[i], r2[i][0] if i == 0 else r2[i], 1e-5)
        for name in ("final_observation", "final_state", "left_grid", "episode_return", "invalid_action"):
            _leaves_equal(r1[5][name], r2[5][name][0] if name == "final_observation" else r2[5][name], 1e-5)
        ends += int(r1[3] | r1[4])
        s1, s2 = r1[1], r2[1]
    assert ends >= 2


def _free_moves(key, state, shape):
    """Random moves among those that leave no robot off the grid nor into a held cell (per robot)."""
    ok = avail_actions(state, shape)
    score = jax.random.uniform(key, ok.shape) + ok
    return jnp.argmax(score, -1)


@functools.cache
def _vstep(env):
    return jax.jit(jax.vmap(env.step))


CFG = EnvConfig(SMALL, robots=3, observation="egocentric_model", t_max=9)
N, FREE = 48, 16  # the shared run's episodes; the first FREE of them move only where nothing blocks


@pytest.fixture(scope="module")
def team_run():
    """48 vmapped team episodes of 3 robots, 12 steps: random moves (episodes end and restart), the first 16
    among the moves nothing blocks (:func:`_free_moves`)."""
    env = TeamEnv(CFG)
    keys = jax.random.split(jax.random.PRNGKey(0), N)
    obs, state = jax.vmap(env.reset)(keys)
    step = _vstep(env)
    free = jax.jit(jax.vmap(_free_moves, in_axes=(0, 0, None)), static_argnums=2)
    trace = [(obs, state)]
    for t in range(12):
        keys = jax.random.split(jax.random.PRNGKey(100 + t), N)
        actions = jax.vmap(_random_moves, in_axes=(0, None))(keys, 3)
        actions = actions.at[:FREE].set(free(keys[:FREE], jax.tree.map(lambda x: x[:FREE], state), CFG.shape))  # noqa: B023
        out = step(keys, state, actions)
        trace.append((state, actions, out))
        state = out[1]
    return env, trace


def test_the_shared_posterior_is_the_inverse_models_on_the_readings_in_order(team_run):
    # The public inverse.update fed robot 0's, then robot 1's, then robot 2's reading of every step, of an
    # episode that ran through 9 steps (T_max) without an end: 3 + 27 readings, 10 γ refreshes.
    env, trace = team_run
    ends = np.array([np.asarray(out[3] | out[4])[:FREE] for _, _, out in trace[1:]])
    e = int(np.argmin(ends[:8].any(0)))  # the first episode that no step 1-8 ended
    assert not ends[:8, e].any()
    pick = lambda s: jax.tree.map(lambda x: x[e], s)  # noqa: E731
    state = pick(trace[0][1])
    scen = state.scenario
    model = inverse.init(scen.wind, CFG.shape, config=CFG.inverse, scale=CFG.scenario.max_strength)
    for t in range(10):
        if t:
            state = pick(trace[t][2][5]["final_state"])
        for r in range(3):
            model = inverse.update(model, state.pos[r], state.reading[r])
    got, want = state.sbl.post, inverse.posterior(model)
    assert int(state.sbl.n_updates) == int(model.n_updates) == 30
    for name in ("f_mean", "f_var", "u_mean", "u_var", "gamma"):
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=2e-4, atol=1e-6, err_msg=name)
    # The readings are the true field at the robots' cells (matched world, no noise).
    np.testing.assert_allclose(state.reading, scen.f[state.pos[:, 0], state.pos[:, 1]], rtol=1e-6)


def test_robots_never_share_a_cell_and_a_held_target_blocks(team_run):
    env, trace = team_run
    moves = MOVES
    blocked_seen = 0
    for before, actions, (_, after, reward, term, _, info) in trace[1:]:
        for s in (after, info["final_state"]):
            pos = np.asarray(s.pos)
            for p in pos:
                assert len({tuple(c) for c in p}) == 3
        final = np.asarray(info["final_state"].pos)
        start, a = np.asarray(before.pos), np.asarray(actions)
        left, blocked = np.asarray(info["robots_left"]), np.asarray(info["blocked"])
        for e in range(start.shape[0]):
            held = [tuple(c) for c in start[e]]
            for r in range(3):
                target = tuple(start[e, r] + moves[a[e, r]])
                out = not (0 <= target[0] < 6 and 0 <= target[1] < 5)
                assert left[e, r] == out
                taken = not out and target in held[:r] + held[r + 1 :]
                assert blocked[e, r] == taken
                held[r] = tuple(start[e, r]) if (out or taken) else target
                assert tuple(final[e, r]) == held[r]
            blocked_seen += int(blocked[e].any())
        np.testing.assert_allclose(reward, np.asarray(info["robot_rewards"]).sum(-1), rtol=1e-6)
        np.testing.assert_array_equal(
            term, np.asarray(info["left_grid"]) | np.asarray(info["final_state"].visited).all((1, 2))
        )
    assert blocked_seen > 0


def test_each_robot_sees_the_others_in_its_window(team_run):
    env, trace = team_run
    obs, state = trace[-1][2][0], trace[-1][2][1]
    r = max(env.config.shape) // 2
    for e in range(4):
        pos = np.asarray(state.pos[e])
        for i in range(3):
            chan = np.asarray(obs[e, i, ..., -1])
            want = np.zeros_like(chan)
            for j in range(3):
                at = pos[j] - pos[i] + r
                if j != i and np.all((at >= 0) & (at < chan.shape)):  # in robot i's window
                    want[tuple(at)] = 1.0
            np.testing.assert_array_equal(chan, want)
            # The rest is robot i's own egocentric view (the one-robot observation of its view).
            own = GasSourceEnv(dataclasses.replace(env.config, robots=1)).get_obs(
                robot_state(jax.tree.map(lambda x: x[e], state), i)  # noqa: B023
            )
            np.testing.assert_array_equal(obs[e, i, ..., :-1], own)


def test_team_step_vmapped_is_the_step_looped_eagerly(team_run):
    # One episode's step run op by op (no jit, no vmap) against its row of the jitted, vmapped step.
    env, trace = team_run
    state, actions, batched = trace[3]
    keys = jax.random.split(jax.random.PRNGKey(102), N)
    e = FREE + 1
    with jax.disable_jit():
        eager = env.step(keys[e], jax.tree.map(lambda x: x[e], state), actions[e])
    _leaves_equal(jax.tree.map(lambda x: x[e], batched[:5]), eager[:5], 1e-5)


def test_team_configs_and_actions_are_checked():
    with pytest.raises(ValueError, match="robots"):
        EnvConfig(SMALL, robots=0)
    with pytest.raises(ValueError, match="do not fit"):
        EnvConfig(SMALL, robots=31)
    with pytest.raises(ValueError, match="compact\\* or egocentric\\*"):
        EnvConfig(SMALL, robots=2, observation="image")
    assert EnvConfig(SMALL, robots=2, truth=TruthConfig(noise=0.01)).robots == 2  # a mismatched world: one plume
    with pytest.raises(ValueError, match="TeamEnv"):
        GasSourceEnv(_config(2))
    assert type(make(_config(1))) is GasSourceEnv and type(make(_config(2))) is TeamEnv
    env = TeamEnv(_config(2, observation="compact"))
    _, state = env.reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        env.step(jax.random.PRNGKey(1), state, jnp.array([0, 1, 2]))
    with pytest.raises(ValueError, match=r"actions\[1\]"):
        env.step(jax.random.PRNGKey(1), state, [0, 7])


def test_starts_are_distinct_and_robot_0_starts_where_one_robot_does(team_run):
    _, trace = team_run
    team_states = trace[0][1]
    keys = jax.random.split(jax.random.PRNGKey(0), N)
    _, one = jax.vmap(GasSourceEnv(dataclasses.replace(CFG, robots=1)).reset)(keys)
    pos = np.asarray(team_states.pos)
    np.testing.assert_array_equal(pos[:, 0], np.asarray(one.pos))
    assert all(len({tuple(c) for c in p}) == 3 for p in pos)
    # The others' starts spread over the grid (uniform: 96 draws miss fewer than 5 of the 30 cells).
    assert len({tuple(c) for c in pos[:, 1:].reshape(-1, 2)}) >= 25
    np.testing.assert_array_equal(np.asarray(team_states.sbl.n_updates), 3)  # every robot read its start
    at = (np.arange(N), pos[:, 0, 0], pos[:, 0, 1])  # robot 0's start reading is the one robot's
    np.testing.assert_allclose(np.asarray(team_states.measured)[at], np.asarray(one.measured)[at], rtol=1e-5)


def _greedy_cfg(robots):
    return _config(robots, observation="compact", inverse=SBLConfig(prior_every=1000))  # no γ refresh


def test_coordinated_greedy_conditions_on_the_earlier_robots_planned_readings():
    # Robot 1's move is Greedy's on the posterior after robot 0's planned reading actually recorded (its
    # covariance does not depend on the value read; no γ refresh in between), whenever it does not collide.
    cfg = _greedy_cfg(2)
    env = TeamEnv(cfg)
    coord = team.make("coordinated_greedy", cfg)
    greedy = policies.make("greedy", cfg)
    checked = 0
    for seed in range(12):
        key = jax.random.PRNGKey(seed)
        obs, state = env.reset(key)
        k = jax.random.fold_in(key, 1)
        a = np.asarray(coord(k, obs, state))
        k0, _ = jax.random.split(k)
        view0 = robot_state(state, 0)
        target0 = np.asarray(state.pos[0]) + MOVES
        if not np.all(target0[int(greedy(k0, obs[0], view0))] == np.asarray(state.pos[1])):
            assert a[0] == int(greedy(k0, obs[0], view0))  # Greedy's own move unless robot 1 stands there
        target = target0[a[0]]
        if tuple(target) == tuple(np.asarray(state.pos[1])):
            continue
        after = inverse.recompute_unchecked(inverse.record_unchecked(state.sbl, jnp.asarray(target), 0.123))
        view1 = robot_state(state.replace(sbl=after), 1)
        scores = policies.window_scores(cfg)(after.post.f_var, view1.pos, None)
        target1 = np.asarray(state.pos[1]) + MOVES
        inside = np.all((target1 >= 0) & (target1 < np.array(cfg.shape)), -1)
        inside &= ~np.all(target1 == target, -1)
        best = np.where(inside, np.asarray(scores), -np.inf)
        assert np.asarray(scores)[a[1]] >= best.max() * (1 - 1e-4), seed
        checked += 1
    assert checked >= 8


def test_team_policies_of_one_robot_are_the_one_robot_policies():
    cfg = _greedy_cfg(1)
    env = TeamEnv(cfg)
    for seed in range(4):
        obs, state = env.reset(jax.random.PRNGKey(seed))
        k = jax.random.PRNGKey(50 + seed)
        want = int(policies.make("greedy", cfg)(k, obs[0], robot_state(state, 0)))
        assert int(team.make("coordinated_greedy", cfg)(k, obs, state)[0]) == want
        assert int(team.make("greedy", cfg)(k, obs, state)[0]) == want


def test_team_policies_never_leave_and_coordinated_greedy_never_collides(team_run):
    env, trace = team_run
    step = _vstep(env)
    for name in ("coordinated_greedy", "sweep"):
        act = jax.jit(jax.vmap(team.make(name, CFG)))
        obs, state = trace[0]
        for t in range(8):
            keys = jax.random.split(jax.random.PRNGKey(t), N)
            obs, state, _, _, _, info = step(keys, state, act(keys, obs, state))
            assert not np.asarray(info["robots_left"]).any(), name
            if name == "coordinated_greedy":  # the sweep may walk into another robot (and wait there)
                assert not np.asarray(info["blocked"]).any()


def test_others_marks_the_other_robots():
    pos = jnp.array([[0, 0], [2, 1], [3, 4]])
    held = np.asarray(others(pos, (6, 5)))
    assert held.sum() == 6
    assert held[0, 2, 1] and held[0, 3, 4] and not held[0, 0, 0]


@pytest.mark.slow
def test_a_team_in_a_building_never_crosses_a_wall():
    cfg = EnvConfig(
        ScenarioConfig(shape=(10, 8), border=1, max_sources=2, layout="rooms", max_wind=0.2),
        robots=3,
        observation="egocentric_model",
        t_max=30,
    )
    env = TeamEnv(cfg)
    n = 16
    obs, state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(2), n))
    assert obs.shape[-1] == 6 + 5 + 1  # the model's maps, the floor's five channels, the others
    act = jax.jit(jax.vmap(team.make("coordinated_greedy", cfg)))
    step = jax.jit(jax.vmap(env.step))
    for t in range(20):
        keys = jax.random.split(jax.random.PRNGKey(40 + t), n)
        obs, state, _, _, _, info = step(keys, state, act(keys, obs, state))
        assert not np.asarray(info["robots_left"]).any() and not np.asarray(info["blocked"]).any()
