"""The inverse model's posterior in world units: the :class:`gsljax.physics.world.Estimate` that
``Mission.estimate`` and the replay report (docs/model.md §9)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsljax import inverse
from gsljax.physics.world import Area, Estimate

# A told wind of "auto" (no anemometer): zero, learnt with this prior sd in every direction (the model's units,
# cells per unit time, docs/model.md §5m): a Péclet number of 1 per cell, well inside the central scheme's range.
AUTO_WIND_SD = 1.0


def told_wind(wind, config: inverse.SBLConfig, where: str = "wind"):
    """``(wind, config)`` for a wind in m/s ``(wx, wy)`` or ``"auto"``: ``"auto"`` is no wind told, learnt from
    the readings (``config`` with ``learn_wind`` on and ``wind_sd`` at least :data:`AUTO_WIND_SD`)."""
    if isinstance(wind, str):
        if wind != "auto":
            raise ValueError(f"{where}: (wx, wy) in m/s, or 'auto' to learn it from the readings; got {wind!r}")
        return (0.0, 0.0), dataclasses.replace(config, learn_wind=True, wind_sd=max(config.wind_sd, AUTO_WIND_SD))
    return wind, config


def in_world(post: inverse.Posterior, area: Area, diffusivity: float, significance: float, min_relative: float):
    """``post`` (one scenario, in the sensor's unit) on ``area``: the maps as arrays ``(NX, NY)`` with the rates
    ``q = u·K`` (``diffusivity`` K in m²/s), the source map at ``significance`` (§5j), its candidate sources of at
    least ``min_relative`` of the largest (:meth:`Area.candidates`), the noise the model took (§5k) and its wind in m/s
    (§5m)."""
    k = float(diffusivity)
    u_mean = area.rate(np.asarray(post.u_mean, np.float64), k)
    u_var = np.asarray(post.u_var, np.float64) * k**2
    u_map = np.asarray(inverse.source_map(u_mean, u_var, significance), np.float64)
    xs, ys = area.centres()
    return Estimate(
        np.asarray(post.f_mean, np.float64),
        np.asarray(post.f_var, np.float64),
        u_mean,
        u_var,
        xs,
        ys,
        area.candidates(u_map, u_var, min_relative),
        noise_sd=1.0 / math.sqrt(float(post.tau_m)),
        source_map=u_map,
        relative_noise=float(post.relative_noise),
        shot_noise=float(post.shot_noise),
        wind=None if post.wind is None else tuple(float(a) * k / area.cell_size for a in np.asarray(post.wind)),
    )
