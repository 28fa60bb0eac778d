"""Team baselines for :class:`gsljax.env.TeamEnv`: ``policy(key, obs, state) -> (R,)`` moves of one team.

- :func:`per_robot`: any one-robot policy (:data:`gsljax.policies.POLICIES`) run by every robot on its own view
  of the shared posterior (:func:`gsljax.env.team.robot_state`): ``greedy``, ``random``, ``lookahead``, … — the
  robots do not coordinate (two may head for the same region; the environment's collision rule holds one back).
- :func:`coordinated_greedy_policy`: robots choose in turn, each by Greedy's criterion on the posterior
  conditioned on the earlier robots' planned readings — exact rank-one downdates of the covariance (for a fixed
  ``γ`` it does not depend on the values read; docs/model.md §5g), no sampling — and never into a cell another
  robot holds or has claimed.
- :func:`joint_lookahead_policy`: the lookahead planner over joint moves: the best plan of ``H`` team steps by a
  beam search robot by robot, every reading scored exactly on the posterior after the plan's earlier ones.
- :func:`sweep_policy`: the area split into ``R`` strips along ``x``; each robot walks to the nearest unvisited
  cell of its own strip.

Build one with :func:`make` (a name in :data:`TEAM_POLICIES`, or any one-robot policy's name, run per robot).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from gsljax import policies
from gsljax.env.core import EnvConfig
from gsljax.env.team import robot_state
from gsljax.policies import neighbours, pick, planners


def robot_keys(key, robots: int) -> jax.Array:
    """``(R, 2)``: each robot's key; one robot's is ``key`` itself (a team of one acts as the policy alone)."""
    return key[None] if robots == 1 else jax.random.split(key, robots)


def per_robot(policy):
    """The team policy of a one-robot ``policy``: robot ``r`` acts on its observation ``obs[r]`` and its view
    :func:`robot_state` of the shared state, with its own key (one robot: ``key`` itself, so a team of one acts
    as the policy alone)."""

    def team(key, obs, state):
        n = state.pos.shape[0]
        keys = robot_keys(key, n)

        def one(k, o, r):
            return policy(k, o, robot_state(state, r))

        return jax.vmap(one)(keys, obs, jnp.arange(n)).astype(jnp.int32)

    return team


def coordinated_greedy_policy(config: EnvConfig, length: float = 1.0):
    """Greedy for a team, coordinated: robot 0 takes Greedy's move on the posterior; robot ``r`` takes Greedy's
    move on the posterior conditioned on the readings robots ``0 … r-1`` plan (their target cells; a robot that
    cannot move plans a reading where it stands), ``Var(f) ← Var(f) − β w²`` per planned reading, exact for the
    current ``γ``. A move into a cell another robot holds (a later robot, where it stands) or has claimed (an
    earlier one, its target) is never taken while another move is allowed. One robot: Greedy itself.

    Args:
        config: the team environment's :class:`EnvConfig`.
        length: Greedy's window length ``ℓ`` in cells, > 0.
    """
    window = policies.window_scores(config, length)

    def policy(key, obs, state):
        del obs
        n = state.pos.shape[0]
        keys = robot_keys(key, n)
        sbl, floor = state.sbl, state.scenario.obstacles
        # The columns Σ e_c of every cell a robot may read next: its 4 neighbours and its own cell.
        near = jax.vmap(lambda p: neighbours(p, config.shape, floor))(state.pos)
        cells = jnp.concatenate([near[0], state.pos[:, None, :]], 1)  # (R, 5, 2)
        cols = planners.columns(sbl, cells.reshape(-1, 2))
        h, held, actions = sbl.post.f_var, state.pos, []
        for r in range(n):
            inside = near[1][r]
            taken = jnp.any(jnp.all(cells[r, :4, None, :] == held[None], -1) & (jnp.arange(n) != r), -1)
            free = inside & ~taken
            a = pick(keys[r], jnp.where(jnp.any(free), free, inside), window(h, state.pos[r], floor))
            moves = free[a]
            j = r * 5 + jnp.where(moves, a, 4)
            cell = cells[r, jnp.where(moves, a, 4)]
            cols, h = planners.plan_reading(sbl, cols, h, j, cell)
            held = held.at[r].set(jnp.where(moves, cell, state.pos[r]))
            actions.append(a)
        return jnp.stack(actions).astype(jnp.int32)

    return policy


def joint_lookahead_policy(
    config: EnvConfig, horizon: int = 2, criterion: str = "var_f", beam: int = 64, length: float = 1.0
):
    """The lookahead planner for a team: the first team step of the best plan of ``horizon`` joint team steps,
    replanned every step (:func:`gsljax.policies.planners.team_tree`). A plan's readings are scored in the order
    the environment takes them (robot 0 first in every team step), each exactly on the posterior after the plan's
    earlier ones (``γ`` fixed; docs/model.md §5g, §11); plans never leave the grid, cross a wall or move a robot
    into a cell another holds, so the first team step is executed as planned. The search keeps the ``beam`` best
    partial plans per robot's move (``horizon · R`` levels). One robot: ``lookahead`` with the same options.

    Args:
        config: the team environment's :class:`EnvConfig`.
        horizon: team steps per plan, 1 … 4.
        criterion: a name in :data:`gsljax.policies.planners.CRITERIA` (what a planned reading scores).
        beam: most partial plans kept per level, ≥ 4.
        length: the ``window`` criterion's region length in cells, > 0.
    """
    horizon, beam, window = policies.plan_options(config, horizon, criterion, beam, length, most=4)

    def policy(key, obs, state):
        del obs
        floor = state.scenario.obstacles
        first, score = planners.team_tree(state.sbl, state.pos, config.shape, horizon, criterion, beam=beam,
                                          window=window, floor=floor)  # fmt: skip
        # No feasible plan (every robot boxed in): each robot a random move inside (the environment holds it).
        keys = robot_keys(key, state.pos.shape[0])
        inside = jax.vmap(lambda p: neighbours(p, config.shape, floor)[1])(state.pos)
        fallback = jax.vmap(lambda k, ok: pick(k, ok))(keys, inside)
        return jnp.where(jnp.isfinite(score), first, fallback).astype(jnp.int32)

    return policy


def sweep_policy(config: EnvConfig):
    """A split-area sweep: robot ``r`` of ``R`` covers the strip ``x ∈ [r·nx/R, (r+1)·nx/R)``, walking to its
    strip's nearest unvisited cell (Manhattan; the larger gap first, ties toward lower ``x`` then ``y``); once its
    strip is visited, or where a wall is in the way, a random move that stays inside. Model-free: the coverage a
    team gets with no model at all."""
    nx, ny = config.shape
    fallback = policies.random_policy(config, fallback="inside")
    xs, ys = jnp.meshgrid(jnp.arange(nx), jnp.arange(ny), indexing="ij")

    def policy(key, obs, state):
        n = state.pos.shape[0]
        keys = robot_keys(key, n)
        lo = (jnp.arange(n) * nx) // n
        hi = ((jnp.arange(n) + 1) * nx) // n

        def one(k, o, r):
            view = robot_state(state, r)
            pos = view.pos
            mine = (xs >= lo[r]) & (xs < hi[r]) & ~state.visited
            dist = jnp.abs(xs - pos[0]) + jnp.abs(ys - pos[1])
            order = dist * (nx * ny) + xs * ny + ys
            flat = jnp.argmin(jnp.where(mine, order, jnp.iinfo(jnp.int32).max).reshape(-1))
            g = jnp.stack([flat // ny, flat % ny]) - pos
            along_x = jnp.abs(g[0]) >= jnp.abs(g[1])
            toward = jnp.where(along_x, jnp.where(g[0] > 0, 0, 1), jnp.where(g[1] > 0, 2, 3)).astype(jnp.int32)
            _, inside = neighbours(pos, config.shape, state.scenario.obstacles)
            return jnp.where(jnp.any(mine) & inside[toward], toward, fallback(k, o, view))

        return jax.vmap(one)(keys, obs, jnp.arange(n)).astype(jnp.int32)

    return policy


TEAM_POLICIES = {
    "coordinated_greedy": coordinated_greedy_policy,
    "joint_lookahead": joint_lookahead_policy,
    "sweep": sweep_policy,
}
"""The team-only policies; any name of :data:`gsljax.policies.POLICIES` is also a team policy, run per robot."""


def names() -> list[str]:
    """Every name :func:`make` builds."""
    return sorted(set(TEAM_POLICIES) | set(policies.POLICIES))


def make(name: str, config: EnvConfig, **options):
    """The team policy ``name`` for ``config`` (a :data:`TEAM_POLICIES` name, or a one-robot policy's run
    :func:`per_robot`), one function object per (name, config, options), with a ``program_key``."""
    if name not in TEAM_POLICIES and name not in policies.POLICIES:
        raise ValueError(f"policy: unknown team policy {name!r}; choose one of {names()}")
    if not isinstance(config, EnvConfig):
        raise ValueError(f"config: expected an EnvConfig, got {type(config).__name__}")
    return _make(name, config, tuple(sorted(options.items())))


def baseline(name: str, config: EnvConfig, **options):
    """The baseline ``name`` for ``config``'s environment: :func:`gsljax.policies.make`'s for one robot, :func:`make`'s
    for a team (what the trainer's evaluations score an agent against)."""
    if config.robots == 1:
        return policies.make(name, config, **options)
    return make(name, config, **options)


@functools.cache
def _make(name, config, options):
    if name in TEAM_POLICIES:
        fn = TEAM_POLICIES[name](config, **dict(options))
        fn.program_key = repr(("team", name, config, options))
        return fn
    one = policies.make(name, config, **dict(options))
    fn = per_robot(one)
    if getattr(one, "program_key", None) is not None:  # a user's registered policy has none: never stored
        fn.program_key = repr(("team", one.program_key))
    return fn
