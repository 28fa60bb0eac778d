"""The gas source localization environment, its observations and its rewards."""

from gsljax.env.core import NUM_ACTIONS, EnvConfig, EnvParams, EnvState, GasSourceEnv
from gsljax.env.observations import OBSERVATIONS
from gsljax.env.rewards import REWARDS, Reward, StepInfo
from gsljax.env.team import TeamEnv, make
from gsljax.grid import MOVES

__all__ = [
    "MOVES",
    "NUM_ACTIONS",
    "OBSERVATIONS",
    "REWARDS",
    "EnvConfig",
    "EnvParams",
    "EnvState",
    "GasSourceEnv",
    "Reward",
    "StepInfo",
    "TeamEnv",
    "make",
]
