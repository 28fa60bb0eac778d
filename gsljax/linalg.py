"""Small batched dense kernels the banded solvers are built from."""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Below this size an unrolled Gauss-Jordan sweep in batch-minor layout beats XLA's batched LU-based
# inverse on CPU (measured at batch 1024: 1.7 µs vs 7.8 µs for 14 × 14, 10.6 µs vs 16.9 µs for 28 × 28).
_UNROLL_MAX = 32


def inverse_no_pivot(m: jax.Array) -> jax.Array:
    """Inverse of a batch of matrices that need no pivoting (SPD matrices, nonsingular M-matrices).

    Both kinds keep every Gauss-Jordan pivot positive, so the sweep is stable without row exchanges.
    Small matrices use an unrolled sweep vectorised over the batch; large ones use ``jnp.linalg.inv``.

    Args:
        m: ``(..., n, n)`` matrices.

    Returns:
        ``(..., n, n)`` inverses.
    """
    n = m.shape[-1]
    if n > _UNROLL_MAX:
        return jnp.linalg.inv(m)
    a = jnp.moveaxis(jnp.moveaxis(m, -1, 0), -1, 0)  # (n, n, ...): batch in the minor (vector) dims
    for k in range(n):
        piv = 1.0 / a[k, k]
        row = a[k] * piv
        col = a[:, k]
        a = a - col[:, None] * row[None, :]
        a = a.at[k, :].set(row)
        a = a.at[:, k].set(-col * piv)
        a = a.at[k, k].set(piv)
    return jnp.moveaxis(jnp.moveaxis(a, 0, -1), 0, -1)
