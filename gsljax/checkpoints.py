"""Orbax checkpoints of a training run: the whole runner state, and the network parameters as their own item.

A checkpoint directory holds one step per chunk (``OUT/checkpoints/<chunk>/``) with two items:
``runner`` (the :class:`gsljax.actor_critic.RunnerState`, for ``--resume``: bit-identical continuation) and
``params`` (the parameters alone, so that an agent is restored without building the trainer or an
environment batch). Runs saved before the split (one ``default`` item, the runner state) still restore:
their parameters are read from inside it.
"""

from __future__ import annotations

from pathlib import Path

import jax


def _abstract(like):
    """``like``'s leaves as ``ShapeDtypeStruct``s placed where they are (resuming on the devices a run uses),
    or on this host's first device for abstract leaves (a run trained on other devices or hosts, whose saved
    layout does not exist here)."""
    local = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def one(x):
        if not hasattr(x, "shape"):
            return x
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding if isinstance(x, jax.Array) else local)

    return jax.tree.map(one, like)


class Checkpoints:
    """The checkpoints of one run directory (atomic: each step is written, then renamed into place)."""

    def __init__(self, directory: str | Path, max_to_keep: int = 2):
        import orbax.checkpoint as ocp

        self.ocp = ocp
        self.directory = Path(directory).resolve()
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep)
        )

    def save(self, chunk: int, runner) -> None:
        """Saves ``runner`` (a RunnerState) and its parameters as step ``chunk``; returns when written."""
        args = self.ocp.args
        self.manager.save(
            chunk,
            args=args.Composite(runner=args.StandardSave(runner), params=args.StandardSave(runner.train_state.params)),
        )
        self.manager.wait_until_finished()

    def latest(self) -> int | None:
        """The latest saved chunk, or ``None``."""
        return self.manager.latest_step()

    def _items(self, chunk: int) -> set[str]:
        step = self.directory / str(chunk)
        return {p.name for p in step.iterdir() if p.is_dir()} if step.is_dir() else set()

    def restore(self, chunk: int, like):
        """The runner state of step ``chunk``, laid out as ``like``'s arrays (a RunnerState or its
        ``jax.eval_shape``)."""
        args = self.ocp.args
        if "runner" in self._items(chunk):
            return self.manager.restore(chunk, args=args.Composite(runner=args.StandardRestore(_abstract(like))))[
                "runner"
            ]
        return self.manager.restore(chunk, args=args.StandardRestore(_abstract(like)))  # saved before the split

    def restore_params(self, chunk: int, like):
        """The network parameters of step ``chunk`` alone, laid out as ``like`` (a parameter tree or its
        ``jax.eval_shape``)."""
        args = self.ocp.args
        if "params" in self._items(chunk):
            out = self.manager.restore(chunk, args=args.Composite(params=args.StandardRestore(_abstract(like))))
            return out["params"]
        # A run saved before the split: the parameters inside the runner state (train_state.params).
        target = {"train_state": {"params": _abstract(like)}}
        restore_args = self.ocp.checkpoint_utils.construct_restore_args(target)
        out = self.manager.restore(
            chunk, args=args.PyTreeRestore(target, restore_args=restore_args, partial_restore=True)
        )
        return out["train_state"]["params"]
