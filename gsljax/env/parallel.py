"""The team environment as a PettingZoo ``ParallelEnv`` (optional extra ``[marl]``): NumPy in and out.

:class:`GasSourceParallelEnv` plays one team episode at a time (no auto-reset: when the episode ends, ``agents``
empties and ``reset`` starts the next), each step one jitted :class:`gsljax.env.TeamEnv` step. Agents
``robot_0 … robot_{R-1}``; observation: the robot's own (``Box``, float32); action: ``Discrete(4)``. Every robot
receives the team reward and ends with the team. Keyword arguments are :class:`gsljax.env.EnvConfig` fields as
in :mod:`gsljax.env.gym` (``robots=3``, ``scenario={"shape": [7, 6]}``, ``params=...``); ``robots`` defaults to 2
here. It passes ``pettingzoo.test.parallel_api_test``::

    from gsljax.env.parallel import GasSourceParallelEnv

    env = GasSourceParallelEnv(robots=3, observation="egocentric_model")
    obs, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)
"""

from __future__ import annotations

import jax
import numpy as np
from gymnasium import spaces as gym_spaces
from pettingzoo import ParallelEnv

from gsljax.env.core import NUM_ACTIONS
from gsljax.env.gym import _config, _gym_space, _seed_key
from gsljax.env.marl import agent_names, stack_actions
from gsljax.env.team import TeamEnv, check_actions


class GasSourceParallelEnv(ParallelEnv):
    """A team of robots on one shared posterior as a PettingZoo ``ParallelEnv`` (the module's docstring)."""

    metadata = {"name": "gsljax_gas_source_team_v0", "render_modes": []}

    def __init__(self, render_mode: str | None = None, **kwargs):
        if render_mode is not None:
            raise ValueError(f"render_mode: this environment renders nothing, got {render_mode!r}")
        self.render_mode = None
        if "config" not in kwargs:
            kwargs.setdefault("robots", 2)
        cfg, self.params = _config(kwargs)
        self.env = TeamEnv(cfg)
        self.possible_agents = agent_names(cfg.robots)
        self.agents: list[str] = []
        self._obs_space = _gym_space(self.env.observation_space())
        self._act_space = gym_spaces.Discrete(NUM_ACTIONS)
        self._state = None
        self._key = None
        self._rng = np.random.default_rng()

    def observation_space(self, agent):
        return self._obs_space  # one object for every agent and call, as PettingZoo asks

    def action_space(self, agent):
        return self._act_space

    @property
    def state(self):
        """The pure environment's :class:`gsljax.env.EnvState` (``None`` before the first ``reset``)."""
        return self._state

    def _split(self, x) -> dict:
        x = np.asarray(x)
        return {a: x[i] for i, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        for space in (self._obs_space, self._act_space):
            space.seed(None if seed is None else int(seed))
        k_reset, self._key = jax.random.split(_seed_key(self._rng))
        obs, self._state = self.env.reset(k_reset, self.params)
        self.agents = list(self.possible_agents)
        return self._split(obs), {a: {} for a in self.agents}

    def step(self, actions: dict):
        if self._state is None:
            raise RuntimeError("GasSourceParallelEnv: call reset() before step()")
        if not self.agents:
            raise RuntimeError("GasSourceParallelEnv: the episode has ended (no agents left); call reset()")
        a = check_actions(stack_actions(actions, self.agents), len(self.agents))
        self._key, k = jax.random.split(self._key)
        _, _, reward, term, trunc, info = self.env.step(k, self._state, a, self.params)
        self._state = info["final_state"]  # no auto-reset here: the episode's own last state
        obs = self._split(info["final_observation"])
        blocked, left = np.asarray(info["blocked"]), np.asarray(info["robots_left"])
        terms = {n: bool(term) for n in self.agents}
        truncs = {n: bool(trunc) for n in self.agents}
        rewards = {n: float(reward) for n in self.agents}
        infos = {n: {"blocked": bool(blocked[i]), "left_grid": bool(left[i])} for i, n in enumerate(self.agents)}
        if bool(term) or bool(trunc):
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def render(self):
        return None

    def close(self):
        pass
