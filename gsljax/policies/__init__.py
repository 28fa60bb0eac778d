"""The non-learned policies: Random and Greedy (the paper's baselines), two planners on the robot's own
model (``lookahead``, ``infotaxis``; :mod:`gsljax.policies.planners`) and a source-knowing oracle.

A policy is a pure function ``policy(key, obs, state) -> action`` of one environment (``jax.vmap`` it
for a batch), with actions as in :mod:`gsljax.env` (0 = +x, 1 = -x, 2 = +y, 3 = -y). Build one with
:func:`make` (a name in :data:`POLICIES` and its options). Random, Greedy and the planners also
carry ``policy.scores(key, obs, state) -> (4,)``, their preference for each move (the action is the best
allowed one, ties broken at random: :func:`pick`), so that a caller can mask moves (:mod:`gsljax.field.mission`:
blocked cells).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from gsljax.env.core import EnvConfig
from gsljax.grid import MOVES
from gsljax.physics.obstacles import closed_faces, moves_between
from gsljax.policies import planners


def neighbours(pos, shape, floor=None):
    """``(4, 2)`` neighbour cells (clipped into the grid) and ``(4,)`` whether each move stays inside: on the
    grid and, with a ``floor`` (:class:`gsljax.physics.obstacles.Obstacles`), not through a wall or into a
    blocked cell."""
    target = pos[None, :] + MOVES
    inside = jnp.all((target >= 0) & (target < jnp.array(shape)), axis=-1)
    if floor is not None:
        inside = inside & ~closed_faces(floor)[:, pos[0], pos[1]]
    return jnp.clip(target, 0, jnp.array(shape) - 1), inside


def pick(key, allowed, score=None):
    """Argmax of ``score`` over allowed actions, ties broken uniformly at random; an allowed action scored
    ``-inf`` (a planner's move with no surviving plan) only where every allowed one is."""
    noise = jax.random.uniform(key, (4,))
    score = jnp.zeros(4) if score is None else score
    # Ties within a relative 1e-6 are broken by the noise; disallowed actions never win. The scale is the finite
    # scores' (an infinite one would make every ratio 0 or NaN).
    finite = allowed & jnp.isfinite(score)
    scale = jnp.maximum(jnp.max(jnp.abs(jnp.where(finite, score, 0.0))), 1e-30)
    ratio = jnp.where(finite, score / scale, -2.0)  # finite ratios lie in [-1, 1]
    total = jnp.where(allowed, ratio + 1e-6 * noise, -jnp.inf)
    return jnp.argmax(total).astype(jnp.int32)


def random_policy(config: EnvConfig, fallback: str = "any"):
    """The paper's Random agent: a uniformly random unvisited neighbour cell if there is one.

    Otherwise (every in-grid neighbour visited) it picks a uniformly random move among ``fallback``:
    ``"any"`` (default) all four, so at the border it may leave the grid and end the episode, or
    ``"inside"``, the in-grid neighbours only. ``"any"`` was chosen by measurement: with it the
    Greedy/Random ratios on 1000 evaluation episodes come out at the paper's (docs/inverse.md "Model choices").
    """
    if fallback not in ("any", "inside"):
        raise ValueError(f"fallback: must be 'any' or 'inside', got {fallback!r}")

    def _unvisited(state):
        cells, inside = neighbours(state.pos, config.shape, state.scenario.obstacles)
        return inside, inside & ~state.visited[cells[:, 0], cells[:, 1]]

    def policy(key, obs, state):
        inside, unvisited = _unvisited(state)
        otherwise = jnp.ones(4, bool) if fallback == "any" else inside
        allowed = jnp.where(jnp.any(unvisited), unvisited, otherwise)
        return pick(key, allowed)

    def scores(key, obs, state):
        # 1 for an unvisited in-grid neighbour, else 0: the best allowed move is a random unvisited one.
        return _unvisited(state)[1].astype(jnp.float32)

    policy.scores = scores
    return policy


def greedy_policy(config: EnvConfig, length: float = 1.0):
    """The benchmark of [18]: move towards the neighbouring region of highest uncertainty.

    The *region* of a neighbour cell ``n`` is a Gaussian window around it: its uncertainty is
    ``Σ_c h_c exp(-|c - n|² / (2 ℓ²))`` with ``h = Var(f)`` from the robot's current posterior and
    ``ℓ = length`` cells (cells off the grid contribute nothing). The move with the largest value
    wins; moves off the grid are never taken.

    Args:
        config: the environment's :class:`EnvConfig`.
        length: window length ``ℓ`` in cells, > 0 (1 chosen by measurement; see docs/inverse.md "Model choices").
    """
    window = window_scores(config, length)

    def scores(key, obs, state):
        del key, obs
        return window(state.sbl.post.f_var, state.pos, state.scenario.obstacles)

    return _best_allowed(config, scores)


def window_scores(config: EnvConfig, length: float = 1.0):
    """Greedy's criterion, ``fn(f_var, pos, floor) -> (4,)``: the uncertainty ``f_var`` ``(nx, ny)`` in the
    Gaussian window (``length`` cells) of each neighbour of ``pos`` (:func:`greedy_policy`; also the
    coordinated team's, :mod:`gsljax.policies.team`)."""
    if not float(length) > 0:
        raise ValueError(f"length: must be > 0, got {length!r}")
    nx, ny = config.shape
    kx, ky = planners.window_matrix(length, nx), planners.window_matrix(length, ny)
    reach = math.ceil(4 * length)  # a floor's window: cells within this many moves (weights down to e^-8)

    def window(f_var, pos, floor):
        cells, _ = neighbours(pos, config.shape)
        if floor is None:
            region = kx @ f_var @ ky  # separable Gaussian window, region[n] for every cell n
            return region[cells[:, 0], cells[:, 1]]
        # In a building the window follows the moves, not the straight line: a cell behind a wall is as far
        # as the way round through a door (Greedy is not drawn against a wall it cannot pass).
        d = moves_between(floor, cells, reach).astype(f_var.dtype)
        weight = jnp.where(d <= reach, jnp.exp(-(d * d) / (2.0 * length**2)), 0.0)
        return jnp.sum(weight * f_var, (-2, -1))

    return window


def _best_allowed(config: EnvConfig, scores):
    """``policy(key, obs, state)``: the best of ``scores`` among the moves that stay on the grid (:func:`pick`),
    carrying ``scores`` as ``policy.scores``."""

    def policy(key, obs, state):
        _, inside = neighbours(state.pos, config.shape, state.scenario.obstacles)
        return pick(key, inside, scores(key, obs, state))

    policy.scores = scores
    return policy


def _check_int(name: str, value, lo: int, hi: int | None = None) -> int:
    """``value`` as an int in ``lo..hi`` (no upper bound when ``hi`` is None), else a ``ValueError`` naming it."""
    ok = not isinstance(value, bool) and isinstance(value, int | np.integer) and value >= lo
    if not ok or (hi is not None and value > hi):
        span = f"in {lo}..{hi}" if hi is not None else f">= {lo}"
        raise ValueError(f"{name}: must be an integer {span}, got {value!r}")
    return int(value)


def oracle_policy(config: EnvConfig):
    """A sanity reference that knows the true sources: walk to the nearest unsampled source cell.

    Distances are in moves (Manhattan); the step reduces the larger of the two coordinate gaps. Once
    every source cell has been sampled it behaves like :func:`random_policy` that stays on the grid.
    """
    fallback = random_policy(config, fallback="inside")

    def policy(key, obs, state):
        scen = state.scenario
        n = scen.source_cells.shape[0]
        live = (jnp.arange(n) < scen.n_sources) & ~state.visited[scen.source_cells[:, 0], scen.source_cells[:, 1]]
        gap = scen.source_cells - state.pos[None, :]
        dist = jnp.where(live, jnp.abs(gap).sum(-1), jnp.iinfo(jnp.int32).max)
        g = gap[jnp.argmin(dist)]
        along_x = jnp.abs(g[0]) >= jnp.abs(g[1])
        toward = jnp.where(along_x, jnp.where(g[0] > 0, 0, 1), jnp.where(g[1] > 0, 2, 3)).astype(jnp.int32)
        _, inside = neighbours(state.pos, config.shape, scen.obstacles)  # a wall in the way: a random open move
        return jnp.where(jnp.any(live) & inside[toward], toward, fallback(key, obs, state))

    return policy


def plan_options(config: EnvConfig, horizon, criterion: str, beam, length, most: int = 8):
    """A planner's options checked: ``(horizon, beam, window)``, the ``window`` criterion's
    :func:`gsljax.policies.planners.window_matrix` pair for ``config``'s grid. ``ValueError`` naming the bad one."""
    horizon = _check_int("horizon", horizon, 1, most)
    if criterion not in planners.CRITERIA:
        raise ValueError(f"criterion: must be one of {planners.CRITERIA}, got {criterion!r}")
    beam = _check_int("beam", beam, 4)
    if not float(length) > 0:
        raise ValueError(f"length: must be > 0, got {length!r}")
    nx, ny = config.shape
    return horizon, beam, (planners.window_matrix(length, nx), planners.window_matrix(length, ny))


def lookahead_policy(
    config: EnvConfig, horizon: int = 3, criterion: str = "var_f", beam: int = 256, length: float = 1.0
):
    """Receding-horizon planning on the robot's model: the first move of the best ``horizon``-move sequence.

    Each sequence is scored exactly for the current ``γ`` by rank-one downdates of the posterior covariance
    (:func:`gsljax.policies.planners.tree_scores`; docs/model.md §5g): the sum over its measurements of ``criterion``
    — ``"var_f"`` the drop of total ``Var(f)``, ``"window"`` Greedy's windowed uncertainty of each cell
    entered (``horizon=1`` is Greedy), ``"var_u"`` the drop of ``Var(u)`` weighted by the source belief.
    Every sequence is scored while ``4^horizon ≤ beam`` (exhaustive), otherwise a beam of ``beam`` partial
    sequences per level. Sequences never leave the grid nor cross a floor's walls; they may revisit cells (a
    repeat measurement scores what it still teaches). Replanned every step.

    Args:
        config: the environment's :class:`EnvConfig`.
        horizon: moves per planned sequence, 1 … 8.
        criterion: a name in :data:`gsljax.policies.planners.CRITERIA`.
        beam: most partial sequences kept per level, ≥ 4.
        length: the ``window`` criterion's region length in cells (Greedy's ``ℓ``), > 0.
    """
    horizon, beam, window = plan_options(config, horizon, criterion, beam, length)

    def scores(key, obs, state):
        del key, obs
        floor = state.scenario.obstacles  # sequences through the walls are never scored
        return planners.tree_scores(
            state.sbl, state.pos, config.shape, horizon, criterion, beam=beam, window=window, floor=floor
        )

    return _best_allowed(config, scores)  # the -inf of a move off the grid is never allowed


def infotaxis_policy(config: EnvConfig, quadrature: int = 5):
    """Infotaxis on the SBL posterior: the move whose measurement most lowers the expected entropy of the
    source belief ``π ∝ E[max(u, 0)]`` (:func:`gsljax.policies.planners.expected_entropy_drop`; docs/model.md §5g).

    One step ahead, as Vergassola et al.'s infotaxis: for each neighbour cell the reading is predicted by the
    posterior, ``y ~ N(f̂_c, h_c + 1/τm)``, and ``E_y[H(π | y)]`` is Gauss–Hermite quadrature with
    ``quadrature`` nodes over it (no sampling). Never off the grid.
    """
    nodes, weights = np.polynomial.hermite_e.hermegauss(_check_int("quadrature", quadrature, 1, 32))
    weights = weights / weights.sum()

    def scores(key, obs, state):
        del key, obs
        cells, _ = neighbours(state.pos, config.shape)
        return planners.expected_entropy_drop(state.sbl, cells, nodes, weights)

    return _best_allowed(config, scores)


POLICIES = {
    "random": random_policy,
    "greedy": greedy_policy,
    "oracle": oracle_policy,
    "lookahead": lookahead_policy,
    "infotaxis": infotaxis_policy,
}
_BUILT_IN = dict(POLICIES)  # a policy registered by a user is never stored (its code is not gsljax's)


def make(name: str, config: EnvConfig, **options):
    """Builds the policy ``name`` for an environment configured by ``config``.

    Example:
        >>> import jax
        >>> from gsljax import policies
        >>> from gsljax.env import EnvConfig, GasSourceEnv
        >>> from gsljax.physics.scenario import ScenarioConfig
        >>> env = GasSourceEnv(EnvConfig(ScenarioConfig(shape=(6, 5), border=1), observation="compact"))
        >>> obs, state = env.reset(jax.random.PRNGKey(0))
        >>> int(policies.make("greedy", env.config)(jax.random.PRNGKey(1), obs, state)) in range(4)
        True
    """
    if name not in POLICIES:
        raise ValueError(f"policy: unknown policy {name!r}; choose one of {sorted(POLICIES)}")
    if not isinstance(config, EnvConfig):
        raise ValueError(f"config: expected an EnvConfig, got {type(config).__name__}")
    try:
        return _make(name, config, tuple(sorted(options.items())))
    except TypeError as err:  # an unhashable option: build it afresh
        if "unhashable" not in str(err):
            raise
        return POLICIES[name](config, **options)


@functools.cache
def _make(name, config, options):
    # One function object per (policy, config, options): jitted rollouts of it are compiled once. Its
    # program_key says all it computes, so gsljax.cache may store programs built on it.
    fn = POLICIES[name](config, **dict(options))
    if POLICIES[name] is _BUILT_IN.get(name):
        fn.program_key = repr((name, config, options))
    return fn
