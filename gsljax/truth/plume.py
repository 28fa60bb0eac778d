"""A time-varying filament plume: gas released as filaments that hop on the (truth's) grid with the wind's drift
and diffusion under a meandering wind; its time-mean is the steady model's field (docs/model.md §10)."""

from __future__ import annotations

import math

import flax.struct
import jax
import jax.numpy as jnp

from gsljax.grid import MOVES, Boundary
from gsljax.truth.config import _V_LIMIT, TruthConfig
from gsljax.truth.mismatch import Mismatch, rotate, true_wind_and_sources


@flax.struct.dataclass
class Plume:
    """The filament plume: ``cells`` ``(P, 2)`` int32 on the truth's grid, ``mass`` ``(P,)`` (0: none),
    ``theta`` the wind's meander angle, ``wind`` the true mean wind (the truth grid's model wind), ``n``
    steps so far, ``source`` ``(P, 2)`` the robot-grid cell of each slot's source, ``rate`` ``(P,)`` its mass
    per release, ``walls`` ``(4,)`` every wall the filaments stop at (the scenarios' and the unknown ones)."""

    cells: jax.Array
    mass: jax.Array
    theta: jax.Array
    wind: jax.Array
    n: jax.Array
    source: jax.Array
    rate: jax.Array
    walls: jax.Array


def _hop(key, plume: Plume, m: Mismatch, cfg: TruthConfig, fine_shape):
    """One filament step of ``time_step()``: each filament hops to a neighbour with probability
    ``dt k² ρ (1 ± v/2)`` (the truth grid's operator as a generator, docs/model.md §10), stays otherwise (and
    where a wall stops it), and is absorbed where it leaves an open side; every ``release_every`` steps each
    source releases one filament (into its slot ring: the oldest filament of that source is dropped)."""
    dt, k = cfg.time_step(), cfg.refine
    k_hop, k_theta = jax.random.split(key)
    keep = math.exp(-dt / cfg.meander_time)
    sigma = math.radians(cfg.meander)
    theta = plume.theta * keep + sigma * math.sqrt(1 - keep**2) * jax.random.normal(k_theta, (), plume.mass.dtype)
    v = jnp.clip(rotate(plume.wind, theta), -_V_LIMIT, _V_LIMIT)
    rate = dt * k**2 * m.ratio
    p = rate * jnp.stack([1 + v[0] / 2, 1 - v[0] / 2, 1 + v[1] / 2, 1 - v[1] / 2])  # MOVES: +x, -x, +y, -y
    r = jax.random.uniform(k_hop, plume.mass.shape, plume.mass.dtype)
    move = jnp.sum(r[:, None] >= jnp.cumsum(p)[None, :], -1)  # 0..3: that move, 4: stay
    step = jnp.concatenate([jnp.asarray(MOVES, jnp.int32), jnp.zeros((1, 2), jnp.int32)])[move]
    target = plume.cells + step
    out_lo, out_hi = target < 0, target >= jnp.array(fine_shape)
    crossed = jnp.stack([out_lo[:, 0], out_hi[:, 0], out_lo[:, 1], out_hi[:, 1]], -1)  # x_lo, x_hi, y_lo, y_hi
    blocked = jnp.any(crossed & plume.walls[None, :], -1)
    absorbed = jnp.any(crossed, -1) & ~blocked
    cells = jnp.where((blocked | absorbed)[:, None], plume.cells, target)
    mass = jnp.where(absorbed, 0.0, plume.mass)
    n = plume.n + 1
    cells, mass = _release(plume.replace(cells=cells, mass=mass, n=n), cfg)
    return plume.replace(cells=cells, mass=mass, theta=theta, n=n)


def _release(plume: Plume, cfg: TruthConfig):
    """Where step ``n`` is a release, slot ``(n / release_every) mod S`` of every source gets a filament of
    mass ``rate`` at one of its ``k × k`` fine cells (cycling, so each gets an equal share)."""
    k, slots = cfg.refine, cfg.slots()
    release = (plume.n % cfg.release_every) == 0
    count = plume.n // cfg.release_every
    new = release & ((jnp.arange(plume.mass.shape[0]) % slots) == count % slots)
    sub = count % (k * k)
    at = plume.source * k + jnp.stack([sub // k, sub % k])[None, :]
    return jnp.where(new[:, None], at, plume.cells), jnp.where(new, plume.rate, plume.mass)


def concentration(plume: Plume, cell, k: int) -> jax.Array:
    """The plume's concentration at the robot's cell centre: ``k²`` × the filament mass of the fine cell there
    (the mean of the four around it for even ``k``, as :func:`at_centres`)."""
    lo = (k - 1) // 2
    base = jnp.asarray(cell, jnp.int32) * k + lo
    d = plume.cells - base[None, :]
    if k % 2 == 1:
        return k**2 * jnp.sum(jnp.where(jnp.all(d == 0, -1), plume.mass, 0.0))
    return k**2 * jnp.sum(jnp.where(jnp.all((d >= 0) & (d <= 1), -1), plume.mass, 0.0)) / 4


def concentration_at(plume: Plume, cell, k: int) -> jax.Array:
    """:func:`concentration` at ``cell`` ``(2,)``, or ``(R,)`` at each of a team's cells ``(R, 2)``."""
    if jnp.ndim(cell) == 2:
        return jax.vmap(lambda c: concentration(plume, c, k))(cell)
    return concentration(plume, cell, k)


def advance(key, plume: Plume, m: Mismatch, cfg: TruthConfig, shape, steps: int) -> Plume:
    """``steps`` filament steps (a scan) on the truth grid of the robot's ``shape``."""
    if steps == 0:
        return plume
    fine = (shape[0] * cfg.refine, shape[1] * cfg.refine)
    return jax.lax.scan(lambda p, kk: (_hop(kk, p, m, cfg, fine), None), plume, jax.random.split(key, steps))[0]


def read_plume(key, plume: Plume, m: Mismatch, cell, cfg: TruthConfig, shape):
    """``(plume, c)``: the plume after a move (``move_time``) and the concentration ``c`` at ``cell`` then,
    or its mean over the ``dwell`` that follows. ``cell`` ``(2,)``, or ``(R, 2)`` a team's cells (the robots
    move and dwell together: one plume, ``c`` ``(R,)``)."""
    k_move, k_dwell = jax.random.split(key)
    plume = advance(k_move, plume, m, cfg, shape, cfg.steps(cfg.move_time))
    n_dwell = cfg.steps(cfg.dwell)

    if n_dwell == 0:
        return plume, concentration_at(plume, cell, cfg.refine)
    fine = (shape[0] * cfg.refine, shape[1] * cfg.refine)

    def one(p, kk):
        p = _hop(kk, p, m, cfg, fine)
        return p, concentration_at(p, cell, cfg.refine)

    plume, values = jax.lax.scan(one, plume, jax.random.split(k_dwell, n_dwell))
    return plume, values.mean(0)


def start_plume(
    key, u, source_cells, n_sources, true_wind, m: Mismatch, cfg: TruthConfig, shape, boundary: Boundary
) -> Plume:
    """A plume at its statistical steady state: sources releasing and filaments moving for ``filament_age``.

    ``u``: the true sources ``(nx, ny)`` (their strengths at ``source_cells`` ``(S, 2)``, the first
    ``n_sources`` used); ``true_wind`` in the robot's cells per unit; the filaments stop at the walls of
    ``boundary`` (the scenarios') and at the episode's unknown ones."""
    slots = cfg.slots()
    n_src = source_cells.shape[0]
    dtype = u.dtype
    strength = u[source_cells[:, 0], source_cells[:, 1]] * (jnp.arange(n_src) < n_sources)
    v, _ = true_wind_and_sources(u, true_wind, m, cfg.refine)
    k_theta, k_run = jax.random.split(key)
    plume = Plume(
        cells=jnp.zeros((n_src * slots, 2), jnp.int32),
        mass=jnp.zeros(n_src * slots, dtype),
        theta=math.radians(cfg.meander) * jax.random.normal(k_theta, (), dtype),
        wind=v,
        n=jnp.zeros((), jnp.int32),
        source=jnp.repeat(source_cells.astype(jnp.int32), slots, 0),
        rate=jnp.repeat(strength * cfg.release_every * cfg.time_step(), slots),
        walls=m.walls | jnp.array([boundary.x_lo, boundary.x_hi, boundary.y_lo, boundary.y_hi]),
    )
    return advance(k_run, plume, m, cfg, shape, cfg.steps(cfg.filament_age))
