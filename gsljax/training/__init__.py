"""The trainer: ``python -m gsljax.train``'s run loop (chunks, logs, checkpoints, ``--resume``, seeds in turn or
vmapped), over :mod:`gsljax.rl`'s algorithm, ending with :func:`gsljax.evaluation.evaluate.score_run`."""
