"""A mission's next waypoints, jitted: one robot's (:class:`RobotCore`) and a fleet's (:class:`FleetCore`,
``Mission(robots=R)``), one robot's move at a time among the others' cells and claims.

Robots of a fleet ask for waypoints when they arrive, not in lockstep, so the choice is one robot's at a time:
:class:`FleetCore.choose` picks robot ``r``'s move on the shared posterior among the moves into a free cell of
its own (not blocked, not marked unreachable for it) that no other robot stands in or is heading for. With
``policy="coordinated_greedy"`` its Greedy criterion is taken after conditioning the posterior on the readings
the others will take where they are heading (exact rank-one downdates for the current ``γ``, as
:func:`gsljax.policies.team.coordinated_greedy_policy`; docs/model.md §11); any one-robot policy scores the
robot's own view (:func:`gsljax.env.team.robot_state`); a trained team's (or one robot's) agent its logits.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from gsljax import inverse, policies
from gsljax.env import EnvConfig, GasSourceEnv, make
from gsljax.env.core import EnvState
from gsljax.env.team import robot_state
from gsljax.grid import cell_mask
from gsljax.policies import planners


def _recorded(state: EnvState, cell, value, shape) -> EnvState:
    """``state`` after the reading ``value`` at ``cell``: one incremental update of the (shared) posterior, the cell
    visited and measured; the robots' cells are the caller's."""
    hit = cell_mask(cell, shape)
    return state.replace(
        sbl=inverse.update_unchecked(state.sbl, cell, value),
        visited=state.visited | hit,
        measured=jnp.where(hit, value, state.measured),
        t=state.t + 1,
    )


def _open_moves(pos, shape, floor, free):
    """``(cells, open)``: the four neighbour cells of ``pos`` and whether each is on the grid, through no wall of
    ``floor`` and ``free`` ``(nx, ny)``."""
    cells, inside = policies.neighbours(pos, shape, floor)
    return cells, inside & free[cells[:, 0], cells[:, 1]]


def _move(key, allowed, scores, sample: bool):
    """The move among ``allowed``: sampled from the softmax of ``scores`` restricted to them, or their best
    (:func:`gsljax.policies.pick`, ties at random)."""
    if sample:
        return jax.random.categorical(key, jnp.where(allowed, scores, -jnp.inf)).astype(jnp.int32)
    return policies.pick(key, allowed, scores)


class RobotCore:
    """The jitted pieces of one robot's mission (hashable by their configuration, so equal missions share programs)."""

    def __init__(self, env_config: EnvConfig, policy, kind: str, sample: bool):
        self.env_config, self.policy, self.kind, self.sample = env_config, policy, kind, sample
        self.env = GasSourceEnv(env_config)
        self._key = (env_config, policy, kind, sample)

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, RobotCore) and self._key == other._key

    @functools.partial(jax.jit, static_argnums=0)
    def observe(self, state: EnvState, cell, value):
        return _recorded(state, cell, value, self.env_config.shape).replace(pos=cell)

    @functools.partial(jax.jit, static_argnums=0)
    def choose(self, key, state: EnvState, free, floor, params):
        """``(action, allowed)``: the policy's best move among the allowed ones (``allowed`` ``(4,)``): into a
        free cell of the area, not through a wall of ``floor`` (the mission's obstacles, or ``None``)."""
        k_score, k_pick = jax.random.split(key)
        obs = self.env.get_obs(state)
        if self.kind == "agent":
            scores = self.policy.scores(k_score, obs, state, params)
        else:
            scores = self.policy.scores(k_score, obs, state)
        _, allowed = _open_moves(state.pos, self.env_config.shape, floor, free)
        return _move(k_pick, allowed, scores, self.sample), allowed


class Scored:
    """A policy without ``scores``, given one: 1 for the move it takes, 0 for the others."""

    def __init__(self, policy, scores):
        self.policy, self.scores = policy, scores

    def __hash__(self):
        return hash(self.policy)

    def __eq__(self, other):
        return isinstance(other, Scored) and other.policy is self.policy


class FleetCore:
    """The jitted pieces of a fleet mission, hashable by their configuration (equal fleets share programs).

    ``policy``: a one-robot baseline with ``scores`` or an agent's policy (``kind`` ``"agent"``; with
    ``agent_robots`` the team size it was trained with: 1 sees its own view, ``R`` the team's observation), or
    ``None`` with ``kind`` ``"coordinated"`` (Greedy's window of ``length`` cells).
    """

    def __init__(self, env_config: EnvConfig, policy, kind: str, sample: bool, length: float = 1.0, agent_robots=1):
        self.env_config, self.policy, self.kind, self.sample = env_config, policy, kind, sample
        self.env = make(env_config)
        self.one = make(dataclasses.replace(env_config, robots=1))
        self.window = policies.window_scores(env_config, length)
        self.agent_robots = agent_robots
        self._key = (env_config, policy, kind, sample, length, agent_robots)

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, FleetCore) and self._key == other._key

    @functools.partial(jax.jit, static_argnums=0)
    def observe(self, state: EnvState, robot, cell, value):
        """The reading ``value`` robot ``robot`` took at ``cell``: one rank-one update of the shared posterior."""
        state = _recorded(state, cell, value, self.env_config.shape)
        return state.replace(pos=state.pos.at[robot].set(cell), reading=state.reading.at[robot].set(value))

    def _scores(self, key, state, robot, planned, pending, params):
        view = robot_state(state, robot)
        if self.kind == "coordinated":
            sbl = state.sbl
            cols, h = planners.columns(sbl, planned), sbl.post.f_var
            for j in range(planned.shape[0]):  # the others' pending readings, in order (exact for the current γ)
                cols, h = planners.plan_reading(sbl, cols, h, j, planned[j], pending[j] & (j != robot))
            return self.window(h, view.pos, state.scenario.obstacles)
        if self.kind == "agent":
            obs = self.env.get_obs(state)[robot] if self.agent_robots > 1 else self.one.get_obs(view)
            return self.policy.scores(key, obs, view, params)
        return self.policy.scores(key, self.one.get_obs(view), view)

    @functools.partial(jax.jit, static_argnums=0)
    def choose(self, key, state: EnvState, robot, free, floor, held, planned, pending, params):
        """``(action, allowed, open)`` for robot ``robot``: its move among ``allowed`` ``(4,)`` — into a cell
        ``free`` for it ``(nx, ny)``, through no wall of ``floor``, not where another robot stands or heads
        (``held`` ``(k·R, 2)``, row ``i`` robot ``i mod R``'s cell or target; ``(-1, -1)`` for none) — and
        ``open`` ``(4,)``, the same without the other robots (none open: the robot is stuck whatever they do).
        ``planned`` ``(R, 2)``, where ``pending``: the cells the others will read next (coordinated Greedy
        conditions on them)."""
        k_score, k_pick = jax.random.split(key)
        cells, open_ = _open_moves(state.pos[robot], self.env_config.shape, floor, free)
        n = state.pos.shape[0]
        others = jnp.arange(held.shape[0]) % n != robot
        taken = jnp.any(jnp.all(cells[:, None, :] == held[None], -1) & others[None], -1)
        allowed = open_ & ~taken
        scores = self._scores(k_score, state, robot, planned, pending, params)
        return _move(k_pick, allowed, scores, self.sample), allowed, open_
