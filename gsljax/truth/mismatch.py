"""Parameter and discretisation mismatch: a wrong told wind, another diffusivity, unknown zero-flux walls, the
truth solved on a finer grid and read at the robot's cell centres (docs/model.md §10)."""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from gsljax.grid import Boundary
from gsljax.physics import forward
from gsljax.truth.config import _V_LIMIT, TruthConfig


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


def rotate(v, angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def told_wind(true_wind: jax.Array, m: Mismatch) -> jax.Array:
    """The wind the robot is told: the true one turned by ``angle`` and scaled by ``speed``."""
    return rotate(true_wind, m.angle) * m.speed


def stencil_with_walls(wind, shape, boundary: Boundary, walls) -> jax.Array:
    """:func:`gsljax.physics.forward.stencil` with traced extra zero-flux ``walls`` ``(4,)`` (``x_lo, x_hi, y_lo,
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
