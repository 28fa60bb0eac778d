"""The environment: observations and rewards by hand (dense oracle), termination, auto-reset, vmap."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import metrics
from gsljax.env import OBSERVATIONS, REWARDS, EnvConfig, EnvParams, GasSourceEnv
from gsljax.env.rewards import StepInfo
from gsljax.grid import MOVES
from gsljax.physics.scenario import ScenarioConfig
from tests.conftest import small_config
from tests.helpers import dense_incremental

# (Termination by covering the grid, and the eager environment: tests/test_eager.py.)
# One environment serves the observation, reward, termination, vmap and disable_jit checks: observations
# and rewards are pure functions, tested on the states this environment records; each registry has one
# integration test through the environment itself.
SMALL = small_config()


def _toward_interior(pos, shape):
    """An action that keeps a cell inside: +x in the left half, -x in the right half."""
    return 0 if pos[0] < shape[0] // 2 else 1


@pytest.fixture(scope="module")
def env(small_env):
    assert small_env.config == SMALL
    return small_env


@pytest.fixture(scope="module")
def scripted(env):
    """A scripted episode of ``SMALL``: reset, a few moves inward (one a revisit), then straight out through
    -y until it leaves the grid; ``(states, rewards, dones, infos, obs)``, ``states[0]`` the reset one."""
    return _scripted(env, jax.random.PRNGKey(7))


def _scripted(env, key, n_fresh=6):
    obs, state = env.reset(key)
    shape = env.config.shape
    states, rewards, dones, infos, actions, observations = [state], [], [], [], [], [obs]
    plan = []
    pos = np.asarray(state.pos).copy()
    for i in range(n_fresh):
        a = _toward_interior(pos, shape) if i != 2 else (1 - actions[-1] if actions else 0)
        plan.append(a)
        actions.append(a)
        pos = pos + np.asarray(MOVES[a])
    plan += [3] * (int(pos[1]) + 1)  # -y until off the grid
    for i, a in enumerate(plan):
        obs, state, r, term, trunc, info = env.step(jax.random.PRNGKey(100 + i), state, a)
        d = term | trunc
        states.append(state)
        observations.append(obs)
        rewards.append(float(r))
        dones.append(bool(d))
        infos.append(info)
        if d:
            break
    return states, rewards, dones, infos, observations


def _observe(name, state, config=SMALL):
    cfg = dataclasses.replace(config, observation=name)
    fn = functools.partial(OBSERVATIONS[name], config=cfg)
    return np.asarray(fn(state)), jax.eval_shape(fn, state).shape


def _source_map(u, var, k):
    """docs/model.md §5j by hand: ``u`` where ``u > k·sd``, else 0; none kept: ``max(u, 0)``."""
    kept = np.where(u > k * np.sqrt(np.maximum(var, 0.0)), u, 0.0)
    return kept if np.any(kept > 0) else np.maximum(u, 0.0)


@pytest.mark.parametrize("name", sorted(OBSERVATIONS))
def test_every_observation_shape_range_finite(name, scripted):
    state = scripted[0][4]  # after four moves inside the grid
    o, shape = _observe(name, state)
    assert o.shape == shape
    assert np.isfinite(o).all()
    nx, ny = SMALL.shape
    p = SMALL.pixels_per_cell
    if name.startswith("image"):
        assert o.shape[:2] == (nx * p + 2, ny * p + 2)
        assert o.min() >= 0 and o.max() <= 255
        # Frame of zeros; cell pixels are >= 16 except the agent's line of p zeros in channel 0.
        frame = np.ones(o.shape[:2], bool)
        frame[1:-1, 1:-1] = False
        assert (o[frame] == 0).all()
        inner = o[1:-1, 1:-1]
        assert ((inner == 0).sum(axis=(0, 1)) == p).all()
        assert (inner[inner != 0] >= 16).all()
    elif name == "measurements":
        assert o.shape == (nx, ny)
        assert (o >= -0.5).all()
    elif name.startswith("egocentric"):
        r = max(nx, ny) // 2
        channels = {"egocentric": 3, "egocentric_model": 6}.get(name, 4)
        assert o.shape == (2 * r + 1, 2 * r + 1, channels)
        assert set(np.unique(o[..., 0])) <= {0.0, 1.0} and o[r, r, 0] == 1
        assert (o[o[..., 0] == 0] == 0).all()  # nothing outside the grid
    else:
        assert o.shape[:2] == (nx, ny)
        assert (o[..., 1] >= 0).all() and (o[..., 1] <= 1).all()
        assert o[..., 2].sum() == 1


def test_the_environment_observes_with_its_registry_function(env, scripted):
    """The integration check of OBSERVATIONS: what ``step`` returns is the registry function of its state,
    as float32 of ``observation_shape()``."""
    states, _, _, _, observations = scripted
    assert env.observation_shape() == observations[0].shape
    for state, obs in zip(states, observations, strict=True):
        assert obs.dtype == jnp.float32
        ref = np.asarray(OBSERVATIONS[SMALL.observation](state, SMALL))
        np.testing.assert_allclose(np.asarray(obs), ref, rtol=1e-6, atol=1e-7)  # jit may fuse differently


@pytest.fixture(scope="module")
def x64_state():
    """A state of ``SMALL`` after four moves with the model in float64 (grids above 15 cells a side)."""
    with jax.enable_x64(True):
        env = GasSourceEnv(SMALL)
        _, state = env.reset(jax.random.PRNGKey(0))
        for i in range(4):
            _, state, *_ = env.step(jax.random.PRNGKey(i), state, _toward_interior(np.asarray(state.pos), SMALL.shape))
        return state


def test_every_observation_in_float64_is_float32_and_traces(x64_state):
    """Grids above 15 cells a side run in float64 (the CLIs switch it on): every observation must trace there
    (the egocentric windows once failed: ``dynamic_slice`` of int32 positions beside an int64 literal) and
    still reach the network as float32, of the shape ``observation_shape`` promises."""
    with jax.enable_x64(True):
        assert x64_state.sbl.post.f_mean.dtype == jnp.float64
        for name in sorted(OBSERVATIONS):
            env_n = GasSourceEnv(dataclasses.replace(SMALL, observation=name))
            obs = jax.jit(env_n.get_obs)(x64_state)
            assert obs.dtype == jnp.float32, name
            assert obs.shape == env_n.observation_shape(), name
            assert np.isfinite(np.asarray(obs)).all(), name


@pytest.mark.parametrize("x64", [False, True], ids=["float32", "float64"])
def test_egocentric_window_by_hand(x64, scripted, x64_state):
    with jax.enable_x64(x64):
        _egocentric_window_by_hand(x64_state if x64 else scripted[0][0])


def _egocentric_window_by_hand(state):
    nx, ny = SMALL.shape
    r = max(nx, ny) // 2
    full = np.asarray(OBSERVATIONS["compact_model"](state, SMALL))
    for pos in [(0, 0), (nx - 1, 0), (2, ny - 1), (nx // 2, ny // 2)]:
        s = state.replace(pos=jnp.array(pos, jnp.int32))
        o = np.asarray(OBSERVATIONS["egocentric_model"](s, SMALL))
        gt = np.asarray(OBSERVATIONS["egocentric_ground_truth"](s, SMALL))
        # The paper's O alone and Agents A / B: the same window with fewer (or other) model channels.
        ego = np.asarray(OBSERVATIONS["egocentric"](s, SMALL))
        np.testing.assert_array_equal(ego, o[..., :3])
        agent_a = np.asarray(OBSERVATIONS["egocentric_sources"](s, SMALL))
        agent_b = np.asarray(OBSERVATIONS["egocentric_concentration"](s, SMALL))
        np.testing.assert_array_equal(agent_a, o[..., [0, 1, 2, 4]])
        np.testing.assert_array_equal(agent_b, o[..., [0, 1, 2, 3]])
        assert (gt[o[..., 0] == 0] == 0).all()
        for dx in range(-r, r + 1):
            for dy in range(-r, r + 1):
                x, y = pos[0] + dx, pos[1] + dy
                cell = o[r + dx, r + dy]
                if 0 <= x < nx and 0 <= y < ny:
                    # Same channels as compact_model without the agent one-hot.
                    np.testing.assert_allclose(cell[1:], full[x, y, [0, 1, 3, 4, 5]], rtol=1e-6)
                    assert cell[0] == 1
                    np.testing.assert_allclose(
                        gt[r + dx, r + dy, 3], state.scenario.f[x, y] / SMALL.conc_scale, rtol=1e-6
                    )
                else:
                    assert (cell == 0).all()


def test_measurements_and_image_by_hand(scripted):
    state = scripted[0][0]
    x, y = np.asarray(state.pos)
    f = np.asarray(state.scenario.f)
    o = np.asarray(OBSERVATIONS["measurements"](state, SMALL))
    expect = np.full(SMALL.shape, -0.5)
    expect[x, y] = f[x, y]  # eq. (8): only the start cell is visited
    np.testing.assert_allclose(o, expect, rtol=1e-6)
    img = _observe("image", state)[0][..., 0]
    p = SMALL.pixels_per_cell
    cell = img[1 + x * p : 1 + (x + 1) * p, 1 + y * p : 1 + (y + 1) * p]
    assert (cell[:, p // 2] == 0).all()  # the agent: a line along x through the middle of its cell
    others = np.delete(cell, p // 2, axis=1)
    np.testing.assert_allclose(others, 32 + 223 * min(f[x, y] / SMALL.conc_scale, 1.0), rtol=1e-5)
    other = (x + 2) % SMALL.shape[0]
    assert (img[1 + other * p : 1 + (other + 1) * p, 1 + y * p : 1 + (y + 1) * p] == 16).all()  # unvisited


def _expected_rewards(name, states, config=SMALL):
    """The rewards of ``name`` along the recorded episode by hand: the dense float64 oracle's posteriors
    (the environment's schedule), POT's exact EMD, eqs. (9)-(15)."""
    scen = states[0].scenario
    f, u = np.asarray(scen.f, np.float64), np.asarray(scen.u)
    cells = np.array([np.asarray(s.pos) for s in states[:-1]])
    values = f[cells[:, 0], cells[:, 1]]
    icfg = config.inverse
    posts = dense_incremental(
        cells, values, np.asarray(scen.wind), config.shape, icfg.gamma0, icfg.tau_s, icfg.tau_m, icfg.prior_every
    )
    if name in ("concentration", "concentration_decrease"):
        err = [np.abs(p["f_mean"] - f).sum() for p in posts]
    elif name == "uncertainty":
        err = [p["f_var"].sum() for p in posts]
    elif name == "sources":
        import ot

        xy = np.stack(np.meshgrid(*map(np.arange, config.shape), indexing="ij"), -1).reshape(-1, 2)
        cost = np.sqrt(((xy[:, None] - xy[None]) ** 2).sum(-1))

        def emd_exact(a, b):
            a, b = np.maximum(a.ravel(), 0), np.maximum(b.ravel(), 0)
            a = a / a.sum() if a.sum() > 0 else np.full(a.size, 1 / a.size)
            return ot.emd2(a, b / b.sum(), cost)

        k = config.inverse.significance  # the reported source map (docs/model.md §5j), by hand
        err = [emd_exact(_source_map(p["u_mean"], p["u_var"], k), u) for p in posts]
    params = EnvParams()
    seen = {tuple(cells[0])}
    out = []
    for t in range(1, len(cells)):
        fresh = tuple(cells[t]) not in seen
        seen.add(tuple(cells[t]))
        if name == "model_free":
            out.append(values[t] - params.mf_baseline if fresh else 0.0)  # eq. (9)
        elif name == "ground_truth":
            out.append(1.0 if fresh and u[tuple(cells[t])] > 0 else 0.0)
        elif name == "concentration_decrease":  # -Δe on every step, plus b on unvisited cells
            out.append(err[t - 1] - err[t] + (params.fresh_bonus if fresh else 0.0))
        else:  # eqs. (11), (13), (15): max{-Δe + 0.1, 0.1} on unvisited cells, 0 on revisits
            out.append(max(err[t - 1] - err[t] + 0.1, 0.1) if fresh else 0.0)
    return np.array(out)


@pytest.mark.parametrize("name", sorted(REWARDS))
def test_every_reward_by_hand_on_a_scripted_episode(name, scripted):
    """Each registry reward as a pure function of the recorded states (its tracked error recomputed on each
    posterior), against the dense oracle."""
    states, _, dones, _, _ = scripted
    assert dones[-1] and not any(dones[:-1])
    cfg = dataclasses.replace(SMALL, reward=name)
    reward = REWARDS[name]
    scen = states[0].scenario

    def error(state):
        return reward.error(scen, state.sbl.post, cfg) if reward.error is not None else jnp.zeros(())

    got = []
    for prev, cur in zip(states[:-2], states[1:-1], strict=True):
        x, y = np.asarray(cur.pos)
        fresh = not bool(prev.visited[x, y])
        info = StepInfo(cur.measured[x, y], jnp.asarray(fresh), scen.u[x, y], error(prev), error(cur))
        got.append(float(reward.fn(info, EnvParams())))
    expect = _expected_rewards(name, states)
    tol = 5e-3 if name == "sources" else 2e-3 * np.maximum(1.0, np.abs(expect))
    assert (np.abs(np.array(got) - expect) < tol).all(), (got, expect)
    assert not np.allclose(expect, 0) or name == "ground_truth"


def test_the_environment_rewards_with_its_registry_function(scripted):
    """The integration check of REWARDS: the environment's own rewards along the scripted episode (its
    reward, eq. 11) against the oracle, the revisit paying 0 and leaving the grid -1 (eq. 16)."""
    _, rewards, _, infos, _ = scripted
    states = scripted[0]
    expect = _expected_rewards(SMALL.reward, states)
    np.testing.assert_allclose(rewards[:-1], expect, atol=2e-3 * max(1.0, np.abs(expect).max()))
    assert rewards[-1] == -1.0 and bool(infos[-1]["left_grid"])
    assert 0.0 in rewards[:-1]  # the scripted revisit


def test_truncation_at_t_max_resets_on_the_same_step(env):
    """Move ``T_max`` is a truncation (not a termination) with its usual reward; the same step returns the
    next episode at ``t = 0`` and keeps the ended one in ``info["final_state"]`` / ``["final_observation"]``."""
    obs, state = env.reset(jax.random.PRNGKey(11))
    start = np.asarray(state.pos)
    first = 0 if start[0] < SMALL.shape[0] - 1 else 1
    rewards = []
    for i in range(SMALL.t_max):  # back and forth along x: never leaves, revisits from the second move on
        a = first if i % 2 == 0 else 1 - first
        prev = state
        obs, state, r, term, trunc, info = env.step(jax.random.PRNGKey(i), state, a)
        rewards.append(float(r))
        assert not bool(term) and bool(trunc) == (i == SMALL.t_max - 1)
        if i < SMALL.t_max - 1:
            assert int(state.t) == i + 1
    assert rewards[-1] == 0.0  # a revisit, rewarded as any revisit (eq. 11)
    final = info["final_state"]
    assert int(final.t) == SMALL.t_max == int(info["episode_length"])
    assert abs(float(info["episode_return"]) - sum(rewards)) < 1e-5
    assert int(final.sbl.n_updates) == SMALL.t_max + 1  # the start and every move measured
    np.testing.assert_array_equal(np.asarray(final.pos), np.asarray(prev.pos) + np.asarray(MOVES[a]))
    np.testing.assert_array_equal(np.asarray(info["final_observation"]), np.asarray(env.get_obs(final)))
    # The returned state is the next episode at t = 0, with its start measured.
    assert int(state.t) == 0 and int(state.visited.sum()) == 1 and int(state.sbl.n_updates) == 1
    np.testing.assert_array_equal(np.asarray(state.pos), np.asarray(state.scenario.start))
    assert float(state.ep_return) == 0.0
    assert not np.allclose(np.asarray(state.scenario.f), np.asarray(final.scenario.f))
    # the step's observation and get_obs(state) are two float32 programs: equal to a few ulps
    np.testing.assert_allclose(np.asarray(obs), np.asarray(env.get_obs(state)), rtol=1e-5, atol=1e-8)


def test_leaving_terminates_with_the_state_before_the_move(scripted):
    """Leaving the grid is a termination (reward -1, eq. 16) that measures nothing: the ended episode's
    final state is the one before the move, posterior and all."""
    states, _, dones, infos, _ = scripted
    assert dones[-1] and not any(dones[:-1])
    info, before = infos[-1], states[-2]
    assert bool(info["terminated"]) and not bool(info["truncated"]) and bool(info["left_grid"])
    final = info["final_state"]
    np.testing.assert_array_equal(np.asarray(final.pos), np.asarray(before.pos))
    np.testing.assert_array_equal(np.asarray(final.visited), np.asarray(before.visited))
    np.testing.assert_array_equal(np.asarray(final.sbl.post.f_mean), np.asarray(before.sbl.post.f_mean))
    assert int(final.t) == int(before.t) + 1 == int(info["episode_length"])


def test_leaving_on_move_t_max_is_both_terminated_and_truncated():
    cfg = dataclasses.replace(SMALL, t_max=1)
    env = GasSourceEnv(cfg)
    _, state = env.reset(jax.random.PRNGKey(3))
    state = state.replace(pos=state.pos.at[0].set(0))  # on the x = 0 edge: -x leaves
    _, _, r, term, trunc, info = env.step(jax.random.PRNGKey(4), state, 1)
    assert bool(term) and bool(trunc) and bool(info["left_grid"]) and float(r) == -1.0


def test_vmap_equals_loop(env):
    n = 3
    keys = jax.random.split(jax.random.PRNGKey(5), n)
    obs_b, st_b = jax.vmap(env.reset)(keys)
    vstep = jax.jit(jax.vmap(env.step))
    singles = [env.reset(k) for k in keys]
    rng = np.random.default_rng(0)
    resets = 0
    for t in range(10):  # random moves leave the 7 x 6 grid: auto-resets in some environments only
        actions = rng.integers(0, 4, n)
        skeys = jax.random.split(jax.random.PRNGKey(50 + t), n)
        out_b = vstep(skeys, st_b, jnp.asarray(actions))
        st_b = out_b[1]
        resets += int(np.asarray(out_b[3]).sum())
        for i in range(n):
            o, s, r, term, trunc, info = env.step(skeys[i], singles[i][1], int(actions[i]))
            singles[i] = (o, s)
            np.testing.assert_allclose(np.asarray(out_b[0][i]), np.asarray(o), rtol=2e-4, atol=2e-5)
            np.testing.assert_allclose(float(out_b[2][i]), float(r), rtol=2e-3, atol=2e-5)
            assert (bool(out_b[3][i]), bool(out_b[4][i])) == (bool(term), bool(trunc))
            np.testing.assert_allclose(
                np.asarray(out_b[5]["final_observation"][i]),
                np.asarray(info["final_observation"]),
                rtol=2e-4,
                atol=2e-5,
            )
            np.testing.assert_array_equal(np.asarray(st_b.pos[i]), np.asarray(s.pos))
    assert resets >= 2


def test_noise_param_changes_measurements_only_when_set(env):
    _, s = env.reset(jax.random.PRNGKey(1))
    _, s0 = env.reset(jax.random.PRNGKey(1), EnvParams(noise_std=0.0))
    _, s1 = env.reset(jax.random.PRNGKey(1), EnvParams(noise_std=0.05))
    x, y = np.asarray(s.pos)
    assert float(s0.measured[x, y]) == float(s.scenario.f[x, y])
    assert float(s1.measured[x, y]) != float(s.scenario.f[x, y])


@pytest.mark.parametrize("solver", ["dual", "sinkhorn"])
def test_sources_error_is_the_metric(solver, scripted):
    state = scripted[0][3]
    cfg = dataclasses.replace(SMALL, reward="sources", emd=metrics.EMDOptions(solver))
    got = REWARDS["sources"].error(state.scenario, state.sbl.post, cfg)
    post, k = state.sbl.post, SMALL.inverse.significance
    u_map = _source_map(np.asarray(post.u_mean), np.asarray(post.u_var), k)
    ref = metrics.emd(jnp.asarray(u_map), state.scenario.u, truth_support=SMALL.scenario.max_sources, solver=solver)
    np.testing.assert_allclose(float(got), float(ref), rtol=1e-5)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"reward": "nope"}, "EnvConfig.reward"),
        ({"observation": "pixels"}, "EnvConfig.observation"),
        ({"t_max": 0}, "EnvConfig.t_max"),
        ({"pixels_per_cell": 1.5}, "EnvConfig.pixels_per_cell"),
        ({"conc_scale": -1.0}, "EnvConfig.conc_scale"),
        ({"emd": "dual"}, "EnvConfig.emd: expected an EMDOptions"),
        ({"t_max": "ten"}, "EnvConfig.t_max: expected an integer, got 'ten'"),
        ({"t_max": True}, "EnvConfig.t_max: expected an integer"),
        ({"scenario": {"shape": (5, 5)}}, "EnvConfig.scenario"),
    ],
)
def test_bad_env_config(kw, match):
    with pytest.raises(ValueError, match=match):
        EnvConfig(**kw)


def test_env_config_from_dict_rejects_unknown_keys():
    from gsljax import config as config_lib

    cfg = config_lib.from_dict(EnvConfig, {"t_max": 30, "scenario": {"shape": [9, 9]}}, where="env")
    assert cfg.t_max == 30 and cfg.shape == (9, 9)
    with pytest.raises(ValueError, match=r"env: unknown key\(s\) \['tmax'\]"):
        config_lib.from_dict(EnvConfig, {"tmax": 30}, where="env")
    with pytest.raises(ValueError, match=r"env.inverse: unknown key"):
        config_lib.from_dict(EnvConfig, {"inverse": {"tau": 1.0}}, where="env")
    with pytest.raises(ValueError, match="config: expected an EnvConfig"):
        GasSourceEnv({"t_max": 3})


def test_a_grid_float32_cannot_solve_needs_float64():
    cfg = EnvConfig(scenario=ScenarioConfig(shape=(20, 20)), observation="compact")
    with pytest.raises(ValueError, match="JAX_ENABLE_X64"):
        GasSourceEnv(cfg)


@pytest.mark.slow
def test_a_grid_float32_cannot_solve_steps_in_float64():
    cfg = EnvConfig(scenario=ScenarioConfig(shape=(20, 20)), observation="compact")
    with jax.enable_x64(True):
        env = GasSourceEnv(cfg)
        obs, state = env.reset(jax.random.PRNGKey(0))
        for t in range(3):
            obs, state, *_ = env.step(jax.random.PRNGKey(t), state, t % 4)
        assert state.sbl.post.f_mean.dtype == jnp.float64
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(state.sbl.post))
        assert bool(jnp.all(state.sbl.post.f_var >= 0))
