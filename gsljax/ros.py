"""``python -m gsljax.ros``: a live mission on a ROS 2 robot through rosbridge (``--help``); the mission is
:mod:`gsljax.field.live`, the connection :mod:`gsljax.field.rosbridge`."""

from gsljax.field.live import main

__all__ = ["main"]

if __name__ == "__main__":
    import sys

    sys.exit(main())
