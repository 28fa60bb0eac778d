"""The sensor of a world that is not the model: a first-order response (``lag``), a log-normal gain error,
saturation and additive noise, at the episode's drawn fractions of the configured strengths (docs/model.md §10)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from gsljax.truth.config import TruthConfig
from gsljax.truth.mismatch import Mismatch


def respond(lagged, c, m: Mismatch, cfg: TruthConfig):
    """The sensor's internal response after a move to a cell whose concentration is ``c``, from ``lagged``
    before it: first order (``lag``, a MOX sensor's time constant), relaxing towards ``c`` over the move and
    the dwell (``c`` held over them); ``c`` itself without a lag."""
    if not cfg.lag > 0:
        return c
    if cfg.randomize:  # this episode's time constant, a fraction of the configured one (0: no lag)
        keep = jnp.exp(-(cfg.move_time + cfg.dwell) / jnp.maximum(m.sensor[2] * cfg.lag, 1e-30))
    else:
        keep = math.exp(-(cfg.move_time + cfg.dwell) / cfg.lag)
    return c + (lagged - c) * keep


def read(key, c, m: Mismatch, cfg: TruthConfig, unit: float):
    """The reading of a sensor responding ``c``: a log-normal gain (mean 1), saturation, additive noise, at
    the episode's fractions ``m.sensor`` of the configured ``gain_noise`` and ``noise``."""
    k_gain, k_noise = jax.random.split(key)
    value = c
    if cfg.gain_noise:
        g = cfg.gain_noise * m.sensor[1] if cfg.randomize else cfg.gain_noise
        value = value * jnp.exp(g * jax.random.normal(k_gain, (), c.dtype) - g * g / 2)
    if math.isfinite(cfg.saturation):
        value = jnp.minimum(value, cfg.saturation * unit)
    if cfg.noise:
        std = cfg.noise * m.sensor[0] if cfg.randomize else cfg.noise
        value = value + std * unit * jax.random.normal(k_noise, (), c.dtype)
    return value
