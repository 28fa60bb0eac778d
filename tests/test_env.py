"""The environment: observations and rewards by hand (dense oracle), termination, auto-reset, vmap."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import metrics
from gsljax.env import OBSERVATIONS, REWARDS, EnvConfig, EnvParams, GasSourceEnv
from gsljax.grid import MOVES
from gsljax.scenario import ScenarioConfig
from tests.helpers import dense_incremental

SMALL = EnvConfig(scenario=ScenarioConfig(shape=(7, 6), border=1, max_sources=3), t_max=12)


def _toward_interior(pos, shape):
    """An action that keeps a cell inside: +x in the left half, -x in the right half."""
    return 0 if pos[0] < shape[0] // 2 else 1


@pytest.mark.parametrize("name", sorted(OBSERVATIONS))
def test_every_observation_shape_range_finite(name):
    env = GasSourceEnv(dataclasses.replace(SMALL, observation=name))
    step = jax.jit(env.step)
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    for i in range(4):
        obs, state, *_ = step(jax.random.PRNGKey(i), state, _toward_interior(np.asarray(state.pos), SMALL.shape))
    assert obs.shape == env.observation_shape()
    assert obs.dtype == jnp.float32
    o = np.asarray(obs)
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


def test_every_observation_in_float64_is_float32_and_traces():
    """Grids above 15 cells a side run in float64 (the CLIs switch it on): every observation must trace there
    (the egocentric windows once failed: ``dynamic_slice`` of int32 positions beside an int64 literal) and
    still reach the network as float32, of the shape ``observation_shape`` promises."""
    with jax.enable_x64(True):
        env = GasSourceEnv(dataclasses.replace(SMALL, observation="compact"))
        step = jax.jit(env.step)
        _, state = env.reset(jax.random.PRNGKey(0))
        for i in range(4):
            _, state, *_ = step(jax.random.PRNGKey(i), state, _toward_interior(np.asarray(state.pos), SMALL.shape))
        assert state.sbl.post.f_mean.dtype == jnp.float64
        for name in sorted(OBSERVATIONS):
            env_n = GasSourceEnv(dataclasses.replace(SMALL, observation=name))
            obs = jax.jit(env_n.get_obs)(state)
            assert obs.dtype == jnp.float32, name
            assert obs.shape == env_n.observation_shape(), name
            assert np.isfinite(np.asarray(obs)).all(), name


@pytest.mark.parametrize("x64", [False, True], ids=["float32", "float64"])
def test_egocentric_window_by_hand(x64):
    with jax.enable_x64(x64):
        _egocentric_window_by_hand()


def _egocentric_window_by_hand():
    env = GasSourceEnv(dataclasses.replace(SMALL, observation="egocentric_model"))
    _, state = env.reset(jax.random.PRNGKey(5))
    nx, ny = SMALL.shape
    r = max(nx, ny) // 2
    full = np.asarray(OBSERVATIONS["compact_model"](state, env.config))
    for pos in [(0, 0), (nx - 1, 0), (2, ny - 1), (nx // 2, ny // 2)]:
        s = state.replace(pos=jnp.array(pos, jnp.int32))
        o = np.asarray(OBSERVATIONS["egocentric_model"](s, env.config))
        gt = np.asarray(OBSERVATIONS["egocentric_ground_truth"](s, env.config))
        # The paper's O alone and Agents A / B: the same window with fewer (or other) model channels.
        ego = np.asarray(OBSERVATIONS["egocentric"](s, env.config))
        np.testing.assert_array_equal(ego, o[..., :3])
        agent_a = np.asarray(OBSERVATIONS["egocentric_sources"](s, env.config))
        agent_b = np.asarray(OBSERVATIONS["egocentric_concentration"](s, env.config))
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


def test_measurements_and_image_by_hand():
    env = GasSourceEnv(dataclasses.replace(SMALL, observation="image"))
    obs, state = env.reset(jax.random.PRNGKey(3))
    x, y = np.asarray(state.pos)
    f = np.asarray(state.scenario.f)
    o = np.asarray(OBSERVATIONS["measurements"](state, env.config))
    expect = np.full(SMALL.shape, -0.5)
    expect[x, y] = f[x, y]  # eq. (8): only the start cell is visited
    np.testing.assert_allclose(o, expect, rtol=1e-6)
    img = np.asarray(obs[..., 0])
    p = SMALL.pixels_per_cell
    cell = img[1 + x * p : 1 + (x + 1) * p, 1 + y * p : 1 + (y + 1) * p]
    assert (cell[:, p // 2] == 0).all()  # the agent: a line along x through the middle of its cell
    others = np.delete(cell, p // 2, axis=1)
    np.testing.assert_allclose(others, 32 + 223 * min(f[x, y] / SMALL.conc_scale, 1.0), rtol=1e-5)
    other = (x + 2) % SMALL.shape[0]
    assert (img[1 + other * p : 1 + (other + 1) * p, 1 + y * p : 1 + (y + 1) * p] == 16).all()  # unvisited


def _scripted(env, key, n_fresh=6):
    """Reset, a few moves inward (one a revisit), then straight out through -y until leaving the grid."""
    obs, state = env.reset(key)
    step = jax.jit(env.step)
    shape = env.config.shape
    states, rewards, dones, infos, actions = [state], [], [], [], []
    plan = []
    pos = np.asarray(state.pos).copy()
    for i in range(n_fresh):
        a = _toward_interior(pos, shape) if i != 2 else (1 - actions[-1] if actions else 0)
        plan.append(a)
        actions.append(a)
        pos = pos + np.asarray(MOVES[a])
    plan += [3] * (int(pos[1]) + 1)  # -y until off the grid
    for i, a in enumerate(plan):
        obs, state, r, d, info = step(jax.random.PRNGKey(100 + i), state, a)
        states.append(state)
        rewards.append(float(r))
        dones.append(bool(d))
        infos.append(info)
        if d:
            break
    return states, rewards, dones, infos


@pytest.mark.parametrize("name", sorted(REWARDS))
def test_every_reward_by_hand_on_a_scripted_episode(name):
    cfg = dataclasses.replace(SMALL, reward=name, t_max=50)
    env = GasSourceEnv(cfg)
    states, rewards, dones, infos = _scripted(env, jax.random.PRNGKey(7))
    assert dones[-1] and not any(dones[:-1])
    assert rewards[-1] == -1.0 and bool(infos[-1]["left_grid"])  # eq. (16)
    scen = states[0].scenario
    f, u = np.asarray(scen.f, np.float64), np.asarray(scen.u)
    cells = np.array([np.asarray(s.pos) for s in states[:-1]])
    values = f[cells[:, 0], cells[:, 1]]
    icfg = cfg.inverse
    posts = dense_incremental(
        cells, values, np.asarray(scen.wind), cfg.shape, icfg.gamma0, icfg.tau_s, icfg.tau_m, icfg.prior_every
    )
    if name == "concentration":
        err = [np.abs(p["f_mean"] - f).sum() for p in posts]
    elif name == "uncertainty":
        err = [p["f_var"].sum() for p in posts]
    elif name == "sources":
        import ot

        xy = np.stack(np.meshgrid(np.arange(cfg.shape[0]), np.arange(cfg.shape[1]), indexing="ij"), -1).reshape(-1, 2)
        cost = np.sqrt(((xy[:, None] - xy[None]) ** 2).sum(-1))

        def emd_exact(a, b):
            a, b = np.maximum(a.ravel(), 0), np.maximum(b.ravel(), 0)
            a = a / a.sum() if a.sum() > 0 else np.full(a.size, 1 / a.size)
            return ot.emd2(a, b / b.sum(), cost)

        err = [emd_exact(p["u_mean"], u) for p in posts]
    params = EnvParams()
    seen = {tuple(cells[0])}
    for t in range(1, len(cells)):
        fresh = tuple(cells[t]) not in seen
        seen.add(tuple(cells[t]))
        if name == "model_free":
            expect = values[t] - params.mf_baseline if fresh else 0.0  # eq. (9)
        elif name == "ground_truth":
            expect = 1.0 if fresh and u[tuple(cells[t])] > 0 else 0.0
        else:  # eqs. (11), (13), (15): max{-Δe + 0.1, 0.1} on unvisited cells, 0 on revisits
            expect = max(err[t - 1] - err[t] + 0.1, 0.1) if fresh else 0.0
        tol = 5e-3 if name == "sources" else 2e-3 * max(1.0, abs(expect))
        assert abs(rewards[t - 1] - expect) < tol, (t, rewards[t - 1], expect)
    assert not all(abs(r) < 1e-9 for r in rewards[:-1]) or name == "ground_truth"
    if name == "concentration":
        assert 0.0 in rewards[:-1]  # the scripted revisit


def test_termination_by_t_max_then_closing_step_and_auto_reset():
    env = GasSourceEnv(dataclasses.replace(SMALL, t_max=3, reward="model_free"))
    obs, state = env.reset(jax.random.PRNGKey(11))
    step = jax.jit(env.step)
    start = np.asarray(state.pos)
    for i in range(3):
        a = 0 if i != 1 else 1  # +x, -x (revisit), +x: stays inside for any start with x <= nx - 2
        if start[0] == SMALL.shape[0] - 1:
            a = 1 - a
        obs, state, r, d, info = step(jax.random.PRNGKey(i), state, a)
        assert not bool(d)
        assert int(state.t) == i + 1
    assert bool(state.closing)
    ret = float(state.ep_return)
    obs, new, r, d, info = step(jax.random.PRNGKey(9), state, 0)  # closes: reward 0, done
    assert bool(d) and float(r) == 0.0 and not bool(info["left_grid"])
    assert int(info["episode_length"]) == 4 and abs(float(info["episode_return"]) - ret) < 1e-6
    # The returned state is the next episode at t = 0, with its start measured.
    assert int(new.t) == 0 and int(new.visited.sum()) == 1 and int(new.sbl.n_updates) == 1
    np.testing.assert_array_equal(np.asarray(new.pos), np.asarray(new.scenario.start))
    assert float(new.ep_return) == 0.0
    assert not np.allclose(np.asarray(new.scenario.f), np.asarray(state.scenario.f))


def test_termination_when_every_cell_is_visited():
    cfg = EnvConfig(scenario=ScenarioConfig(shape=(3, 3), border=1, max_sources=1), t_max=100, reward="model_free")
    env = GasSourceEnv(cfg)
    obs, state = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    # Walk to (0, 0), then snake over the 3 x 3 grid.
    x, y = np.asarray(state.pos)
    moves = [1] * x + [3] * y + [2, 2, 0, 3, 3, 0, 2, 2]
    for a in moves:
        obs, state, r, d, _ = step(jax.random.PRNGKey(a), state, a)
        assert not bool(d)
    assert bool(state.visited.all()) and bool(state.closing)
    obs, state, r, d, info = step(jax.random.PRNGKey(1), state, 0)
    assert bool(d) and float(r) == 0.0


def test_vmap_equals_loop():
    env = GasSourceEnv(dataclasses.replace(SMALL, reward="concentration", observation="compact_model", t_max=4))
    n = 3
    keys = jax.random.split(jax.random.PRNGKey(5), n)
    obs_b, st_b = jax.vmap(env.reset)(keys)
    reset, step, vstep = jax.jit(env.reset), jax.jit(env.step), jax.jit(jax.vmap(env.step))
    singles = [reset(k) for k in keys]
    rng = np.random.default_rng(0)
    for t in range(6):  # crosses a closing step and an auto-reset
        actions = rng.integers(0, 4, n)
        skeys = jax.random.split(jax.random.PRNGKey(50 + t), n)
        out_b = vstep(skeys, st_b, jnp.asarray(actions))
        st_b = out_b[1]
        for i in range(n):
            o, s, r, d, _ = step(skeys[i], singles[i][1], int(actions[i]))
            singles[i] = (o, s)
            np.testing.assert_allclose(np.asarray(out_b[0][i]), np.asarray(o), rtol=2e-4, atol=2e-5)
            np.testing.assert_allclose(float(out_b[2][i]), float(r), rtol=2e-3, atol=2e-5)
            assert bool(out_b[3][i]) == bool(d)
            np.testing.assert_array_equal(np.asarray(st_b.pos[i]), np.asarray(s.pos))


def test_one_episode_without_jit():
    cfg = EnvConfig(
        scenario=ScenarioConfig(shape=(4, 4), border=1, max_sources=2),
        t_max=3,
        reward="concentration",
        observation="image_concentration",
        pixels_per_cell=2,
    )
    env = GasSourceEnv(cfg)
    with jax.disable_jit():
        obs, state = env.reset(jax.random.PRNGKey(2))
        for i in range(4):
            a = _toward_interior(np.asarray(state.pos), cfg.shape)
            obs, state, r, d, _ = env.step(jax.random.PRNGKey(i), state, a)
            assert np.isfinite(float(r))
    assert bool(d)  # t_max = 3 moves, then the closing step
    assert obs.shape == (10, 10, 2)


def test_noise_param_changes_measurements_only_when_set():
    env = GasSourceEnv(dataclasses.replace(SMALL, reward="model_free"))
    _, s = env.reset(jax.random.PRNGKey(1))
    _, s0 = env.reset(jax.random.PRNGKey(1), EnvParams(noise_std=0.0))
    _, s1 = env.reset(jax.random.PRNGKey(1), EnvParams(noise_std=0.05))
    x, y = np.asarray(s.pos)
    assert float(s0.measured[x, y]) == float(s.scenario.f[x, y])
    assert float(s1.measured[x, y]) != float(s.scenario.f[x, y])


@pytest.mark.parametrize("solver", ["dual", "sinkhorn"])
def test_sources_error_is_the_metric(solver):
    env = GasSourceEnv(dataclasses.replace(SMALL, reward="sources", emd_solver=solver))
    _, state = env.reset(jax.random.PRNGKey(4))
    ref = metrics.emd(state.sbl.post.u_mean, state.scenario.u, truth_support=SMALL.scenario.max_sources, solver=solver)
    np.testing.assert_allclose(float(state.error), float(ref), rtol=1e-5)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"reward": "nope"}, "EnvConfig.reward"),
        ({"observation": "pixels"}, "EnvConfig.observation"),
        ({"t_max": 0}, "EnvConfig.t_max"),
        ({"pixels_per_cell": 1.5}, "EnvConfig.pixels_per_cell"),
        ({"conc_scale": -1.0}, "EnvConfig.conc_scale"),
        ({"emd_epsilon": 0.0}, "EnvConfig.emd_epsilon"),
        ({"emd_solver": "pot"}, "EnvConfig.emd_solver"),
        ({"emd_iterations": 0}, "EnvConfig.emd_iterations"),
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
    with jax.enable_x64(True):
        env = GasSourceEnv(cfg)
        obs, state = env.reset(jax.random.PRNGKey(0))
        for t in range(3):
            obs, state, reward, done, _ = env.step(jax.random.PRNGKey(t), state, t % 4)
        assert state.sbl.post.f_mean.dtype == jnp.float64
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(state.sbl.post))
        assert bool(jnp.all(state.sbl.post.f_var >= 0))
