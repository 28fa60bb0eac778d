"""The robot's model of its sensor: a known first-order response undone before the inverse model
(docs/model.md §5i), and a noise that grows with the concentration (§5k).

A first-order sensor (a MOX sensor's time constant ``τ``) relaxes towards the concentration ``c`` it is held
in: after an interval ``Δt`` its response is ``y = c + (y_prev - c) k`` with ``k = exp(-Δt/τ)``, so the
concentration behind a reading is ``c = (y - k y_prev) / (1 - k)`` — exact for a noise-free sensor held at
one cell over the interval (the simulator's, ``gsljax.truth.sensor``). Additive noise of std ``σ`` on the
readings becomes noise of std ``σ √(1 + k²) / (1 - k)`` on ``c`` (correlated between neighbouring readings);
:func:`lag_noise_gain` states the factor.

A sensor whose error is a share of what it reads (a calibration or gain error, the fluctuation of an
intermittent plume about its mean) has a noise variance ``σr² c²`` beside the constant ``σa²`` for a reading of
concentration ``c``; one that counts arrivals (the filaments of an intermittent plume over an averaging
window, a photo-ionisation detector's ions) has a shot noise, a variance ``q c`` that grows with ``c`` itself.
:func:`relative_precision` is the precision the inverse model gives a cell's readings, ``1 / (σa² + q |ĉ| +
σr² ĉ²)`` from its estimate ``ĉ`` there (``SBLConfig.shot_noise`` = ``q``, ``SBLConfig.relative_noise`` = ``σr``).
Learnt (``SBLConfig.learn_shot_noise``, ``learn_relative_noise``), ``q`` and ``σr²`` are the weighted
least-squares fit of the readings' *innovations* — each reading against the model's prediction before it,
``E[(o − f̂_c)²] = h_c + 1/τ + q |f̂_c| + σr² f̂_c²`` — which a model that has already fitted the readings cannot
shrink (:func:`innovation_moments`, :func:`learnt_noise`).
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np


def check_lag(name: str, lag) -> float:
    """``lag`` (a sensor time constant, ``>= 0``, 0: none) as a float, else a ``ValueError`` naming ``name``."""
    try:
        v = float(lag)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number (a time constant >= 0), got {lag!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"{name}: a sensor time constant must be finite and >= 0 (0: no lag), got {lag!r}")
    return v


def lag_keep(interval, lag: float):
    """``k = exp(-interval / lag)``: the share of its previous response a first-order sensor keeps after
    ``interval`` (in the unit of ``lag``); 0 without a lag (``lag`` 0). NumPy or JAX arrays alike."""
    if lag == 0:
        return 0.0 * interval
    lib = jnp if isinstance(interval, jax.Array) else np
    return lib.exp(-interval / lag)


def undo_lag(value, previous, keep):
    """The concentration a first-order sensor responded to: ``(value - keep · previous) / (1 - keep)``, with
    ``previous`` the reading before ``value`` and ``keep`` from :func:`lag_keep` (``< 1``)."""
    return (value - keep * previous) / (1.0 - keep)


def lag_noise_gain(keep: float) -> float:
    """How much :func:`undo_lag` multiplies independent reading noise by: ``√(1 + k²) / (1 - k)``."""
    return math.sqrt(1.0 + keep * keep) / (1.0 - keep)


# The noise terms beside the constant ``1/τm`` (docs/model.md §5k): a reading where the concentration is ``f`` has
# variance ``1/τm + Σ_k θ_k x_k`` with the regressors ``x = (1, |f|, f²)``: an additive noise beyond the floor
# ``1/τm``, a shot noise (a variance that grows with ``f``) and a relative one (``θ = σr²``). Each ``θ_k x_k`` is a
# variance: with the regressor carrying ``POWERS[k]`` powers of the unit, ``θ_k`` carries ``2 - POWERS[k]``.
TERMS = ("additive", "shot", "relative")
POWERS = (0, 1, 2)
# The moments :func:`innovation_moments` sums: ``Σ w x_k y`` for each term, then ``Σ w x_i x_j`` for these pairs.
PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def regressors(f):
    """``(..., 3)`` the terms' regressors ``(1, |f|, f²)`` at concentrations ``f``."""
    return jnp.stack([jnp.ones_like(f), jnp.abs(f), f * f], -1)


def concentration_variance(f_mean, theta):
    """``θ0 + θ1 |f̂| + θ2 f̂²``: the variance the terms ``θ`` (:data:`TERMS`; ``θ2 = σr²``) add to a reading where
    the model's concentration map is ``f̂`` (docs/model.md §5k), in the unit of ``f̂`` squared; ``theta[..., k]``
    broadcastable to ``f_mean``."""
    return theta[..., 0] + theta[..., 1] * jnp.abs(f_mean) + theta[..., 2] * f_mean * f_mean


def relative_precision(tau, rel_var):
    """The precision of a cell's readings, ``τ_c = 1 / (1/τ + v_c) = τ / (1 + τ v_c)``, with ``v`` the
    :func:`concentration_variance` map and ``τ`` (the constant noise's precision) broadcastable to it, in one
    unit. ``τ`` itself where ``v = 0``; never above it; positive."""
    return tau / (1.0 + tau * rel_var)


def told_terms(shot_noise: float, relative_noise: float, unit):
    """``(..., 3)`` the told terms ``θ`` in the unit ``unit`` ``(...)``: ``(0, shot_noise / unit,
    relative_noise²)`` (the additive term is only ever learnt; ``shot_noise`` in the measurements' unit)."""
    shot = shot_noise / unit
    return jnp.stack([jnp.zeros_like(shot), shot, jnp.full_like(shot, relative_noise**2)], -1)


def reported_noise(tau, theta) -> dict:
    """The noise a :class:`gsljax.inverse.config.Posterior` reports from the constant noise's precision ``τ``
    ``(...)`` and the terms ``θ`` ``(..., 3)``, in their unit: ``tau_m = 1/(1/τ + θ0)``, ``shot_noise = θ1``,
    ``relative_noise = √θ2``."""
    return dict(
        tau_m=relative_precision(tau, theta[..., 0]), shot_noise=theta[..., 1], relative_noise=jnp.sqrt(theta[..., 2])
    )


def innovation_moments(f_c, h_c, value, tau, theta):
    """``(..., 9)``: one reading's terms of the weighted least-squares fit of the noise terms (docs/model.md §5k):
    ``w x_k y`` for each term, then ``w x_i x_j`` for :data:`PAIRS`, with ``x`` the :func:`regressors` of ``f_c``,
    ``y = (o − f̂_c)² − h_c − 1/τ`` (``E[y] = θ · x``), ``w = 1/(h_c + 1/τ + θ · x)²`` (the squared predictive
    variance at the current estimate ``theta`` ``(..., 3)``), ``f_c``, ``h_c`` the predictive mean and variance of
    the reading's cell before it, ``value`` the reading, ``τ`` the constant noise's precision; all in one unit."""
    x = regressors(f_c)
    var = h_c + 1.0 / tau + jnp.sum(theta * x, -1)
    w = 1.0 / (var * var)
    y = (value - f_c) ** 2 - h_c - 1.0 / tau
    pairs = [x[..., i] * x[..., j] for i, j in PAIRS]
    return w[..., None] * jnp.concatenate([x * y[..., None], jnp.stack(pairs, -1)], -1)


def rescale_moments(moments, shrink):
    """Summed :func:`innovation_moments` in a unit ``1/shrink`` times the old (the data's unit grew): each as that
    reading's terms would be, ``x_k`` carrying ``POWERS[k]`` powers of the unit, ``y`` two, ``w`` minus four."""
    powers = [POWERS[k] - 2 for k in range(3)] + [POWERS[i] + POWERS[j] - 4 for i, j in PAIRS]
    return moments * jnp.stack([shrink**p for p in powers], -1)


def rescale_terms(theta, shrink):
    """The terms ``θ`` ``(..., 3)`` in a unit ``1/shrink`` times the old: ``θ_k`` times ``shrink^(2 − POWERS[k])``."""
    return theta * jnp.stack([shrink ** (2 - p) for p in POWERS], -1)


def _solve(a, r):
    """``a⁻¹ r`` for a symmetric ``k × k`` system (``k <= 3``) of ``(...)`` arrays, by Cramer's rule on the system
    scaled to a unit diagonal (the moments span many orders of magnitude; scaled, no product overflows float32):
    elementwise, so cheap to compile and batch (``a`` is a Gram matrix plus the identity: positive definite)."""
    k = len(r)
    d = [jax.lax.rsqrt(a[i][i]) for i in range(k)]
    y = _cramer([[a[i][j] * d[i] * d[j] for j in range(k)] for i in range(k)], [r[i] * d[i] for i in range(k)])
    return [y[i] * d[i] for i in range(k)]


def _cramer(a, r):
    if len(r) == 1:
        return [r[0] / a[0][0]]
    if len(r) == 2:
        det = a[0][0] * a[1][1] - a[0][1] * a[0][1]
        return [(r[0] * a[1][1] - r[1] * a[0][1]) / det, (r[1] * a[0][0] - r[0] * a[0][1]) / det]
    c00 = a[1][1] * a[2][2] - a[1][2] * a[1][2]
    c01 = a[0][2] * a[1][2] - a[0][1] * a[2][2]
    c02 = a[0][1] * a[1][2] - a[0][2] * a[1][1]
    c11 = a[0][0] * a[2][2] - a[0][2] * a[0][2]
    c12 = a[0][1] * a[0][2] - a[0][0] * a[1][2]
    c22 = a[0][0] * a[1][1] - a[0][1] * a[0][1]
    det = a[0][0] * c00 + a[0][1] * c01 + a[0][2] * c02
    return [
        (c00 * r[0] + c01 * r[1] + c02 * r[2]) / det,
        (c01 * r[0] + c11 * r[1] + c12 * r[2]) / det,
        (c02 * r[0] + c12 * r[1] + c22 * r[2]) / det,
    ]


def tempered(theta, learnt: tuple, factor: float):
    """The terms ``θ`` ``(..., 3)`` as they weigh the readings: those ``learnt`` (three booleans) times
    ``factor`` (``SBLConfig.noise_temper``), a tempered likelihood; the told ones as told (docs/model.md §5k)."""
    if factor == 1.0:
        return theta
    return theta * jnp.where(jnp.asarray(learnt), factor, 1.0).astype(theta.dtype)


def learnt_noise(moments, told, learn: tuple, largest: float):
    """``θ`` ``(..., 3)`` from summed :func:`innovation_moments` ``(..., 9)``: the non-negative weighted
    least-squares fit of ``y ≈ θ · x`` over the terms ``learn`` names (three booleans, :data:`TERMS`), the others
    held at their ``told`` values ``(..., 3)`` (their part of ``y`` taken out). Each learnt term has its told value
    as a prior counted as one reading of weight 1 (``x_k = 1`` alone, ``y = told_k``: a reading predicted with
    variance 1 — less than any the model predicts with some confidence: the data decide from the first of those
    on). Non-negative exactly: every subset of the learnt terms solved by its normal equations, the feasible
    solution (all ``>= 0``; none learnt: 0) of least weighted squares kept. Learnt terms kept in ``[0, largest²]``."""
    told = jnp.broadcast_to(jnp.asarray(told, moments.dtype), moments.shape[:-1] + (3,))
    t = [told[..., k] for k in range(3)]
    g = [[None] * 3 for _ in range(3)]  # Σ w x xᵀ, as (...) arrays: everything below is elementwise
    for n, (i, j) in enumerate(PAIRS):
        g[i][j] = g[j][i] = moments[..., 3 + n]
    free = [k for k in range(3) if learn[k]]
    # The right-hand side with the prior readings, the told terms' part of y taken out.
    r = [moments[..., k] + t[k] - sum(g[k][j] * t[j] for j in range(3) if not learn[j]) for k in range(3)]
    best = [jnp.zeros_like(t[k]) if learn[k] else t[k] for k in range(3)]
    best_loss = jnp.zeros_like(t[0])
    for size in range(1, len(free) + 1):
        for idx in itertools.combinations(free, size):
            a = [[g[i][j] + (1.0 if i == j else 0.0) for j in idx] for i in idx]
            theta = _solve(a, [r[i] for i in idx])
            loss = -sum(r[i] * th for i, th in zip(idx, theta, strict=True))  # θᵀAθ − 2θᵀr at the solution
            ok = loss < best_loss
            for th in theta:
                ok = ok & (th >= 0)
            for k in free:
                cand = theta[idx.index(k)] if k in idx else jnp.zeros_like(t[k])
                best[k] = jnp.where(ok, cand, best[k])
            best_loss = jnp.where(ok, loss, best_loss)
    top = largest * largest
    best = jnp.stack(best, -1)
    return jnp.where(jnp.asarray(learn), jnp.clip(best, 0.0, top), told)
