"""``python -m gsljax.replay LOG.csv ...``: a measurement log to source maps in metres (``--help``); the
replay is :mod:`gsljax.field.replay`."""

from gsljax.field.replay import Log, estimate, main, read_log

__all__ = ["Log", "estimate", "main", "read_log"]

if __name__ == "__main__":
    main()
