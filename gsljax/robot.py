"""``python -m gsljax.robot``: the paper"s Fig. 6 with a simulated robot (or a fleet, ``--robots R``) among trees
(``--help``); the robot is :mod:`gsljax.field.robot`, the fleet :mod:`gsljax.field.fleet`, the CLI
:mod:`gsljax.field.simulate`."""

from gsljax.field.fleet import run_fleet
from gsljax.field.robot import run_mission
from gsljax.field.simulate import main

__all__ = ["main", "run_fleet", "run_mission"]

if __name__ == "__main__":
    main()
