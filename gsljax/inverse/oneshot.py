"""The one-shot SBL model for a log of measurements (eqs. 4-7): :func:`estimate` runs ``config.iterations``
full SBL iterations, each the Gaussian posterior for fixed γ (:mod:`gsljax.inverse.banded`) then
``γ <- E[u²]`` (docs/model.md §5), with all measurements at once."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from gsljax.inverse.banded import data_scale, in_units, learnt_tau_m, sbl_iteration, tally
from gsljax.inverse.checks import check_log, check_measurement_scale, check_prior
from gsljax.inverse.config import RELATIVE_NOISE_MAX, Posterior, SBLConfig
from gsljax.inverse.incremental import empty_unchecked, recompute_unchecked, record_unchecked
from gsljax.inverse.sensor import (
    concentration_variance,
    learnt_noise,
    relative_precision,
    reported_noise,
    tempered,
    told_terms,
)
from gsljax.inverse.wind import basis as wind_basis
from gsljax.inverse.wind import prior_precision
from gsljax.inverse.wind import step as wind_step
from gsljax.physics.forward import stencil
from gsljax.physics.obstacles import Obstacles

# With a learnt wind the one-shot model steps it after every this many iterations (docs/model.md §5m).
_WIND_ROUND = 3


@functools.partial(jax.jit, static_argnames=("shape", "boundary", "config"))
def _estimate(cells, values, mask, wind, gamma, scale, shape, boundary, config, obstacles=None):
    """``gamma``: in the measurements' units, or ``None`` for ``gamma0`` (in units of ``scale²``);
    ``scale``: the unit, or ``None`` for the data's own (:func:`gsljax.inverse.banded.data_scale`)."""
    if scale is None:
        scale = data_scale(values, mask)
    values = values / scale[..., None]
    if gamma is None:
        gamma = jnp.full(values.shape[:-1] + shape, config.gamma0, values.dtype)
    else:
        gamma = gamma / scale[..., None, None] ** 2
    coef = stencil(wind, shape, boundary, obstacles=obstacles)
    blocked = None
    if obstacles is not None:  # no source in a blocked cell (docs/model.md §2): γ = 0 there, kept by the updates
        blocked = jnp.broadcast_to(obstacles.blocked, gamma.shape)
        gamma = jnp.where(blocked, 0.0, gamma)
    counts, sums, sumsq = tally(cells, values, mask, shape)  # sumsq: used by learn_tau_m only (else dropped)
    tau = jnp.full(values.shape[:-1], config.tau_m, values.dtype)
    noise = told_terms(config.shot_noise, config.relative_noise, scale)  # θ, normalised
    weigh = noise
    if any(config.learnt_terms):  # §5k: from the innovations, the log read in order; tempered to weigh
        noise = _learnt_noise(coef, cells, values, mask, gamma, scale, config, blocked)
        weigh = tempered(noise, config.learnt_terms, config.noise_temper)

    def body(carry, _):
        post, tau, coef, wind = carry
        post = sbl_iteration(coef, counts, sums, post.gamma, config.tau_s, _precision(post, tau), config.overrelax)
        if blocked is not None:  # a blocked cell's γ stays 0 exactly (its update would give the floor)
            post = post.replace(gamma=jnp.where(blocked, 0.0, post.gamma))
        if config.learn_tau_m:  # §5h: the precision's EM update beside γ's, from the same posterior
            tau = learnt_tau_m(counts, sums, sumsq, post.f_mean, post.f_var, config.tau_m)
        return (post, tau, coef, wind), None

    def _precision(post, tau):
        tau_m = tau if config.learn_tau_m else config.tau_m
        if config.concentration_noise:  # §5k: each cell's precision, the last f̂'s
            tau_m = relative_precision(tau_m, concentration_variance(post.f_mean, weigh[..., None, None, :]))
        return tau_m

    # The posterior rides in the carry: only the last one is kept (not a stack of all K).
    zero = jnp.zeros_like(gamma)
    wind = jnp.broadcast_to(wind, gamma.shape[:-2] + (2,))
    carry = (
        Posterior(zero, zero, zero, zero, gamma),
        tau,
        jnp.broadcast_to(coef, gamma.shape[:-2] + coef.shape[-3:]),
        wind,
    )
    rounds = (config.iterations - 1) // _WIND_ROUND if config.learn_wind else 0
    if rounds:
        # §5m: after every third iteration but the last three, the wind's step at that γ (where the log has
        # wind_start readings or more).
        w_basis = wind_basis(shape, boundary, obstacles, values.dtype)
        told = wind
        prec = prior_precision(told, config.wind_direction_sd, config.wind_speed_sd, config.wind_sd)
        enough = (jnp.sum(mask, -1) >= config.wind_start)[..., None]

        def wind_round(carry, _):
            carry, _ = jax.lax.scan(body, carry, None, length=_WIND_ROUND)
            post, tau, coef, w = carry
            args = (coef, w_basis, w, told, prec, counts, sums, sumsq, post.gamma, _precision(post, tau))
            w_new, coef_new = wind_step(*args, tau_s=config.wind_tau_s)
            w_new = jnp.where(enough, w_new, w)
            coef_new = jnp.where(enough[..., None, None], coef_new, coef)
            return (post, tau, coef_new, w_new), None

        carry, _ = jax.lax.scan(wind_round, carry, None, length=rounds)
    (post, tau, _, wind), _ = jax.lax.scan(body, carry, None, length=config.iterations - rounds * _WIND_ROUND)
    post = post.replace(**reported_noise(tau, noise), wind=wind)  # with a learnt additive term, the constant noise
    return in_units(post, scale)


def _learnt_noise(coef, cells, values, mask, gamma, scale, config, blocked=None):
    """``(..., 3)`` the noise terms ``θ`` the incremental model learns from a log's innovations
    (:mod:`gsljax.inverse.incremental`, ``learn_*_noise``; docs/model.md §5k), the readings taken in their order:
    ``T`` posteriors, one per reading. ``values`` and ``θ`` in the unit ``scale``, the incremental model's fixed
    one."""
    if config.learn_wind:  # the noise from the told wind's innovations (the wind is learnt after, §5m)
        config = dataclasses.replace(config, learn_wind=False)
    state = empty_unchecked(coef, gamma, config, scale=scale, blocked=blocked)
    values = values * scale[..., None]  # the state divides by its unit

    def step(st, xs):
        # Each posterior by a full factorisation: the rank-one route's result (exact either way) from a
        # program of one branch, which compiles in about half the time (docs/model.md §5k).
        cell, value, valid = xs
        return recompute_unchecked(record_unchecked(st, cell, value, valid), full=True), None

    xs = (jnp.moveaxis(cells, -2, 0), jnp.moveaxis(values, -1, 0), jnp.moveaxis(mask, -1, 0))
    state, _ = jax.lax.scan(step, state, xs)
    # The estimate of the last refresh and the innovations since: θ as a refresh now would set it.
    return learnt_noise(state.innovations, state.told_noise, state.learnt_terms, RELATIVE_NOISE_MAX)


def estimate(
    cells,
    values,
    wind,
    shape,
    *,
    mask=None,
    config: SBLConfig = SBLConfig(),
    gamma=None,
    scale=None,
    boundary="dirichlet",
    obstacles: Obstacles | None = None,
) -> Posterior:
    """Source and concentration maps with uncertainty from a log of measurements (one-shot SBL).

    Runs ``config.iterations`` full iterations from ``γ = gamma0`` (or ``gamma``) with all measurements at
    once and returns the last Gaussian posterior and the updated ``γ``. Batched over leading dimensions.
    The model runs on the measurements divided by ``scale`` (docs/model.md §5f): by default the largest
    ``|o|`` of the log, so that measuring in other units (``c·o``) gives ``c·f̂``, ``c·û`` and ``c²·Var``.

    Args:
        cells: ``(..., T, 2)`` integer cells ``(x, y)`` where measurement ``t`` was taken; revisits allowed.
        values: ``(..., T)`` measured concentrations ``o_t``.
        wind: ``(..., 2)`` wind ``(vx, vy)`` known to the model, ``|v| <= 2`` (with ``config.learn_wind`` the centre
            of its prior, then learnt: docs/model.md §5m; the posterior's ``wind`` is the one it used).
        shape: grid ``(nx, ny)``.
        mask: optional ``(..., T)`` booleans; ``False`` slots are ignored (their values may be anything).
        config: :class:`SBLConfig`; τs, τm and ``gamma0`` are in units of ``scale``.
        gamma: optional ``(..., nx, ny)`` initial prior variances in the measurements' units (warm start,
            e.g. a previous posterior's ``gamma``), ``> 0``.
        scale: the measurement unit: ``None`` for the data's own (the largest ``|o|``, 1 for a log of
            zeros), or a fixed finite ``> 0`` value, scalar or ``(...)`` (``1.0``: the hyperparameters are in
            the measurements' units, as in the paper).
        boundary: ``"dirichlet"`` or a mapping of sides to ``"neumann"``, as in :func:`gsljax.physics.forward.solve`.
        obstacles: walls and blocked cells inside the area (:class:`gsljax.physics.obstacles.Obstacles`,
            unbatched or with the batch; docs/model.md §2): the model's operator has them, a blocked cell holds
            no source (``û = 0``, ``Var(u) = 0`` there), and a reading there is refused.

    Returns:
        :class:`Posterior` with fields of shape ``(..., nx, ny)`` (``tau_m``: ``(...)``, the measurement
        precision in the measurements' units: ``config.tau_m / scale²``, or the learnt one with
        ``config.learn_tau_m``; ``1/√tau_m`` is the noise std the model assumes).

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
    cells, values, mask, w, shape, b, obs, batch = check_log(
        cells, values, mask, wind, shape, config, boundary, obstacles
    )
    dtype = values.dtype
    g, s = check_prior(gamma, scale, shape, dtype, batch)
    check_measurement_scale("values", jnp.max(jnp.abs(values), axis=-1, initial=0.0), dtype)
    return _estimate(cells, values, mask, w, g, s, shape, b, config, obs)
