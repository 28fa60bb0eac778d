"""The robot's model of its sensor: a known first-order response undone before the inverse model
(docs/model.md §5i).

A first-order sensor (a MOX sensor's time constant ``τ``) relaxes towards the concentration ``c`` it is held
in: after an interval ``Δt`` its response is ``y = c + (y_prev - c) k`` with ``k = exp(-Δt/τ)``, so the
concentration behind a reading is ``c = (y - k y_prev) / (1 - k)`` — exact for a noise-free sensor held at
one cell over the interval (the simulator's, ``gsljax.truth.sensor``). Additive noise of std ``σ`` on the
readings becomes noise of std ``σ √(1 + k²) / (1 - k)`` on ``c`` (correlated between neighbouring readings);
:func:`lag_noise_gain` states the factor.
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
