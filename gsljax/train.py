"""``python -m gsljax.train``: trains an agent (``--help``); the trainer is :mod:`gsljax.training.run`."""

from gsljax.training.run import load_config, main, run

__all__ = ["load_config", "main", "run"]

if __name__ == "__main__":
    main()
