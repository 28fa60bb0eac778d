"""Walls and blocked cells in the forward model, and ROS occupancy maps resampled to the grid.

The operator with obstacles is checked against an independent float64 assembly from the face fluxes
(written here, face by face), the banded solve against the dense one, global conservation (every source leaves
through the open sides), a room whose only way out is its door, and the maps against images written byte by
byte."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax.grid import Boundary
from gsljax.physics import forward
from gsljax.physics.obstacles import Obstacles, check_obstacles
from gsljax.physics.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyMap, load_map, obstacles_for
from gsljax.physics.world import Area


def _faces(shape, obs: Obstacles, boundary: Boundary):
    """Every face as ``(a, b, axis)``: ``b`` None off the grid (an area side), skipping walls and area walls."""
    nx, ny = shape
    blocked = np.asarray(obs.blocked)
    for x in range(nx):
        for y in range(ny):
            if blocked[x, y]:
                continue
            for axis, (dx, dy) in ((0, (1, 0)), (1, (0, 1))):
                bx, by = x + dx, y + dy
                if bx < nx and by < ny:
                    wall = np.asarray(obs.wall_x)[x, y] if axis == 0 else np.asarray(obs.wall_y)[x, y]
                    if not wall and not blocked[bx, by]:
                        yield (x, y), (bx, by), axis
                elif not (boundary.x_hi if axis == 0 else boundary.y_hi):
                    yield (x, y), None, axis  # the high side
            # the low sides
            if x == 0 and not boundary.x_lo:
                yield None, (x, y), 0
            if y == 0 and not boundary.y_lo:
                yield None, (x, y), 1


def _face_flux_rows(shape, wind, obs, boundary):
    """For each face, ``(a, b, coefficients)``: the flux from ``a`` to ``b`` (along +axis) as a linear form in
    ``f`` (a dict cell -> coefficient), ``J = −(f_b − f_a) + v (f_a + f_b) / 2``, off-grid cells ``f = 0``."""
    for a, b, axis in _faces(shape, obs, boundary):
        v = float(wind[axis])
        coef = {}
        if a is not None:
            coef[a] = 1.0 + v / 2
        if b is not None:
            coef[b] = coef.get(b, 0.0) - 1.0 + v / 2
        yield a, b, coef


def _dense_by_faces(shape, wind, obs, boundary):
    """``A`` assembled face by face: row ``c`` is the net outflow of open cell ``c``; blocked rows identity."""
    nx, ny = shape
    idx = lambda c: c[0] * ny + c[1]  # noqa: E731
    a = np.zeros((nx * ny, nx * ny))
    for lo, hi, coef in _face_flux_rows(shape, wind, obs, boundary):
        for cell, sign in ((lo, 1.0), (hi, -1.0)):  # the flux leaves lo, enters hi
            if cell is not None:
                for c, k in coef.items():
                    a[idx(cell), idx(c)] += sign * k
    for c in np.argwhere(np.asarray(obs.blocked)):
        a[idx(c), idx(c)] = 1.0
    return a


def _random_obstacles(rng, shape, boundary, density=0.25):
    while True:
        nx, ny = shape
        obs = Obstacles(
            blocked=jnp.asarray(rng.random((nx, ny)) < 0.1),
            wall_x=jnp.asarray(rng.random((nx - 1, ny)) < density),
            wall_y=jnp.asarray(rng.random((nx, ny - 1)) < density),
        )
        try:
            return check_obstacles(obs, shape, boundary)
        except ValueError:
            continue


@pytest.mark.parametrize("sides", [{}, {"x_lo": "wall", "y_hi": "wall"}])
def test_operator_with_obstacles_is_the_face_flux_assembly_and_the_banded_solve_the_dense_one(sides):
    rng = np.random.default_rng(0)
    shape = (7, 6)
    b = Boundary.parse(sides or "dirichlet")
    for _ in range(4):
        obs = _random_obstacles(rng, shape, b)
        wind = rng.uniform(-2, 2, 2)
        ref = _dense_by_faces(shape, wind, obs, b)
        np.testing.assert_allclose(forward.operator_dense(wind, shape, boundary=b, obstacles=obs), ref, atol=1e-12)
        u = np.where(np.asarray(obs.blocked), 0.0, rng.random(shape) * (rng.random(shape) < 0.3))
        with jax.enable_x64(True):
            f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(wind), boundary=b, obstacles=obs))
        np.testing.assert_allclose(f, np.linalg.solve(ref, u.ravel()).reshape(shape), rtol=1e-9, atol=1e-12)
        assert (f >= -1e-12).all() and (f[np.asarray(obs.blocked)] == 0).all()  # an M-matrix; no gas in a block
        # Conservation: what the sources emit leaves through the open sides, all of it.
        out = sum(  # a side face's flux J along +axis leaves at the high side, enters at the low one
            sum(k * f[c] for c, k in coef.items()) * (1.0 if hi is None else -1.0)
            for lo, hi, coef in _face_flux_rows(shape, wind, obs, b)
            if lo is None or hi is None
        )
        np.testing.assert_allclose(out, u.sum(), rtol=1e-9)


def test_a_room_empties_through_its_door_only():
    """A 3 x 3 room walled off in a 9 x 9 area but for one face: a source inside it sends all its gas out
    through the door, none through the walls, and outside the room the gas is strongest beside the door."""
    n = 9
    obs = Obstacles.open((n, n))
    wx, wy = np.zeros((n - 1, n), bool), np.zeros((n, n - 1), bool)
    wx[2, 3:6] = wx[5, 3:6] = True  # the room is x, y in 3..5: its west and east walls
    wy[3:6, 2] = wy[3:6, 5] = True  # south and north
    wx[5, 4] = False  # the door: east, at y = 4
    obs = obs.replace(wall_x=jnp.asarray(wx), wall_y=jnp.asarray(wy))
    u = np.zeros((n, n))
    u[3, 3] = 2.0
    wind = np.array([0.0, 0.8])  # blowing along the door's wall: the gas must still leave by the door
    with jax.enable_x64(True):
        f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(wind), obstacles=obs))
    door = -(f[6, 4] - f[5, 4]) + wind[0] * (f[5, 4] + f[6, 4]) / 2
    np.testing.assert_allclose(door, 2.0, rtol=1e-9)
    outside = f.copy()
    outside[3:6, 3:6] = -1
    assert np.unravel_index(np.argmax(outside), f.shape) == (6, 4)
    # Without the door the room is sealed: refused, naming a cell of it.
    with pytest.raises(ValueError, match=r"9 open cell\(s\) around cell \(3, 3\).*sealed"):
        sealed = obs.replace(wall_x=jnp.asarray(wx).at[5, 4].set(True))
        forward.solve(jnp.asarray(u), jnp.asarray(wind), obstacles=sealed)


def test_batched_obstacles_equal_each_alone_and_eager_equals_jitted():
    rng = np.random.default_rng(3)
    shape, b = (6, 5), Boundary()
    sets = [_random_obstacles(rng, shape, b) for _ in range(3)]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *sets)
    u = jnp.asarray(np.where(np.asarray(batch.blocked), 0.0, rng.random((3,) + shape)), jnp.float32)
    wind = jnp.asarray(rng.uniform(-1.5, 1.5, (3, 2)), jnp.float32)
    together = forward.solve(u, wind, obstacles=batch)
    for i, o in enumerate(sets):
        np.testing.assert_allclose(together[i], forward.solve(u[i], wind[i], obstacles=o), rtol=1e-5, atol=1e-7)
    with jax.disable_jit():
        eager = forward.solve(u[0], wind[0], obstacles=sets[0])
    np.testing.assert_allclose(eager, together[0], rtol=1e-5, atol=1e-7)
    # One set for a batch of sources broadcasts; the residual of the solve vanishes.
    f = forward.solve(u[:2] * 0 + u[0], wind[0], obstacles=sets[0])
    assert float(jnp.abs(forward.residual(f[1], u[0], wind[0], obstacles=sets[0])).max()) < 1e-5


def test_bad_obstacles_are_refused():
    u, w = jnp.zeros((5, 4)), jnp.zeros(2)
    obs = Obstacles.open((5, 4))
    with pytest.raises(ValueError, match=r"wall_x: expected shape \(\.\.\., 4, 4\)"):
        forward.solve(u, w, obstacles=obs.replace(wall_x=jnp.zeros((5, 4), bool)))
    with pytest.raises(ValueError, match="booleans"):
        forward.solve(u, w, obstacles=obs.replace(blocked=jnp.full((5, 4), 2)))
    with pytest.raises(TypeError, match="Obstacles"):
        forward.solve(u, w, obstacles=np.zeros((5, 4), bool))
    with pytest.raises(ValueError, match="a source lies in a blocked cell"):
        forward.solve(u.at[1, 1].set(1.0), w, obstacles=Obstacles.from_blocked(np.eye(5, 4)))
    with pytest.raises(ValueError, match="every cell is blocked"):
        forward.solve(u, w, obstacles=Obstacles.from_blocked(np.ones((5, 4))))


def _write_pgm(path, rows):
    """A binary PGM (P5) written by hand: ``rows`` ``(height, width)`` uint8, the first row the image's top."""
    rows = np.asarray(rows, np.uint8)
    path.write_bytes(f"P5\n{rows.shape[1]} {rows.shape[0]}\n255\n".encode() + rows.tobytes())


def _building_pixels():
    """A 60 x 40 pixel map (0.1 m) of a 6 x 4 m floor, as ROS saves one (254 free, 0 occupied, 205 unknown):
    an interior wall at x = 2.9-3.1 m with a door at y = 1.2-2.0 m, a pillar at (0.8-1.6, 2.4-3.2) m, an unknown
    strip along the top."""
    img = np.full((40, 60), 254, np.uint8)  # [row from the top, column]
    img[:2, :] = 205  # unknown along the top
    img[:, 29:31] = 0  # the wall: columns 29, 30 (x = 2.9-3.1 m)
    img[40 - 20 : 40 - 12, 29:31] = 254  # the door: y = 1.2-2.0 m (pixel rows 12..19 from the bottom)
    img[8:16, 8:16] = 0  # the pillar: pixel rows 24..31 from the bottom, columns 8..15
    return img


def test_a_ros_map_resampled_to_the_grid(tmp_path):
    _write_pgm(tmp_path / "floor.pgm", _building_pixels())
    (tmp_path / "floor.yaml").write_text(
        "image: floor.pgm\nresolution: 0.1\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
    )
    m = load_map(tmp_path / "floor.yaml")
    assert m.cells.shape == (60, 40) and m.origin == (-1.0, 2.0) and m.resolution == 0.1
    assert m.cells[29, 25] == OCCUPIED and m.cells[29, 13] == FREE  # the wall, its door
    assert m.cells[5, 39] == UNKNOWN and m.cells[29, 39] == OCCUPIED
    assert m.cells[12, 28] == OCCUPIED and m.cells[12, 22] == FREE  # the pillar, counted from the bottom
    area = Area(6.0, 4.0, (15, 10))  # 0.4 m cells, the area on the map's own origin
    obs = m.obstacles(area)
    wx = np.asarray(obs.wall_x)
    # The wall (2.9-3.1 m) lies inside the cells x = 7 (2.8-3.2 m), half of their pixels: not blocked, but the
    # straight passages from their centre to either neighbour's cross it, except at the door.
    assert np.asarray(obs.blocked)[7].sum() == 0
    assert wx[6].tolist() == wx[7].tolist()
    assert [y for y in range(10) if not wx[7, y]] == [3, 4]  # the door: y = 1.2-2.0 m, cells 3 and 4
    assert np.asarray(obs.blocked)[2:4, 6:8].all() and np.asarray(obs.blocked).sum() == 4  # the pillar
    # The gas of a source west of the wall crosses it at the door.
    u = jnp.zeros((15, 10)).at[2, 2].set(1.0)
    f = np.asarray(forward.solve(u, jnp.zeros(2), obstacles=obs))
    assert f[8, 4] > 3 * f[8, 8]
    # The area elsewhere on the map; beyond it, refused.
    assert not np.asarray(m.obstacles(Area(2.4, 4.0, (6, 10)), offset=(2.6, 2.0)).blocked).any()
    with pytest.raises(ValueError, match="reaches beyond the map"):
        m.obstacles(area, offset=(0.0, 2.0))


def test_negated_png_maps_sealed_rooms_and_the_in_python_forms(tmp_path):
    from PIL import Image

    occ = np.zeros((20, 20), bool)  # [x, y]
    occ[8:12, 8:12] = True  # a block
    occ[0:6, 14] = occ[6, 14:20] = True  # a room in the top-left corner with no door: sealed
    rows = np.where(occ, 255, 0).astype(np.uint8).T[::-1]  # negate: white occupied
    Image.fromarray(rows).save(tmp_path / "m.png")
    (tmp_path / "m.yaml").write_text(
        "image: m.png\nresolution: 0.5\norigin: [0, 0, 0]\nnegate: 1\noccupied_thresh: 0.65\nfree_thresh: 0.25\n"
    )
    area = Area(10.0, 10.0, (10, 10))
    with pytest.warns(UserWarning, match="sealed off"):
        a = obstacles_for(tmp_path / "m.yaml", area, boundary={"x_lo": "wall", "y_hi": "wall"})
    assert np.asarray(a.blocked)[4:6, 4:6].all()
    assert np.asarray(a.blocked)[0:3, 7:10].all()  # the sealed room, blocked
    # The same map as an array, and the image alone (covering the area): the same obstacles.
    b = OccupancyMap.from_array(occ, 0.5).obstacles(area)  # open sides: the room drains by the area's top
    assert not np.asarray(b.blocked)[0:3, 7:10].any() and np.asarray(b.blocked)[4:6, 4:6].all()
    Image.fromarray(np.where(occ, 0, 254).astype(np.uint8).T[::-1]).save(tmp_path / "plain.png")
    c = obstacles_for(tmp_path / "plain.png", area)
    for k in ("blocked", "wall_x", "wall_y"):
        np.testing.assert_array_equal(getattr(b, k), getattr(c, k))
    d = obstacles_for(np.asarray(b.blocked), area)
    np.testing.assert_array_equal(d.blocked, b.blocked)
    assert not np.asarray(d.wall_x).any()
    with pytest.raises(ValueError, match=r"boolean \(10, 10\) array"):
        obstacles_for(np.zeros((9, 10), bool), area)


_GOOD = {"image": "m.pgm", "resolution": "0.1", "origin": "[0, 0, 0]", "negate": "0", "occupied_thresh": "0.65",
         "free_thresh": "0.2"}  # fmt: skip


def _yaml(**change):
    keys = {**_GOOD, **change}
    return "".join(f"{k}: {v}\n" for k, v in keys.items() if v is not None)


@pytest.mark.parametrize(
    "text, match",
    [
        (_yaml(free_thresh=None), r"missing key\(s\) \['free_thresh'\]"),
        (_yaml(foo="1"), r"unknown key\(s\) \['foo'\]"),
        (_yaml(origin="[0, 0, 0.5]"), "rotated"),
        (_yaml(origin="[0, 0]"), r"\[x, y, yaw\]"),
        (_yaml(occupied_thresh="0.2", free_thresh="0.65"), "free_thresh < occupied_thresh"),
        (_yaml(resolution="-1"), "resolution must be a positive number"),
        (_yaml(image="bad.pgm"), "not an image"),
        ("- a list\n", "expected a mapping"),
    ],
)
def test_malformed_maps_are_refused_naming_the_file(tmp_path, text, match):
    _write_pgm(tmp_path / "m.pgm", np.full((4, 4), 254))
    (tmp_path / "bad.pgm").write_bytes(b"P5\n4 4\n255\n")  # truncated: no pixels
    (tmp_path / "x.yaml").write_text(text)
    with pytest.raises(ValueError, match=match) as e:
        load_map(tmp_path / "x.yaml")
    assert "x.yaml" in str(e.value)
    with pytest.raises(FileNotFoundError):
        load_map(tmp_path / "none.yaml")
