"""Random gas dispersion scenarios: sources, wind, true concentration and start cell (paper Sec. V-A)."""

from __future__ import annotations

import dataclasses
import functools
import math

import flax.struct
import jax
import jax.numpy as jnp

from gsljax.config import convert_fields
from gsljax.grid import MAX_WIND, MOVES, Boundary, check_shape
from gsljax.physics import forward, obstacles

# The largest source strength a scenario may have: the environment's model measures in units of it, and
# float32 carries units up to ~2.6e15 (gsljax.inverse.banded.scale_range) with the concentrations a few times larger.
MAX_STRENGTH = 1e12


# The most a uniform unit source may be amplified, max_c (A⁻¹ 1)_c, for any wind the scenarios draw. All
# Dirichlet sides: 16 on 14 x 14 at any wind; two walls: 336 at wind 2. Three walls trap the gas against
# the wind (1e5 at wind 0.5, 6e8 at wind 1 on 14 x 14): the forward solve itself goes wrong in float32
# there, and the inverse model turns non-finite in float32 and float64 alike
# (benchmarks/history/2026-12-22-results-log.md, "Walls").
MAX_AMPLIFICATION = 1e3
# The strongest wind component of the "rooms" layout: a uniform wind drives the gas against the walls of a room
# whose doors lie upwind. Measured (float64, dense) over 150 sampled floors on 14 x 14 at the four corner winds
# of each bound: the largest amplification max_c (A⁻¹ 1)_c was 315 at 0.2 (p99 260, median 68), 860 at 0.3,
# 5900 at 0.5 and 1.7e6 at 1 (open area at 1: 9).
ROOMS_MAX_WIND = 0.2


@functools.lru_cache(maxsize=64)
def amplification(shape: tuple[int, int], boundary: Boundary, max_wind: float) -> float:
    """``max_c (A⁻¹ 1)_c`` over winds on an 11 x 11 grid of ``[-max_wind, max_wind]²`` (float64, dense):
    how far the steady state amplifies a uniform source; 16 or so with no walls."""
    import numpy as np

    best = 0.0
    for wx in np.linspace(-max_wind, max_wind, 11):
        for wy in np.linspace(-max_wind, max_wind, 11):
            a = forward.operator_dense(np.array([wx, wy]), shape, boundary=boundary)
            best = max(best, float(np.linalg.solve(a, np.ones(a.shape[0])).max()))
    return best


@dataclasses.dataclass(frozen=True)
class ScenarioConfig:
    """Distribution of scenarios (docs/model.md §3; defaults are the paper's).

    Attributes:
        shape: grid ``(nx, ny)``.
        min_sources, max_sources: the number of sources is uniform on ``{min..max}``.
        border: sources avoid a border of this many cells (paper: 2).
        min_strength, max_strength: source strengths are uniform on this interval.
        max_wind: each wind component is uniform on ``[-max_wind, max_wind]`` (``<= 2``).
        boundary: ``"dirichlet"`` or a mapping of sides to ``"neumann"`` (see :class:`gsljax.grid.Boundary`).
        layout: the floor: ``"open"`` (the paper's: no obstacles) or ``"rooms"`` (four rooms of random sizes,
            two doors each: :func:`gsljax.physics.obstacles.rooms`; each side at least 4 cells); the scenario's
            field has its walls (docs/model.md §2).
    """

    shape: tuple[int, int] = (14, 14)
    min_sources: int = 1
    max_sources: int = 5
    border: int = 2
    min_strength: float = 0.1
    max_strength: float = 1.0
    max_wind: float = 1.0
    boundary: object = "dirichlet"
    layout: str = "open"

    def __post_init__(self):
        convert_fields(self, at_least={"min_sources": 0, "max_sources": 0, "border": 0})
        object.__setattr__(self, "shape", check_shape(self.shape))
        object.__setattr__(self, "boundary", Boundary.parse(self.boundary))
        nx, ny = self.shape
        if not 1 <= self.min_sources <= self.max_sources:
            raise ValueError(
                f"ScenarioConfig: need 1 <= min_sources <= max_sources, got {self.min_sources}, {self.max_sources}"
            )
        free = (nx - 2 * self.border) * (ny - 2 * self.border)
        if nx - 2 * self.border < 1 or ny - 2 * self.border < 1 or free < self.max_sources:
            raise ValueError(
                f"ScenarioConfig: a border of {self.border} on a {nx}x{ny} grid leaves {max(free, 0)} cells "
                f"for {self.max_sources} distinct sources"
            )
        if not (math.isfinite(self.max_strength) and self.max_strength <= MAX_STRENGTH):
            raise ValueError(
                f"ScenarioConfig.max_strength: must be finite and <= {MAX_STRENGTH:g} (the environment's model "
                f"measures in units of it), got {self.max_strength!r}"
            )
        if not 0 < self.min_strength <= self.max_strength:
            raise ValueError(
                f"ScenarioConfig: need 0 < min_strength <= max_strength, got {self.min_strength}, {self.max_strength}"
            )
        if self.layout != "open" and self.layout not in obstacles.LAYOUTS:
            raise ValueError(
                f"ScenarioConfig.layout: unknown layout {self.layout!r}; choose 'open' or one of "
                f"{sorted(obstacles.LAYOUTS)}"
            )
        if self.layout == "rooms" and self.max_wind > ROOMS_MAX_WIND:
            raise ValueError(
                f"ScenarioConfig.max_wind: at most {ROOMS_MAX_WIND:g} with layout 'rooms' (a uniform wind drives the "
                "gas against a room's walls: at 0.2 the worst of 150 floors amplifies a uniform source 315 x, at 0.5 "
                f"5900 x, beyond what the model resolves; indoors the drift is weak), got {self.max_wind:g}; "
                "configs/rooms.yaml sets both"
            )
        if self.layout == "rooms" and min(nx, ny) < 4:
            raise ValueError(f"ScenarioConfig.layout: 'rooms' needs at least 4 cells a side, got a {nx}x{ny} grid")
        walls = self.boundary.x_lo + self.boundary.x_hi + self.boundary.y_lo + self.boundary.y_hi
        if self.layout != "open" and walls >= 3:
            raise ValueError(
                f"ScenarioConfig.layout: {self.layout!r} inside three zero-flux sides traps the gas in the rooms "
                "away from the open side; open a side"
            )
        if not 0 <= self.max_wind <= MAX_WIND:
            raise ValueError(f"ScenarioConfig.max_wind: must be in [0, {MAX_WIND}], got {self.max_wind}")
        b = self.boundary
        if b.x_lo + b.x_hi + b.y_lo + b.y_hi >= 3:  # fewer walls stay far below the limit (see above)
            k = amplification(self.shape, b, float(self.max_wind))
            if k > MAX_AMPLIFICATION:
                walls = ", ".join(n for n in ("x_lo", "x_hi", "y_lo", "y_hi") if getattr(b, n))
                raise ValueError(
                    f"ScenarioConfig.boundary: zero-flux walls on {walls} with winds up to {self.max_wind:g} trap "
                    f"the gas (the steady state reaches {k:.2g} x a uniform source, more than the "
                    f"{MAX_AMPLIFICATION:g} the model can resolve); open a side or lower max_wind"
                )


@flax.struct.dataclass
class Scenario:
    """One scenario (or a batch along leading dims).

    Attributes:
        u: ``(..., nx, ny)`` true source strengths.
        f: ``(..., nx, ny)`` true concentration, ``A f = u``.
        wind: ``(..., 2)`` wind ``(vx, vy)``.
        start: ``(..., 2)`` int32 start cell ``(x, y)``.
        source_cells: ``(..., max_sources, 2)`` int32 source cells; rows past ``n_sources`` are padding.
        n_sources: ``(...)`` int32 number of sources.
        obstacles: the walls and blocked cells of the floor (:class:`gsljax.physics.obstacles.Obstacles`);
            ``None`` in the open layout.
    """

    u: jax.Array
    f: jax.Array
    wind: jax.Array
    start: jax.Array
    source_cells: jax.Array
    n_sources: jax.Array
    obstacles: obstacles.Obstacles | None = None


def sample_sources(key: jax.Array, config: ScenarioConfig):
    """Source map ``u`` ``(nx, ny)``, padded source cells and their count (distinct cells)."""
    nx, ny = config.shape
    b = config.border
    k_n, k_cell, k_s = jax.random.split(key, 3)
    n = jax.random.randint(k_n, (), config.min_sources, config.max_sources + 1)
    wx, wy = nx - 2 * b, ny - 2 * b
    flat = jax.random.choice(k_cell, wx * wy, (config.max_sources,), replace=False)
    cells = jnp.stack([flat // wy + b, flat % wy + b], -1).astype(jnp.int32)
    strength = jax.random.uniform(k_s, (config.max_sources,), minval=config.min_strength, maxval=config.max_strength)
    used = jnp.arange(config.max_sources) < n
    u = jnp.zeros(config.shape).at[cells[:, 0], cells[:, 1]].add(jnp.where(used, strength, 0.0))
    return u, cells, n


@functools.partial(jax.jit, static_argnames=("config",))
def sample_unchecked(key, config):
    """:func:`sample` without the checks (traced callers: the environment's reset)."""
    k_src, k_wind, k_start = jax.random.split(key, 3)
    u, cells, n = sample_sources(k_src, config)
    wind = jax.random.uniform(k_wind, (2,), minval=-config.max_wind, maxval=config.max_wind)
    nx, ny = config.shape
    start = jnp.stack(
        [
            jax.random.randint(k_start, (), 0, nx),
            jax.random.randint(jax.random.fold_in(k_start, 1), (), 0, ny),
        ]
    ).astype(jnp.int32)
    floor = None
    if config.layout != "open":  # no layout blocks a cell yet: the sources and the start may lie anywhere
        floor = obstacles.LAYOUTS[config.layout](jax.random.fold_in(key, 7), config.shape)
    f = forward.solve_unchecked(u, wind, config.boundary, floor)
    return Scenario(
        u=u, f=f, wind=wind, start=start, source_cells=cells, n_sources=n.astype(jnp.int32), obstacles=floor
    )


def sample(key: jax.Array, config: ScenarioConfig = ScenarioConfig()) -> Scenario:
    """Draws one scenario: ``n_s ~ U{min..max}`` distinct sources in the interior, strengths, wind, start.

    Pure and key-first; ``jax.vmap(sample, in_axes=(0, None))(keys, config)`` draws a batch.

    Args:
        key: a ``jax.random`` key.
        config: :class:`ScenarioConfig` (static).

    Returns:
        :class:`Scenario`.

    Example:
        >>> import jax
        >>> s = sample(jax.random.PRNGKey(0))
        >>> s.u.shape, s.f.shape, bool((s.f >= 0).all())
        ((14, 14), (14, 14), True)
    """
    if not isinstance(config, ScenarioConfig):
        raise ValueError(f"config: expected a ScenarioConfig, got {type(config).__name__}")
    return sample_unchecked(key, config)


def random_walk(key: jax.Array, start: jax.Array, steps: int, shape: tuple[int, int]) -> jax.Array:
    """A measurement path of ``steps`` cells: a random walk from ``start`` that reflects off the border.

    For offline studies of the inverse model (and the defaults sweep); not the paper's Random agent,
    which prefers unvisited neighbours.

    Args:
        key: a ``jax.random`` key.
        start: ``(2,)`` int start cell.
        steps: path length ``T >= 1`` (static).
        shape: grid ``(nx, ny)`` (static).

    Returns:
        ``(T, 2)`` int32 cells, ``path[0] == start``.
    """

    def step(pos, k):
        move = jnp.asarray(MOVES)[k]
        nxt = pos + move
        nxt = jnp.where((nxt < 0) | (nxt >= jnp.array(shape)), pos - move, nxt)
        return nxt, nxt

    start = jnp.asarray(start, jnp.int32)
    _, path = jax.lax.scan(step, start, jax.random.randint(key, (steps - 1,), 0, 4))
    return jnp.concatenate([start[None], path], 0)
