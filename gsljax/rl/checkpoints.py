"""Orbax checkpoints of a training run: the whole runner state, and the network parameters as their own item.

A checkpoint directory holds one step per chunk (``OUT/checkpoints/<chunk>/``) with two items:
``runner`` (the :class:`gsljax.rl.actor_critic.RunnerState`, for ``--resume``: bit-identical continuation) and
``params`` (the parameters alone, so that an agent is restored without building the trainer or an
environment batch). Runs saved before the split (one ``default`` item, the runner state) still restore:
their parameters are read from inside it.
"""

from __future__ import annotations

import os
import signal
import warnings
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


def crash_point(name: str) -> None:
    """Kills this process with SIGKILL where ``$GSLJAX_CRASH_AT`` names this point (the crash-safety tests
    stop real runs at each step of a chunk's bookkeeping). A no-op otherwise."""
    if os.environ.get("GSLJAX_CRASH_AT") == name:
        os.kill(os.getpid(), signal.SIGKILL)


class Checkpoints:
    """The checkpoints of one run directory (atomic: each step is written, then renamed into place)."""

    def __init__(self, directory: str | Path, max_to_keep: int = 2):
        import orbax.checkpoint as ocp

        self.ocp = ocp
        self.directory = Path(directory).resolve()
        self.manager = ocp.CheckpointManager(
            self.directory,
            # A kill mid-write leaves orbax's temporary directory; the next run of this directory removes it.
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, cleanup_tmp_directories=True),
        )

    def save(self, chunk: int, runner) -> None:
        """Saves ``runner`` (a RunnerState) and its parameters as step ``chunk``; returns when written."""
        args = self.ocp.args
        self.manager.save(
            chunk,
            args=args.Composite(runner=args.StandardSave(runner), params=args.StandardSave(runner.train_state.params)),
        )
        crash_point(f"checkpoint_write:{chunk}")  # a kill while orbax writes (its temporary directory not yet renamed)
        self.manager.wait_until_finished()

    def latest(self) -> int | None:
        """The latest saved chunk, or ``None``."""
        return self.manager.latest_step()

    def steps(self) -> list[int]:
        """Every saved chunk, newest first."""
        return sorted(self.manager.all_steps(), reverse=True)

    def restore_intact(self, like, what: str = "runner"):
        """``(chunk, tree)`` from the newest checkpoint that restores (``what``: ``"runner"`` or ``"params"``),
        warning about each newer one that does not (e.g. cut off or corrupted on disk); ``(None, None)``
        when there is none. A checkpoint that does not fit ``like`` (another config) is an error, not
        skipped."""
        restore = self.restore if what == "runner" else self.restore_params
        errors = []
        for chunk in self.steps():
            try:
                saved = self._shapes(chunk, what)
            except Exception as err:  # orbax/tensorstore raise many types for unreadable files
                errors.append((chunk, err))
                continue
            wrong = _misfits(saved, like)
            if wrong:
                raise ValueError(
                    f"checkpoint {self.directory / str(chunk)} does not fit this config ({'; '.join(wrong)}); "
                    "a run resumes with the settings it was trained with"
                )
            try:
                tree = restore(chunk, like)
            except Exception as err:
                errors.append((chunk, err))
                continue
            for bad, err in errors:
                warnings.warn(
                    f"checkpoint {self.directory / str(bad)} is unreadable ({_short(err)}); using chunk {chunk}",
                    stacklevel=2,
                )
            return chunk, tree
        if errors:
            raise ValueError(
                f"checkpoint: no readable checkpoint in {self.directory} "
                f"({'; '.join(f'chunk {c}: {_short(e)}' for c, e in errors)})"
            )
        return None, None

    def _items(self, chunk: int) -> set[str]:
        step = self.directory / str(chunk)
        return {p.name for p in step.iterdir() if p.is_dir()} if step.is_dir() else set()

    def _shapes(self, chunk: int, what: str) -> dict[str, tuple] | None:
        """``{name: shape}`` of the arrays saved as item ``what`` of step ``chunk`` (``None`` for a run saved
        before the split, which is checked by its restore alone); raises if the metadata is unreadable."""
        items = self._items(chunk)
        if what not in items:
            if "default" in items or not items:
                if not items:
                    raise FileNotFoundError(f"{self.directory / str(chunk)} holds no items")
                return None
            raise FileNotFoundError(f"{self.directory / str(chunk) / what} is missing")
        meta = self.ocp.StandardCheckpointHandler().metadata(self.directory / str(chunk) / what)
        tree = getattr(meta, "tree", meta)
        return {_name(path): tuple(m.shape) for path, m in jax.tree_util.tree_leaves_with_path(tree)}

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


def _short(err: Exception) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text[:200]}"


def _name(path) -> str:
    parts = []
    for k in path:
        parts.append(str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k)))))
    return ".".join(parts)


def _misfits(saved: dict | None, like) -> list[str]:
    """The arrays of ``like`` whose saved shapes differ (at most three, named), or that are not saved."""
    if saved is None:
        return []
    out = []
    for path, x in jax.tree_util.tree_leaves_with_path(like):
        if not hasattr(x, "shape"):
            continue
        name = _name(path)
        if name not in saved:
            out.append(f"{name} is not in it")
        elif tuple(saved[name]) != tuple(x.shape):
            out.append(f"{name} is {saved[name]}, this config needs {tuple(x.shape)}")
    return out[:3] + ([f"and {len(out) - 3} more"] if len(out) > 3 else [])
