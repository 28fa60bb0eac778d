"""Forward model: residual, superposition, positivity, symmetry, analytic point source, walls."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special

from gsljax.physics import forward

RNG = np.random.default_rng(0)
WALLS = [
    "dirichlet",
    {"x_lo": "neumann"},
    {"y_hi": "wall", "x_hi": "wall"},
    {"x_lo": "wall", "x_hi": "wall", "y_lo": "wall"},
]


@pytest.mark.parametrize("boundary", WALLS)
@pytest.mark.parametrize("shape", [(14, 14), (5, 9), (1, 4), (7, 1)])
def test_matches_dense_operator(shape, boundary):
    wind = np.array([0.8, -1.3])
    u = RNG.uniform(0, 1, shape)
    f = np.asarray(forward.solve(u, wind, boundary=boundary), np.float64)
    a = forward.operator_dense(wind, shape, boundary=boundary)
    assert np.abs(a @ f.ravel() - u.ravel()).max() < 1e-4 * np.abs(u).max() * max(1.0, np.abs(f).max())
    # Relative to the field's scale: with walls and wind blowing into them f can reach ~1e7 (float32).
    res = forward.residual(f, u, wind, boundary=boundary)
    assert float(jnp.abs(res).max()) < 1e-4 * max(1.0, np.abs(f).max())


def test_operator_rows_are_the_model_md_stencil():
    # 4 f[x,y] - neighbours + vx (f[x+1]-f[x-1])/2 + vy (f[y+1]-f[y-1])/2, f = 0 outside.
    vx, vy = 0.6, -0.4
    a = forward.operator_dense([vx, vy], (4, 5))
    c = 2 * 5 + 2
    assert a[c, c] == 4
    assert a[c, c + 5] == pytest.approx(-1 + vx / 2)
    assert a[c, c - 5] == pytest.approx(-1 - vx / 2)
    assert a[c, c + 1] == pytest.approx(-1 + vy / 2)
    assert a[c, c - 1] == pytest.approx(-1 - vy / 2)
    assert np.count_nonzero(a[c]) == 5


def test_superposition_and_scaling():
    wind = jnp.array([0.3, 0.9])
    u1 = jnp.asarray(RNG.uniform(0, 1, (10, 12)))
    u2 = jnp.asarray(RNG.uniform(-1, 1, (10, 12)))
    f = forward.solve(jnp.stack([u1, u2, 2 * u1 - 3 * u2]), wind)
    np.testing.assert_allclose(f[2], 2 * f[0] - 3 * f[1], atol=1e-5)


@pytest.mark.parametrize("boundary", WALLS)
def test_positivity(boundary):
    # The M-matrix property holds up to |v| = 2; with walls, wind into a wall piles gas up like exp(|v| L),
    # beyond float32's range for |v| near 2, so the walled cases use |v| <= 1.
    vmax = 2.0 if boundary == "dirichlet" else 1.0
    winds = jnp.asarray(RNG.uniform(-vmax, vmax, (64, 2)))
    u = jnp.asarray(RNG.uniform(0, 1, (64, 9, 11)) * (RNG.uniform(size=(64, 9, 11)) < 0.2))
    f = forward.solve(u, winds, boundary=boundary)
    assert bool(jnp.isfinite(f).all())
    assert bool((f >= 0).all())


def test_mirror_symmetry():
    u = jnp.asarray(RNG.uniform(0, 1, (11, 8)))
    f = forward.solve(u, jnp.array([0.7, -0.2]))
    f_mirror = forward.solve(u[::-1], jnp.array([-0.7, -0.2]))
    np.testing.assert_allclose(f_mirror, f[::-1], rtol=1e-5, atol=1e-7)
    f_mirror_y = forward.solve(u[:, ::-1], jnp.array([0.7, 0.2]))
    np.testing.assert_allclose(f_mirror_y, f[:, ::-1], rtol=1e-5, atol=1e-7)


def test_batch_broadcast_and_vmap_equal_loop():
    u = jnp.asarray(RNG.uniform(0, 1, (6, 7, 7)))
    w = jnp.asarray(RNG.uniform(-1, 1, (6, 2)))
    batched = forward.solve(u, w)
    looped = jnp.stack([forward.solve(u[i], w[i]) for i in range(6)])
    vmapped = jax.vmap(lambda a, b: forward.solve(a, b))(u, w)
    np.testing.assert_allclose(batched, looped, atol=1e-6)
    np.testing.assert_allclose(vmapped, looped, atol=1e-6)
    shared = forward.solve(u, w[0])
    np.testing.assert_allclose(shared[3], forward.solve(u[3], w[0]), atol=1e-6)


def _point_source_error(n, wind):
    """Max relative error against the free-space Green's function on the ring 3 <= r <= 6."""
    c = n // 2
    u = jnp.zeros((n, n)).at[c, c].set(1.0)
    f = np.asarray(forward.solve(u, jnp.asarray(wind)), np.float64)
    x, y = np.meshgrid(np.arange(n) - c, np.arange(n) - c, indexing="ij")
    r = np.hypot(x, y)
    speed = np.hypot(*wind)
    exact = np.exp((wind[0] * x + wind[1] * y) / 2) * special.k0(speed * r / 2 + 1e-300) / (2 * np.pi)
    ring = (r >= 3) & (r <= 6)
    return np.abs(f[ring] - exact[ring]).max() / np.abs(exact[ring]).max()


def test_free_space_point_source():
    # f(r) = exp(v·r/2) K0(|v| r/2) / (2π) solves -∇²f + v·∇f = δ in the plane. Away from the source
    # the 5-point scheme matches it to O(h²); the big grid keeps the Dirichlet border far away.
    assert _point_source_error(121, (0.4, -0.3)) < 0.02
    assert _point_source_error(121, (0.8, 0.0)) < 0.03


def test_point_source_converges_under_refinement():
    # Refine h: the same physical problem with cell size h uses wind v·h and source 1 (mass) in cell units,
    # so comparing at fixed physical radius the error must shrink roughly like h².
    v = np.array([0.6, 0.2])
    errs = []
    for h in (1.0, 0.5):
        n = int(round(81 / h)) | 1
        c = n // 2
        u = jnp.zeros((n, n)).at[c, c].set(1.0)
        f = np.asarray(forward.solve(u, jnp.asarray(v * h)), np.float64)
        x, y = np.meshgrid((np.arange(n) - c) * h, (np.arange(n) - c) * h, indexing="ij")
        r = np.hypot(x, y)
        exact = np.exp((v[0] * x + v[1] * y) / 2) * special.k0(np.hypot(*v) * r / 2 + 1e-300) / (2 * np.pi)
        ring = (r >= 4) & (r <= 8)
        errs.append(np.abs(f[ring] - exact[ring]).max() / np.abs(exact[ring]).max())
    assert errs[1] < errs[0] / 2.5, errs


@pytest.mark.parametrize("boundary", WALLS)
def test_flux_conservation(boundary):
    # Σ u = the total flux leaving through the open (Dirichlet) faces; none crosses a wall.
    from gsljax.grid import Boundary

    nx, ny = 9, 7
    vx, vy = 0.7, -0.5
    u = RNG.uniform(0, 1, (nx, ny))
    f = np.asarray(forward.solve(u, jnp.array([vx, vy]), boundary=boundary), np.float64)
    b = Boundary.parse(boundary)
    # Face flux J = -(f_out - f_in) + v (f_out + f_in)/2 outward, with f_out = 0 at an open face.
    out = 0.0
    if not b.x_hi:
        out += np.sum(f[-1] * (1 + vx / 2))
    if not b.x_lo:
        out += np.sum(f[0] * (1 - vx / 2))
    if not b.y_hi:
        out += np.sum(f[:, -1] * (1 + vy / 2))
    if not b.y_lo:
        out += np.sum(f[:, 0] * (1 - vy / 2))
    assert out == pytest.approx(u.sum(), rel=1e-4)


def test_large_grid_solves():
    u = jnp.zeros((200, 200)).at[100, 80].set(1.0)
    f = forward.solve(u, jnp.array([0.5, 0.5]))
    assert bool(jnp.isfinite(f).all()) and float(f.min()) >= -1e-7
    assert float(jnp.abs(forward.residual(f, u, jnp.array([0.5, 0.5]))).max()) < 1e-4


def test_large_batches_are_solved_in_chunks_equal_to_one_at_a_time():
    """Batches above forward._CHUNK go through the chunked path, padded to whole chunks."""
    rng = np.random.default_rng(4)
    n = forward._CHUNK + 44  # one full chunk and a padded one (300 = 5 × 60 for the 2-d batch below)
    u = jnp.asarray(rng.uniform(0, 1, (n, 6, 5)), jnp.float32)
    w = jnp.asarray(rng.uniform(-1.5, 1.5, (n, 2)), jnp.float32)
    f = forward.solve(u, w)
    for i in (0, forward._CHUNK - 1, forward._CHUNK, n - 1):
        np.testing.assert_allclose(f[i], forward.solve(u[i], w[i]), rtol=1e-5, atol=1e-6)
    f2 = forward.solve(u.reshape(5, n // 5, 6, 5), w.reshape(5, n // 5, 2))
    np.testing.assert_allclose(f2.reshape(f.shape), f, rtol=1e-6, atol=1e-7)
    a = forward.operator_dense(np.asarray(w[-1], np.float64), (6, 5))
    np.testing.assert_allclose(a @ np.asarray(f[-1], np.float64).ravel(), np.asarray(u[-1]).ravel(), atol=1e-4)
