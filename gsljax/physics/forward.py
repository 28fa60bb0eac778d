"""Forward dispersion model: the steady advection-diffusion operator and its banded solve (eqs. 1-2)."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from gsljax.grid import OFFSETS, Boundary, broadcast_batch, check_field, check_wind, is_concrete, shift
from gsljax.linalg import inverse_no_pivot
from gsljax.physics.obstacles import Obstacles, check_obstacles, with_obstacles


def stencil(
    wind: jax.Array,
    shape: tuple[int, int],
    boundary: Boundary | None = None,
    xp=jnp,
    obstacles: Obstacles | None = None,
) -> jax.Array:
    """Coefficients of the discretised operator ``A`` row by row (docs/model.md §2).

    Row ``(x, y)`` of ``A f = u`` reads ``Σ_k coef[k, x, y] f[(x, y) + OFFSETS[k]]``. This is the
    finite-volume form of ``∇·(-∇f + v f) = u`` with central face fluxes
    ``J_{x+1/2} = -(f[x+1] - f[x]) + vx (f[x+1] + f[x]) / 2``; a zero-flux wall drops its face flux,
    which only changes the diagonal (``2 -> 1 ± v/2`` along that axis). Neighbours off the grid get 0
    (Dirichlet ``f = 0`` outside, or no coupling through a wall).

    Args:
        wind: ``(..., 2)`` wind ``(vx, vy)`` in cells per unit time (not validated here).
        shape: grid ``(nx, ny)``.
        boundary: which sides are zero-flux walls.
        xp: array module, ``jax.numpy`` (default) or ``numpy`` for float64 reference work.
        obstacles: walls between cells and blocked cells inside the area
            (:func:`gsljax.physics.obstacles.with_obstacles`; not validated here), broadcast against the wind's
            batch; ``None``: none.

    Returns:
        ``(..., 5, nx, ny)`` coefficients in the order of ``grid.OFFSETS``.
    """
    boundary = boundary or Boundary()
    nx, ny = shape
    vx = wind[..., 0, None, None]
    vy = wind[..., 1, None, None]
    ones = xp.ones(wind.shape[:-1] + (nx, ny), wind.dtype)
    xi = np.arange(nx)[:, None]
    yi = np.arange(ny)[None, :]
    centre = 4.0 * ones
    if boundary.x_lo:
        centre = centre + xp.where(xi == 0, vx / 2 - 1, 0.0)
    if boundary.x_hi:
        centre = centre + xp.where(xi == nx - 1, -vx / 2 - 1, 0.0)
    if boundary.y_lo:
        centre = centre + xp.where(yi == 0, vy / 2 - 1, 0.0)
    if boundary.y_hi:
        centre = centre + xp.where(yi == ny - 1, -vy / 2 - 1, 0.0)
    east = xp.where(xi < nx - 1, -1 + vx / 2, 0.0) * ones
    west = xp.where(xi > 0, -1 - vx / 2, 0.0) * ones
    north = xp.where(yi < ny - 1, -1 + vy / 2, 0.0) * ones
    south = xp.where(yi > 0, -1 - vy / 2, 0.0) * ones
    coef = xp.stack([centre, east, west, north, south], axis=-3)
    return coef if obstacles is None else with_obstacles(coef, wind, obstacles, xp)


def apply_stencil(coef: jax.Array, f: jax.Array) -> jax.Array:
    """``A f`` for stencil coefficients ``coef`` ``(..., 5, nx, ny)`` and a field ``f`` ``(..., nx, ny)``."""
    return sum(coef[..., k, :, :] * shift(f, dx, dy) for k, (dx, dy) in enumerate(OFFSETS))


def residual(f, u, wind, *, boundary="dirichlet", obstacles: Obstacles | None = None) -> jax.Array:
    """Residual ``A f - u`` of eq. (2) on every cell, shape ``(..., nx, ny)``.

    Example:
        >>> import jax.numpy as jnp
        >>> u = jnp.zeros((14, 14)).at[7, 7].set(1.0)
        >>> f = solve(u, jnp.array([0.5, -0.3]))
        >>> float(jnp.abs(residual(f, u, jnp.array([0.5, -0.3]))).max()) < 1e-5
        True
    """
    b = Boundary.parse(boundary)
    f = check_field("f", f)
    u = check_field("u", u, f.shape[-2:])
    w = check_wind(wind, b)
    obs = None if obstacles is None else check_obstacles(obstacles, f.shape[-2:], b)
    return apply_stencil(stencil(w, f.shape[-2:], b, obstacles=obs), f) - u


def operator_coo(
    wind, shape, *, boundary="dirichlet", obstacles: Obstacles | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The operator ``A`` as float64 COO triplets ``(rows, cols, values)`` in flat order ``c = x * ny + y``
    (with ``obstacles``: unbatched; a closed face's coupling is left out).

    Feed them to ``scipy.sparse.coo_matrix((values, (rows, cols)), shape=(C, C))`` for a sparse reference
    or export; never used on a hot path.
    """
    b = Boundary.parse(boundary)
    check_wind(wind, b)
    w = np.asarray(wind, np.float64)
    if w.shape != (2,):
        raise ValueError(f"wind: expected shape (2,), got {w.shape}")
    nx, ny = shape
    if obstacles is not None:
        obstacles = check_obstacles(obstacles, shape, b)
        if obstacles.blocked.ndim != 2:
            raise ValueError(f"obstacles: expected one (unbatched) set, got blocked of shape {obstacles.blocked.shape}")
        obstacles = jax.tree.map(np.asarray, obstacles)
    coef = stencil(w, (nx, ny), b, xp=np, obstacles=obstacles)
    xs, ys = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    rows, cols, vals = [], [], []
    for k, (dx, dy) in enumerate(OFFSETS):
        inside = (xs + dx >= 0) & (xs + dx < nx) & (ys + dy >= 0) & (ys + dy < ny)
        if k:  # a coupling a wall removed is no entry
            inside &= coef[k] != 0
        rows.append(xs[inside] * ny + ys[inside])
        cols.append((xs[inside] + dx) * ny + ys[inside] + dy)
        vals.append(coef[k][inside])
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)


def operator_dense(wind, shape, *, boundary="dirichlet", obstacles: Obstacles | None = None) -> np.ndarray:
    """The operator ``A`` as a dense ``(C, C)`` NumPy matrix in flat order ``c = x * ny + y``.

    For tests, small grids and export to other tools; never used on a hot path.
    """
    rows, cols, vals = operator_coo(wind, shape, boundary=boundary, obstacles=obstacles)
    c = shape[0] * shape[1]
    a = np.zeros((c, c))
    np.add.at(a, (rows, cols), vals)
    return a


def _line_blocks(coef: jax.Array):
    """Splits ``A`` into x-line blocks: ``T[i]`` (ny × ny tridiagonal), east/west couplings (diagonal)."""
    centre, east, west, north, south = (coef[..., k, :, :] for k in range(5))
    ny = coef.shape[-1]
    eye = jnp.eye(ny, dtype=coef.dtype)
    up = jnp.eye(ny, k=1, dtype=coef.dtype)
    down = jnp.eye(ny, k=-1, dtype=coef.dtype)
    t = centre[..., None] * eye + north[..., None] * up + south[..., None] * down
    return t, east, west


# Batches larger than this are solved a chunk at a time: the sweep's working set (the Schur inverses of a
# chunk) then stays in cache. Measured at batch 1024 on 14 × 14: 40 µs per solve unchunked, 25 / 26 / 23 µs
# with chunks of 64 / 128 / 256.
_CHUNK = 256


@functools.partial(jax.jit, static_argnames=("boundary",))
def solve_unchecked(u: jax.Array, wind: jax.Array, boundary: Boundary, obstacles: Obstacles | None = None) -> jax.Array:
    """:func:`solve` without the checks, for traced callers (``boundary`` a :class:`Boundary`; ``obstacles``
    unbatched or with ``u``'s batch)."""
    batch = u.shape[:-2]
    n = math.prod(batch)
    if n <= _CHUNK:
        return _block_thomas(u, wind, boundary, obstacles)
    chunks = -(-n // _CHUNK)
    pad = chunks * _CHUNK - n  # padded scenarios solve u = 0 in still air (harmless, dropped below)

    def chunked(x):  # (batch..., rest) -> (chunks, _CHUNK, rest), padded with zeros (False)
        x = x.reshape((n,) + x.shape[len(batch) :])
        x = jnp.pad(x, ((0, pad),) + ((0, 0),) * (x.ndim - 1))
        return x.reshape((chunks, _CHUNK) + x.shape[1:])

    batched = obstacles is not None and obstacles.blocked.ndim > 2
    xs = (chunked(u), chunked(wind), jax.tree.map(chunked, obstacles) if batched else None)
    f = jax.lax.map(lambda x: _block_thomas(x[0], x[1], boundary, x[2] if batched else obstacles), xs)
    return f.reshape((chunks * _CHUNK,) + u.shape[-2:])[:n].reshape(u.shape)


def _block_thomas(u: jax.Array, wind: jax.Array, boundary: Boundary, obstacles: Obstacles | None) -> jax.Array:
    return solve_stencil_unchecked(u, stencil(wind, u.shape[-2:], boundary, obstacles=obstacles))


def solve_stencil_unchecked(u: jax.Array, coef: jax.Array) -> jax.Array:
    """``A⁻¹ u`` for an operator given by its stencil ``coef`` ``(..., 5, nx, ny)`` (:func:`stencil`'s
    layout; an M-matrix, e.g. one whose walls are traced), batched over the leading dims; no checks."""
    # Block Thomas over x-lines: A is block tridiagonal with ny × ny tridiagonal diagonal blocks and
    # diagonal off-diagonal blocks. Cost nx · ny³; every Schur complement is an M-matrix, so no pivoting.
    t, east, west = _line_blocks(coef)
    # Move the line axis first for the scan: (nx, batch..., ny[, ny]).
    t = jnp.moveaxis(t, -3, 0)
    east = jnp.moveaxis(east, -2, 0)
    west = jnp.moveaxis(west, -2, 0)
    rhs = jnp.moveaxis(u, -2, 0)

    def forward(carry, xs):
        s_inv_prev, y_prev, e_prev = carry
        t_i, w_i, e_i, u_i = xs
        # S_i = T_i - W_i S_{i-1}^{-1} E_{i-1},  y_i = u_i - W_i S_{i-1}^{-1} y_{i-1}
        s_i = t_i - w_i[..., :, None] * s_inv_prev * e_prev[..., None, :]
        y_i = u_i - w_i * jnp.einsum("...ij,...j->...i", s_inv_prev, y_prev)
        s_inv = inverse_no_pivot(s_i)
        return (s_inv, y_i, e_i), (s_inv, y_i)

    zero_m = jnp.zeros_like(t[0])
    zero_v = jnp.zeros_like(rhs[0])
    _, (s_inv, y) = jax.lax.scan(forward, (zero_m, zero_v, zero_v), (t, west, east, rhs))

    def backward(f_next, xs):
        s_inv_i, y_i, e_i = xs
        f_i = jnp.einsum("...ij,...j->...i", s_inv_i, y_i - e_i * f_next)
        return f_i, f_i

    _, f = jax.lax.scan(backward, zero_v, (s_inv, y, east), reverse=True)
    return jnp.moveaxis(f, 0, -2)


def log_det_unchecked(coef: jax.Array) -> jax.Array:
    """``log det A`` ``(...)`` of the operator with stencil ``coef`` ``(..., 5, nx, ny)`` (an M-matrix: the
    determinant is positive): the sum over the x-lines of ``log det S_i``, the Schur complements of the block
    Thomas sweep (:func:`solve_stencil_unchecked`). Differentiable; no checks."""
    t, east, west = _line_blocks(coef)
    t = jnp.moveaxis(t, -3, 0)
    east = jnp.moveaxis(east, -2, 0)
    west = jnp.moveaxis(west, -2, 0)

    def forward_sweep(carry, xs):
        s_inv_prev, e_prev = carry
        t_i, w_i, e_i = xs
        s_i = t_i - w_i[..., :, None] * s_inv_prev * e_prev[..., None, :]
        s_inv, logdet = inverse_no_pivot(s_i, log_det=True)  # an M-matrix: positive pivots, no LAPACK
        return (s_inv, e_i), logdet

    zero_m = jnp.zeros_like(t[0])
    _, logdets = jax.lax.scan(forward_sweep, (zero_m, jnp.zeros_like(east[0])), (t, west, east))
    return jnp.sum(logdets, axis=0)


def solve(u, wind, *, boundary="dirichlet", obstacles: Obstacles | None = None) -> jax.Array:
    """Concentration field ``f`` solving ``A f = u`` (eqs. 1-2, docs/model.md §2).

    A jitted block-tridiagonal (banded) solve over x-lines, cost ``O(nx · ny³)``, batched over all
    leading dimensions. For ``|vx|, |vy| <= 2`` the operator is an M-matrix, so ``u >= 0`` gives ``f >= 0``.

    Args:
        u: ``(..., nx, ny)`` source strengths per cell.
        wind: ``(..., 2)`` constant wind ``(vx, vy)``; its leading dims broadcast against ``u``'s.
        boundary: ``"dirichlet"`` (f = 0 outside the grid, the default), or a mapping of sides to
            ``"neumann"`` for zero-flux walls, e.g. ``{"x_lo": "neumann"}``.
        obstacles: walls between cells and blocked cells inside the area
            (:class:`gsljax.physics.obstacles.Obstacles`, unbatched or batched like ``u``); no source may lie in
            a blocked cell, and every open cell must reach a side where gas leaves.

    Returns:
        ``(..., nx, ny)`` concentrations, the broadcast batch shape of ``u`` and ``wind``.

    Example:
        >>> import jax.numpy as jnp
        >>> from gsljax import forward
        >>> u = jnp.zeros((14, 14)).at[5, 6].set(1.0)
        >>> f = forward.solve(u, jnp.array([1.0, 0.0]))
        >>> f.shape, bool((f >= 0).all())
        ((14, 14), True)
    """
    b = Boundary.parse(boundary)
    u = check_field("u", u)
    w = check_wind(wind, b)
    batch = broadcast_batch(("u", u.shape, 2), ("wind", w.shape, 1))
    obs = None
    if obstacles is not None:
        obs = check_obstacles(obstacles, u.shape[-2:], b)
        batch = broadcast_batch(("u and wind", batch + u.shape[-2:], 2), ("obstacles.blocked", obs.blocked.shape, 2))
        if is_concrete(u) and bool(jnp.any((u != 0) & obs.blocked)):
            raise ValueError("u: a source lies in a blocked cell (no gas there, docs/model.md §2)")
        if obs.blocked.ndim > 2:
            obs = jax.tree.map(lambda a: jnp.broadcast_to(a, batch + a.shape[-2:]), obs)
    dtype = jnp.result_type(u.dtype, w.dtype)
    u = jnp.broadcast_to(u, batch + u.shape[-2:]).astype(dtype)
    w = jnp.broadcast_to(w, batch + (2,)).astype(dtype)
    return solve_unchecked(u, w, b, obs)
