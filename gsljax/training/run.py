"""``python -m gsljax.train``: trains an actor-critic agent with progress, logs, checkpoints, then scores it.

The algorithm is :mod:`gsljax.rl.actor_critic` (``make_train(config) -> train(key)``); this module runs its
update as jitted chunks of ``updates_per_chunk`` updates with a Python outer loop for the progress bar, the
CSV (and optional TensorBoard) log, an orbax checkpoint after every chunk (:mod:`gsljax.rl.checkpoints`) and
``--resume``, over every device and process (:mod:`gsljax.devices`); the final evaluation is
:func:`gsljax.evaluation.evaluate.score_run`. ``python -m gsljax.train`` with no ``--config`` trains ``TrainConfig()``.
"""

from __future__ import annotations

import argparse
import csv
import io
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from gsljax import cache, devices, inverse, metrics
from gsljax import config as config_lib
from gsljax.evaluation import evaluate, rollout, scores
from gsljax.rl import agent
from gsljax.rl.actor_critic import RunnerState, TrainConfig, make_chunks
from gsljax.rl.checkpoints import Checkpoints, crash_point


def load_config(path: str | None = None, overrides=()) -> TrainConfig:
    """A :class:`TrainConfig` from YAML (top-level keys are its fields) plus ``KEY=VALUE`` overrides
    (dotted keys reach nested sections, e.g. ``env.reward=sources``); see :func:`gsljax.config.load`."""
    return config_lib.load(TrainConfig, path, overrides)


CSV_FIELDS = [
    "chunk",
    "update",
    "env_steps",
    "episodes",
    "wall_s",
    "steps_per_s",
    "mean_return",
    "mean_length",
    "mean_reward",
    "loss",
    "pg_loss",
    "value_loss",
    "entropy",
    "lr",
    "eval_E_source",
    # Standard errors over the seeds of a --seeds run (NaN for one seed; empty in rows of runs logged before
    # these columns existed): the spread of mean_return and of eval_E_source across the seeds.
    "mean_return_se",
    "eval_E_source_se",
]


def _tensorboard_writer(out: Path):
    """A ``tensorboardX.SummaryWriter`` on ``out / "tensorboard"`` (the optional ``tensorboard`` extra)."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError as err:
        raise ValueError("--tensorboard needs the tensorboardX package: pip install -e '.[tensorboard]'") from err
    return SummaryWriter(str(out / "tensorboard"))


def _write_atomic(path: Path, text: str) -> None:
    """Writes ``path`` so that a kill leaves either the old file or the new one, never a part."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _write_csv(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, CSV_FIELDS)
    w.writeheader()
    w.writerows(rows)
    _write_atomic(path, buf.getvalue())


def _stack(trees):
    """Per-seed runners -> one runner with the seeds on a leading axis (the layout of a vmapped run)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _in_turn(update_chunk, num_envs: int, seeds: agent.Seeds):
    """``update_chunk`` for a runner whose leaves lead with the seeds: each seed's chunk in turn through the
    one-seed program, placed on every device as a one-seed run's (so no second compile), results stacked.
    The chunks are dispatched one after another without waiting, so the devices never idle between seeds."""

    def run_all(runner, total_updates):
        outs = [update_chunk(devices.shard(r, num_envs), total_updates) for r in seeds.split(runner)]
        return _stack([r for r, _ in outs]), _stack([m for _, m in outs])

    return run_all


def make_seed_chunks(config: TrainConfig, vmap_seeds: bool | None = None):
    """``(init, update_chunk)`` of the CLI's runs: ``init(keys)`` (one key per seed) -> the runner, then
    ``update_chunk(runner, total_updates) -> (runner, metrics)`` per chunk (:func:`make_chunks`).

    One seed: the runner placed on every device. ``seeds > 1``: the runner and the metrics lead with the
    seeds either way (the checkpoints' layout). ``vmap_seeds=True`` runs them side by side in one vmapped
    program; ``False`` one after another through the one-seed program, each chunk of each seed on every
    device, so that its ``i``-th seed is exactly the run of ``seed + i`` alone (the vmapped seeds are that to
    round-off); ``None``: one after another on CPU in one process (~1.2x, 1.1-1.4x, faster than vmapped on 2 cores,
    benchmarks/history/2026-12-22-results-log.md "Seeds in turn"), vmapped on an accelerator or over several processes.
    """
    init, update_chunk = make_chunks(config)
    if config.seeds == 1:
        return (lambda keys: devices.shard(init(keys[0]), config.num_envs)), update_chunk
    if vmap_seeds is None:
        vmap_seeds = jax.default_backend() != "cpu" or jax.process_count() > 1
    if not vmap_seeds:
        return (lambda keys: _stack([init(k) for k in keys])), _in_turn(
            update_chunk, config.num_envs, agent.Seeds.of(config)
        )
    return jax.jit(jax.vmap(init)), jax.jit(jax.vmap(update_chunk, in_axes=(0, None)))


def initial_weights(runner: RunnerState, config: TrainConfig) -> RunnerState:
    """``runner`` with the network weights of the finished run ``config.init_from`` (every seed the same),
    placed as ``runner``'s own; the optimiser state, environments and keys stay ``runner``'s (a fresh start of
    training from trained weights: a fine-tune). ``ValueError`` naming ``init_from`` when the directory holds no
    finished one-seed run or its network differs from ``config``'s."""
    src = Path(config.init_from)
    try:
        source = agent.load_config(src)
    except ValueError as err:
        raise ValueError(f"init_from: {err}") from None
    if source.seeds != 1:
        raise ValueError(f"init_from: {src} trained {source.seeds} seeds; start from a one-seed run")
    agent.same_network(source, config, f"init_from: {src}")
    try:
        params = agent.load_params(src, source)
    except ValueError as err:
        raise ValueError(f"init_from: {err}") from None
    if config.seeds > 1:
        params = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (config.seeds,) + x.shape), params)
    old = runner.train_state.params
    params = jax.tree.map(lambda new, o: jax.device_put(np.asarray(new, o.dtype), o.sharding), params, old)
    return runner.replace(train_state=runner.train_state.replace(params=params))


def run(
    config: TrainConfig,
    out: Path,
    *,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    tensorboard: bool = False,
    vmap_seeds: bool | None = None,
) -> RunnerState:
    """Trains with checkpoints and a CSV log in ``out``; ``resume`` continues from the latest checkpoint.

    ``stop_after`` ends after that many chunks of this call (to test resuming). ``tensorboard`` also writes
    every ``metrics.csv`` column as a scalar (step = env steps) under ``out / "tensorboard"``.
    ``vmap_seeds``: how ``seeds > 1`` train (:func:`make_seed_chunks`).
    """
    from tqdm.auto import tqdm

    # Several processes (--distributed): every one trains (the update is one SPMD program) and saves the
    # orbax checkpoint together (OUT must then be one shared directory); process 0 alone writes the config,
    # the CSV, TensorBoard and runs the evaluations, on a host copy of the (replicated) parameters.
    primary = jax.process_index() == 0
    writer = _tensorboard_writer(out) if tensorboard and primary else None

    out.mkdir(parents=True, exist_ok=True)
    ckpt = Checkpoints(out / "checkpoints")
    if not resume and ckpt.latest() is not None:
        raise ValueError(f"--out: {out} already holds a run; continue it with --resume {out} or pick another --out")
    if not resume and (out / "config.yaml").exists():
        print(f"note: {out} holds a run stopped before its first checkpoint; starting it afresh")
    init, update_chunk = make_seed_chunks(config, vmap_seeds)
    runner = init(jnp.stack([jax.random.PRNGKey(config.seed + i) for i in range(config.seeds)]))
    start = 0
    rows = []
    csv_path = out / "metrics.csv"
    if resume:
        # The newest checkpoint that reads (a corrupted one is skipped with a warning); none at all: the run
        # was stopped during its first chunk and starts again from the beginning.
        last, restored = ckpt.restore_intact(runner)
        if last is None:
            print(f"note: {out} has no checkpoint yet (stopped during its first chunk); starting from chunk 0")
        else:
            runner = devices.shard(restored, config.num_envs) if config.seeds == 1 else restored
            start = last + 1
            if csv_path.exists():
                with open(csv_path) as fh:  # rows of chunks after the checkpoint are redone
                    rows = [r for r in csv.DictReader(fh) if int(r["chunk"]) <= last]
    if start == 0 and config.init_from is not None:  # a fine-tune's first chunk (a checkpoint holds its own weights)
        runner = initial_weights(runner, config)
    if resume and config.lr_anneal and (out / "config.yaml").exists():
        before = (yaml.safe_load((out / "config.yaml").read_text()) or {}).get("total_env_steps")
        if before is not None and int(before) != config.total_env_steps:
            print(
                f"note: lr_anneal: the learning rate now falls to 0 over {config.total_env_steps} env steps instead "
                f"of the {int(before)} the run was started for; the continued run is not the one this total "
                "gives in one go"
            )
    if primary:  # only now: a resume that failed above leaves the run's config as it was
        _write_atomic(out / "config.yaml", yaml.safe_dump(config_lib.to_dict(config), sort_keys=False))

    env = rollout.scoring_env(config.env)
    evaluating = bool(config.eval_episodes) and primary

    bar = tqdm(total=config.num_chunks, initial=start, desc="train", unit="chunk", disable=not (progress and primary))
    episodes = sum(int(r["episodes"]) for r in rows)
    done_chunks = 0
    shown_e_src = float("nan")
    for chunk in range(start, config.num_chunks):
        t0 = time.perf_counter()
        runner, m = update_chunk(runner, config.num_updates)
        per_seed = jax.device_get(m)  # each value (seeds,) for a --seeds run, a scalar otherwise
        m = {k: np.mean(v) if k != "episodes" else np.sum(v) for k, v in per_seed.items()}
        wall = time.perf_counter() - t0
        steps = config.steps_per_update * config.updates_per_chunk
        e_src = e_src_se = float("nan")
        if evaluating and ((chunk + 1) % config.eval_every == 0 or chunk == config.num_chunks - 1):
            runs = agent.Seeds.of(config).runs(config, agent.host_params(runner.train_state.params))
            rolls = rollout.rollouts(  # every seed in one program
                env,
                runs.values(),
                config.eval_episodes,
                seed=rollout.RUNNING_SEED,
                progress=False,
            )
            e_seeds = [
                scores.summarise("agent", roll, config.env.t_max, 0, config.env)["E_source"]["mean"] for roll in rolls
            ]
            e_src, e_src_se = float(np.mean(e_seeds)), metrics.standard_error(e_seeds)
        row = {
            "chunk": chunk,
            "update": int(np.max(runner.update)),
            "env_steps": int(np.max(runner.update)) * config.steps_per_update,
            "episodes": int(m["episodes"]),
            "wall_s": round(wall, 3),
            "steps_per_s": round(steps / wall, 1),
            **{
                k: float(m[k])
                for k in ("mean_return", "mean_length", "mean_reward", "loss", "pg_loss", "value_loss", "entropy", "lr")
            },
            "eval_E_source": e_src,
            "mean_return_se": metrics.standard_error(per_seed["mean_return"]),
            "eval_E_source_se": e_src_se,
        }
        rows.append(row)
        # The chunk's CSV row first, then its checkpoint: a kill between the two redoes the chunk on
        # --resume, which drops the rows after the checkpoint it restores (no row lost, none twice).
        if primary:
            _write_csv(csv_path, rows)
        crash_point(f"after_csv:{chunk}")
        ckpt.save(chunk, runner)
        crash_point(f"after_checkpoint:{chunk}")
        if writer is not None:
            for k, v in row.items():
                if k not in ("chunk", "env_steps") and np.isfinite(v):
                    writer.add_scalar(f"train/{k}", v, row["env_steps"])
            writer.flush()
        episodes += row["episodes"]
        if np.isfinite(e_src):
            shown_e_src = e_src
        bar.set_postfix(
            episodes=episodes,
            steps_s=f"{row['steps_per_s']:.0f}",
            ret=f"{row['mean_return']:.2f}",
            E_src=f"{shown_e_src:.1f}",  # the latest running evaluation (every eval_every chunks)
        )
        bar.update(1)
        done_chunks += 1
        if stop_after is not None and done_chunks >= stop_after:
            break
    bar.close()
    if writer is not None:
        writer.close()
    return runner


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m gsljax.train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", help="YAML of TrainConfig fields (see configs/)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a field, e.g. --set lr=3e-4 --set env.reward=sources",
    )
    ap.add_argument("--out", default="runs/default", help="run directory (config, metrics.csv, checkpoints)")
    ap.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its latest checkpoint")
    ap.add_argument(
        "--init-from",
        metavar="RUN",
        help="start from the weights of the finished run RUN (a fine-tune; the same network); sets `init_from`",
    )
    ap.add_argument(
        "--eval-episodes",
        type=int,
        default=1000,
        help="held-out episodes for the final agent/Greedy/Random evaluation (0 skips it)",
    )
    ap.add_argument(
        "--seeds",
        type=int,
        help="train this many seeds (seed, seed + 1, ...; on CPU one after another, each exactly its one-seed run); "
        "sets `seeds`",
    )
    ap.add_argument(
        "--vmap-seeds",
        action="store_true",
        help="with --seeds: run the seeds side by side in one vmapped program (the default on an accelerator)",
    )
    ap.add_argument(
        "--distributed",
        action="store_true",
        help="call jax.distributed.initialize() first (one process per host; see docs/training.md)",
    )
    ap.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="with --distributed: process 0's address (default $JAX_COORDINATOR_ADDRESS; none: auto-detect)",
    )
    ap.add_argument(
        "--num-processes",
        type=int,
        help="with --distributed: how many processes (default $JAX_NUM_PROCESSES; none: auto-detect)",
    )
    ap.add_argument(
        "--process-id",
        type=int,
        help="with --distributed: this process's index (default $JAX_PROCESS_ID; none: auto-detect)",
    )
    ap.add_argument(
        "--tensorboard",
        action="store_true",
        help="also log the metrics to OUT/tensorboard (needs the 'tensorboard' extra: tensorboardX)",
    )
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    multi = {"--coordinator": args.coordinator, "--num-processes": args.num_processes, "--process-id": args.process_id}
    if not args.distributed and any(v is not None for v in multi.values()):
        ap.error(f"{', '.join(k for k, v in multi.items() if v is not None)}: only with --distributed")
    if args.distributed:
        try:
            settings = devices.process_settings(args.coordinator, args.num_processes, args.process_id)
        except ValueError as err:
            ap.error(str(err))
        devices.initialize(*settings)
    if args.eval_episodes < 0:
        ap.error("--eval-episodes must be >= 0")
    if args.resume and args.init_from is not None:
        ap.error("--init-from: not with --resume (a resumed run continues from its own checkpoint)")
    if args.seeds is not None and args.seeds < 1:
        ap.error(f"--seeds: must be >= 1, got {args.seeds}")
    try:
        cache.enable()
    except ValueError as err:
        ap.error(str(err))
    try:
        if args.resume:
            out = Path(args.resume)
            if not (out / "config.yaml").exists():
                raise ValueError(f"--resume: {out} has no config.yaml")
            cfg = agent.saved_config(out / "config.yaml", args.set)  # keys the run predates keep their old values
        else:
            out = Path(args.out)
            extra = [f"seeds={args.seeds}"] if args.seeds is not None else []
            extra += [f"init_from={args.init_from}"] if args.init_from is not None else []
            cfg = load_config(args.config, args.set + extra)
        # One CPU device per core (before anything touches a device; $GSLJAX_CPU_DEVICES sets the count):
        # each device steps its own environments and minibatch rows (devices.vmap, shard_map), which trained
        # 1.3x faster than one device on 2 cores (benchmarks/history/2026-12-22-results-log.md "Devices").
        if not args.distributed:
            devices.use_cpu_cores(batch=cfg.num_envs)
        if jax.process_index() == 0:  # before anything compiles
            config_lib.check_output_dir(out, "--resume" if args.resume else "--out")
    except ValueError as err:
        ap.error(str(err))
    inverse.enable_float64_if_needed(cfg.env.shape, announce=True)
    print(
        f"training {cfg.algorithm} on {cfg.env.shape[0]}x{cfg.env.shape[1]}, reward {cfg.env.reward}, "
        f"observation {cfg.env.observation}: {cfg.num_chunks} chunks of "
        f"{cfg.updates_per_chunk * cfg.steps_per_update} env steps -> {out}"
    )
    if cfg.train_env != cfg.env:
        print(
            f"the agent learns on the estimate with noise_temper {cfg.train_env.inverse.noise_temper:g} "
            f"(train_noise_temper) and is scored on env.inverse's {cfg.env.inverse.noise_temper:g} (docs/training.md)"
        )
    if jax.process_count() > 1:
        print(
            f"process {jax.process_index()} of {jax.process_count()}: {len(jax.devices())} devices in all, "
            f"{len(jax.local_devices())} here; the environment batch is split over all of them"
        )
    t0 = time.perf_counter()
    try:
        runner = run(
            cfg,
            out,
            resume=bool(args.resume),
            progress=not args.quiet,
            tensorboard=args.tensorboard,
            vmap_seeds=True if args.vmap_seeds else None,
        )
    except ValueError as err:
        ap.error(str(err))
    print(f"trained in {time.perf_counter() - t0:.0f} s")
    if args.eval_episodes and jax.process_index() == 0:
        params = agent.host_params(runner.train_state.params)
        summary = evaluate.score_run(cfg, params, out, args.eval_episodes, not args.quiet)
        refs = [r for r in evaluate.TEAM_REFERENCES if r in summary]  # a team's
        for name in ("agent", "greedy", "random", *refs):
            e, c = summary[name]["E_source"], summary[name]["E_con"]
            print(f"{name:>7}: E_source {e['mean']:8.2f} ± {e['se']:.2f}   E_con {c['mean']:8.2f} ± {c['se']:.2f}")
        over = "over seeds" if cfg.seeds > 1 else "paired over episodes"
        for ref in ("greedy", *refs):
            vs = summary["agent"].get(f"vs_{ref}")
            if vs is None:
                continue
            print(
                f"agent / {ref}: E_source {vs['E_source']['ratio']['mean']:.3f} ± {vs['E_source']['ratio']['se']:.3f}"
                f"   E_con {vs['E_con']['ratio']['mean']:.3f} ± {vs['E_con']['ratio']['se']:.3f}   (± {over})"
            )
        print(f"wrote {out / 'eval.json'}, {out / 'eval_per_step.png'}, {out / 'learning_curve.png'}")


if __name__ == "__main__":
    main()
