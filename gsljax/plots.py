"""``python -m gsljax.plots``: compares finished training runs (Fig. 2, Table 1, ``--convergence`` for Fig. 5;
``--help``); the comparison is :mod:`gsljax.evaluation.compare`, the figures :mod:`gsljax.figures`."""

from gsljax.evaluation.compare import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
