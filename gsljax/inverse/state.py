"""The incremental model's state (:class:`SBLState`): the readings so far, the factors of the last
factorisation and the rank-one corrections since, the learnt noise terms, and what is derived from them
(the precisions, the posterior in the measurements' units). :mod:`gsljax.inverse.incremental` updates it."""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from gsljax.inverse.banded import in_units
from gsljax.inverse.config import Posterior, SBLConfig
from gsljax.inverse.sensor import relative_precision, reported_noise, told_terms
from gsljax.inverse.wind import prior_precision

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

    The model runs on the measurements divided by ``scale`` (docs/model.md §5f): ``norm``, ``gamma``,
    ``asa``, the factors and the chain are in those normalised units; :attr:`post` is the posterior in
    the measurements' units.

    Attributes:
        coef: ``(..., 5, nx, ny)`` operator stencil (the known wind and boundary).
        counts: ``(..., nx, ny)`` measurements per cell (``N``).
        sums: ``(..., nx, ny)`` sum of measured values per cell (``b``, in the measurements' units).
        sumsq: ``(..., nx, ny)`` sum of their squares (for a learnt ``τm``, §5h).
        rel_var: ``(..., nx, ny)`` the variance the noise terms add to a cell's readings beside ``1/τ``,
            normalised (``θ0 + θ1 |f̂| + θ2 f̂²`` of the posterior at the last γ refresh, §5k; zeros without them).
        noise: ``(..., 3)`` the terms ``θ`` (:data:`gsljax.inverse.sensor.TERMS`: additive, shot ``q``,
            relative ``σr²``), normalised: 0, ``shot_noise`` and ``relative_noise²``, or those learnt
            (``learn_additive_noise``, ``learn_shot_noise``, ``learn_relative_noise``) their latest estimates.
        innovations: ``(..., 9)`` the innovations' summed moments for the learnt terms, normalised
            (:func:`gsljax.inverse.sensor.innovation_moments`).
        tau: ``(...)`` the measurement precision of the next posterior, normalised: ``tau_m``, or with
            ``learn_tau_m`` its latest EM estimate (refreshed with ``γ``).
        gamma: ``(..., nx, ny)`` prior variances the next Gaussian posterior uses, in units of ``scale²``.
        n_updates: ``(...)`` int32 measurements added so far.
        norm: the latest :class:`Posterior` of the normalised model (its ``gamma`` equals ``gamma``).
        scale: ``(...)`` the measurement unit: fixed, or (``auto_scale``) the largest ``|o|`` so far, 0
            before the first non-zero measurement (then the unit is 1).
        asa: ``(..., nx, ny)`` ``diag(A Σ_f Aᵀ)`` of the latest normalised posterior (for ``Var(u)``).
        p_inv, l: ``(..., nx, ny, ny)`` and ``(..., nx, 2ny, ny)`` block LDLᵀ factors of the base ``Q``.
        chain: ``(..., m, nx, ny)`` Sherman-Morrison vectors ``s_k`` since the base (zeros after), with
            ``m = min(prior_every, 8)``; a full chain forces a refactorisation.
        chain_len: ``(...)`` int32 vectors used in ``chain``.
        stale: ``(...)`` bool, the next posterior needs a full factorisation.
        pending_cell, pending_value, pending: the measurement recorded by :func:`record_unchecked`
            and not yet folded into the posterior.
        blocked: ``(..., nx, ny)`` bool, the cells obstacles block (no gas, no sensor, no source: their ``γ``
            is 0; docs/model.md §2); all False without obstacles.
        wind: ``(..., 2)`` the model's wind, whose stencil ``coef`` is: told, or learnt (``learn_wind``,
            docs/model.md §5m); ``None`` where the state was not given one (reported, never used, without learning).
        told_wind, wind_precision, wind_basis: with ``learn_wind``, the prior's centre ``(..., 2)`` and precision
            ``(..., 2, 2)`` (:func:`gsljax.inverse.wind.prior_precision`) and the stencil's derivatives ``(..., 2, 5,
            nx, ny)`` (:func:`gsljax.inverse.wind.basis`); ``None`` without.
        tau_s, tau_m, prior_every, learn_tau_m, refresh_iterations, overrelax, relative_noise,
            learn_relative_noise, shot_noise, learn_shot_noise, learn_additive_noise, noise_temper, learn_wind,
            wind_every, wind_start, wind_tau_s: static hyperparameters copied from the :class:`SBLConfig`.
        auto_scale: static; ``scale`` follows the data (``True``) or is fixed.
    """

    coef: jax.Array
    counts: jax.Array
    sums: jax.Array
    sumsq: jax.Array
    rel_var: jax.Array
    noise: jax.Array
    innovations: jax.Array
    tau: jax.Array
    gamma: jax.Array
    n_updates: jax.Array
    norm: Posterior
    scale: jax.Array
    asa: jax.Array
    p_inv: jax.Array
    l: jax.Array
    chain: jax.Array
    chain_len: jax.Array
    stale: jax.Array
    pending_cell: jax.Array
    pending_value: jax.Array
    pending: jax.Array
    blocked: jax.Array
    wind: jax.Array | None = None
    told_wind: jax.Array | None = None
    wind_precision: jax.Array | None = None
    wind_basis: jax.Array | None = None
    tau_s: float = flax.struct.field(pytree_node=False, default=SBLConfig.tau_s)
    tau_m: float = flax.struct.field(pytree_node=False, default=SBLConfig.tau_m)
    prior_every: int = flax.struct.field(pytree_node=False, default=SBLConfig.prior_every)
    auto_scale: bool = flax.struct.field(pytree_node=False, default=True)
    learn_tau_m: bool = flax.struct.field(pytree_node=False, default=False)
    refresh_iterations: int = flax.struct.field(pytree_node=False, default=SBLConfig.refresh_iterations)
    overrelax: float = flax.struct.field(pytree_node=False, default=SBLConfig.overrelax)
    relative_noise: float = flax.struct.field(pytree_node=False, default=SBLConfig.relative_noise)
    learn_relative_noise: bool = flax.struct.field(pytree_node=False, default=False)
    shot_noise: float = flax.struct.field(pytree_node=False, default=SBLConfig.shot_noise)
    learn_shot_noise: bool = flax.struct.field(pytree_node=False, default=False)
    learn_additive_noise: bool = flax.struct.field(pytree_node=False, default=False)
    noise_temper: float = flax.struct.field(pytree_node=False, default=SBLConfig.noise_temper)
    learn_wind: bool = flax.struct.field(pytree_node=False, default=False)
    wind_every: int = flax.struct.field(pytree_node=False, default=SBLConfig.wind_every)
    wind_start: int = flax.struct.field(pytree_node=False, default=SBLConfig.wind_start)
    wind_tau_s: float = flax.struct.field(pytree_node=False, default=SBLConfig.wind_tau_s)

    @property
    def relative(self) -> bool:
        """Static: the readings' noise has terms beside the constant ``1/τ`` (a shot or relative noise told, or a
        learnt term; §5k)."""
        return bool(self.relative_noise or self.shot_noise) or self.learns_noise

    @property
    def learns_noise(self) -> bool:
        """Static: a noise term is learnt from the innovations (§5k)."""
        return any(self.learnt_terms)

    @property
    def learnt_terms(self) -> tuple:
        """Static: which of the noise terms (additive, shot, relative) are learnt (§5k)."""
        return (self.learn_additive_noise, self.learn_shot_noise, self.learn_relative_noise)

    @property
    def told_noise(self):
        """``(..., 3)`` the told noise terms, normalised (:func:`gsljax.inverse.sensor.told_terms`)."""
        return told_terms(self.shot_noise, self.relative_noise, self.unit)

    @property
    def precision(self):
        """The normalised precision of the constant noise: the static ``tau_m``, or the traced ``tau`` when
        it is learnt (so the default model's programs are those of a constant)."""
        return self.tau if self.learn_tau_m else self.tau_m

    @property
    def cell_precision(self):
        """The normalised precision of a reading at each cell: :attr:`precision`, or with a
        noise terms beside it the ``(..., nx, ny)`` map ``1 / (1/τ + rel_var)`` (§5k)."""
        if not self.relative:
            return self.precision
        tau = self.tau[..., None, None] if self.learn_tau_m else self.tau_m
        return relative_precision(tau, self.rel_var)

    @property
    def unit(self) -> jax.Array:
        """``(...)`` the unit the normalised model measures in (``scale``, or 1 before any non-zero value)."""
        return jnp.where(self.scale > 0, self.scale, 1.0).astype(self.gamma.dtype)

    @property
    def post(self) -> Posterior:
        """The latest Gaussian posterior in the measurements' units (``f̂``, ``h``, ``û``, ``Var(u)``, ``γ``,
        ``τm``)."""
        return in_units(self.norm.replace(**reported_noise(self.tau, self.noise), wind=self.wind), self.unit)


def blank(
    coef, gamma, config: SBLConfig, stale: bool, scale=None, blocked=None, wind=None, wind_basis=None
) -> SBLState:
    """A state with no measurements; factors, ``norm`` and ``asa`` zero (to be filled by the caller).
    ``scale``: a fixed unit (scalar or ``(...)``), or ``None`` to follow the data; ``blocked``: the cells
    obstacles block (``(..., nx, ny)``, broadcast to ``gamma``'s; their ``γ`` set to 0), or ``None``: none;
    ``wind``: the wind of ``coef`` ``(..., 2)`` (needed with ``config.learn_wind``, then the told one, with
    ``wind_basis``, :func:`gsljax.inverse.wind.basis`)."""
    nx, ny = gamma.shape[-2:]
    batch = gamma.shape[:-2]
    told = precision = None
    if config.learn_wind:
        if wind is None or wind_basis is None:
            raise ValueError("SBLConfig.learn_wind: the state needs the told wind and the stencil's wind basis")
        wind = jnp.broadcast_to(jnp.asarray(wind, gamma.dtype), batch + (2,))
        wind_basis = jnp.broadcast_to(jnp.asarray(wind_basis, gamma.dtype), batch + (2, 5, nx, ny))
        told = wind
        precision = prior_precision(wind, config.wind_direction_sd, config.wind_speed_sd, config.wind_sd)
    else:
        wind_basis = None
        wind = None if wind is None else jnp.broadcast_to(jnp.asarray(wind, gamma.dtype), batch + (2,))
    blocked = jnp.zeros(gamma.shape, bool) if blocked is None else jnp.broadcast_to(blocked, gamma.shape)
    gamma = jnp.where(blocked, 0.0, gamma)  # no source in a blocked cell: u = 0 exactly there
    zeros = jnp.zeros_like(gamma)
    fixed = jnp.zeros(batch, gamma.dtype) if scale is None else jnp.broadcast_to(jnp.asarray(scale, gamma.dtype), batch)
    return SBLState(
        coef=coef,
        counts=zeros,
        sums=zeros,
        sumsq=zeros,
        rel_var=zeros,
        # θ normalised: the told q in the unit (1 until the data set one, then rescaled as it grows).
        noise=told_terms(config.shot_noise, config.relative_noise, jnp.where(fixed > 0, fixed, 1.0)),
        innovations=jnp.zeros(batch + (9,), gamma.dtype),
        tau=jnp.full(batch, config.tau_m, gamma.dtype),
        gamma=gamma,
        n_updates=jnp.zeros(batch, jnp.int32),
        norm=Posterior(zeros, zeros, zeros, zeros, gamma),
        scale=fixed,
        asa=zeros,
        p_inv=jnp.zeros(batch + (nx, ny, ny), gamma.dtype),
        l=jnp.zeros(batch + (nx, 2 * ny, ny), gamma.dtype),
        chain=jnp.zeros(batch + (min(config.prior_every, _MAX_CHAIN), nx, ny), gamma.dtype),
        chain_len=jnp.zeros(batch, jnp.int32),
        stale=jnp.full(batch, stale),
        pending_cell=jnp.zeros(batch + (2,), jnp.int32),
        pending_value=jnp.zeros(batch, gamma.dtype),
        pending=jnp.zeros(batch, bool),
        blocked=blocked,
        wind=wind,
        told_wind=told,
        wind_precision=precision,
        wind_basis=wind_basis,
        tau_s=config.tau_s,
        tau_m=config.tau_m,
        prior_every=config.prior_every,
        auto_scale=scale is None,
        learn_tau_m=config.learn_tau_m,
        refresh_iterations=config.refresh_iterations,
        overrelax=config.overrelax,
        relative_noise=config.relative_noise,
        learn_relative_noise=config.learn_relative_noise,
        shot_noise=config.shot_noise,
        learn_shot_noise=config.learn_shot_noise,
        learn_additive_noise=config.learn_additive_noise,
        noise_temper=config.noise_temper,
        learn_wind=config.learn_wind,
        wind_every=config.wind_every,
        wind_start=config.wind_start,
        wind_tau_s=config.wind_tau_s,
    )
