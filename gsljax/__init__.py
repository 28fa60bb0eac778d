"""gsljax: gas source localization with a sparse Bayesian inverse model and reinforcement learning in JAX."""

from gsljax import grid, inverse, metrics
from gsljax.grid import Boundary
from gsljax.inverse import Posterior, SBLConfig, SBLState, estimate
from gsljax.physics import forward, scenario
from gsljax.physics.scenario import Scenario, ScenarioConfig

__version__ = "0.1.0"

__all__ = [
    "Boundary",
    "Posterior",
    "SBLConfig",
    "SBLState",
    "Scenario",
    "ScenarioConfig",
    "estimate",
    "forward",
    "grid",
    "inverse",
    "metrics",
    "scenario",
]
