"""Sparse Bayesian learning inverse model: source maps with uncertainty from measurements (eqs. 4-7).

The façade of the inverse model. One-shot :func:`estimate` for a log of measurements
(:mod:`gsljax.inverse.oneshot`), and the incremental model ``init`` / ``update`` / ``posterior`` that the
environment and the Greedy policy run (:mod:`gsljax.inverse.incremental`, its state :mod:`gsljax.inverse.state`).
Both are built on the Gaussian posterior for fixed γ in the banded form (:mod:`gsljax.inverse.banded`,
``O(nx · ny³)``), share their settings and result types (:mod:`gsljax.inverse.config`), weigh the readings with
the sensor's noise (:mod:`gsljax.inverse.sensor`) and check their inputs with one prologue
(:mod:`gsljax.inverse.checks`). The map an estimate reports and is scored by:
:func:`source_map` (:mod:`gsljax.inverse.maps`). The evidence of the readings (:func:`log_evidence`,
:mod:`gsljax.inverse.evidence`) and the wind learnt by it (``SBLConfig.learn_wind``, :mod:`gsljax.inverse.wind`).
"""

from gsljax.inverse.banded import data_scale
from gsljax.inverse.checks import (
    FLOAT32_MAX_SIDE,
    check_measurement_scale,
    check_precision,
    enable_float64_if_needed,
)
from gsljax.inverse.config import Posterior, SBLConfig
from gsljax.inverse.evidence import log_evidence
from gsljax.inverse.incremental import (
    empty_for,
    empty_of,
    empty_unchecked,
    init,
    posterior,
    recompute_unchecked,
    record_unchecked,
    update,
    update_unchecked,
)
from gsljax.inverse.maps import source_map
from gsljax.inverse.oneshot import estimate
from gsljax.inverse.state import SBLState
from gsljax.inverse.wind import basis as wind_basis

__all__ = [
    "FLOAT32_MAX_SIDE",
    "Posterior",
    "SBLConfig",
    "SBLState",
    "check_measurement_scale",
    "check_precision",
    "data_scale",
    "empty_for",
    "empty_of",
    "empty_unchecked",
    "enable_float64_if_needed",
    "estimate",
    "init",
    "log_evidence",
    "posterior",
    "record_unchecked",
    "recompute_unchecked",
    "source_map",
    "update",
    "update_unchecked",
    "wind_basis",
]
