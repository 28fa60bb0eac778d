"""``python -m gsljax.robustness``: every policy along each model-mismatch axis (``--help``); the study is
:mod:`gsljax.evaluation.robustness`."""

from gsljax.evaluation.robustness import main, run

__all__ = ["main", "run"]

if __name__ == "__main__":
    main()
