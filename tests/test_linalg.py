"""The small dense kernels against NumPy: batched no-pivot inverse and the unrolled SPD solve."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import linalg


def _spd(rng, batch, n):
    a = rng.normal(size=batch + (n, n))
    return a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(n)


@pytest.mark.parametrize("n", [1, 3, 5, 14])
def test_inverse_no_pivot_of_spd_and_m_matrices(n):
    rng = np.random.default_rng(n)
    spd = _spd(rng, (7,), n)
    m = -rng.uniform(0, 1, (7, n, n)) / n
    m[:, np.arange(n), np.arange(n)] = 1.5  # strictly diagonally dominant with non-positive off-diagonals
    for a in (spd, m):
        got = np.asarray(linalg.inverse_no_pivot(jnp.asarray(a)))
        np.testing.assert_allclose(got @ a, np.broadcast_to(np.eye(n), a.shape), atol=2e-3)


@pytest.mark.parametrize("n", [1, 2, 5, 7])
def test_solve_spd_unrolled_vmapped_equals_numpy(n):
    rng = np.random.default_rng(10 + n)
    m = _spd(rng, (9,), n)
    b = rng.normal(size=(9, n))
    got = np.asarray(jax.vmap(linalg.solve_spd_unrolled)(jnp.asarray(m), jnp.asarray(b)))
    ref = np.linalg.solve(m, b[..., None])[..., 0]
    np.testing.assert_allclose(got, ref, rtol=2e-3, atol=2e-3 * np.abs(ref).max())
    with jax.disable_jit():
        one = np.asarray(linalg.solve_spd_unrolled(jnp.asarray(m[0]), jnp.asarray(b[0])))
    np.testing.assert_allclose(one, ref[0], rtol=2e-3, atol=2e-3 * np.abs(ref[0]).max())
