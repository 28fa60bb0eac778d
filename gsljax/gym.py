"""``import gsljax.gym`` registers ``gsljax/GasSource-v0`` with Gymnasium (extra ``[gym]``); the Gymnasium face
is :mod:`gsljax.env.gym`."""

from gsljax.env.gym import ENV_ID, GasSourceGymEnv, GasSourceVectorEnv, register

__all__ = ["ENV_ID", "GasSourceGymEnv", "GasSourceVectorEnv", "register"]
