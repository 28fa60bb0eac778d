"""Small batched dense kernels the banded solvers are built from."""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Below this size an unrolled Gauss-Jordan sweep in batch-minor layout beats XLA's batched LU-based
# inverse on CPU (measured at batch 1024: 1.7 µs vs 7.8 µs for 14 × 14, 10.6 µs vs 16.9 µs for 28 × 28).
_UNROLL_MAX = 32


def inverse_no_pivot(m: jax.Array, log_det: bool = False):
    """Inverse of a batch of matrices that need no pivoting (SPD matrices, nonsingular M-matrices).

    Both kinds keep every Gauss-Jordan pivot positive, so the sweep is stable without row exchanges.
    Small matrices use an unrolled sweep vectorised over the batch; large ones use ``jnp.linalg.inv``.
    No LAPACK call either way for small ones (a LAPACK custom call inside a loop run on several CPU devices
    at once under ``shard_map`` deadlocked XLA's CPU runtime: the learnt wind's evidence, 2026-12-24).

    Args:
        m: ``(..., n, n)`` matrices.
        log_det: also return ``log det m`` ``(...)``, the sum of the pivots' logarithms (static).

    Returns:
        ``(..., n, n)`` inverses (and the log-determinants).
    """
    n = m.shape[-1]
    if n > _UNROLL_MAX:
        return (jnp.linalg.inv(m), jnp.linalg.slogdet(m)[1]) if log_det else jnp.linalg.inv(m)
    a = jnp.moveaxis(jnp.moveaxis(m, -1, 0), -1, 0)  # (n, n, ...): batch in the minor (vector) dims
    logs = jnp.zeros(m.shape[:-2], m.dtype) if log_det else None
    for k in range(n):
        if log_det:
            logs = logs + jnp.log(a[k, k])
        piv = 1.0 / a[k, k]
        row = a[k] * piv
        col = a[:, k]
        a = a - col[:, None] * row[None, :]
        a = a.at[k, :].set(row)
        a = a.at[:, k].set(-col * piv)
        a = a.at[k, k].set(piv)
    inv = jnp.moveaxis(jnp.moveaxis(a, 0, -1), 0, -1)
    return (inv, logs) if log_det else inv


def solve_spd_unrolled(m: jax.Array, b: jax.Array) -> jax.Array:
    """``m⁻¹ b`` for one small symmetric positive definite ``m`` ``(n, n)``, ``b`` ``(n,)``.

    An unrolled Cholesky factorisation and two triangular sweeps, written element by element so that
    under ``vmap`` every operation is one vector operation across the batch (in the dual EMD solver's
    5 × 5 Newton systems: 53 vs 61 µs per pair with XLA's batched ``solve``, 18 steps, batch 1024).
    """
    n = b.shape[-1]
    low = [[None] * n for _ in range(n)]
    inv_diag = [None] * n
    for j in range(n):
        d = m[j, j] - sum(low[j][k] * low[j][k] for k in range(j))
        low[j][j] = jnp.sqrt(d)
        inv_diag[j] = 1.0 / low[j][j]
        for i in range(j + 1, n):
            low[i][j] = (m[i, j] - sum(low[i][k] * low[j][k] for k in range(j))) * inv_diag[j]
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum(low[i][k] * y[k] for k in range(i))) * inv_diag[i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, n))) * inv_diag[i]
    return jnp.stack(x)
