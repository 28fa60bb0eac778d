"""Obstacles inside the area: zero-flux walls between neighbouring cells and blocked cells (docs/model.md §2).

A wall on the face between two cells drops that face's flux ``J = −(f_b − f_a) + v (f_a + f_b)/2`` from both
cells' balances, exactly as a zero-flux side of the area does (:class:`gsljax.grid.Boundary`): the coupling
between the two cells is removed and each diagonal loses the face's ``1 ± v/2``. A *blocked* cell (a pillar,
furniture, the inside of a wall) holds no gas and no sensor: every face it has is a wall, and its own row is
the identity (``f = 0`` there, for ``u = 0`` there). Neither changes the operator's band, so the banded solve
and every module that applies the stencil take obstacles unchanged, and the operator stays an M-matrix (a wall
only removes off-diagonals and the diagonal's matching share) — as long as every open cell is connected through
open faces to a side of the area where gas leaves (Dirichlet). A region sealed off from every such side has no
steady state for a source in it, and :func:`check_obstacles` refuses it.

Example:
    >>> import jax.numpy as jnp
    >>> from gsljax.physics import forward, obstacles
    >>> room = obstacles.Obstacles.open((8, 8))
    >>> room = room.replace(wall_x=room.wall_x.at[3, :].set(True).at[3, 4].set(False))  # a wall with a door
    >>> f = forward.solve(jnp.zeros((8, 8)).at[1, 4].set(1.0), jnp.zeros(2), obstacles=room)
    >>> bool(f[4, 4] > f[4, 1])  # beyond the wall, the gas is strongest at the door
    True
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from gsljax.grid import Boundary, check_shape, is_concrete


@flax.struct.dataclass
class Obstacles:
    """Walls and blocked cells on an ``(nx, ny)`` grid; boolean arrays, batched over leading dimensions.

    Attributes:
        blocked: ``(..., nx, ny)`` cells that hold no gas and no sensor.
        wall_x: ``(..., nx − 1, ny)``: ``wall_x[x, y]`` is a wall on the face between ``(x, y)`` and ``(x + 1, y)``.
        wall_y: ``(..., nx, ny − 1)``: ``wall_y[x, y]`` is a wall between ``(x, y)`` and ``(x, y + 1)``.
    """

    blocked: jax.Array
    wall_x: jax.Array
    wall_y: jax.Array

    @classmethod
    def open(cls, shape) -> Obstacles:
        """No wall and no blocked cell on a grid of ``shape``."""
        nx, ny = check_shape(shape)
        zeros = functools.partial(jnp.zeros, dtype=bool)
        return cls(blocked=zeros((nx, ny)), wall_x=zeros((nx - 1, ny)), wall_y=zeros((nx, ny - 1)))

    @classmethod
    def from_blocked(cls, blocked) -> Obstacles:
        """Blocked cells ``(nx, ny)`` (anything boolean-like) and no wall between open cells."""
        b = np.asarray(blocked)
        if b.ndim != 2:
            raise ValueError(f"blocked: expected an (nx, ny) array, got shape {b.shape}")
        return cls.open(b.shape).replace(blocked=jnp.asarray(b.astype(bool)))

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.blocked.shape[-2:])


def closed_faces(obstacles: Obstacles, xp=jnp):
    """``(..., 4, nx, ny)`` which of each cell's faces carry no flux, in the order of ``grid.OFFSETS[1:]``
    (+x, −x, +y, −y): a wall, or a blocked cell on either side. The area's own sides are not included
    (:class:`gsljax.grid.Boundary` holds them)."""
    b = xp.asarray(obstacles.blocked)
    wx = xp.asarray(obstacles.wall_x) | b[..., :-1, :] | b[..., 1:, :]
    wy = xp.asarray(obstacles.wall_y) | b[..., :, :-1] | b[..., :, 1:]
    pad = [(0, 0)] * (b.ndim - 2)
    east = xp.pad(wx, pad + [(0, 1), (0, 0)])
    west = xp.pad(wx, pad + [(1, 0), (0, 0)])
    north = xp.pad(wy, pad + [(0, 0), (0, 1)])
    south = xp.pad(wy, pad + [(0, 0), (1, 0)])
    return xp.stack([east, west, north, south], axis=-3)


def with_obstacles(coef, wind, obstacles: Obstacles, xp=jnp):
    """Stencil coefficients ``coef`` ``(..., 5, nx, ny)`` (:func:`gsljax.physics.forward.stencil`'s) of the
    wind ``wind`` ``(..., 2)`` with the ``obstacles``' walls and blocked cells: each closed face's coupling
    dropped and its ``1 ± v/2`` taken off the diagonal, a blocked cell's row the identity. Traceable; the
    obstacles broadcast against ``coef``'s batch."""
    closed = closed_faces(obstacles, xp)
    vx = wind[..., 0, None, None]
    vy = wind[..., 1, None, None]
    # The diagonal's share of each face (the face flux's coefficient of the cell's own f): +x 1 + vx/2, ...
    share = (1.0 + vx / 2, 1.0 - vx / 2, 1.0 + vy / 2, 1.0 - vy / 2)
    centre = coef[..., 0, :, :]
    for k in range(4):
        centre = centre - xp.where(closed[..., k, :, :], share[k], 0.0)
    blocked = xp.asarray(obstacles.blocked)
    centre = xp.where(blocked, 1.0, centre)
    sides = [xp.where(closed[..., k, :, :] | blocked, 0.0, coef[..., k + 1, :, :]) for k in range(4)]
    return xp.stack([centre, *sides], axis=-3)


def rooms(key: jax.Array, shape, min_room: int = 2) -> Obstacles:
    """A floor of four rooms (traced, for the scenario sampler): a wall across the area along y at a random
    ``x`` and one along x at a random ``y`` (each room at least ``min_room`` cells a side), each of the four wall
    segments the crossing makes holding one door (an open face) at a random place. Every room has two doors,
    so all reach every side of the area; no cell is blocked."""
    nx, ny = shape
    kx, ky, *kd = jax.random.split(key, 6)
    # The wall between x = xw and xw + 1 (the faces wall_x[xw, :]), and between y = yw and yw + 1.
    xw = jax.random.randint(kx, (), min_room - 1, nx - min_room)
    yw = jax.random.randint(ky, (), min_room - 1, ny - min_room)
    door_y = (jax.random.randint(kd[0], (), 0, yw + 1), jax.random.randint(kd[1], (), yw + 1, ny))
    door_x = (jax.random.randint(kd[2], (), 0, xw + 1), jax.random.randint(kd[3], (), xw + 1, nx))
    xs, ys = jnp.arange(nx - 1)[:, None], jnp.arange(ny)[None, :]
    wall_x = (xs == xw) & (ys != door_y[0]) & (ys != door_y[1])
    xs, ys = jnp.arange(nx)[:, None], jnp.arange(ny - 1)[None, :]
    wall_y = (ys == yw) & (xs != door_x[0]) & (xs != door_x[1])
    return Obstacles(blocked=jnp.zeros((nx, ny), bool), wall_x=wall_x, wall_y=wall_y)


def moves_between(obstacles: Obstacles, cells, steps: int) -> jax.Array:
    """``(k, nx, ny)`` the fewest moves from each of ``cells`` ``(k, 2)`` to every cell through open faces
    (never through a wall, into or out of a blocked cell, or off the grid), where at most ``steps`` (static);
    ``steps + 1`` beyond. Traced: ``steps`` relaxations of the distances over the four moves."""
    nx, ny = obstacles.shape
    far = jnp.asarray(steps + 1, jnp.int32)
    xs, ys = jnp.arange(nx)[:, None], jnp.arange(ny)[None, :]
    d = jnp.where((xs == cells[:, 0, None, None]) & (ys == cells[:, 1, None, None]), 0, far).astype(jnp.int32)
    open_ = ~closed_faces(obstacles)  # (4, nx, ny): +x, -x, +y, -y faces of each cell
    blocked = obstacles.blocked

    def relax(_, d):
        p = jnp.pad(d, ((0, 0), (1, 1), (1, 1)), constant_values=steps + 1)
        # The neighbour across each face: +x is p[x + 2, y + 1] in the padded array, and so on.
        nb = (p[:, 2:, 1:-1], p[:, :-2, 1:-1], p[:, 1:-1, 2:], p[:, 1:-1, :-2])
        best = d
        for k in range(4):
            best = jnp.minimum(best, jnp.where(open_[k], nb[k] + 1, far))
        return jnp.where(blocked, far, jnp.minimum(best, far))

    return jax.lax.fori_loop(0, steps, relax, d)


# The scenario layouts (ScenarioConfig.layout): "open", the paper's, has no obstacles.
LAYOUTS = {"rooms": rooms}


def outlet_regions(obstacles: Obstacles, boundary: Boundary) -> tuple[np.ndarray, np.ndarray]:
    """``(labels, drained)`` for one (unbatched) set of obstacles: ``labels`` ``(nx, ny)`` the connected open
    regions (through open faces; ``-1`` on blocked cells) and ``drained`` ``(regions,)`` whether each reaches a
    side of the area where gas leaves (not a wall of ``boundary``). Host code (NumPy), for validation."""
    blocked = np.asarray(obstacles.blocked, bool)
    nx, ny = blocked.shape
    closed = np.asarray(closed_faces(obstacles, np), bool)
    labels = np.where(blocked, -1, np.arange(nx * ny).reshape(nx, ny))
    big = nx * ny
    # Label propagation: each open cell takes the least label among itself and its neighbours across open
    # faces until nothing changes (at most one pass per cell of the longest path).
    for _ in range(nx * ny):
        lab = np.where(labels < 0, big, labels)
        new = lab.copy()
        new[:-1] = np.minimum(new[:-1], np.where(closed[0, :-1], big, lab[1:]))
        new[1:] = np.minimum(new[1:], np.where(closed[1, 1:], big, lab[:-1]))
        new[:, :-1] = np.minimum(new[:, :-1], np.where(closed[2, :, :-1], big, lab[:, 1:]))
        new[:, 1:] = np.minimum(new[:, 1:], np.where(closed[3, :, 1:], big, lab[:, :-1]))
        new = np.where(blocked, -1, new)
        if np.array_equal(new, labels):
            break
        labels = new
    ids, labels = np.unique(labels, return_inverse=True)
    labels = labels.reshape(nx, ny)
    if ids[0] == -1:  # blocked cells first: renumber the open regions from 0
        labels = labels - 1
    n = int(labels.max()) + 1
    edge = np.zeros((nx, ny), bool)
    edge[0, :] |= not boundary.x_lo
    edge[-1, :] |= not boundary.x_hi
    edge[:, 0] |= not boundary.y_lo
    edge[:, -1] |= not boundary.y_hi
    drained = np.zeros(n, bool)
    drained[np.unique(labels[edge & ~blocked])] = True
    return labels, drained


def check_obstacles(obstacles, shape, boundary: Boundary | None = None, name: str = "obstacles") -> Obstacles:
    """``obstacles`` as boolean :class:`Obstacles` of grid ``shape`` (batched allowed), else a ``ValueError``
    naming ``name``: wrong type or shapes, or an open region sealed off from every side where gas leaves
    (no steady state for a source there; block it, or open a door)."""
    if not isinstance(obstacles, Obstacles):
        raise TypeError(f"{name}: expected gsljax.physics.obstacles.Obstacles, got {type(obstacles).__name__}")
    nx, ny = check_shape(shape)
    boundary = boundary or Boundary()
    shapes = {"blocked": (nx, ny), "wall_x": (nx - 1, ny), "wall_y": (nx, ny - 1)}
    for field, (a, b) in shapes.items():
        got = tuple(getattr(obstacles, field).shape)
        if got[-2:] != (a, b):
            raise ValueError(f"{name}.{field}: expected shape (..., {a}, {b}) on a {nx} x {ny} grid, got {got}")
    if not all(map(is_concrete, (obstacles.blocked, obstacles.wall_x, obstacles.wall_y))):  # traced: shapes only
        return obstacles
    arrays = {}
    for field in shapes:
        a = np.asarray(getattr(obstacles, field))
        if a.dtype != bool:
            if not np.isin(a, (0, 1)).all():
                raise ValueError(f"{name}.{field}: expected booleans (or 0/1), got values other than 0 and 1")
            a = a.astype(bool)
        arrays[field] = a
    batch = np.broadcast_shapes(*(a.shape[:-2] for a in arrays.values()))
    flat = {k: np.broadcast_to(a, batch + a.shape[-2:]).reshape((-1,) + a.shape[-2:]) for k, a in arrays.items()}
    for i in range(flat["blocked"].shape[0]):
        one = Obstacles(**{k: a[i] for k, a in flat.items()})
        if one.blocked.all():
            raise ValueError(f"{name}: every cell is blocked" + (f" (batch item {i})" if batch else ""))
        labels, drained = outlet_regions(one, boundary)
        if not drained.all():
            region = int(np.flatnonzero(~drained)[0])
            cells = np.argwhere(labels == region)
            where = f" (batch item {i})" if batch else ""
            raise ValueError(
                f"{name}: {len(cells)} open cell(s) around cell {tuple(cells[0].tolist())}{where} are sealed off by "
                "walls from every side of the area where gas leaves: a source there has no steady state. Block "
                "those cells or open a door (docs/model.md §2)"
            )
    return Obstacles(**{k: jnp.asarray(a) for k, a in arrays.items()})
