"""Sparse Bayesian learning inverse model: source maps with uncertainty from measurements (eqs. 4-7).

The model (MODEL.md §5): ``p(f | u) ∝ exp(-τs/2 ‖A f - u‖²)``, ``p(o | f) ∝ exp(-τm/2 Σ_t (f[c_t] - o_t)²)``,
``u_c ~ N(0, γ_c)``. One iteration computes the Gaussian posterior over ``(f, u)`` for fixed ``γ`` and
then sets ``γ_c <- E[u_c²]``. The Gaussian posterior uses the banded form (MODEL.md §5b): with
``D = diag(γ + 1/τs)``, ``Q = Aᵀ D⁻¹ A + τm N`` is block pentadiagonal over x-lines. A block LDLᵀ
sweep over the lines and the Takahashi selected-inversion sweep back give the mean and every entry
of ``Σ_f = Q⁻¹`` within two lines of the diagonal, which is all that ``Var(f)`` and ``Var(u)`` need.
Cost ``O(nx · ny³)`` per iteration, independent of the number of measurements.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.struct
import jax
import jax.numpy as jnp

from gsljax.batching import where_apply
from gsljax.forward import apply_stencil, stencil
from gsljax.grid import (
    OFFSETS,
    Boundary,
    check_cells,
    check_field,
    check_finite,
    check_positive,
    check_shape,
    check_wind,
    flat_index,
    is_concrete,
    shift,
)
from gsljax.linalg import inverse_no_pivot

# Offsets δ = (dx, dy) with Q[j, j+δ] possibly non-zero and δ "upper" (dx > 0, or dx = 0 and dy >= 0).
# AᵀA couples cells up to two steps apart; the lower half follows by symmetry.
_UPPER = ((0, 0), (0, 1), (0, 2), (1, -1), (1, 0), (1, 1), (2, 0))


@dataclasses.dataclass(frozen=True)
class SBLConfig:
    """Hyperparameters of the SBL inverse model (static, never traced).

    Attributes:
        tau_s: precision of the PDE residual ``A f - u`` (eq. 4). Larger trusts the model more.
        tau_m: precision of a measurement (eq. 5), ``1 / noise variance``.
        gamma0: initial prior variance of every ``u_c`` (eq. 6).
        iterations: full SBL iterations ``K`` run by :func:`estimate` (each: Gaussian posterior, then γ).
        prior_every: :func:`update` refreshes ``γ`` on every ``prior_every``-th measurement (paper: 5).

    The defaults were chosen by recovery error on held-out simulated episodes; see README "Model choices"
    and ``benchmarks/RESULTS.md``.
    """

    tau_s: float = 1000.0
    tau_m: float = 1.0e4
    gamma0: float = 0.1
    iterations: int = 30
    prior_every: int = 5

    def __post_init__(self):
        check_positive("SBLConfig.tau_s", self.tau_s)
        check_positive("SBLConfig.tau_m", self.tau_m)
        check_positive("SBLConfig.gamma0", self.gamma0)
        for name in ("iterations", "prior_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"SBLConfig.{name}: must be an integer >= 1, got {v!r}")


@flax.struct.dataclass
class Posterior:
    """Marginals of the Gaussian posterior, each ``(..., nx, ny)``.

    Attributes:
        f_mean: ``E[f]``, the concentration map ``f̂``.
        f_var: ``Var(f)``, the uncertainty map ``h`` (eq. 7 text).
        u_mean: ``E[u]``, the source map ``û``.
        u_var: ``Var(u)``.
        gamma: the prior variances after this posterior's γ update (use them to warm-start).
    """

    f_mean: jax.Array
    f_var: jax.Array
    u_mean: jax.Array
    u_var: jax.Array
    gamma: jax.Array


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


def _factor_posterior(coef, counts, sums, gamma, tau_s: float, tau_m: float):
    """Gaussian posterior marginals for fixed ``γ`` (MODEL.md §5b); all inputs ``(..., nx, ny)``.

    Returns ``f_mean, f_var, u_mean, u_var`` and what the incremental update reuses: ``asa =
    diag(A Σ_f Aᵀ)`` and the block LDLᵀ factors of ``Q`` (``p_inv`` ``(..., nx, ny, ny)``, the inverse
    pivot blocks; ``l`` ``(..., nx, 2ny, ny)``, the multipliers of lines ``i+1`` and ``i+2``).
    """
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

    def block2(a11, a12, a22):
        top = jnp.concatenate([a11, a12], -1)
        bot = jnp.concatenate([jnp.swapaxes(a12, -1, -2), a22], -1)
        return jnp.concatenate([top, bot], -2)

    w0 = block2(qd_p[0], q1_p[0], qd_p[1])
    r0 = jnp.concatenate([rhs_p[0], rhs_p[1]], -1)

    # FORWARD SWEEP: block LDLᵀ, eliminating one x-line per step. Line i couples to line i+2 only
    # through the diagonal Q[i, i+2], so that part of the rank-ny update is elementwise.
    def eliminate(carry, xs):
        w, r = carry
        q2_i, q1_next, qd_next2, rhs_next2 = xs
        p_inv = inverse_no_pivot(w[..., :ny, :ny])
        r1 = w[..., ny:, :ny]  # Schur block of line i+1 against line i
        l1 = r1 @ p_inv
        l2 = q2_i[..., :, None] * p_inv  # diag(Q[i+2, i]) P⁻¹
        u11 = l1 @ jnp.swapaxes(r1, -1, -2)
        u12 = l1 * q2_i[..., None, :]
        u22 = l2 * q2_i[..., None, :]
        w_new = block2(w[..., ny:, ny:] - u11, q1_next - u12, qd_next2 - u22)
        z = r[..., :ny]
        r_new = jnp.concatenate(
            [
                r[..., ny:] - jnp.einsum("...ij,...j->...i", l1, z),
                rhs_next2 - q2_i * (p_inv @ z[..., None])[..., 0],
            ],
            -1,
        )
        return (w_new, r_new), (p_inv, jnp.concatenate([l1, l2], -2), z)

    _, (p_inv, l, z) = jax.lax.scan(eliminate, (w0, r0), (q2d, q1_p[1 : nx + 1], qd_p[2:], rhs_p[2:]))

    # BACKWARD SWEEP: back substitution for the mean and Takahashi recursion for the band of Σ.
    def select(carry, xs):
        x_next, s = carry
        p_inv_i, l_i, z_i = xs
        x_i = jnp.einsum("...ij,...j->...i", p_inv_i, z_i) - jnp.einsum("...ji,...j->...i", l_i, x_next)
        sl = s @ l_i
        s_ii = p_inv_i + jnp.swapaxes(l_i, -1, -2) @ sl
        s_next_i = -sl[..., :ny, :]  # Σ[line i+1, line i]
        s_next2_i = -sl[..., ny:, :]  # Σ[line i+2, line i]
        s_new = block2(s_ii, jnp.swapaxes(s_next_i, -1, -2), s[..., :ny, :ny])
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

    s0 = block2(eye, zm, eye)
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

    u_mean, u_var = _source_marginals(coef, f_mean, asa, gamma, tau_s)
    return f_mean, sig[(0, 0)], u_mean, u_var, asa, jnp.moveaxis(p_inv, 0, -3), jnp.moveaxis(l, 0, -3)


def _source_marginals(coef, f_mean, asa, gamma, tau_s):
    """``E[u] = Γ D⁻¹ A μ_f`` and ``Var(u) = γ/(1 + τs γ) + (γ/d)² diag(A Σ_f Aᵀ)`` (MODEL.md §5b).

    ``A Σ_f Aᵀ = (D⁻¹ + A⁻ᵀ M A⁻¹)⁻¹`` lies between 0 and ``D`` (Loewner order), so its diagonal is
    clipped to ``[0, d]``: float32 round-off in the stencil quadratic form must not make ``Var(u)``
    negative (then ``γ = E[u²]`` would turn negative and the next factorisation indefinite).
    """
    d = gamma + 1.0 / tau_s
    ratio = gamma / d
    asa = jnp.clip(asa, 0.0, d)
    return ratio * apply_stencil(coef, f_mean), gamma / (1.0 + tau_s * gamma) + ratio**2 * asa


def _gaussian_posterior(coef, counts, sums, gamma, tau_s: float, tau_m: float):
    """``f_mean, f_var, u_mean, u_var`` of the Gaussian posterior for fixed ``γ`` (see :func:`_factor_posterior`)."""
    return _factor_posterior(coef, counts, sums, gamma, tau_s, tau_m)[:4]


def _column(p_inv, l, e):
    """``Q⁻¹ e`` from the block LDLᵀ factors of :func:`_factor_posterior`; ``e`` ``(..., nx, ny)``.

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


def _sbl_iteration(coef, counts, sums, gamma, tau_s, tau_m):
    """One SBL iteration: the Gaussian posterior for ``gamma``, then ``γ <- E[u²]``."""
    f_mean, f_var, u_mean, u_var = _gaussian_posterior(coef, counts, sums, gamma, tau_s, tau_m)
    return Posterior(f_mean, f_var, u_mean, u_var, u_mean**2 + u_var)


@functools.partial(jax.jit, static_argnames=("shape", "boundary", "config"))
def _estimate(cells, values, mask, wind, gamma, shape, boundary, config):
    nx, ny = shape
    coef = stencil(wind, shape, boundary)
    flat = flat_index(cells, shape)
    onehot = jax.nn.one_hot(flat, nx * ny, dtype=values.dtype) * mask[..., None]
    counts = jnp.sum(onehot, axis=-2).reshape(onehot.shape[:-2] + shape)
    sums = jnp.einsum("...tc,...t->...c", onehot, values).reshape(counts.shape)

    def body(g, _):
        post = _sbl_iteration(coef, counts, sums, g, config.tau_s, config.tau_m)
        return post.gamma, post

    _, posts = jax.lax.scan(body, gamma, None, length=config.iterations)
    return jax.tree.map(lambda a: a[-1], posts)


# Largest grid side the float32 posterior is accurate on. The banded form factorises Q = Aᵀ D⁻¹ A + M,
# whose condition number grows like side⁴ · max(d)/min(d); measured against float64 on one-shot estimates
# from random walks (30 SBL iterations): worst-case-of-90 % relative error of f_mean 1e-4 at 14 × 14, 8e-3 at
# 16 × 16, 0.12 at 18 × 18, NaN posteriors at 20 × 20 (README "Model choices").
FLOAT32_MAX_SIDE = 15


def check_precision(shape: tuple[int, int], dtype) -> None:
    """Raises ``ValueError`` when ``dtype`` is too coarse for an accurate posterior on ``shape``."""
    if jnp.dtype(dtype) != jnp.float64 and max(shape) > FLOAT32_MAX_SIDE:
        raise ValueError(
            f"shape {tuple(shape)}: the {jnp.dtype(dtype).name} inverse model is ill-conditioned beyond "
            f"{FLOAT32_MAX_SIDE} cells a side (its posterior goes wrong, then NaN, at 18-20); run in float64: "
            "set JAX_ENABLE_X64=1 in the environment (or jax.config.update('jax_enable_x64', True) before "
            "creating arrays) and pass float64 inputs"
        )


def enable_float64_if_needed(shape: tuple[int, int]) -> bool:
    """For command-line entry points: turns on float64 (``jax_enable_x64``) when float32 cannot solve ``shape``.

    Call before creating arrays; returns whether it switched. Library code instead raises (see
    :func:`check_precision`), leaving the choice to the caller.
    """
    if max(shape) > FLOAT32_MAX_SIDE and not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)
        return True
    return False


def _check_measurements(cells, values, mask, shape):
    cells = check_cells("cells", cells, shape)
    if cells.ndim < 2:
        raise ValueError(f"cells: expected shape (..., T, 2), got {cells.shape}")
    values = jnp.asarray(values)
    if values.shape != cells.shape[:-1]:
        raise ValueError(f"values: expected shape {cells.shape[:-1]} to match cells {cells.shape}, got {values.shape}")
    if not jnp.issubdtype(values.dtype, jnp.floating):
        values = values.astype(jnp.result_type(float))
    if mask is None:
        mask = jnp.ones(values.shape, bool)
    else:
        mask = jnp.asarray(mask)
        if mask.shape != values.shape or mask.dtype != bool:
            raise ValueError(f"mask: expected a boolean array of shape {values.shape}, got {mask.dtype}{mask.shape}")
    # Masked-out slots may hold anything (e.g. padding); only the used values must be finite.
    check_finite("values", jnp.where(mask, values, 0.0))
    return cells, jnp.where(mask, values, 0.0), mask


def _check_gamma(gamma, shape, dtype, batch):
    if gamma is None:
        return None
    g = check_field("gamma", gamma, shape)
    if is_concrete(g) and bool(jnp.any(g <= 0)):
        raise ValueError("gamma: prior variances must be > 0 everywhere")
    return jnp.broadcast_to(g.astype(dtype), batch + shape)


def estimate(
    cells,
    values,
    wind,
    shape,
    *,
    mask=None,
    config: SBLConfig = SBLConfig(),
    gamma=None,
    boundary="dirichlet",
) -> Posterior:
    """Source and concentration maps with uncertainty from a log of measurements (one-shot SBL).

    Runs ``config.iterations`` full iterations from ``γ = gamma0`` (or ``gamma``) with all measurements at
    once and returns the last Gaussian posterior and the updated ``γ``. Batched over leading dimensions.

    Args:
        cells: ``(..., T, 2)`` integer cells ``(x, y)`` where measurement ``t`` was taken; revisits allowed.
        values: ``(..., T)`` measured concentrations ``o_t``.
        wind: ``(..., 2)`` wind ``(vx, vy)`` known to the model, ``|v| <= 2``.
        shape: grid ``(nx, ny)``.
        mask: optional ``(..., T)`` booleans; ``False`` slots are ignored (their values may be anything).
        config: :class:`SBLConfig`.
        gamma: optional ``(..., nx, ny)`` initial prior variances (warm start), ``> 0``.
        boundary: ``"dirichlet"`` or a mapping of sides to ``"neumann"``, as in :func:`gsljax.forward.solve`.

    Returns:
        :class:`Posterior` with fields of shape ``(..., nx, ny)``.

    Example:
        >>> import jax.numpy as jnp
        >>> from gsljax import forward, inverse
        >>> wind = jnp.array([0.5, 0.2])
        >>> f = forward.solve(jnp.zeros((6, 6)).at[2, 3].set(1.0), wind)
        >>> cells = jnp.array([[x, y] for x in range(6) for y in range(6)])
        >>> post = inverse.estimate(cells, f[cells[:, 0], cells[:, 1]], wind, (6, 6))
        >>> tuple(int(i) for i in jnp.unravel_index(post.u_mean.argmax(), (6, 6)))
        (2, 3)
    """
    if not isinstance(config, SBLConfig):
        raise ValueError(f"config: expected an SBLConfig, got {type(config).__name__}")
    shape = check_shape(shape)
    b = Boundary.parse(boundary)
    cells, values, mask = _check_measurements(cells, values, mask, shape)
    w = check_wind(wind, b)
    batch = jnp.broadcast_shapes(cells.shape[:-2], w.shape[:-1])
    dtype = jnp.result_type(values.dtype, w.dtype)
    t = cells.shape[-2]
    cells = jnp.broadcast_to(cells, batch + (t, 2))
    values = jnp.broadcast_to(values, batch + (t,)).astype(dtype)
    mask = jnp.broadcast_to(mask, batch + (t,))
    w = jnp.broadcast_to(w, batch + (2,)).astype(dtype)
    check_precision(shape, dtype)
    g = _check_gamma(gamma, shape, dtype, batch)
    if g is None:
        g = jnp.full(batch + shape, config.gamma0, dtype)
    return _estimate(cells, values, mask, w, g, shape, b, config)


# Most rank-one updates kept before refactorising (bounds the chain's memory when prior_every is large).
_MAX_CHAIN = 8


@flax.struct.dataclass
class SBLState:
    """State of the incremental inverse model (one scenario, or a batch along leading dims).

    Between two γ refreshes ``Q`` changes by ``τm e_c e_cᵀ`` per measurement, so :func:`update` does
    not refactorise: it keeps the block LDLᵀ factors of the last factorised ``Q`` (the *base*) and the
    Sherman-Morrison corrections made since, ``Σ_f = Q_base⁻¹ - Σ_k s_k s_kᵀ``. A full factorisation
    happens only when the base is stale (after a γ refresh, or for a state from
    :func:`empty_unchecked`).

    Attributes:
        coef: ``(..., 5, nx, ny)`` operator stencil (the known wind and boundary).
        counts: ``(..., nx, ny)`` measurements per cell (``N``).
        sums: ``(..., nx, ny)`` sum of measured values per cell (``b``).
        gamma: ``(..., nx, ny)`` prior variances the next Gaussian posterior uses.
        n_updates: ``(...)`` int32 measurements added so far.
        post: the latest :class:`Posterior` (its ``gamma`` equals ``gamma`` above).
        asa: ``(..., nx, ny)`` ``diag(A Σ_f Aᵀ)`` of the latest posterior (for ``Var(u)``).
        p_inv, l: ``(..., nx, ny, ny)`` and ``(..., nx, 2ny, ny)`` block LDLᵀ factors of the base ``Q``.
        chain: ``(..., m, nx, ny)`` Sherman-Morrison vectors ``s_k`` since the base (zeros after), with
            ``m = min(prior_every, 8)``; a full chain forces a refactorisation.
        chain_len: ``(...)`` int32 vectors used in ``chain``.
        stale: ``(...)`` bool, the next posterior needs a full factorisation.
        pending_cell, pending_value, pending: the measurement recorded by :func:`record_unchecked`
            and not yet folded into ``post``.
        tau_s, tau_m, prior_every: static hyperparameters copied from the :class:`SBLConfig`.
    """

    coef: jax.Array
    counts: jax.Array
    sums: jax.Array
    gamma: jax.Array
    n_updates: jax.Array
    post: Posterior
    asa: jax.Array
    p_inv: jax.Array
    l: jax.Array
    chain: jax.Array
    chain_len: jax.Array
    stale: jax.Array
    pending_cell: jax.Array
    pending_value: jax.Array
    pending: jax.Array
    tau_s: float = flax.struct.field(pytree_node=False, default=SBLConfig.tau_s)
    tau_m: float = flax.struct.field(pytree_node=False, default=SBLConfig.tau_m)
    prior_every: int = flax.struct.field(pytree_node=False, default=SBLConfig.prior_every)


def _blank(coef, gamma, config: SBLConfig, stale: bool) -> SBLState:
    """A state with no measurements; factors, ``post`` and ``asa`` zero (to be filled by the caller)."""
    nx, ny = gamma.shape[-2:]
    batch = gamma.shape[:-2]
    zeros = jnp.zeros_like(gamma)
    return SBLState(
        coef=coef,
        counts=zeros,
        sums=zeros,
        gamma=gamma,
        n_updates=jnp.zeros(batch, jnp.int32),
        post=Posterior(zeros, zeros, zeros, zeros, gamma),
        asa=zeros,
        p_inv=jnp.zeros(batch + (nx, ny, ny), gamma.dtype),
        l=jnp.zeros(batch + (nx, 2 * ny, ny), gamma.dtype),
        chain=jnp.zeros(batch + (min(config.prior_every, _MAX_CHAIN), nx, ny), gamma.dtype),
        chain_len=jnp.zeros(batch, jnp.int32),
        stale=jnp.full(batch, stale),
        pending_cell=jnp.zeros(batch + (2,), jnp.int32),
        pending_value=jnp.zeros(batch, gamma.dtype),
        pending=jnp.zeros(batch, bool),
        tau_s=config.tau_s,
        tau_m=config.tau_m,
        prior_every=config.prior_every,
    )


def _refactor(state: SBLState) -> SBLState:
    """The posterior by a full factorisation of the current ``Q``, which becomes the new base."""
    f_mean, f_var, u_mean, u_var, asa, p_inv, l = _factor_posterior(
        state.coef, state.counts, state.sums, state.gamma, state.tau_s, state.tau_m
    )
    return state.replace(
        post=Posterior(f_mean, f_var, u_mean, u_var, state.gamma),
        asa=asa,
        p_inv=p_inv,
        l=l,
        chain=jnp.zeros_like(state.chain),
        chain_len=jnp.zeros_like(state.chain_len),
    )


def _sherman_morrison(state: SBLState) -> SBLState:
    """Folds the pending measurement into the posterior as a rank-one update of ``Q`` (one scenario).

    With ``w = Σ_f e_c`` (from the base factors and the chain), ``β = τm / (1 + τm w_c)``:
    ``μ += β (o - μ_c) w``, ``Var(f) -= β w²``, ``diag(A Σ_f Aᵀ) -= β (A w)²``; ``s = √β w`` joins the chain.
    """
    nx, ny = state.counts.shape[-2:]
    cx, cy = state.pending_cell[0], state.pending_cell[1]
    e = jax.nn.one_hot(cx * ny + cy, nx * ny, dtype=state.gamma.dtype).reshape(nx, ny)
    w = _column(state.p_inv, state.l, e)
    w = w - jnp.einsum("k,kxy->xy", state.chain[:, cx, cy], state.chain)
    beta = state.tau_m / (1.0 + state.tau_m * w[cx, cy])
    post = state.post
    f_mean = post.f_mean + beta * (state.pending_value - post.f_mean[cx, cy]) * w
    aw = apply_stencil(state.coef, w)
    asa = state.asa - beta * aw**2
    u_mean, u_var = _source_marginals(state.coef, f_mean, asa, state.gamma, state.tau_s)
    slot = jnp.minimum(state.chain_len, state.chain.shape[0] - 1)
    # Nothing pending: the same state (the factors are passed through untouched either way).
    on = state.pending
    keep = lambda new, old: jnp.where(on, new, old)  # noqa: E731
    return state.replace(
        post=Posterior(
            keep(f_mean, post.f_mean),
            keep(post.f_var - beta * w**2, post.f_var),
            keep(u_mean, post.u_mean),
            keep(u_var, post.u_var),
            state.gamma,
        ),
        asa=keep(asa, state.asa),
        chain=state.chain.at[slot].set(keep(jnp.sqrt(beta) * w, state.chain[slot])),
        chain_len=state.chain_len + on.astype(jnp.int32),
    )


def _fold(state: SBLState) -> SBLState:
    """The posterior after the pending measurement, by refactorisation or rank-one update (one scenario)."""
    full = state.pending & (state.stale | (state.chain_len >= state.chain.shape[0]))
    inc = _sherman_morrison(state)
    return where_apply(full, _refactor, (state,), inc, chunk=1 / 16)


@functools.partial(jax.jit, static_argnames=("shape", "boundary", "config"))
def _init(wind, gamma, shape, boundary, config):
    coef = stencil(wind, shape, boundary)
    # The prior's Q = Aᵀ D⁻¹ A is the worst-conditioned base (no measurement pins any cell); the first
    # update refactorises with its measurement in, as after a γ refresh.
    return _refactor(_blank(coef, gamma, config, stale=True))


def init(wind, shape, *, config: SBLConfig = SBLConfig(), gamma=None, boundary="dirichlet") -> SBLState:
    """Starts the incremental inverse model with no measurements (the prior, ``γ = gamma0``).

    Args:
        wind: ``(..., 2)`` wind known to the model.
        shape: grid ``(nx, ny)``.
        config: :class:`SBLConfig` (its τs, τm and ``prior_every`` travel in the state).
        gamma: optional ``(..., nx, ny)`` initial prior variances.
        boundary: as in :func:`gsljax.forward.solve`.

    Returns:
        :class:`SBLState` with batch shape ``wind.shape[:-1]``.

    Example:
        >>> import jax.numpy as jnp
        >>> from gsljax import inverse
        >>> state = inverse.init(jnp.array([0.3, 0.0]), (5, 5))
        >>> state = inverse.update(state, jnp.array([2, 2]), 0.4)
        >>> inverse.posterior(state).f_mean.shape
        (5, 5)
    """
    if not isinstance(config, SBLConfig):
        raise ValueError(f"config: expected an SBLConfig, got {type(config).__name__}")
    shape = check_shape(shape)
    b = Boundary.parse(boundary)
    w = check_wind(wind, b)
    check_precision(shape, w.dtype)
    g = _check_gamma(gamma, shape, w.dtype, w.shape[:-1])
    if g is None:
        g = jnp.full(w.shape[:-1] + shape, config.gamma0, w.dtype)
    return _init(w, g, shape, b, config)


def record_unchecked(state: SBLState, cell: jax.Array, value: jax.Array, valid=True) -> SBLState:
    """Adds one measurement to ``N`` and ``b`` without recomputing the posterior (``post`` goes stale).

    Pair each call with one :func:`recompute_unchecked` (a second record before it makes the next
    posterior a full refactorisation); the environment uses the split to choose, per scenario, between
    a continuing and a freshly reset state before paying for one posterior.
    """
    shape = state.counts.shape[-2:]
    valid = jnp.asarray(valid)
    onehot = jax.nn.one_hot(flat_index(cell, shape), shape[0] * shape[1], dtype=bool)
    hit = onehot.reshape(onehot.shape[:-1] + shape) & valid[..., None, None]
    value = jnp.asarray(value, state.sums.dtype)
    counts = state.counts + hit
    sums = state.sums + jnp.where(hit, value[..., None, None], 0.0)
    n = state.n_updates + valid.astype(jnp.int32)
    cell = jnp.broadcast_to(jnp.asarray(cell, jnp.int32), state.pending_cell.shape)
    return state.replace(
        counts=counts,
        sums=sums,
        n_updates=n,
        stale=state.stale | (state.pending & valid),
        pending_cell=jnp.where(valid[..., None], cell, state.pending_cell),
        pending_value=jnp.where(valid, value, state.pending_value),
        pending=state.pending | valid,
    )


def recompute_unchecked(state: SBLState) -> SBLState:
    """Folds the recorded measurement into the Gaussian posterior; then ``γ <- E[u²]`` where due.

    A scenario with nothing recorded is returned unchanged. ``γ`` is refreshed on every
    ``prior_every``-th measurement (paper Sec. V-B: once every 5 steps), after its posterior, which
    makes the next posterior a full refactorisation. Per scenario exactly one of the two posterior
    routes runs under ``vmap`` (see :mod:`gsljax.batching`).
    """
    if state.n_updates.ndim:
        return jax.vmap(recompute_unchecked)(state)
    # Without a pending measurement _fold returns the state as it was (no tree-wide select over the
    # factors, which would copy them on every step).
    new = _fold(state)
    due = state.pending & (state.n_updates % state.prior_every == 0)
    gamma = jnp.where(due, new.post.u_mean**2 + new.post.u_var, state.gamma)
    return new.replace(
        gamma=gamma,
        post=new.post.replace(gamma=gamma),
        stale=jnp.where(state.pending, due, state.stale),
        pending=jnp.zeros_like(state.pending),
    )


def update_unchecked(state: SBLState, cell: jax.Array, value: jax.Array, valid=True) -> SBLState:
    """:func:`update` without input validation, for use inside jitted code (the environment)."""
    return recompute_unchecked(record_unchecked(state, cell, value, valid))


def empty_unchecked(coef: jax.Array, gamma: jax.Array, config: SBLConfig) -> SBLState:
    """An :class:`SBLState` with no measurements for stencil ``coef`` ``(..., 5, nx, ny)``.

    Its ``post`` is all zeros (not yet computed): record measurements, then :func:`recompute_unchecked`
    (a full factorisation).
    """
    return _blank(coef, gamma, config, stale=True)


_update_jit = jax.jit(update_unchecked)


def update(state: SBLState, cell, value, valid=True) -> SBLState:
    """Adds one measurement and recomputes the Gaussian posterior with the current ``γ``.

    On every ``prior_every``-th measurement the prior variances are refreshed, ``γ <- E[u²]``, after the
    posterior is computed (so the returned posterior used the old ``γ`` and the next one uses the new).
    Fixed shapes and branch-free: vmappable and usable inside ``jax.jit``/``lax.scan``. Between γ
    refreshes the posterior is a Sherman-Morrison update of the last factorisation (exact, about a tenth
    of a refactorisation's cost); under ``vmap`` only the scenarios due for a refactorisation pay for one.

    Args:
        state: an :class:`SBLState` from :func:`init` or :func:`update`.
        cell: ``(..., 2)`` integer cell ``(x, y)`` of the measurement.
        value: ``(...)`` measured concentration.
        valid: ``(...)`` booleans; ``False`` leaves that scenario's state unchanged.

    Returns:
        The new :class:`SBLState`.
    """
    shape = state.counts.shape[-2:]
    cell = check_cells("cell", cell, shape)
    value = jnp.asarray(value)
    check_finite("value", value)
    return _update_jit(state, cell, value, valid)


def posterior(state: SBLState) -> Posterior:
    """The latest Gaussian posterior of an :class:`SBLState` (``f̂``, ``h``, ``û``, ``Var(u)``, ``γ``)."""
    return state.post
