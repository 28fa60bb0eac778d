"""The evidence of the SBL model: the log marginal likelihood of the readings, ``log p(o | γ, wind, ...)``
(docs/model.md §5l), by the banded factorisation the posterior already uses.

With ``f``'s prior precision ``P = Aᵀ D⁻¹ A`` (``D = diag(γ + 1/τs)``, the PDE residual's and the sources'
variances together) and readings ``o_t = f_{c_t} + ε_t``, ``ε_t ~ N(0, 1/τ_{c_t})``, the readings are Gaussian
with covariance ``S P⁻¹ Sᵀ + diag(1/τ)`` (``S`` picks the read cells). By the matrix determinant lemma and
Woodbury, with ``Q = P + diag(τ N)`` (the posterior precision) and ``b = τ ⊙ Σ_t o_t e_{c_t}``:

    log p(o) = −½ (Σ_t τ_{c_t} o_t² − bᵀ Q⁻¹ b) − ½ log det Q + ½ log det P + ½ Σ_t log τ_{c_t} − (T/2) log 2π

where ``bᵀ Q⁻¹ b = Σ_i z_iᵀ P_i⁻¹ z_i`` (``z = L⁻¹ b`` and the pivots ``P_i`` of the forward elimination alone: no
backward sweep), ``log det Q`` the sum of the block LDLᵀ pivots' log-determinants
and ``log det P = 2 log det A − Σ_c log d_c`` (``log det A`` from the forward model's block Thomas sweep,
:func:`gsljax.physics.forward.log_det_unchecked`). ``O(nx · ny³)`` like one posterior, and differentiable:
``jax.grad`` of it with respect to the wind (or ``γ``) is the gradient of the evidence.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from gsljax.inverse.banded import data_scale, forward_sweep, tally
from gsljax.inverse.checks import check_log, check_prior
from gsljax.inverse.config import SBLConfig
from gsljax.physics.forward import log_det_unchecked, stencil
from gsljax.physics.obstacles import Obstacles


def normalised_unchecked(coef, counts, sums, sumsq, gamma, tau_s: float, tau):
    """The log evidence of readings tallied per cell (``counts``, ``sums``, ``sumsq`` ``(..., nx, ny)``, in the
    model's normalised unit) under stencil ``coef`` ``(..., 5, nx, ny)``, prior variances ``gamma`` and the readings'
    precision ``tau`` (a number or ``(..., nx, ny)``), by the module's formula: the forward elimination of ``Q``
    only (:func:`gsljax.inverse.banded.forward_sweep`; ``bᵀ Q⁻¹ b`` from its pivots and ``L⁻¹ b``), with
    ``log det A`` from the forward model's sweep. ``(...)``."""
    tau = jnp.asarray(tau, sums.dtype)
    grid = counts.shape[-2:]
    batch = jnp.broadcast_shapes(coef.shape[:-3], counts.shape[:-2], sums.shape[:-2], gamma.shape[:-2], tau.shape[:-2])
    coef = jnp.broadcast_to(coef, batch + coef.shape[-3:])
    counts, sums, sumsq, gamma, tau = (jnp.broadcast_to(a, batch + grid) for a in (counts, sums, sumsq, gamma, tau))
    p_inv, _, z, _, log_det_q = forward_sweep(coef, counts, sums, gamma, tau_s, tau, log_det=True)
    d = gamma + 1.0 / tau_s
    log_det_p = 2.0 * log_det_unchecked(coef) - jnp.sum(jnp.log(d), axis=(-2, -1))
    b_q_b = jnp.sum(z * jnp.einsum("l...ij,l...j->l...i", p_inv, z), axis=(0, -1))  # bᵀ Q⁻¹ b = Σ zᵢᵀ Pᵢ⁻¹ zᵢ
    quad = jnp.sum(tau * sumsq, axis=(-2, -1)) - b_q_b
    n = jnp.sum(counts, axis=(-2, -1))
    log_tau = jnp.sum(counts * jnp.log(tau), axis=(-2, -1))
    return -0.5 * quad - 0.5 * log_det_q + 0.5 * log_det_p + 0.5 * log_tau - 0.5 * n * math.log(2 * math.pi)


def log_evidence_unchecked(cells, values, mask, wind, gamma, tau, scale, shape, boundary, config, obstacles=None):
    """:func:`log_evidence` without the checks (traced callers). ``gamma``: normalised (units of ``scale²``),
    ``tau``: the readings' precision, normalised, a number or ``(..., nx, ny)``; ``scale`` ``(...)``."""
    values = values / scale[..., None]
    coef = stencil(wind, shape, boundary, obstacles=obstacles)
    if obstacles is not None:  # no source in a blocked cell: its γ is 0 (docs/model.md §2)
        gamma = jnp.where(obstacles.blocked, 0.0, gamma)
    counts, sums, sumsq = tally(cells, values, mask, shape)
    normalised = normalised_unchecked(coef, counts, sums, sumsq, gamma, config.tau_s, tau)
    n = jnp.sum(mask, axis=-1).astype(values.dtype)
    return normalised - n * jnp.log(scale)  # the density of the readings in their own unit


_log_evidence = functools.partial(jax.jit, static_argnames=("shape", "boundary", "config"))(log_evidence_unchecked)


def log_evidence(
    cells,
    values,
    wind,
    shape,
    *,
    mask=None,
    config: SBLConfig = SBLConfig(),
    gamma=None,
    tau_m=None,
    scale=None,
    boundary="dirichlet",
    obstacles: Obstacles | None = None,
) -> jax.Array:
    """``log p(o | γ, wind)``: the log marginal likelihood of the readings under the Gaussian SBL model (the
    module's formula), a density in the readings' own unit. Batched over leading dimensions.

    The noise is the constant one, precision ``tau_m`` (the config's ``tau_m`` in units of ``scale``, or a
    precision in the measurements' units given here, a number or per cell ``(..., nx, ny)``); the config's
    learnt and told concentration terms are not part of it (pass the precision a posterior used instead).

    Args:
        cells, values, mask, wind, shape, config, scale, boundary, obstacles: as :func:`gsljax.inverse.estimate`.
        gamma: ``(..., nx, ny)`` prior variances in the measurements' units (``None``: ``config.gamma0`` in
            units of ``scale²``), e.g. an estimate's ``gamma``.
        tau_m: the readings' precision in the measurements' units (``None``: ``config.tau_m`` in units of
            ``scale``).

    Returns:
        ``(...)`` the log evidence.

    Example:
        >>> import jax.numpy as jnp
        >>> from gsljax import forward, inverse
        >>> f = forward.solve(jnp.zeros((6, 6)).at[2, 3].set(1.0), jnp.array([0.5, 0.0]))
        >>> cells = jnp.array([[x, y] for x in range(6) for y in range(6)])
        >>> o = f[cells[:, 0], cells[:, 1]]
        >>> right = inverse.log_evidence(cells, o, jnp.array([0.5, 0.0]), (6, 6), scale=1.0)
        >>> wrong = inverse.log_evidence(cells, o, jnp.array([-0.5, 0.0]), (6, 6), scale=1.0)
        >>> bool(right > wrong)
        True
    """
    cells, values, mask, w, shape, b, obs, batch = check_log(
        cells, values, mask, wind, shape, config, boundary, obstacles
    )
    dtype = values.dtype
    g, s = check_prior(gamma, scale, shape, dtype, batch)
    if s is None:
        s = data_scale(values, mask)
    g = jnp.full(batch + shape, config.gamma0, dtype) if g is None else g / s[..., None, None] ** 2
    if tau_m is None:
        tau = jnp.full(batch + shape, config.tau_m, dtype)
    else:
        tau = jnp.asarray(tau_m, dtype)
        if not bool(jnp.all(jnp.isfinite(tau) & (tau > 0))):
            raise ValueError("tau_m: the readings' precision must be finite and > 0")
        tau = jnp.broadcast_to(tau if tau.ndim >= 2 else tau[..., None, None], batch + shape) * s[..., None, None] ** 2
    return _log_evidence(cells, values, mask, w, g, tau, s, shape, b, config, obs)
