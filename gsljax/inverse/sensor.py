"""The robot's model of its sensor: a known first-order response undone before the inverse model
(docs/model.md §5i), and a noise that grows with the concentration (§5k).

A first-order sensor (a MOX sensor's time constant ``τ``) relaxes towards the concentration ``c`` it is held
in: after an interval ``Δt`` its response is ``y = c + (y_prev - c) k`` with ``k = exp(-Δt/τ)``, so the
concentration behind a reading is ``c = (y - k y_prev) / (1 - k)`` — exact for a noise-free sensor held at
one cell over the interval (the simulator's, ``gsljax.truth.sensor``). Additive noise of std ``σ`` on the
readings becomes noise of std ``σ √(1 + k²) / (1 - k)`` on ``c`` (correlated between neighbouring readings);
:func:`lag_noise_gain` states the factor.

A sensor whose error is a share of what it reads (a calibration or gain error, the fluctuation of an
intermittent plume about its mean) has noise variance ``σa² + σr² c²`` for a reading of concentration ``c``:
:func:`relative_precision` is the precision the inverse model gives a cell's readings, from its estimate of
``c`` there (``SBLConfig.relative_noise`` = ``σr``). Learnt (``SBLConfig.learn_relative_noise``), ``σr`` is
the weighted least-squares fit of the readings' *innovations* — each reading against the model's prediction
before it, ``E[(o − f̂_c)²] = h_c + 1/τ_c + σr² f̂_c²`` — which a model that has already fitted the readings
cannot shrink (:func:`innovation_moments`, :func:`learnt_relative_noise`).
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


def relative_variance(f_mean, relative_noise: float):
    """``(σr f̂)²``: the variance a relative noise ``σr`` adds to a reading where the model's concentration map
    is ``f̂`` (docs/model.md §5k), in the unit of ``f̂`` squared."""
    return (relative_noise * f_mean) ** 2


def relative_precision(tau, rel_var):
    """The precision of a cell's readings, ``τ_c = 1 / (1/τ + v_c) = τ / (1 + τ v_c)``, with ``v`` the
    :func:`relative_variance` map and ``τ`` (the constant noise's precision) broadcastable to it, in one unit.
    ``τ`` itself where ``v = 0``; never above it; positive."""
    return tau / (1.0 + tau * rel_var)


def innovation_moments(f_c, h_c, value, tau, sigma):
    """``(w x y, w x²)``: one reading's terms of the weighted least-squares fit of ``σr²`` (docs/model.md §5k):
    ``x = f̂_c²``, ``y = (o − f̂_c)² − h_c − 1/τ`` (``E[y] = σr² x``), ``w = 1/(h_c + 1/τ + σ² x)²`` (the squared
    predictive variance at the current estimate ``σ``), with ``f_c``, ``h_c`` the predictive mean and variance of
    the reading's cell before it, ``value`` the reading, ``τ`` the constant noise's precision; all in one unit.
    A cell predicted at 0 adds nothing."""
    x = f_c * f_c
    var = h_c + 1.0 / tau + sigma * sigma * x
    w = 1.0 / (var * var)
    return jnp.stack([w * x * ((value - f_c) ** 2 - h_c - 1.0 / tau), w * x * x], -1)


def learnt_relative_noise(moments, prior, largest: float):
    """``σr`` from summed :func:`innovation_moments` ``(..., 2)``: ``Σ w x y / Σ w x²``, with ``prior`` counted as
    one reading of weight 1 (a cell at the unit's concentration predicted with variance 1 — less than any reading
    the model predicts with some confidence: the data decide from the first of those on), kept in
    ``[0, largest]``."""
    s2 = (moments[..., 0] + prior * prior) / (moments[..., 1] + 1.0)
    return jnp.sqrt(jnp.clip(s2, 0.0, largest * largest))
