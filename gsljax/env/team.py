"""A team of robots on one shared posterior: :class:`TeamEnv`, the environment with ``EnvConfig.robots = R``
(docs/model.md §11).

The team moves in *team steps*: every robot takes one of the four moves, in the fixed order robot 0, 1, …, and
its reading is one rank-one update of the one shared incremental posterior (the Sherman–Morrison step of
:mod:`gsljax.inverse`; a γ refresh every ``prior_every`` readings, counted over the team). ``T_max`` counts team
steps, so an episode holds up to ``R·T_max`` readings after the ``R`` start readings.

Rules (one robot, ``R = 1``, is :class:`gsljax.env.GasSourceEnv` exactly — the same observations, states,
rewards and keys, tested bit for bit):

- **Starts**: robot 0 at the scenario's start (its reading the one robot's first); the others at distinct cells
  drawn uniformly from the rest of the grid (no cell blocked). At ``t = 0`` every robot reads its start, in order
  (a deployed robot reads where it stands).
- **Collisions**: moves resolve in order. A robot whose target is held — by a robot before it (where that one
  now is) or after it (where it still is) — stays in its cell and measures it again (``info["blocked"]``). Two
  robots never share a cell; two robots swapping cells both stay.
- **Leaving**: a move off the grid or through a wall ends the team's episode (eq. 16: that robot's reward −1,
  no reading from it; the others still measure).
- **Rewards**: one team reward, the paper's reward of each reading summed over the team's readings in
  order — each reading's error decrease is measured from the posterior before it (the previous robot's), so a
  shaped reward of ``R`` fresh cells is ``Σ_r max{e_{r-1} − e_r + 0.1, 0.1}`` (``info["robot_rewards"]``,
  ``(R,)``, holds the terms). The episode ends when every cell is visited, too.
- **Observations**: ``(R, ...)``, robot ``r``'s own view (its egocentric window or its one-hot position in a
  compact grid) plus, with ``R > 1``, one more channel: the other robots' cells (1), windowed like the rest.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from gsljax import inverse, truth
from gsljax.env import spaces
from gsljax.env.core import (
    NUM_ACTIONS,
    EnvConfig,
    EnvParams,
    EnvState,
    GasSourceEnv,
    _check_params,
    _noisy,
    check_action,
)
from gsljax.env.observations import with_floor
from gsljax.env.rewards import StepInfo
from gsljax.grid import MOVES, cell_mask, centred_window, is_concrete
from gsljax.physics import obstacles


def robot_state(state: EnvState, robot) -> EnvState:
    """Robot ``robot``'s view of a team's state: an :class:`EnvState` of one robot (its cell, its reading) on
    the shared posterior, what a one-robot policy acts on (:func:`gsljax.policies.team.per_robot`)."""
    return state.replace(pos=state.pos[robot], reading=state.reading[robot])


def others(pos: jax.Array, shape) -> jax.Array:
    """``(R, nx, ny)`` bool: for each robot the cells the other robots of ``pos`` ``(R, 2)`` hold."""
    held = jax.vmap(cell_mask, in_axes=(0, None))(pos, shape)
    return jnp.any(held, 0)[None] & ~held


def leaving_moves(state: EnvState, shape) -> jax.Array:
    """``(R, 4)`` bool: each robot's moves (in the order of ``grid.MOVES``) off the grid or, on a floor, through a
    wall or into a blocked cell — the moves that end the team's episode (eq. 16)."""
    target = state.pos[:, None, :] + jnp.asarray(MOVES)[None]
    off = jnp.any((target < 0) | (target >= jnp.array(shape)), -1)
    if state.scenario.obstacles is None:
        return off
    closed = obstacles.closed_faces(state.scenario.obstacles)[:, state.pos[:, 0], state.pos[:, 1]]  # (4, R)
    return off | closed.T


def check_actions(actions, robots: int) -> jax.Array:
    """Concrete ``actions`` must be ``(robots,)`` integers in ``{0, 1, 2, 3}`` (``ValueError`` naming the first
    bad robot otherwise); traced ones pass (the step clamps them and flags ``info["invalid_action"]``)."""
    if not is_concrete(actions):
        return check_action(actions, "actions")
    try:
        shape = np.shape(actions)
    except (TypeError, ValueError):
        shape = None
    if shape != (robots,):
        raise ValueError(f"actions: expected one move per robot, shape ({robots},), got {actions!r}")
    return check_action(actions, "actions")


class TeamEnv(GasSourceEnv):
    """``R = config.robots`` robots on one grid and one shared posterior, gymnax-style (the module's rules).

    ``step(key, state, actions)`` takes ``(R,)`` actions and returns ``(obs, state, reward, terminated,
    truncated, info)`` as :meth:`GasSourceEnv.step`, with ``obs`` ``(R, ...)``, ``state.pos`` ``(R, 2)`` and one
    team reward; ``info`` adds ``robot_rewards``, ``robots_left`` and ``blocked`` ``(R,)`` (``left_grid``: any
    robot left). :mod:`gsljax.env.marl` gives it JaxMARL's dict interface and PettingZoo's ``ParallelEnv``.

    Example:
        >>> import jax, jax.numpy as jnp
        >>> from gsljax.env import EnvConfig, TeamEnv
        >>> from gsljax.physics.scenario import ScenarioConfig
        >>> env = TeamEnv(EnvConfig(ScenarioConfig(shape=(6, 5), border=1), observation="compact", robots=2))
        >>> obs, state = env.reset(jax.random.PRNGKey(0))
        >>> obs.shape, state.pos.shape
        ((2, 6, 5, 4), (2, 2))
        >>> obs, state, reward, terminated, truncated, info = env.step(jax.random.PRNGKey(1), state, jnp.array([0, 2]))
    """

    @property
    def robots(self) -> int:
        return self.config.robots

    @property
    def name(self) -> str:
        return "GasSourceTeam-v0"

    def observation_space(self, params: EnvParams | None = None):
        """One robot's observation space (every robot's is the same): ``observation_shape()[1:]``."""
        del params
        return spaces.box(-np.inf, np.inf, self.observation_shape()[1:])

    def get_obs(self, state: EnvState, params: EnvParams | None = None, key: jax.Array | None = None) -> jax.Array:
        """``(R, ...)`` float32: each robot's observation (its view of :func:`robot_state`), with the others'
        cells as a last channel where ``R > 1``."""
        del params, key
        cfg = self.config
        ego = cfg.observation.startswith("egocentric")

        def one(pos, reading, held):
            view = state.replace(pos=pos, reading=reading)
            obs = with_floor(self._obs(view, cfg), view, cfg)
            if cfg.robots == 1:
                return obs
            held = held[..., None].astype(obs.dtype)
            channel = centred_window(held, pos)[..., 1:] if ego else held
            return jnp.concatenate([obs, channel], -1)

        out = jax.vmap(one)(state.pos, state.reading, others(state.pos, cfg.shape))
        return out.astype(jnp.float32)

    def _starts(self, key, start, floor) -> jax.Array:
        """``(R, 2)``: the scenario's ``start`` for robot 0, distinct cells drawn uniformly (not blocked) for
        the others."""
        if self.robots == 1:
            return start[None]
        nx, ny = self.config.shape
        free = ~cell_mask(start, (nx, ny))
        if floor is not None:
            free = free & ~floor.blocked
        p = free.reshape(-1).astype(jnp.float32)
        flat = jax.random.choice(
            jax.random.fold_in(key, 0x7EA), nx * ny, (self.robots - 1,), replace=False, p=p / p.sum()
        )
        rest = jnp.stack([flat // ny, flat % ny], -1).astype(start.dtype)
        return jnp.concatenate([start[None], rest], 0)

    def _first(self, key, params):
        cfg = self.config
        scen, value, sbl, ts = self._new_episode(key, params)
        sbl = inverse.recompute_unchecked(sbl, full=True)  # a new model: always a factorisation
        pos = self._starts(key, scen.start, scen.obstacles)
        hit = cell_mask(pos[0], cfg.shape)
        visited, measured, readings = hit, jnp.where(hit, value, 0.0), [value]
        keys = [jax.random.fold_in(key, 0x7EA + r) for r in range(1, self.robots)]
        if ts is None:
            true = scen.f[pos[1:, 0], pos[1:, 1]]
        elif self.robots > 1:  # each sensor settled at its start (the truth's plume, gain, noise)
            truth_keys = jnp.stack([jax.random.fold_in(k, 1) for k in keys])
            ts, true = truth.start_team(truth_keys, ts, scen, pos[1:], cfg.truth, self._unit)
        else:
            ts = ts.replace(lagged=jnp.reshape(ts.lagged, (1,)))
        for r in range(1, self.robots):  # the others' start readings, in order
            v = _noisy(keys[r - 1], true[r - 1], params).astype(value.dtype)
            sbl = inverse.recompute_unchecked(inverse.record_unchecked(sbl, pos[r], v))
            hit = cell_mask(pos[r], cfg.shape)
            visited, measured = visited | hit, jnp.where(hit, v, measured)
            readings.append(v)
        state = EnvState(
            scenario=scen,
            pos=pos,
            visited=visited,
            measured=measured,
            reading=jnp.stack(readings),
            sbl=sbl,
            error=self._error(scen, sbl.post),
            t=jnp.zeros((), jnp.int32),
            ep_return=jnp.zeros((), scen.f.dtype),
            truth=ts,
        )
        return self.get_obs(state), state

    def step(self, key: jax.Array, state: EnvState, actions, params: EnvParams | None = None):
        """One team step (the module's rules): ``actions`` ``(R,)`` in ``{0: +x, 1: -x, 2: +y, 3: -y}``, checked
        when concrete (a wrong shape or value is a ``ValueError`` naming the robot). Returns ``(obs, state,
        reward, terminated, truncated, info)`` as :meth:`GasSourceEnv.step`."""
        params = self.default_params if params is None else _check_params(params)
        return self._step(key, state, check_actions(actions, self.robots), params)

    def _moves(self, state, actions):
        """``(pos, left, blocked)`` ``(R, 2)``, ``(R,)``, ``(R,)`` after the moves, resolved in order."""
        robots = jnp.arange(self.robots)
        target = state.pos + jnp.asarray(MOVES)[actions]
        left = leaving_moves(state, self.config.shape)[robots, actions]
        pos, blocked = state.pos, []
        for r in range(self.robots):
            held = jnp.any(jnp.all(pos == target[r], -1) & (robots != r))
            pos = pos.at[r].set(jnp.where(left[r] | held, state.pos[r], target[r]))
            blocked.append(held & ~left[r])
        return pos, left, jnp.stack(blocked)

    @functools.partial(jax.jit, static_argnums=0)
    def _step(self, key, state, actions, params):
        cfg = self.config
        k_meas, k_reset = jax.random.split(key)
        invalid = (actions < 0) | (actions >= NUM_ACTIONS) | (actions != jnp.round(actions))
        actions = jnp.clip(jnp.round(actions), 0, NUM_ACTIONS - 1).astype(jnp.int32)
        pos, left, blocked = self._moves(state, actions)

        # The readings, in order: each one rank-one update of the shared posterior and one reward term.
        scen, sbl, ts, error = state.scenario, state.sbl, state.truth, state.error
        visited, measured, readings, rewards = state.visited, state.measured, [], []
        keys = [k_meas if r == 0 else jax.random.fold_in(k_meas, r + 1) for r in range(self.robots)]
        if ts is None:
            true = scen.f[pos[:, 0], pos[:, 1]]
        else:  # the robots move and dwell together: one plume step, each sensor its own lag (as _measure's keys)
            truth_keys = jnp.stack([jax.random.fold_in(k, 1) for k in keys])
            ts, true = truth.measure_team(truth_keys, ts, scen, pos, cfg.truth, self._unit)
        for r in range(self.robots):
            reading = _noisy(keys[r], true[r], params)
            value = self._model_value(reading, state.reading[r])
            hit = cell_mask(pos[r], cfg.shape) & ~left[r]
            fresh = ~jnp.any(visited & hit)
            sbl = inverse.recompute_unchecked(inverse.record_unchecked(sbl, pos[r], value, valid=~left[r]))
            new_error = jnp.where(left[r], error, self._error(scen, sbl.post))
            info = StepInfo(value, fresh, scen.u[pos[r, 0], pos[r, 1]], error, new_error)
            reward = jnp.where(left[r], params.leave_penalty, self._reward.fn(info, params))
            rewards.append(reward.astype(state.ep_return.dtype))
            readings.append(jnp.where(left[r], state.reading[r], reading))
            error, visited, measured = new_error, visited | hit, jnp.where(hit, value, measured)
        robot_rewards = jnp.stack(rewards)
        reward = robot_rewards[0] if self.robots == 1 else jnp.sum(robot_rewards)
        t = state.t + 1
        any_left = jnp.any(left)
        terminated = any_left | jnp.all(visited)
        truncated = t >= cfg.t_max
        final = EnvState(
            scenario=scen,
            pos=pos,
            visited=visited,
            measured=measured,
            reading=jnp.stack(readings),
            sbl=sbl,
            error=error,
            t=t.astype(jnp.int32),
            ep_return=state.ep_return + reward,
            truth=ts,
        )
        obs, new_state, reward, terminated, truncated, out = self._end_step(
            k_reset, params, state, final, reward, terminated, truncated, any_left, jnp.any(invalid)
        )
        out.update(robot_rewards=robot_rewards, robots_left=left, blocked=blocked)
        return obs, new_state, reward, terminated, truncated, out


def make(config: EnvConfig) -> GasSourceEnv:
    """The environment for ``config``: :class:`GasSourceEnv` for one robot, :class:`TeamEnv` for a team."""
    return TeamEnv(config) if config.robots > 1 else GasSourceEnv(config)
