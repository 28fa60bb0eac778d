"""``python -m gsljax.evaluate``: scores policies and trained runs on held-out episodes (``--help``); the
evaluator is :mod:`gsljax.evaluation.evaluate`."""

from gsljax.evaluation.evaluate import main, score_run

__all__ = ["main", "score_run"]

if __name__ == "__main__":
    main()
