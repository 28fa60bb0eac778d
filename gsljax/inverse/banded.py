"""The Gaussian posterior of the SBL model for fixed prior variances γ, by banded linear algebra (eqs. 4-7).

The model (docs/model.md §5): ``p(f | u) ∝ exp(-τs/2 ‖A f - u‖²)``, ``p(o | f) ∝ exp(-τm/2 Σ_t (f[c_t] - o_t)²)``,
``u_c ~ N(0, γ_c)``. The banded form (docs/model.md §5b): with ``D = diag(γ + 1/τs)``,
``Q = Aᵀ D⁻¹ A + τm N`` is block pentadiagonal over x-lines. A block LDLᵀ sweep over the lines and the
Takahashi selected-inversion sweep back give the mean and every entry of ``Σ_f = Q⁻¹`` within two lines of
the diagonal, which is all that ``Var(f)`` and ``Var(u)`` need. Cost ``O(nx · ny³)`` per posterior,
independent of the number of measurements. :mod:`gsljax.inverse` (one-shot) and :mod:`gsljax.inverse.incremental`
(one measurement at a time) are built on it.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from gsljax.grid import OFFSETS, flat_index, shift
from gsljax.inverse.config import Posterior
from gsljax.linalg import inverse_no_pivot
from gsljax.physics.forward import apply_stencil

# The most an over-relaxed update may set γ to, in the model's unit (§5f): SBLConfig.RANGES' largest γ0, what
# float32 solves. Where the data leave a cell unconstrained (three zero-flux walls in still air) E[u²]/γ stays
# above 1 and the over-relaxed step compounds it: γ reached float32's largest value within ~20 refreshes
# (benchmarks/soak.py; 1e5 still left non-finite posteriors there). The largest γ of 128 Greedy or Random
# episodes in each evaluated world was 345 (the plume world), so it changes nothing there.
GAMMA_MAX = 1e3
# Offsets δ = (dx, dy) with Q[j, j+δ] possibly non-zero and δ "upper" (dx > 0, or dx = 0 and dy >= 0).
# AᵀA couples cells up to two steps apart; the lower half follows by symmetry.
_UPPER = ((0, 0), (0, 1), (0, 2), (1, -1), (1, 0), (1, 1), (2, 0))


def _diag(vals: jax.Array, k: int) -> jax.Array:
    """``M[..., y, y + k] = vals[..., y]`` as a dense ``(..., ny, ny)`` matrix."""
    ny = vals.shape[-1]
    return vals[..., :, None] * jnp.eye(ny, k=k, dtype=vals.dtype)


def _take_diag(m: jax.Array, k: int) -> jax.Array:
    """``out[..., y] = m[..., y, y + k]`` (0 where ``y + k`` is outside)."""
    d = jnp.diagonal(m, offset=k, axis1=-2, axis2=-1)
    missing = m.shape[-1] - d.shape[-1]
    pad = [(0, 0)] * (d.ndim - 1) + [(0, missing) if k >= 0 else (missing, 0)]
    return jnp.pad(d, pad)


def _precision_bands(coef: jax.Array, weight: jax.Array) -> dict:
    """``Q[j, j+δ]`` of ``Aᵀ diag(weight) A`` for every upper offset δ, each ``(..., nx, ny)``."""
    out = {}
    for delta in _UPPER:
        acc = jnp.zeros_like(weight)
        for k1, o1 in enumerate(OFFSETS):
            o2 = (o1[0] + delta[0], o1[1] + delta[1])
            if o2 in OFFSETS:
                k2 = OFFSETS.index(o2)
                # Row r = j - o1 holds A[r, j] = coef[k1, r] and A[r, j + δ] = coef[k2, r].
                acc = acc + shift(coef[..., k1, :, :] * weight * coef[..., k2, :, :], -o1[0], -o1[1])
        out[delta] = acc
    return out


def _sigma_full(bands: dict, delta: tuple[int, int]) -> jax.Array:
    """``Σ[j, j+δ]`` over cells ``j`` for any δ within the 13-point stencil, from the upper bands."""
    if delta in bands:
        return bands[delta]
    neg = (-delta[0], -delta[1])
    return shift(bands[neg], delta[0], delta[1])


def _block2(a11, a12, a22):
    """The symmetric ``2 × 2`` block matrix ``[[a11, a12], [a12ᵀ, a22]]``."""
    top = jnp.concatenate([a11, a12], -1)
    bot = jnp.concatenate([jnp.swapaxes(a12, -1, -2), a22], -1)
    return jnp.concatenate([top, bot], -2)


def forward_sweep(coef, counts, sums, gamma, tau_s: float, tau_m: float, log_det: bool = False):
    """The block LDLᵀ elimination of ``Q = Aᵀ D⁻¹ A + τm N`` with the right-hand side ``b = τm · sums``, line by
    line (all inputs ``(..., nx, ny)``): ``(p_inv, l, z, q00, log_det_q)`` with the lines first — ``p_inv``
    ``(nx, ..., ny, ny)`` the inverse pivot blocks, ``l`` ``(nx, ..., 2ny, ny)`` the multipliers of lines ``i+1``
    and ``i+2``, ``z`` ``(nx, ..., ny)`` the lines of ``L⁻¹ b`` (so ``bᵀ Q⁻¹ b = Σ_i z_iᵀ P_i⁻¹ z_i``) —, ``Q``'s
    diagonal ``q00`` ``(..., nx, ny)`` and, with ``log_det`` (static), ``log det Q`` ``(...)`` from the sweep's own
    pivots (no LAPACK call; ``None`` without).
    The evidence needs no more (:mod:`gsljax.inverse.evidence`); :func:`factor_posterior` sweeps back from it."""
    nx, ny = counts.shape[-2:]
    d = gamma + 1.0 / tau_s
    q = _precision_bands(coef, 1.0 / d)
    q00 = q[(0, 0)] + tau_m * counts

    # Line blocks: diagonal Q[i,i], first off-diagonal Q[i,i+1], second off-diagonal Q[i,i+2].
    upper = _diag(q[(0, 1)], 1) + _diag(q[(0, 2)], 2)
    qd = _diag(q00, 0) + upper + jnp.swapaxes(upper, -1, -2)
    q1 = _diag(q[(1, 0)], 0) + _diag(q[(1, 1)], 1) + _diag(q[(1, -1)], -1)
    q2d = q[(2, 0)]
    rhs = tau_m * sums

    # Lines first, padded with two decoupled identity lines so every step sees lines i, i+1, i+2.
    qd = jnp.moveaxis(qd, -3, 0)
    q1 = jnp.moveaxis(q1, -3, 0)
    q2d = jnp.moveaxis(q2d, -2, 0)
    rhs = jnp.moveaxis(rhs, -2, 0)
    eye = jnp.broadcast_to(jnp.eye(ny, dtype=qd.dtype), qd.shape[1:])
    zm = jnp.zeros_like(eye)
    zv = jnp.zeros_like(rhs[0])
    qd_p = jnp.concatenate([qd, eye[None], eye[None]], 0)
    q1_p = jnp.concatenate([q1, zm[None], zm[None]], 0)
    rhs_p = jnp.concatenate([rhs, zv[None], zv[None]], 0)

    w0 = _block2(qd_p[0], q1_p[0], qd_p[1])
    r0 = jnp.concatenate([rhs_p[0], rhs_p[1]], -1)

    # FORWARD SWEEP: block LDLᵀ, eliminating one x-line per step. Line i couples to line i+2 only
    # through the diagonal Q[i, i+2], so that part of the rank-ny update is elementwise.
    def eliminate(carry, xs):
        w, r = carry
        q2_i, q1_next, qd_next2, rhs_next2 = xs
        pivot = w[..., :ny, :ny]
        p_inv, logs = inverse_no_pivot(pivot, log_det=True) if log_det else (inverse_no_pivot(pivot), None)
        r1 = w[..., ny:, :ny]  # Schur block of line i+1 against line i
        l1 = r1 @ p_inv
        l2 = q2_i[..., :, None] * p_inv  # diag(Q[i+2, i]) P⁻¹
        u11 = l1 @ jnp.swapaxes(r1, -1, -2)
        u12 = l1 * q2_i[..., None, :]
        u22 = l2 * q2_i[..., None, :]
        w_new = _block2(w[..., ny:, ny:] - u11, q1_next - u12, qd_next2 - u22)
        z = r[..., :ny]
        r_new = jnp.concatenate(
            [
                r[..., ny:] - jnp.einsum("...ij,...j->...i", l1, z),
                rhs_next2 - q2_i * (p_inv @ z[..., None])[..., 0],
            ],
            -1,
        )
        return (w_new, r_new), (p_inv, jnp.concatenate([l1, l2], -2), z, logs)

    _, (p_inv, l, z, logs) = jax.lax.scan(eliminate, (w0, r0), (q2d, q1_p[1 : nx + 1], qd_p[2:], rhs_p[2:]))
    return p_inv, l, z, q00, None if logs is None else jnp.sum(logs, axis=0)


def factor_posterior(coef, counts, sums, gamma, tau_s: float, tau_m: float):
    """Gaussian posterior marginals for fixed ``γ`` (docs/model.md §5b); all inputs ``(..., nx, ny)``.

    Returns ``f_mean, f_var, u_mean, u_var`` and what the incremental update reuses: ``asa =
    diag(A Σ_f Aᵀ)`` and the block LDLᵀ factors of ``Q`` (``p_inv`` ``(..., nx, ny, ny)``, the inverse
    pivot blocks; ``l`` ``(..., nx, 2ny, ny)``, the multipliers of lines ``i+1`` and ``i+2``).
    """
    ny = counts.shape[-1]
    p_inv, l, z, q00, _ = forward_sweep(coef, counts, sums, gamma, tau_s, tau_m)
    dtype = p_inv.dtype
    eye = jnp.broadcast_to(jnp.eye(ny, dtype=dtype), p_inv.shape[1:])
    zm = jnp.zeros_like(eye)
    r0 = jnp.zeros(z.shape[1:-1] + (2 * ny,), dtype)

    # BACKWARD SWEEP: back substitution for the mean and Takahashi recursion for the band of Σ.
    def select(carry, xs):
        x_next, s = carry
        p_inv_i, l_i, z_i = xs
        x_i = jnp.einsum("...ij,...j->...i", p_inv_i, z_i) - jnp.einsum("...ji,...j->...i", l_i, x_next)
        sl = s @ l_i
        s_ii = p_inv_i + jnp.swapaxes(l_i, -1, -2) @ sl
        s_next_i = -sl[..., :ny, :]  # Σ[line i+1, line i]
        s_next2_i = -sl[..., ny:, :]  # Σ[line i+2, line i]
        s_new = _block2(s_ii, jnp.swapaxes(s_next_i, -1, -2), s[..., :ny, :ny])
        x_new = jnp.concatenate([x_i, x_next[..., :ny]], -1)
        s_nt = jnp.swapaxes(s_next_i, -1, -2)
        band = jnp.stack(
            [
                _take_diag(s_ii, 0),
                _take_diag(s_ii, 1),
                _take_diag(s_ii, 2),
                _take_diag(s_nt, -1),
                _take_diag(s_nt, 0),
                _take_diag(s_nt, 1),
                _take_diag(s_next2_i, 0),
            ],
            0,
        )
        return (x_new, s_new), (x_i, band)

    s0 = _block2(eye, zm, eye)
    x0 = jnp.zeros_like(r0)
    _, (mean, band) = jax.lax.scan(select, (x0, s0), (p_inv, l, z), reverse=True)
    f_mean = jnp.moveaxis(mean, 0, -2)
    band = jnp.moveaxis(band, 0, -2)  # (7, ..., nx, ny) with the line axis put back
    sig = {delta: band[k] for k, delta in enumerate(_UPPER)}

    # Var(u) needs diag(A Σ Aᵀ)_r = Σ_{o1,o2} A[r, r+o1] A[r, r+o2] Σ[r+o1, r+o2].
    asa = jnp.zeros_like(f_mean)
    for k1, o1 in enumerate(OFFSETS):
        for k2, o2 in enumerate(OFFSETS):
            s12 = _sigma_full(sig, (o2[0] - o1[0], o2[1] - o1[1]))
            asa = asa + coef[..., k1, :, :] * coef[..., k2, :, :] * shift(s12, o1[0], o1[1])

    u_mean, u_var = source_marginals(coef, f_mean, asa, gamma, tau_s)
    # Σ_cc >= 1/Q_cc for any SPD Q (the variance given every other cell): an exact floor that float32
    # round-off in the selected inversion must not cross (it did, by -8e-5, at the defaults).
    f_var = jnp.maximum(sig[(0, 0)], 1.0 / q00)
    return f_mean, f_var, u_mean, u_var, asa, jnp.moveaxis(p_inv, 0, -3), jnp.moveaxis(l, 0, -3)


def precision_diag(coef, counts, gamma, tau_s: float, tau_m: float) -> jax.Array:
    """``Q_cc = (Aᵀ D⁻¹ A)_cc + τm N_c``, each ``(..., nx, ny)``: ``1/Q_cc`` is an exact lower bound on ``Var(f_c)``."""
    w = 1.0 / (gamma + 1.0 / tau_s)
    out = tau_m * counts
    for k, o in enumerate(OFFSETS):
        out = out + shift(coef[..., k, :, :] ** 2 * w, -o[0], -o[1])
    return out


def source_marginals(coef, f_mean, asa, gamma, tau_s):
    """``E[u] = Γ D⁻¹ A μ_f`` and ``Var(u) = γ/(1 + τs γ) + (γ/d)² diag(A Σ_f Aᵀ)`` (docs/model.md §5b).

    ``A Σ_f Aᵀ = (D⁻¹ + A⁻ᵀ M A⁻¹)⁻¹`` lies between 0 and ``D`` (Loewner order), so its diagonal is
    clipped to ``[0, d]``: float32 round-off in the stencil quadratic form must not make ``Var(u)``
    negative (then ``γ = E[u²]`` would turn negative and the next factorisation indefinite).
    """
    d = gamma + 1.0 / tau_s
    ratio = gamma / d
    asa = jnp.clip(asa, 0.0, d)
    return ratio * apply_stencil(coef, f_mean), gamma / (1.0 + tau_s * gamma) + ratio**2 * asa


def gaussian_posterior(coef, counts, sums, gamma, tau_s: float, tau_m: float):
    """``f_mean, f_var, u_mean, u_var`` of the Gaussian posterior for fixed ``γ`` (see :func:`factor_posterior`)."""
    return factor_posterior(coef, counts, sums, gamma, tau_s, tau_m)[:4]


def sigma_column(p_inv, l, e):
    """``Q⁻¹ e`` from the block LDLᵀ factors of :func:`factor_posterior`; ``e`` ``(..., nx, ny)``.

    Two sweeps of small matrix-vector products over the lines, about ``10 · nx · ny²`` flops. Unrolled
    over the lines (``nx`` is static): a ``scan`` would transpose the factors to line-major order under
    ``vmap`` on every call (measured 18 µs vs 11 µs per scenario at batch 1024 on 14 × 14).
    """
    nx, ny = e.shape[-2:]
    zero = jnp.zeros_like(e[..., 0, :])
    rhs = [e[..., i, :] for i in range(nx)] + [zero, zero]
    mv = functools.partial(jnp.einsum, "...ij,...j->...i")
    # Forward: z_i is line i of L⁻¹ e; r carries the partially eliminated lines i+1, i+2.
    r = jnp.concatenate([rhs[0], rhs[1]], -1)
    zs = []
    for i in range(nx):
        z = r[..., :ny]
        zs.append(z)
        r = jnp.concatenate([r[..., ny:], rhs[i + 2]], -1) - mv(l[..., i, :, :], z)
    # Backward: x_i = P_i⁻¹ z_i - L_iᵀ [x_{i+1}; x_{i+2}].
    x_next = jnp.zeros_like(r)
    xs = [None] * nx
    for i in reversed(range(nx)):
        xs[i] = mv(p_inv[..., i, :, :], zs[i]) - mv(jnp.swapaxes(l[..., i, :, :], -1, -2), x_next)
        x_next = jnp.concatenate([xs[i], x_next[..., :ny]], -1)
    return jnp.stack(xs, -2)


def in_units(post: Posterior, scale) -> Posterior:
    """A posterior of the normalised model (measurements divided by ``scale``) in the measurements' units:
    means and the shot noise times ``scale``, variances and ``γ`` times ``scale²`` (docs/model.md §5f).
    ``scale`` ``(...)``."""
    s0 = jnp.asarray(scale)
    s = s0[..., None, None]
    tau = None if post.tau_m is None else post.tau_m / s0**2
    shot = None if post.shot_noise is None else post.shot_noise * s0
    means = (post.f_mean * s, post.f_var * s**2, post.u_mean * s, post.u_var * s**2, post.gamma * s**2)
    return Posterior(*means, tau, post.relative_noise, shot, post.wind)


def scale_range(dtype) -> tuple[float, float]:
    """The measurement units ``dtype`` can carry: ``(tiny^0.4, max^0.4)`` of its range, about
    ``(5e-16, 1.5e15)`` in float32. Variances are the normalised model's times ``scale²``; the bounds leave
    them a factor ``max^0.2`` (5e7 in float32) of headroom each way."""
    fi = jnp.finfo(dtype)
    return float(fi.tiny) ** 0.4, float(fi.max) ** 0.4


def data_scale(values, mask=None) -> jax.Array:
    """The measurement scale of a log: the largest ``|o|`` over the (unmasked) measurements, over the last
    axis; 1 where there is none or all are zero (docs/model.md §5f); values below the dtype's smallest unit
    (:func:`scale_range`, ~7e-16 in float32) count as zero. Positively homogeneous within that range:
    ``data_scale(c·o) = c·data_scale(o)`` for ``c > 0``."""
    a = jnp.abs(values)
    if mask is not None:
        a = jnp.where(mask, a, 0.0)
    a = jnp.where(a >= scale_range(a.dtype)[0], a, 0.0)  # values too small to be a unit count as zero
    m = jnp.max(a, axis=-1, initial=0.0)
    return jnp.where(m > 0, m, 1.0)


def tally(cells, values, mask, shape):
    """A log's readings per cell: ``(counts N, sums b, sums of squares)``, each ``(..., nx, ny)``, from ``cells``
    ``(..., T, 2)``, ``values`` and ``mask`` ``(..., T)`` (masked-out slots count nothing)."""
    nx, ny = shape
    onehot = jax.nn.one_hot(flat_index(cells, shape), nx * ny, dtype=values.dtype) * mask[..., None]
    counts = jnp.sum(onehot, axis=-2).reshape(onehot.shape[:-2] + shape)
    sums = jnp.einsum("...tc,...t->...c", onehot, values).reshape(counts.shape)
    sumsq = jnp.einsum("...tc,...t->...c", onehot, values**2).reshape(counts.shape)
    return counts, sums, sumsq


def sbl_iteration(coef, counts, sums, gamma, tau_s, tau_m, overrelax: float = 1.0):
    """One SBL iteration: the Gaussian posterior for ``gamma`` (and ``tau_m``: a number, ``(...)``, or per cell
    ``(..., nx, ny)``), then the γ update (:func:`gamma_update`: ``γ <- E[u²]`` with ``overrelax`` 1)."""
    tau = tau_m if isinstance(tau_m, float) or jnp.ndim(tau_m) == gamma.ndim else jnp.asarray(tau_m)[..., None, None]
    f_mean, f_var, u_mean, u_var = gaussian_posterior(coef, counts, sums, gamma, tau_s, tau)
    return Posterior(f_mean, f_var, u_mean, u_var, gamma_update(gamma, u_mean, u_var, overrelax))


def gamma_update(gamma, u_mean, u_var, overrelax: float = 1.0):
    """The prior variances' update from a posterior for ``gamma`` (docs/model.md §5d).

    EM (``overrelax`` 1, eq. 7's M-step): ``γ ← E[u²] = û² + Var(u)``. Over-relaxed (``ω = overrelax`` > 1,
    static): the same step taken ``ω`` times as far in ``log γ``, ``γ ← γ (E[u²] / γ)^ω`` — the same fixed
    points (``γ = E[u²]``), and where EM creeps (a cell pruned or grown by a few per cent per iteration) ``ω``
    times the progress. The extra factor ``(E[u²]/γ)^(ω-1)`` is kept within a hundredfold either way and the
    result within ``[tiny^½, GAMMA_MAX]``, so no γ underflows to 0 or runs away where the data leave a cell
    unconstrained.
    """
    em = u_mean**2 + u_var
    if overrelax == 1.0:
        return em
    tiny = jnp.sqrt(jnp.finfo(em.dtype).tiny)
    ratio = em / jnp.maximum(gamma, tiny)
    extra = jnp.clip(ratio ** (overrelax - 1.0), 1e-2, 1e2)
    return jnp.clip(em * extra, tiny, GAMMA_MAX)


# The least measurement precision learnt (SBLConfig.RANGES' floor: below it float32 loses accuracy).
TAU_M_FLOOR = 10.0


def learnt_tau_m(counts, sums, sumsq, f_mean, f_var, cap: float) -> jax.Array:
    """The EM update of the measurement precision (docs/model.md §5h), ``(...)`` from ``(..., nx, ny)`` fields.

    ``τm ← N / Σ_t E[(o_t − f_{c_t})²]``, the expectation under the Gaussian posterior ``(f_mean, f_var)``:
    per cell ``Σ_{t∈c} (o_t − μ_c)² + N_c h_c`` with ``Σ_{t∈c} (o_t − μ_c)² = sumsq_c − 2 μ_c b_c + N_c μ_c²``
    (``b`` = ``sums``, ``sumsq`` the sum of squared values; all in the model's normalised units). Kept in
    ``[TAU_M_FLOOR, cap]``; ``cap`` with no measurement.
    """
    n = jnp.sum(counts, (-2, -1))
    residual = jnp.maximum(sumsq - 2.0 * f_mean * sums + counts * f_mean**2, 0.0)  # >= 0 up to round-off
    expected = jnp.sum(residual + counts * f_var, (-2, -1))
    tiny = jnp.finfo(f_mean.dtype).tiny
    return jnp.where(n > 0, jnp.clip(n / jnp.maximum(expected, tiny), TAU_M_FLOOR, cap), cap).astype(f_mean.dtype)
