"""``python -m gsljax.robot``: the paper"s Fig. 6 with a simulated robot among trees (``--help``); the robot is
:mod:`gsljax.field.robot`."""

from gsljax.field.robot import main, run_mission

__all__ = ["main", "run_mission"]

if __name__ == "__main__":
    main()
