"""gsljax: gas source localization with a sparse Bayesian inverse model and reinforcement learning in JAX."""

from gsljax import cache, grid, inverse, metrics
from gsljax.grid import Boundary
from gsljax.inverse import Posterior, SBLConfig, SBLState, estimate
from gsljax.physics import forward, scenario, world
from gsljax.physics.scenario import Scenario, ScenarioConfig
from gsljax.physics.world import Area

__version__ = "0.1.0"

cache.enable_compilation_cache()  # on by default for library use; GSLJAX_CACHE_DIR=off turns it off (gsljax.cache)

__all__ = [
    "Area",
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
    "world",
]
