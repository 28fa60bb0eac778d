"""Gymnasium face of the environment (optional extra ``[gym]``): ``gymnasium.make("gsljax/GasSource-v0")``.

Importing this module registers ``gsljax/GasSource-v0`` (Gymnasium 1.x has no plugin entry points: a
program that does not import gsljax can name the module in the id, ``gymnasium.make(
"gsljax.gym:gsljax/GasSource-v0")``). Keyword arguments are :class:`gsljax.env.EnvConfig` fields, nested ones
as mappings (``scenario={"shape": [7, 6]}``), converted and checked as in a config file, plus ``params`` (an
:class:`gsljax.env.EnvParams` or a mapping of its fields) and ``render_mode``::

    import gymnasium
    import gsljax.gym  # noqa: F401  (registers the environment)

    env = gymnasium.make("gsljax/GasSource-v0", t_max=10, observation="egocentric", reward="sources")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

    envs = gymnasium.make_vec("gsljax/GasSource-v0", num_envs=256, vectorization_mode="vector_entry_point")

NumPy in and out. :class:`GasSourceGymEnv` is one environment (no auto-reset: after ``terminated`` or
``truncated`` call ``reset``). :class:`GasSourceVectorEnv` steps all ``num_envs`` environments as one jitted
``vmap`` of the pure step (never ``N`` Python environments) and auto-resets on the same step
(``metadata["autoreset_mode"] = SAME_STEP``): where an episode ended the returned observation is the next
episode's first and the ended one's last is in ``info["final_obs"]`` (``info["_final_obs"]`` marks them),
its info in ``info["final_info"]``, as Gymnasium 1.x's vector environments name them.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping

import gymnasium
import jax
import numpy as np
from gymnasium import spaces as gym_spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from gsljax import config as config_lib
from gsljax import figures
from gsljax.env import NUM_ACTIONS, EnvConfig, EnvParams, GasSourceEnv
from gsljax.env.core import check_action

ENV_ID = "gsljax/GasSource-v0"
_INFO_KEYS = ("t", "left_grid", "episode_return", "episode_length")


def _config(kwargs: dict) -> tuple[EnvConfig, EnvParams]:
    kwargs = dict(kwargs)
    params = kwargs.pop("params", None)
    cfg = kwargs.pop("config", None)
    if cfg is not None:
        if kwargs:
            raise ValueError(f"{ENV_ID}: give either config= or EnvConfig fields, not both (got {sorted(kwargs)})")
        if not isinstance(cfg, EnvConfig):
            raise ValueError(f"{ENV_ID}: config: expected an EnvConfig, got {type(cfg).__name__}")
    else:
        cfg = config_lib.from_dict(EnvConfig, kwargs, where=ENV_ID)
    if params is None:
        params = EnvParams()
    elif isinstance(params, Mapping):
        unknown = set(params) - {f.name for f in dataclasses.fields(EnvParams)}
        if unknown:
            raise ValueError(f"{ENV_ID}: params: unknown key(s) {sorted(unknown)}")
        values = {}
        for k, v in params.items():
            try:
                values[k] = config_lib.convert(v, float)  # the config files' conversion ("1e-2" -> 0.01)
            except (TypeError, ValueError):
                raise ValueError(f"{ENV_ID}: params.{k}: expected a number, got {v!r}") from None
        params = EnvParams(**values)
    elif not isinstance(params, EnvParams):
        raise ValueError(f"{ENV_ID}: params: expected an EnvParams or a mapping, got {type(params).__name__}")
    return cfg, params.check()


def _gym_space(space) -> gym_spaces.Space:
    """A :mod:`gsljax.env.spaces` space as Gymnasium's."""
    if hasattr(space, "n"):
        return gym_spaces.Discrete(space.n)
    shape = tuple(space.shape)
    low, high = (np.broadcast_to(np.asarray(b, np.float32), shape) for b in (space.low, space.high))
    return gym_spaces.Box(low, high, shape=shape, dtype=np.float32)


def _action(a) -> int:
    """One action as a Python int in ``0..3`` (:func:`gsljax.env.core.check_action`), or a ``ValueError``."""
    if np.ndim(a) != 0:
        raise ValueError(f"action: expected one integer move in {{0, 1, 2, 3}}, got {a!r}")
    return int(check_action(a))


def _seed_key(np_random: np.random.Generator) -> jax.Array:
    """A JAX key drawn from Gymnasium's seeded generator (same seed, same key)."""
    return jax.random.PRNGKey(int(np_random.integers(0, 2**31 - 1)))


def _host_info(info: dict) -> dict:
    return {k: np.asarray(info[k]).item() for k in _INFO_KEYS}


class GasSourceGymEnv(gymnasium.Env):
    """One gas source localization episode at a time, as a ``gymnasium.Env`` (NumPy in and out).

    Observation: the configured observation (``EnvConfig.observation``) as float32, ``Box`` (images in
    ``[0, 255]``, the others unbounded); action: ``Discrete(4)``, ``0: +x, 1: -x, 2: +y, 3: -y``. Info:
    ``t`` (moves before this one), ``left_grid``, ``episode_return``, ``episode_length``.
    ``render_mode="rgb_array"``: the model's source estimate with the true sources and the path, and the
    true concentration field, as an ``(H, W, 3)`` uint8 image.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode: str | None = None, **kwargs):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: expected one of {self.metadata['render_modes']} or None, got {render_mode!r}"
            )
        self.render_mode = render_mode
        cfg, self.params = _config(kwargs)
        self.env = GasSourceEnv(cfg)
        self.observation_space = _gym_space(self.env.observation_space())
        self.action_space = gym_spaces.Discrete(NUM_ACTIONS)
        self._state = None
        self._key = None
        self._ended = False
        self._path: list[tuple[int, int]] = []

    @property
    def state(self):
        """The pure environment's :class:`gsljax.env.EnvState` (``None`` before the first ``reset``)."""
        return self._state

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        k_reset, self._key = jax.random.split(_seed_key(self.np_random))
        obs, self._state = self.env.reset(k_reset, self.params)
        self._ended = False
        self._path = [tuple(int(v) for v in np.asarray(self._state.pos))]
        return np.asarray(obs), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError(f"{ENV_ID}: call reset() before step()")
        if self._ended:
            raise RuntimeError(f"{ENV_ID}: the episode has ended (terminated or truncated); call reset()")
        a = _action(action)
        self._key, k = jax.random.split(self._key)
        _, _, reward, term, trunc, info = self.env.step(k, self._state, a, self.params)
        # No auto-reset here: the episode's own last state (the pure step has already started the next).
        self._state = info["final_state"]
        terminated, truncated = bool(term), bool(trunc)
        self._ended = terminated or truncated
        if not bool(info["left_grid"]):
            self._path.append(tuple(int(v) for v in np.asarray(self._state.pos)))
        return np.asarray(info["final_observation"]), float(reward), terminated, truncated, _host_info(info)

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn(f"{ENV_ID}: render() without a render_mode (give render_mode='rgb_array')")
            return None
        if self._state is None:
            raise RuntimeError(f"{ENV_ID}: call reset() before render()")
        return render_rgb(self._state, self._path)


def render_rgb(state, path) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 picture of one state (:func:`gsljax.figures.state_rgb`): the model's ``û`` with
    the true sources and the robot's path, beside the true concentration ``f``."""
    scen = state.scenario
    sources = np.asarray(scen.source_cells)[: int(scen.n_sources)]
    return figures.state_rgb(np.asarray(state.sbl.post.u_mean), np.asarray(scen.f), sources, path, int(state.t))


@functools.cache
def _batched(env: GasSourceEnv, num_envs: int):
    """Jitted ``reset(key, params)`` and ``step(key, states, actions, params)`` of ``num_envs`` environments
    (one program each per config and size; the key is carried and split inside)."""

    @jax.jit
    def reset(key, params):
        k_reset, key = jax.random.split(key)
        obs, state = jax.vmap(env._reset, in_axes=(0, None))(jax.random.split(k_reset, num_envs), params)
        return key, obs, state

    # The batch state is donated: each call reuses its buffers instead of writing a fresh copy of every
    # environment's model factors (the host keeps only the returned state).
    @functools.partial(jax.jit, donate_argnums=(0, 1))
    def step(key, state, actions, params):
        key, k = jax.random.split(key)
        obs, state, reward, term, trunc, info = jax.vmap(env._step, in_axes=(0, 0, 0, None))(
            jax.random.split(k, num_envs), state, actions, params
        )
        host = {k: info[k] for k in _INFO_KEYS}
        return key, obs, state, reward, term, trunc, info["final_observation"], host

    return reset, step


class GasSourceVectorEnv(VectorEnv):
    """``num_envs`` environments stepped by one jitted vmapped program, same-step auto-reset.

    ``reset(seed=s)`` draws the episodes from ``jax.random.PRNGKey(s)``; the batch equals
    ``jax.vmap(GasSourceEnv.step)`` step for step (tested). Info: ``t``, ``left_grid``,
    ``episode_return``, ``episode_length`` for every environment (with Gymnasium's ``_key`` masks); where
    an episode ended also ``final_obs`` (an object array, ``None`` elsewhere) and ``final_info``.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, render_mode: str | None = None, **kwargs):
        if not (isinstance(num_envs, int) and not isinstance(num_envs, bool) and num_envs >= 1):
            raise ValueError(f"num_envs: must be an integer >= 1, got {num_envs!r}")
        if render_mode is not None:
            raise ValueError(f"{ENV_ID}: the vector environment does not render (render_mode={render_mode!r})")
        cfg, self.params = _config(kwargs)
        self.env = GasSourceEnv(cfg)
        self.num_envs = num_envs
        self.single_observation_space = _gym_space(self.env.observation_space())
        self.single_action_space = gym_spaces.Discrete(NUM_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._reset_fn, self._step_fn = _batched(self.env, num_envs)
        self._key = self._state = None
        self._all = np.ones(num_envs, bool)

    @property
    def state(self):
        """The batched :class:`gsljax.env.EnvState` (leading axis ``num_envs``; ``None`` before ``reset``).
        ``step`` donates it to the jitted step (its buffers are reused): copy what you keep across steps."""
        return self._state

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._np_random, self._np_random_seed = gymnasium.utils.seeding.np_random(seed)
            key = jax.random.PRNGKey(seed)
        else:
            key = _seed_key(self.np_random)
        self._key, obs, self._state = self._reset_fn(key, self.params)
        return np.asarray(obs), {}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError(f"{ENV_ID}: call reset() before step()")
        a = np.asarray(actions)
        if a.shape != (self.num_envs,):
            raise ValueError(f"actions: expected shape ({self.num_envs},), got {a.shape}")
        self._key, obs, self._state, reward, term, trunc, final_obs, host = self._step_fn(
            self._key, self._state, check_action(a, "actions"), self.params
        )
        terminated, truncated = np.asarray(term), np.asarray(trunc)
        info = {}
        for k, v in host.items():
            info[k], info[f"_{k}"] = np.asarray(v), self._all
        ended = terminated | truncated
        if ended.any():
            last = np.asarray(final_obs)  # on the host as a whole: a gather of a varying count would recompile
            objs = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(ended):
                objs[i] = last[i].copy()
            info["final_obs"], info["_final_obs"] = objs, ended
            final_info = {}
            for k in _INFO_KEYS:
                final_info[k] = np.where(ended, info[k], np.zeros_like(info[k]))
                final_info[f"_{k}"] = ended
            info["final_info"], info["_final_info"] = final_info, ended
        return np.asarray(obs), np.asarray(reward, np.float64), terminated, truncated, info


def register() -> None:
    """Registers ``gsljax/GasSource-v0`` (done on import; repeated calls do nothing)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="gsljax.env.gym:GasSourceGymEnv",
            vector_entry_point="gsljax.env.gym:GasSourceVectorEnv",
        )


register()
