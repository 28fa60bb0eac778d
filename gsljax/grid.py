"""Grid geometry, boundary conditions and input validation shared by every module (docs/model.md §1)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

# The five-point stencil, as (dx, dy) offsets of a row's neighbours: centre, +x, -x, +y, -y.
OFFSETS: tuple[tuple[int, int], ...] = ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1))

# Largest |wind component| for which central differences keep the operator an M-matrix
# (off-diagonals -1 ± v/2 stay <= 0), so that u >= 0 gives f >= 0 (docs/model.md §2).
MAX_WIND = 2.0

_SIDES = ("x_lo", "x_hi", "y_lo", "y_hi")


@dataclasses.dataclass(frozen=True)
class Boundary:
    """Which sides of the domain are zero-flux walls; every other side is Dirichlet (f = 0 outside).

    Sides are named by axis: ``x_lo`` is the face at x = -1/2, ``x_hi`` at x = nx - 1/2, likewise for y.
    A wall sets the total flux ``-∇f + v f`` through that face to zero (paper Sec. III-A: Neumann walls).

    Example:
        >>> Boundary.parse("dirichlet")
        Boundary(x_lo=False, x_hi=False, y_lo=False, y_hi=False)
        >>> Boundary.parse({"x_lo": "wall"}).x_lo
        True
    """

    x_lo: bool = False
    x_hi: bool = False
    y_lo: bool = False
    y_hi: bool = False

    def __post_init__(self):
        if all(getattr(self, s) for s in _SIDES):
            raise ValueError(
                "boundary: zero-flux walls on all four sides admit no steady state for positive sources; "
                "leave at least one side Dirichlet"
            )

    @classmethod
    def parse(cls, spec: str | Mapping | Boundary) -> Boundary:
        """Builds a Boundary from ``"dirichlet"``, ``"neumann"``/``"wall"`` on some sides, or a Boundary.

        Args:
            spec: ``"dirichlet"`` (all sides open), or a mapping from side name (``x_lo``, ``x_hi``,
                ``y_lo``, ``y_hi``) to ``"dirichlet"`` or ``"neumann"``/``"wall"``, or a Boundary.
        """
        if isinstance(spec, Boundary):
            return spec
        if isinstance(spec, str):
            if spec.lower() == "dirichlet":
                return cls()
            raise ValueError(
                f"boundary: unknown value {spec!r}; use 'dirichlet' or a mapping such as "
                "{'x_lo': 'neumann'} (all four sides Neumann is singular)"
            )
        if isinstance(spec, Mapping):
            unknown = set(spec) - set(_SIDES)
            if unknown:
                raise ValueError(f"boundary: unknown side(s) {sorted(unknown)}; allowed {list(_SIDES)}")
            kw = {}
            for side, kind in spec.items():
                kind_s = str(kind).lower()
                if kind_s not in ("dirichlet", "neumann", "wall"):
                    raise ValueError(f"boundary[{side!r}]: {kind!r} is not 'dirichlet', 'neumann' or 'wall'")
                kw[side] = kind_s in ("neumann", "wall")
            return cls(**kw)
        raise ValueError(f"boundary: expected a string, a mapping or a Boundary, got {type(spec).__name__}")


def check_shape(shape: Sequence[int]) -> tuple[int, int]:
    """Validates a grid shape ``(nx, ny)`` and returns it as a tuple of ints."""
    try:
        nx, ny = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape: expected two positive integers (nx, ny), got {shape!r}") from None
    if nx < 1 or ny < 1 or (nx, ny) != tuple(shape):
        raise ValueError(f"shape: expected two positive integers (nx, ny), got {tuple(shape)!r}")
    return nx, ny


def is_concrete(x) -> bool:
    """True when ``x`` holds values we can inspect in Python (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def broadcast_batch(first: tuple[str, tuple, int], second: tuple[str, tuple, int]) -> tuple[int, ...]:
    """The broadcast batch shape of two arrays, each given as ``(name, shape, trailing)`` with ``trailing``
    core dimensions after the batch; a ``ValueError`` naming both arguments when they do not broadcast."""
    (na, sa, ka), (nb, sb, kb) = first, second
    ba, bb = tuple(sa[: len(sa) - ka]), tuple(sb[: len(sb) - kb])
    try:
        return jnp.broadcast_shapes(ba, bb)
    except ValueError:
        raise ValueError(
            f"{na} and {nb}: batch shapes {ba} ({na} {tuple(sa)}) and {bb} ({nb} {tuple(sb)}) do not broadcast"
        ) from None


def check_finite(name: str, x) -> None:
    """Raises ``ValueError`` if a concrete array holds NaN or inf (tracers are left alone)."""
    if is_concrete(x):
        a = np.asarray(x)
        if a.size and not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: must be finite, found NaN or inf")


def check_wind(wind, boundary: Boundary | None = None, name: str = "wind") -> jax.Array:
    """Validates a wind array of shape ``(..., 2)`` and returns it as a float array.

    Raises ``ValueError`` for a wrong trailing dimension, NaN/inf, or a component outside
    ``[-2, 2]`` (outside ``(-2, 2)`` along an axis with a wall), where the scheme stops being monotone.
    """
    w = jnp.asarray(wind)
    if w.ndim < 1 or w.shape[-1] != 2:
        raise ValueError(f"{name}: expected shape (..., 2) holding (vx, vy), got {w.shape}")
    if not jnp.issubdtype(w.dtype, jnp.floating):
        w = w.astype(jnp.result_type(float))
    check_finite(name, w)
    if is_concrete(w):
        a = np.abs(np.asarray(w))
        if a.size and a.max() > MAX_WIND:
            raise ValueError(
                f"{name}: |vx| and |vy| must be <= {MAX_WIND} for the central scheme to stay monotone "
                f"(u >= 0 gives f >= 0); got max |v| = {a.max():.4g}"
            )
        if boundary is not None:
            for axis, walls in ((0, boundary.x_lo or boundary.x_hi), (1, boundary.y_lo or boundary.y_hi)):
                if walls and a.size and a[..., axis].max() >= MAX_WIND:
                    raise ValueError(
                        f"{name}: with a zero-flux wall across axis {axis}, |v| along it must be < {MAX_WIND}"
                    )
    return w


def check_field(name: str, x, shape: tuple[int, int] | None = None) -> jax.Array:
    """Validates a field of shape ``(..., nx, ny)`` (finite, floating) and returns it as an array."""
    a = jnp.asarray(x)
    if a.ndim < 2:
        raise ValueError(f"{name}: expected shape (..., nx, ny), got {a.shape}")
    if shape is not None and a.shape[-2:] != tuple(shape):
        raise ValueError(f"{name}: expected trailing shape {tuple(shape)}, got {a.shape[-2:]}")
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.result_type(float))
    check_finite(name, a)
    return a


def check_cells(name: str, cells, shape: tuple[int, int]) -> jax.Array:
    """Validates integer cells of shape ``(..., 2)`` as ``(x, y)`` inside an ``nx × ny`` grid."""
    c = jnp.asarray(cells)
    if c.ndim < 1 or c.shape[-1] != 2:
        raise ValueError(f"{name}: expected shape (..., 2) holding (x, y), got {c.shape}")
    if not jnp.issubdtype(c.dtype, jnp.integer):
        raise ValueError(f"{name}: expected an integer array of cell indices, got dtype {c.dtype}")
    if is_concrete(c) and c.size:
        a = np.asarray(c)
        nx, ny = shape
        bad = (a[..., 0] < 0) | (a[..., 0] >= nx) | (a[..., 1] < 0) | (a[..., 1] >= ny)
        if bad.any():
            first = tuple(int(v) for v in a[bad][0])
            raise ValueError(
                f"{name}: cell {first} lies outside the grid; x must be in [0, {nx - 1}], y in [0, {ny - 1}]"
            )
    return c


def check_positive(name: str, value: float) -> float:
    """Validates a finite, strictly positive scalar."""
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
    return v


def shift(field: jax.Array, dx: int, dy: int) -> jax.Array:
    """``g[..., x, y] = field[..., x + dx, y + dy]``, zero where ``(x + dx, y + dy)`` is off the grid."""
    nx, ny = field.shape[-2:]
    out = jnp.zeros_like(field)
    xs_dst = slice(max(0, -dx), nx - max(0, dx))
    xs_src = slice(max(0, dx), nx - max(0, -dx))
    ys_dst = slice(max(0, -dy), ny - max(0, dy))
    ys_src = slice(max(0, dy), ny - max(0, -dy))
    if xs_dst.start >= xs_dst.stop or ys_dst.start >= ys_dst.stop:
        return out
    return out.at[..., xs_dst, ys_dst].set(field[..., xs_src, ys_src])


def flat_index(cells: jax.Array, shape: tuple[int, int]) -> jax.Array:
    """Flat cell index ``c = x * ny + y`` of ``(..., 2)`` integer cells (docs/model.md §1)."""
    return cells[..., 0] * shape[1] + cells[..., 1]


# The four moves of the paper, as (dx, dy): action 0 = +x, 1 = -x, 2 = +y, 3 = -y. A NumPy array: a
# module-level jax array would start the XLA backend at import, before `jax.distributed.initialize()` or
# `jax_num_cpu_devices` can be set (index it with a traced action as `jnp.asarray(MOVES)[a]`).
MOVES = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], np.int32)


def cell_mask(cell: jax.Array, shape: tuple[int, int]) -> jax.Array:
    """``(nx, ny)`` boolean mask that is True only at ``cell = (x, y)`` (branch-free, traceable)."""
    x = jnp.arange(shape[0])[:, None]
    y = jnp.arange(shape[1])[None, :]
    return (x == cell[0]) & (y == cell[1])


def centred_window(fields: jax.Array, cell: jax.Array) -> jax.Array:
    """``(nx, ny, k)`` fields -> ``(2r+1, 2r+1, k+1)`` with ``r = max(nx, ny) // 2``: an inside-the-grid channel
    (1 on the grid, 0 off it) and the fields in the window centred on ``cell``, 0 off the grid.

    The agent-centred window of the ``egocentric`` observations and of the ``image_centred`` network.
    """
    nx, ny, _ = fields.shape
    r = max(nx, ny) // 2
    grid = jnp.concatenate([jnp.ones((nx, ny, 1), fields.dtype), fields], -1)
    padded = jnp.pad(grid, ((r, r), (r, r), (0, 0)))
    # Padded cell (x + r, y + r) is cell (x, y): the window from the agent's cell is centred on it.
    cell = jnp.asarray(cell)
    start = (cell[0], cell[1], jnp.zeros((), cell.dtype))  # one index dtype, also under x64
    return jax.lax.dynamic_slice(padded, start, (2 * r + 1, 2 * r + 1, grid.shape[-1]))
