"""``gsljax.mission.Mission``: the live robot loop in metres; it is :mod:`gsljax.field.mission`."""

from gsljax.field.mission import Mission

__all__ = ["Mission"]
