"""The Gymnasium face: env_checker, seeding, truncation/termination, episode statistics, rendering, and the
vector environment equal to the pure environment step for step."""

import dataclasses

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import gsljax.gym  # noqa: F401  (registers gsljax/GasSource-v0)
from gsljax.env import EnvConfig, GasSourceEnv, spaces
from gsljax.physics.scenario import ScenarioConfig

KW = dict(scenario={"shape": [7, 6], "border": 1, "max_sources": 2}, t_max=6, observation="egocentric")
CFG = EnvConfig(ScenarioConfig(shape=(7, 6), border=1, max_sources=2), t_max=6, observation="egocentric")


def _inward(pos, shape=(7, 6)):
    """A move that stays on the grid (towards the centre along x)."""
    return 0 if pos[0] < shape[0] // 2 else 1


@pytest.fixture(scope="module")
def env():
    e = gymnasium.make(gsljax.gym.ENV_ID, render_mode="rgb_array", **KW)
    yield e
    e.close()


def test_make_builds_the_config_and_spaces(env):
    assert env.unwrapped.env.config == CFG
    pure = GasSourceEnv(CFG)
    assert env.observation_space.shape == pure.observation_shape() and env.observation_space.dtype == np.float32
    assert env.action_space == gymnasium.spaces.Discrete(4)
    # The module-prefixed id imports gsljax.gym itself (Gymnasium 1.x has no plugin entry points).
    e2 = gymnasium.make("gsljax.gym:gsljax/GasSource-v0", **KW)
    assert e2.unwrapped.env.config == CFG
    e3 = gymnasium.make(gsljax.gym.ENV_ID, config=CFG, params={"noise_std": "0.05"})
    assert e3.unwrapped.env.config == CFG and e3.unwrapped.params.noise_std == 0.05
    with pytest.raises(ValueError, match="unknown key"):
        gymnasium.make(gsljax.gym.ENV_ID, params={"noise": 0.1})
    with pytest.raises(ValueError, match="noise_std"):
        gymnasium.make(gsljax.gym.ENV_ID, params={"noise_std": -1.0})
    with pytest.raises(ValueError, match="params.lower_bound: expected a number"):
        gymnasium.make(gsljax.gym.ENV_ID, params={"lower_bound": "low"})
    with pytest.raises(ValueError, match="either config"):
        gymnasium.make(gsljax.gym.ENV_ID, config=CFG, t_max=3)


def test_env_checker_passes(env):
    check_env(env.unwrapped, skip_render_check=False)


def test_same_seed_same_episode(env):
    def run(seed):
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for t in range(4):
            obs, r, *_ = env.step(_inward(env.unwrapped.state.pos) if t % 2 == 0 else 2)
            out += [obs, np.array(r)]
        return out

    a, b, c = run(3), run(3), run(4)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))


def test_truncation_at_t_max_then_reset_required(env):
    obs, _ = env.reset(seed=1)
    first = _inward(env.unwrapped.state.pos)
    for t in range(CFG.t_max):  # back and forth: never leaves
        obs, r, term, trunc, info = env.step(first if t % 2 == 0 else 1 - first)
        assert not term and trunc == (t == CFG.t_max - 1) and info["t"] == t
    assert info["episode_length"] == CFG.t_max and obs.shape == env.observation_space.shape
    with pytest.raises(RuntimeError, match="reset"):
        env.unwrapped.step(0)
    env.reset(seed=1)
    env.step(0 if env.unwrapped.state.pos[0] < 6 else 1)  # fine again after reset


def test_leaving_terminates_with_reward_minus_one(env):
    env.reset(seed=2)
    pos = np.asarray(env.unwrapped.state.pos)
    for _ in range(int(pos[1])):
        _, r, term, trunc, _ = env.step(3)  # -y to the edge
        assert not term
    obs, r, term, trunc, info = env.step(3)  # off the grid
    assert term and not trunc and r == -1.0 and info["left_grid"]
    assert np.asarray(env.unwrapped.state.pos)[1] == 0  # the ended episode's state: before the move


def test_record_episode_statistics(env):
    wrapped = gymnasium.wrappers.RecordEpisodeStatistics(env)
    rng = np.random.default_rng(0)
    for ep in range(3):
        wrapped.reset(seed=10 + ep)
        total, n, done = 0.0, 0, False
        while not done:
            _, r, term, trunc, info = wrapped.step(int(rng.integers(0, 4)))
            total, n, done = total + r, n + 1, term or trunc
        assert info["episode"]["l"] == n == info["episode_length"] <= CFG.t_max
        np.testing.assert_allclose(info["episode"]["r"], total, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(info["episode_return"], total, rtol=1e-5, atol=1e-5)


def test_render_draws_the_path(env):
    env.reset(seed=5)
    img0 = env.render()
    assert img0.dtype == np.uint8 and img0.ndim == 3 and img0.shape[2] == 3 and img0.std() > 10
    env.step(_inward(env.unwrapped.state.pos))
    img1 = env.render()
    assert img1.shape == img0.shape and np.abs(img1.astype(int) - img0).sum() > 0


def test_bad_input_is_refused(env):
    with pytest.raises(ValueError, match="unknown key"):
        gymnasium.make(gsljax.gym.ENV_ID, t_maxx=3)
    with pytest.raises(ValueError, match="t_max"):
        gymnasium.make(gsljax.gym.ENV_ID, t_max="many")
    with pytest.raises(ValueError, match="render_mode"):
        gsljax.gym.GasSourceGymEnv(render_mode="human")
    env.reset(seed=0)
    for bad in (4, -1, 0.5, "up", [0, 1]):
        with pytest.raises(ValueError, match="action"):
            env.unwrapped.step(bad)
    with pytest.raises(ValueError, match="num_envs"):
        gymnasium.make_vec(gsljax.gym.ENV_ID, num_envs=0, vectorization_mode="vector_entry_point")


def test_vector_env_equals_the_pure_env_step_for_step():
    """The vector env's one vmapped program against the pure environment stepped one row at a time (the
    jitted single-environment programs the other tests here compile already), with the same keys."""
    n, steps, seed = 4, 14, 7
    venv = gymnasium.make_vec(gsljax.gym.ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", **KW)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert venv.observation_space.shape == (n, *GasSourceEnv(CFG).observation_shape())
    pure = GasSourceEnv(CFG)
    params = pure.default_params
    obs_v, _ = venv.reset(seed=seed)
    k_reset, key = jax.random.split(jax.random.PRNGKey(seed))
    rows = [pure.reset(k, params) for k in jax.random.split(k_reset, n)]
    states = [s for _, s in rows]
    np.testing.assert_allclose(obs_v, np.stack([np.asarray(o) for o, _ in rows]), rtol=1e-6, atol=1e-6)
    rng, ended = np.random.default_rng(0), 0
    for _ in range(steps):
        a = rng.integers(0, 4, n)
        obs_v, r_v, term_v, trunc_v, info = venv.step(a)
        key, k = jax.random.split(key)
        out = [pure.step(ki, s, int(ai), params) for ki, s, ai in zip(jax.random.split(k, n), states, a, strict=True)]
        states = [o[1] for o in out]
        obs_p, r_p, term_p, trunc_p = (np.stack([np.asarray(o[j]) for o in out]) for j in (0, 2, 3, 4))
        np.testing.assert_allclose(obs_v, obs_p, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(r_v, r_p, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(term_v, term_p)
        np.testing.assert_array_equal(trunc_v, trunc_p)
        done = term_p | trunc_p
        if done.any():
            ended += int(done.sum())
            np.testing.assert_array_equal(info["_final_obs"], done)
            for i in np.flatnonzero(done):
                np.testing.assert_allclose(info["final_obs"][i], np.asarray(out[i][5]["final_observation"]), atol=1e-6)
            assert all(info["final_obs"][i] is None for i in np.flatnonzero(~done))
            np.testing.assert_array_equal(info["final_info"]["_episode_length"], done)
        else:
            assert "final_obs" not in info
    assert ended >= 3  # random moves leave, and t_max = 6 truncates
    venv.close()


@pytest.mark.skipif(
    tuple(int(v) for v in gymnasium.__version__.split(".")[:2]) < (1, 4),
    reason="Gymnasium < 1.4's vector RecordEpisodeStatistics assumes next-step autoreset (passed with 1.4.0)",
)
def test_vector_record_episode_statistics_matches_the_env():
    n = 3
    venv = gymnasium.wrappers.vector.RecordEpisodeStatistics(
        gymnasium.make_vec(gsljax.gym.ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", **KW)
    )
    venv.reset(seed=0)
    rng, seen = np.random.default_rng(1), 0
    for _ in range(12):
        _, _, term, trunc, info = venv.step(rng.integers(0, 4, n))
        done = term | trunc
        if done.any():
            seen += int(done.sum())
            ep, fi = info["episode"], info["final_info"]
            np.testing.assert_array_equal(ep["l"][done], fi["episode_length"][done])
            np.testing.assert_allclose(ep["r"][done], fi["episode_return"][done], rtol=1e-5, atol=1e-5)
    assert seen >= 2


def test_bad_vector_actions_are_refused():
    venv = gsljax.gym.GasSourceVectorEnv(num_envs=4, **KW)  # 4: the programs of the step-for-step test
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros(4, int))
    venv.reset(seed=0)
    bad_actions = ((np.zeros(3, int), "shape"), (np.array([0, 1, 2, 4]), r"actions\[3\]"), (np.full(4, 0.5), "integer"))
    for bad, msg in bad_actions:
        with pytest.raises(ValueError, match=msg):
            venv.step(bad)


def test_spaces_of_the_pure_env_are_gymnax_like():
    pure = GasSourceEnv(dataclasses.replace(CFG, observation="image"))
    box, disc = pure.observation_space(pure.default_params), pure.action_space(pure.default_params)
    assert disc.n == 4 and bool(disc.contains(jnp.int32(3))) and not bool(disc.contains(jnp.int32(4)))
    assert tuple(box.shape) == pure.observation_shape()
    assert float(np.min(box.low)) == 0.0 and float(np.max(box.high)) == 255.0
    obs, _ = jax.jit(pure.reset)(jax.random.PRNGKey(0))
    assert bool(box.contains(obs)) and bool(box.contains(box.sample(jax.random.PRNGKey(1))))
    assert int(disc.sample(jax.random.PRNGKey(2))) in range(4)


def test_gsljax_spaces_without_gymnax():
    """The fallback classes (used where gymnax is not installed): bounds, sampling (finite where a bound is
    infinite), membership."""
    box = spaces.Box(-np.inf, 1.0, (3, 2))
    x = box.sample(jax.random.PRNGKey(0))
    assert x.shape == (3, 2) and bool(jnp.all(jnp.isfinite(x))) and bool(box.contains(x))
    assert not bool(box.contains(jnp.full((3, 2), 2.0))) and not bool(box.contains(jnp.zeros(3)))
    both = spaces.Box(0.0, 255.0, (4,))
    assert bool(both.contains(both.sample(jax.random.PRNGKey(1))))
    free = spaces.Box(-np.inf, np.inf, (2,))
    assert bool(jnp.all(jnp.isfinite(free.sample(jax.random.PRNGKey(2)))))
    d = spaces.Discrete(4)
    draws = {int(d.sample(k)) for k in jax.random.split(jax.random.PRNGKey(3), 64)}
    assert draws == {0, 1, 2, 3} and not bool(d.contains(jnp.float32(1.0)))
    with pytest.raises(ValueError, match="num_categories"):
        spaces.Discrete(0)
    with pytest.raises(ValueError, match="low"):
        spaces.Box(1.0, 0.0, (2,))


def test_gymnax_wrappers_run_the_pure_env():
    """gymnax 1.x's own wrappers (FlattenObservationWrapper checks gymnax's Box; LogWrapper reads the
    6-tuple and counts episodes itself) on the pure environment under jit and vmap: their episode
    statistics equal the environment's."""
    pytest.importorskip("gymnax")
    from gymnax.environments import spaces as gx_spaces
    from gymnax.wrappers.purerl import FlattenObservationWrapper, LogWrapper

    pure = GasSourceEnv(CFG)
    assert isinstance(pure.observation_space(pure.default_params), gx_spaces.Box)
    assert isinstance(pure.action_space(pure.default_params), gx_spaces.Discrete)
    env = LogWrapper(FlattenObservationWrapper(pure))
    params, n = env.default_params, 4
    size = int(np.prod(pure.observation_shape()))
    assert env.observation_space(params).shape == (size,)
    obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(0), n), params)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    rng, seen = np.random.default_rng(2), 0
    for t in range(12):
        keys = jax.random.split(jax.random.PRNGKey(100 + t), n)
        obs, state, r, term, trunc, info = step(keys, state, jnp.asarray(rng.integers(0, 4, n)), params)
        assert obs.shape == (n, size) and info["final_observation"].shape == (n, size)
        done = np.asarray(info["returned_episode"])
        if done.any():
            seen += int(done.sum())
            np.testing.assert_allclose(
                np.asarray(info["returned_episode_returns"])[done], np.asarray(info["episode_return"])[done], atol=1e-5
            )
            np.testing.assert_array_equal(
                np.asarray(info["returned_episode_lengths"])[done], np.asarray(info["episode_length"])[done]
            )
    assert seen >= 2
