"""The world the robot measures in, when it is not the robot's model (docs/model.md §10).

The robot's inverse model is always the steady advection–diffusion model of docs/model.md §2 with the wind
and diffusivity it is told and Dirichlet sides. The truth it measures may differ (``TruthConfig``, the
``env.truth`` config section):

- parameters: the wind the robot is told is the true one turned by ``wind_direction`` degrees and scaled by
  ``1 ± wind_speed``; the true diffusivity is ``2^(±diffusivity)`` times the assumed one; ``walls`` zero-flux
  walls on random sides that the model does not know;
- discretisation: the truth solved on a grid ``refine`` times finer, read at the robot's cell centre;
- a time-varying plume (``plume="filaments"``): gas released as filaments that hop on the grid (or the
  ``refine`` grid) with the wind's drift and diffusion and are absorbed where they leave, under a meandering
  wind (``meander`` degrees); a reading is the instantaneous concentration at the robot's cell, or its mean
  over ``dwell`` time units. Without meander the filaments' mean field *is* the steady model's (a lattice
  random walk whose generator is the model's operator, §10), so intermittency alone is a zero-mean error;
- the sensor: a first-order response (``lag``, a MOX sensor's time constant), a multiplicative gain error
  (``gain_noise``, log-normal, mean 1), additive noise (``noise``) and saturation.

Each mismatch is drawn per episode: with ``randomize=False`` at exactly the configured strength with a random
sign (the robustness study), with ``randomize=True`` uniformly up to it (domain randomisation). Everything is
fixed-shape and branch-free under ``vmap``; a config with no mismatch (``TruthConfig()``) is the matched world,
and the environment then runs exactly as without this module.

Units: times in diffusion times ``h²/K`` of a cell (the model's unit, §9); ``noise`` and ``saturation`` in
units of ``conc_scale · max_strength`` (about the 99.9th percentile of cell concentrations).
"""

from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from gsljax import forward
from gsljax.config import convert_fields
from gsljax.grid import MAX_WIND, MOVES, Boundary

PLUMES = ("steady", "filaments")
# Along an axis the central scheme stays monotone (and the filaments' hop probabilities non-negative) for
# |v| <= 2: true winds are clipped to this (the told wind and the scenario's never reach it).
_V_LIMIT = 0.98 * MAX_WIND


@dataclasses.dataclass(frozen=True)
class TruthConfig:
    """How the world the robot measures differs from its model (``env.truth``; docs/model.md §10).

    Attributes:
        wind_direction: degrees between the true wind and the wind the robot is told.
        wind_speed: relative error of the told wind speed (told = true × (1 ± this)), ``< 0.4``.
        diffusivity: ``log2`` of true / assumed diffusivity (``1``: the truth diffuses 2× faster or slower).
        walls: zero-flux walls on this many random sides (0–2) that the model does not know.
        refine: the truth is solved on a grid this many times finer (1–4) and read at the cell centres.
        plume: ``"steady"`` (the model's steady state) or ``"filaments"`` (a time-varying plume).
        meander: standard deviation in degrees of the filament plume's wind direction (an Ornstein–Uhlenbeck
            process of correlation time ``meander_time``).
        meander_time: its correlation time.
        dwell: time the robot averages the reading over (0: instantaneous); filament plume only.
        move_time: time a move takes.
        filament_dt: the filaments' time step (``<= 1/4``; the mean field is exact at any step).
        filament_age: filaments older than this are dropped (their mass left is below ~0.5 %, §10).
        release_every: a source releases one filament every this many steps (fewer filaments, more intermittency).
        noise: additive Gaussian noise, standard deviation in units of ``conc_scale · max_strength``.
        gain_noise: ``σ`` of a log-normal gain (mean 1) on each reading.
        lag: time constant of the sensor's first-order response (0: none).
        saturation: readings are clipped at this (units of ``conc_scale · max_strength``; ``inf``: none).
        randomize: draw every mismatch per episode uniformly up to its strength (domain randomisation)
            instead of at it.
    """

    wind_direction: float = 0.0
    wind_speed: float = 0.0
    diffusivity: float = 0.0
    walls: int = 0
    refine: int = 1
    plume: str = "steady"
    meander: float = 0.0
    meander_time: float = 4.0
    dwell: float = 0.0
    move_time: float = 1.0
    filament_dt: float = 0.25
    filament_age: float = 64.0
    release_every: int = 2
    noise: float = 0.0
    gain_noise: float = 0.0
    lag: float = 0.0
    saturation: float = math.inf
    randomize: bool = False

    def __post_init__(self):
        convert_fields(self)
        for name in ("wind_direction", "diffusivity", "meander", "dwell", "noise", "gain_noise", "lag"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"TruthConfig.{name}: must be a finite number >= 0, got {v!r}")
        if not 0 <= self.wind_speed < 0.4:
            raise ValueError(f"TruthConfig.wind_speed: must be in [0, 0.4) (a relative error), got {self.wind_speed!r}")
        if self.diffusivity > 0.9:
            raise ValueError(
                f"TruthConfig.diffusivity: at most 0.9 (a ratio of 1.87 either way: a truth diffusing more slowly "
                f"carries a faster model wind, which the grid holds up to 2 cells per unit), got {self.diffusivity!r}"
            )
        if not 0 <= self.walls <= 2:
            raise ValueError(f"TruthConfig.walls: 0, 1 or 2 unknown walls, got {self.walls!r}")
        if not 1 <= self.refine <= 4:
            raise ValueError(f"TruthConfig.refine: an integer in 1..4, got {self.refine!r}")
        if self.plume not in PLUMES:
            raise ValueError(f"TruthConfig.plume: one of {PLUMES}, got {self.plume!r}")
        for name in ("move_time", "meander_time", "filament_age"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"TruthConfig.{name}: must be a finite number > 0, got {v!r}")
        if not 0 < self.filament_dt <= 0.25:
            raise ValueError(f"TruthConfig.filament_dt: must be in (0, 0.25] (a hop's odds), got {self.filament_dt!r}")
        if self.release_every < 1:
            raise ValueError(f"TruthConfig.release_every: an integer >= 1, got {self.release_every!r}")
        if not self.saturation > 0:
            raise ValueError(f"TruthConfig.saturation: must be > 0 (inf: none), got {self.saturation!r}")
        if self.plume == "steady" and (self.meander or self.dwell):
            raise ValueError("TruthConfig: meander and dwell belong to the filament plume (plume: filaments)")

    @property
    def matched(self) -> bool:
        """No mismatch at all: the environment measures its model's own field."""
        return self == TruthConfig(
            meander_time=self.meander_time,
            move_time=self.move_time,
            filament_dt=self.filament_dt,
            filament_age=self.filament_age,
            release_every=self.release_every,
            randomize=self.randomize,
        )

    @property
    def sensor_state(self) -> bool:
        """Whether the sensor carries a state between readings (a lag)."""
        return self.lag > 0

    def time_step(self) -> float:
        """The filaments' step in the robot's time unit: ``filament_dt`` of the truth grid's own unit
        (``(h/refine)²`` over the largest true diffusivity), so that no hop probability exceeds 1."""
        return self.filament_dt / (self.refine**2 * 2.0**self.diffusivity)

    def steps(self, duration: float) -> int:
        """Filament steps in ``duration`` time units (at least 1 for a positive duration)."""
        return max(1, round(duration / self.time_step())) if duration > 0 else 0

    def slots(self) -> int:
        """Filament slots per source: the releases within one ``filament_age``."""
        return max(1, math.ceil(self.steps(self.filament_age) / self.release_every))


@flax.struct.dataclass
class Mismatch:
    """One episode's drawn mismatch: ``angle`` (radians, told = true turned by it), ``speed`` (told / true),
    ``ratio`` (true / assumed diffusivity), ``walls`` ``(4,)`` bool for ``x_lo, x_hi, y_lo, y_hi``, and
    ``sensor`` ``(3,)``: the fractions of the configured ``noise``, ``gain_noise`` and ``lag`` this episode's
    sensor has (ones, or uniform in ``[0, 1]`` with ``randomize``)."""

    angle: jax.Array
    speed: jax.Array
    ratio: jax.Array
    walls: jax.Array
    sensor: jax.Array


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


@flax.struct.dataclass
class World:
    """The truth's state in an episode: its drawn ``mismatch``, the filament ``plume`` (``None`` for a steady
    truth) and ``lagged``, the sensor's internal response after the last reading (with a lag)."""

    mismatch: Mismatch
    plume: Plume | None
    lagged: jax.Array


def draw(key: jax.Array, cfg: TruthConfig) -> Mismatch:
    """Draws one episode's mismatch (see :class:`TruthConfig`: at the strengths, or up to them)."""
    k_sign, k_mag, k_walls, k_n = jax.random.split(key, 4)
    sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, (3,)), 1.0, -1.0)
    mag = jax.random.uniform(k_mag, (3,)) if cfg.randomize else jnp.ones(3)
    angle = sign[0] * mag[0] * jnp.deg2rad(cfg.wind_direction)
    speed = 1.0 + sign[1] * mag[1] * cfg.wind_speed
    ratio = 2.0 ** (sign[2] * mag[2] * cfg.diffusivity)
    n_walls = jax.random.randint(k_n, (), 0, cfg.walls + 1) if cfg.randomize else cfg.walls
    order = jax.random.permutation(k_walls, 4)  # the sides, in random order: the first n_walls get walls
    walls = jnp.zeros(4, bool).at[order].set(jnp.arange(4) < n_walls)
    # The sensor's own key (folded in, so the draws above are those of the world before it had one).
    sensor = jax.random.uniform(jax.random.fold_in(key, 7), (3,)) if cfg.randomize else jnp.ones(3)
    return Mismatch(angle=angle, speed=speed, ratio=ratio, walls=walls, sensor=sensor)


def _rotate(v, angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def told_wind(true_wind: jax.Array, m: Mismatch) -> jax.Array:
    """The wind the robot is told: the true one turned by ``angle`` and scaled by ``speed``."""
    return _rotate(true_wind, m.angle) * m.speed


def stencil_with_walls(wind, shape, boundary: Boundary, walls) -> jax.Array:
    """:func:`gsljax.forward.stencil` with traced extra zero-flux ``walls`` ``(4,)`` (``x_lo, x_hi, y_lo,
    y_hi``) on top of the static ``boundary``: a wall only changes the diagonal of the side's cells."""
    coef = forward.stencil(wind, shape, boundary)
    nx, ny = shape
    vx, vy = wind[..., 0, None, None], wind[..., 1, None, None]
    xi, yi = np.arange(nx)[:, None], np.arange(ny)[None, :]
    static = (boundary.x_lo, boundary.x_hi, boundary.y_lo, boundary.y_hi)
    terms = (
        (xi == 0, vx / 2 - 1),
        (xi == nx - 1, -vx / 2 - 1),
        (yi == 0, vy / 2 - 1),
        (yi == ny - 1, -vy / 2 - 1),
    )
    centre = coef[..., 0, :, :]
    for side, ((at, term), has) in enumerate(zip(terms, static, strict=True)):
        if not has:  # a wall the static boundary already has is not added twice
            centre = centre + jnp.where(at & walls[..., side, None, None], term, 0.0)
    return coef.at[..., 0, :, :].set(centre)


def _fine(u: jax.Array, k: int) -> jax.Array:
    """Sources spread evenly over the ``k × k`` fine cells of their cell (each gets ``u / k²``: the same
    emission density, docs/model.md §10)."""
    return jnp.repeat(jnp.repeat(u, k, -2), k, -1) / k**2


def at_centres(f_fine: jax.Array, k: int) -> jax.Array:
    """A fine field read at the coarse cell centres (bilinear: the ``k × k`` block's middle)."""
    if k == 1:
        return f_fine
    nx, ny = f_fine.shape[-2] // k, f_fine.shape[-1] // k
    lo, frac = (k - 1) // 2, ((k - 1) / 2) % 1  # a centre sits at fine index i·k + (k-1)/2
    a = f_fine[..., lo::k, lo::k][..., :nx, :ny]
    if frac == 0:
        return a
    b = f_fine[..., lo + 1 :: k, lo::k][..., :nx, :ny]
    c = f_fine[..., lo::k, lo + 1 :: k][..., :nx, :ny]
    d = f_fine[..., lo + 1 :: k, lo + 1 :: k][..., :nx, :ny]
    return (a + b + c + d) / 4


def true_wind_and_sources(u, true_wind, m: Mismatch, k: int):
    """On the truth's grid (``k`` times finer): the model-unit wind and sources of the true diffusivity
    (``-Δf + v/ρ·∇f = u/ρ``; a finer grid carries ``v/k`` and ``u/k²``)."""
    v = jnp.clip(true_wind / m.ratio / k, -_V_LIMIT, _V_LIMIT)
    return v, _fine(u, k) / m.ratio


def steady_field(u, true_wind, m: Mismatch, cfg: TruthConfig, boundary: Boundary) -> jax.Array:
    """The truth's steady field on the robot's cells ``(nx, ny)``: the true wind, diffusivity and walls, on
    the ``refine`` grid, read at the cell centres."""
    k = cfg.refine
    v, src = true_wind_and_sources(u, true_wind, m, k)
    coef = stencil_with_walls(v, src.shape[-2:], boundary, m.walls)
    return at_centres(forward.solve_stencil_unchecked(src, coef), k)


# The filament plume -------------------------------------------------------------------------------------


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
    v = jnp.clip(_rotate(plume.wind, theta), -_V_LIMIT, _V_LIMIT)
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


def advance(key, plume: Plume, m: Mismatch, cfg: TruthConfig, shape, steps: int) -> Plume:
    """``steps`` filament steps (a scan) on the truth grid of the robot's ``shape``."""
    if steps == 0:
        return plume
    fine = (shape[0] * cfg.refine, shape[1] * cfg.refine)
    return jax.lax.scan(lambda p, kk: (_hop(kk, p, m, cfg, fine), None), plume, jax.random.split(key, steps))[0]


def read_plume(key, plume: Plume, m: Mismatch, cell, cfg: TruthConfig, shape):
    """``(plume, c)``: the plume after a move (``move_time``) and the concentration ``c`` at ``cell`` then,
    or its mean over the ``dwell`` that follows."""
    k_move, k_dwell = jax.random.split(key)
    plume = advance(k_move, plume, m, cfg, shape, cfg.steps(cfg.move_time))
    n_dwell = cfg.steps(cfg.dwell)
    if n_dwell == 0:
        return plume, concentration(plume, cell, cfg.refine)
    fine = (shape[0] * cfg.refine, shape[1] * cfg.refine)

    def one(p, kk):
        p = _hop(kk, p, m, cfg, fine)
        return p, concentration(p, cell, cfg.refine)

    plume, values = jax.lax.scan(one, plume, jax.random.split(k_dwell, n_dwell))
    return plume, values.mean()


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


# An episode's truth and the sensor ---------------------------------------------------------------------


def changes_field(cfg: TruthConfig) -> bool:
    """Whether the true mean field differs from the model's own steady solve (a wrong told wind alone does not)."""
    return bool(cfg.diffusivity or cfg.walls or cfg.refine > 1)


def episode(key, scen, cfg: TruthConfig, boundary: Boundary, unit: float):
    """``(scenario, world, value)`` of a new episode in a mismatched world.

    ``scen`` is a scenario drawn by :func:`gsljax.scenario.sample_unchecked` (its wind the true one). The
    returned scenario carries the wind the robot is told and the truth's mean field ``f`` (what the
    concentration error scores against); ``value`` is the sensor's reading at the start cell (the sensor
    has settled there)."""
    k_m, k_plume, k_read = jax.random.split(key, 3)
    m = draw(k_m, cfg)
    shape = scen.f.shape
    f = steady_field(scen.u, scen.wind, m, cfg, boundary) if changes_field(cfg) else scen.f
    plume = None
    if cfg.plume == "filaments":
        plume = start_plume(k_plume, scen.u, scen.source_cells, scen.n_sources, scen.wind, m, cfg, shape, boundary)
        c = concentration(plume, scen.start, cfg.refine)
    else:
        c = f[scen.start[0], scen.start[1]]
    world = World(mismatch=m, plume=plume, lagged=c)
    value = _sensor(k_read, c, m, cfg, unit)
    return scen.replace(wind=told_wind(scen.wind, m), f=f), world, value


def measure(key, world: World, scen, cell, cfg: TruthConfig, unit: float):
    """``(world, value)``: the sensor's reading after a move to ``cell`` (the plume moved on, the lag)."""
    k_plume, k_read = jax.random.split(key)
    plume = world.plume
    if plume is not None:
        plume, c = read_plume(k_plume, plume, world.mismatch, cell, cfg, scen.f.shape)
    else:
        c = scen.f[cell[0], cell[1]]
    lagged = c
    m = world.mismatch
    if cfg.lag > 0:  # first order: the response relaxes towards c over the move (c held over it)
        if cfg.randomize:  # this episode's time constant, a fraction of the configured one (0: no lag)
            keep = jnp.exp(-(cfg.move_time + cfg.dwell) / jnp.maximum(m.sensor[2] * cfg.lag, 1e-30))
        else:
            keep = math.exp(-(cfg.move_time + cfg.dwell) / cfg.lag)
        lagged = c + (world.lagged - c) * keep
    return world.replace(plume=plume, lagged=lagged), _sensor(k_read, lagged, m, cfg, unit)


def _sensor(key, c, m: Mismatch, cfg: TruthConfig, unit: float):
    """The reading of a sensor responding ``c``: a log-normal gain (mean 1), saturation, additive noise, at
    the episode's fractions ``m.sensor`` of the configured ``gain_noise`` and ``noise``."""
    k_gain, k_noise = jax.random.split(key)
    value = c
    if cfg.gain_noise:
        g = cfg.gain_noise * m.sensor[1] if cfg.randomize else cfg.gain_noise
        value = value * jnp.exp(g * jax.random.normal(k_gain, (), c.dtype) - g * g / 2)
    if math.isfinite(cfg.saturation):
        value = jnp.minimum(value, cfg.saturation * unit)
    if cfg.noise:
        std = cfg.noise * m.sensor[0] if cfg.randomize else cfg.noise
        value = value + std * unit * jax.random.normal(k_noise, (), c.dtype)
    return value
