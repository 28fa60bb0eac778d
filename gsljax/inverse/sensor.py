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


def concentration_variance(f_mean, shot, relative):
    """``q |f̂| + (σr f̂)²``: the variance a shot noise ``q`` and a relative noise ``σr`` add to a reading where the
    model's concentration map is ``f̂`` (docs/model.md §5k), in the unit of ``f̂`` squared (``q`` in the unit of
    ``f̂``); ``shot``, ``relative`` broadcastable to ``f_mean``."""
    return shot * jnp.abs(f_mean) + (relative * f_mean) ** 2


def relative_precision(tau, rel_var):
    """The precision of a cell's readings, ``τ_c = 1 / (1/τ + v_c) = τ / (1 + τ v_c)``, with ``v`` the
    :func:`concentration_variance` map and ``τ`` (the constant noise's precision) broadcastable to it, in one
    unit. ``τ`` itself where ``v = 0``; never above it; positive."""
    return tau / (1.0 + tau * rel_var)


# The moments :func:`innovation_moments` sums, by name: x1 = |f̂_c| (the shot term's regressor), x2 = f̂_c² (the
# relative term's), y the innovation's excess over the constant noise; each weighted by w.
MOMENTS = ("x1 y", "x2 y", "x1 x1", "x1 x2", "x2 x2")


def innovation_moments(f_c, h_c, value, tau, shot, relative):
    """``(..., 5)``: one reading's terms of the weighted least-squares fit of the noise's concentration terms
    (docs/model.md §5k, in the order of :data:`MOMENTS`): ``x1 = |f̂_c|``, ``x2 = f̂_c²``,
    ``y = (o − f̂_c)² − h_c − 1/τ`` (``E[y] = q x1 + σr² x2``), ``w = 1/(h_c + 1/τ + q x1 + σr² x2)²`` (the
    squared predictive variance at the current estimates ``q = shot``, ``σr = relative``), with ``f_c``, ``h_c``
    the predictive mean and variance of the reading's cell before it, ``value`` the reading, ``τ`` the constant
    noise's precision; all in one unit. A cell predicted at 0 adds nothing."""
    x1 = jnp.abs(f_c)
    x2 = f_c * f_c
    var = h_c + 1.0 / tau + shot * x1 + relative * relative * x2
    w = 1.0 / (var * var)
    y = (value - f_c) ** 2 - h_c - 1.0 / tau
    return jnp.stack([w * x1 * y, w * x2 * y, w * x1 * x1, w * x1 * x2, w * x2 * x2], -1)


def rescale_moments(moments, shrink):
    """Summed :func:`innovation_moments` in a unit ``1/shrink`` times the old (the data's unit grew): the
    terms with ``x1`` (one power of the unit short of the others) divided by ``shrink`` per ``x1``."""
    k = jnp.stack([1.0 / shrink, jnp.ones_like(shrink), 1.0 / shrink**2, 1.0 / shrink, jnp.ones_like(shrink)], -1)
    return moments * k


def learnt_noise(moments, shot, relative, learn_shot: bool, learn_relative: bool, largest: float):
    """``(q, σr)`` ``(..., 2)`` from summed :func:`innovation_moments` ``(..., 5)``: the non-negative weighted
    least-squares fit of ``y ≈ q x1 + σr² x2`` over the coefficients learnt (``learn_shot``,
    ``learn_relative``), the others held at their told ``shot``, ``relative``. Each learnt coefficient has its told
    value as a prior counted as one reading of weight 1 (a cell at the unit's concentration predicted with
    variance 1 — less than any reading the model predicts with some confidence: the data decide from the first of
    those on). Where the joint fit makes one coefficient negative, the better of the two single-term fits
    (larger reduction of the weighted squares, ``b²/a``) with the other at 0. ``q`` and ``σr²`` kept in
    ``[0, largest²]``."""
    m1y, m2y, m11, m12, m22 = (moments[..., k] for k in range(5))
    shot = jnp.broadcast_to(shot, m1y.shape)
    rel2 = jnp.broadcast_to(relative * relative, m1y.shape)
    top = largest * largest
    a11, a22 = m11 + 1.0, m22 + 1.0
    if learn_shot and learn_relative:
        r1, r2 = m1y + shot, m2y + rel2
        det = a11 * a22 - m12 * m12
        q, s2 = (r1 * a22 - r2 * m12) / det, (r2 * a11 - r1 * m12) / det
        q1, s1 = jnp.maximum(r1 / a11, 0.0), jnp.maximum(r2 / a22, 0.0)
        first = q1 * r1 >= s1 * r2  # the shot term alone reduces the squares more
        ok = (q >= 0) & (s2 >= 0)
        q = jnp.where(ok, q, jnp.where(first, q1, 0.0))
        s2 = jnp.where(ok, s2, jnp.where(first, 0.0, s1))
    elif learn_shot:
        q, s2 = (m1y - rel2 * m12 + shot) / a11, rel2
    elif learn_relative:
        q, s2 = shot, (m2y - shot * m12 + rel2) / a22
    else:
        q, s2 = shot, rel2
    return jnp.stack([jnp.clip(q, 0.0, top), jnp.sqrt(jnp.clip(s2, 0.0, top))], -1)
