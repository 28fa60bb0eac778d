"""The team environment in JaxMARL's interface: dicts keyed ``robot_0 … robot_{R-1}``, pure and jittable.

:class:`GasSourceMARL` wraps :class:`gsljax.env.TeamEnv` as JaxMARL's ``MultiAgentEnv`` is used — ``reset(key) ->
(obs, state)``, ``step(key, state, actions) -> (obs, state, rewards, dones, infos)`` with ``dones["__all__"]``,
``get_avail_actions(state)``, ``observation_space(agent)``, ``action_space(agent)``, ``agents``, ``num_agents`` —
so JaxMARL's own wrappers (``jaxmarl.wrappers.baselines.LogWrapper``, tested) and its IPPO/MAPPO scripts run on
it. It needs no JaxMARL: the interface is duck-typed. Every robot receives the team reward (the shared
posterior's, :mod:`gsljax.env.team`); the episode ends for all robots at once (auto-reset on the same step, or to
``reset_state`` where one is given). ``infos`` holds ``(R,)`` arrays only (JaxMARL's scripts reshape them per
actor): ``robot_rewards`` (each reading's term of the team reward), ``blocked``, ``left_grid``, ``terminated``,
``truncated`` (episode returns are logged by JaxMARL's ``LogWrapper``).

Example:
    >>> import jax
    >>> from gsljax.env import EnvConfig
    >>> from gsljax.env.marl import GasSourceMARL
    >>> from gsljax.physics.scenario import ScenarioConfig
    >>> env = GasSourceMARL(EnvConfig(ScenarioConfig(shape=(6, 5), border=1), observation="compact", robots=2))
    >>> obs, state = env.reset(jax.random.PRNGKey(0))
    >>> sorted(obs), obs["robot_0"].shape
    (['robot_0', 'robot_1'], (6, 5, 4))
    >>> actions = {"robot_0": 0, "robot_1": 2}
    >>> obs, state, rewards, dones, infos = env.step(jax.random.PRNGKey(1), state, actions)
    >>> bool(dones["__all__"])
    False
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from gsljax.env import spaces
from gsljax.env.core import NUM_ACTIONS, EnvConfig, EnvParams, EnvState
from gsljax.env.team import TeamEnv, check_actions, leaving_moves, others
from gsljax.grid import MOVES


def agent_names(robots: int) -> list[str]:
    """``["robot_0", …]``: the agents' names in every multi-agent face."""
    return [f"robot_{i}" for i in range(robots)]


class GasSourceMARL:
    """:class:`gsljax.env.TeamEnv` behind JaxMARL's dict interface (the module's docstring)."""

    def __init__(self, config: EnvConfig, params: EnvParams | None = None):
        self.env = TeamEnv(config)
        self.params = self.env.default_params if params is None else params.check()
        self.num_agents = config.robots
        self.agents = agent_names(config.robots)
        space = self.env.observation_space()
        self.observation_spaces = {a: space for a in self.agents}
        self.action_spaces = {a: spaces.discrete(NUM_ACTIONS) for a in self.agents}

    def __eq__(self, other):
        return type(other) is type(self) and other.env == self.env and other.params == self.params

    def __hash__(self):
        return hash((type(self), self.env))

    @property
    def name(self) -> str:
        return "GasSourceTeam-v0"

    @property
    def agent_classes(self) -> dict:
        return {"robot": list(self.agents)}

    def observation_space(self, agent: str):
        return self.observation_spaces[agent]

    def action_space(self, agent: str):
        return self.action_spaces[agent]

    def _split(self, x) -> dict:
        return {a: x[i] for i, a in enumerate(self.agents)}

    def get_obs(self, state: EnvState) -> dict:
        return self._split(self.env.get_obs(state))

    @functools.partial(jax.jit, static_argnums=0)
    def reset(self, key: jax.Array):
        obs, state = self.env._first(key, self.params)
        return self._split(obs), state

    def step(self, key: jax.Array, state: EnvState, actions: dict, reset_state: EnvState | None = None):
        """One team step; where the episode ended, the next episode's first (``reset_state``'s if given)."""
        return self._step(key, state, check_actions(stack_actions(actions, self.agents), self.num_agents), reset_state)

    @functools.partial(jax.jit, static_argnums=0)
    def _step(self, key, state, actions, reset_state):
        obs, state, reward, terminated, truncated, info = self.env._step(key, state, actions, self.params)
        done = terminated | truncated
        if reset_state is not None:
            state = jax.tree.map(lambda a, b: jnp.where(done, a, b), reset_state, state)
            obs = jnp.where(done, self.env.get_obs(reset_state), obs)
        n = self.num_agents
        dones = {a: done for a in self.agents} | {"__all__": done}
        rewards = {a: reward for a in self.agents}
        infos = {
            "robot_rewards": info["robot_rewards"],
            "blocked": info["blocked"],
            "left_grid": info["robots_left"],
            "terminated": jnp.broadcast_to(terminated, (n,)),
            "truncated": jnp.broadcast_to(truncated, (n,)),
        }
        return self._split(obs), state, rewards, dones, infos

    @functools.partial(jax.jit, static_argnums=0)
    def get_avail_actions(self, state: EnvState) -> dict:
        """Each robot's ``(4,)`` bool moves (``grid.MOVES``'s order) that stay on the grid, cross no wall and
        enter no cell another robot holds now (one claimed this step can still block it: the env's rule)."""
        return self._split(avail_actions(state, self.env.config.shape))


def avail_actions(state: EnvState, shape) -> jax.Array:
    """``(R, 4)`` bool: the moves of :meth:`GasSourceMARL.get_avail_actions` for a team's state."""
    target = jnp.clip(state.pos[:, None, :] + jnp.asarray(MOVES)[None], 0, jnp.array(shape) - 1)
    occupied = jax.vmap(lambda h, c: h[c[:, 0], c[:, 1]])(others(state.pos, shape), target)
    return ~leaving_moves(state, shape) & ~occupied


def stack_actions(actions, agents: list[str]) -> jax.Array:
    """``(R,)``: a dict of one move per agent, in the agents' order (``ValueError`` naming what is missing, extra
    or not one move); the values themselves are checked by :func:`gsljax.env.team.check_actions`."""
    if not isinstance(actions, dict) or set(actions) != set(agents):
        got = sorted(actions) if isinstance(actions, dict) else type(actions).__name__
        raise ValueError(f"actions: expected a dict with one move for each of {agents}, got {got}")
    for a in agents:
        move = actions[a]
        size = move.size if hasattr(move, "size") else np.size(move)  # an array or tracer; a list, a number
        if size != 1:
            raise ValueError(f"actions[{a!r}]: expected one move, got {move!r}")
    return jnp.stack([jnp.asarray(actions[a]).reshape(()) for a in agents])
