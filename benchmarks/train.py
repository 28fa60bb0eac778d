"""End-to-end training throughput (collect + GAE + update) per observation, and compile time.

gsljax: one jitted chunk of ``--updates`` A2C/PPO updates (``num_envs × num_steps`` env steps each),
compile excluded. Baseline: the plain NumPy/SciPy environment loop of ``benchmarks/env.py`` (env steps
alone, no learning), run in the same process. ``--seeds N`` times the trainer's ``--seeds`` path (on CPU
seed after seed through the one-seed program, ``--vmap-seeds`` side by side in one vmapped program; env
steps of all seeds counted), ``--devices`` the CPU devices the batch is split over (the trainer uses one
per core).
"""

import argparse
import time

import jax
import jax.numpy as jnp
from env import numpy_rate

from _common import machine, report
from gsljax.training import run as train


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--observations",
        nargs="+",
        default=["compact", "compact_model", "egocentric_model", "image", "image:image_centred"],
        help="OBSERVATION[:NETWORK] (network default: auto)",
    )
    ap.add_argument("--num-envs", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--algorithm", default="a2c")
    ap.add_argument("--updates", type=int, default=5)
    ap.add_argument("--ppo", default=None, help="EPOCHSxMINIBATCHES for --algorithm ppo (default: TrainConfig's)")
    ap.add_argument("--seeds", type=int, default=1, help="seeds, as train --seeds")
    ap.add_argument("--vmap-seeds", action="store_true", help="the seeds in one vmapped program, as train --vmap-seeds")
    ap.add_argument("--devices", type=int, default=1, help="CPU devices to split the environments over")
    args = ap.parse_args()
    ppo = []
    if args.ppo:
        epochs, x, minibatches = args.ppo.partition("x")
        if not (x and epochs.isdigit() and minibatches.isdigit()):
            ap.error(f"--ppo: expected EPOCHSxMINIBATCHES such as 4x4, got {args.ppo!r}")
        ppo = [f"ppo_epochs={epochs}", f"ppo_minibatches={minibatches}"]
    jax.config.update("jax_num_cpu_devices", args.devices)  # before anything touches a device
    print("machine:", machine(), f"({args.devices} CPU devices, {args.seeds} seeds)")
    base = numpy_rate("concentration")
    for spec in args.observations:
        obs, _, net = spec.partition(":")
        for n in args.num_envs:
            cfg = train.load_config(
                None,
                [
                    f"env.observation={obs}",
                    f"network={net or 'auto'}",
                    f"num_envs={n}",
                    f"updates_per_chunk={args.updates}",
                    f"algorithm={args.algorithm}",
                    "lr=1e-4",
                    "normalize_advantages=false",
                    "eval_episodes=0",
                    f"seeds={args.seeds}",
                ]
                + ppo,
            )
            init, update_chunk = train.make_seed_chunks(cfg, vmap_seeds=True if args.vmap_seeds else None)
            keys = jnp.stack([jax.random.PRNGKey(i) for i in range(args.seeds)])
            runner = jax.block_until_ready(init(keys))
            t0 = time.perf_counter()
            runner, m = jax.block_until_ready(update_chunk(runner, cfg.num_updates))
            comp = time.perf_counter() - t0
            best = float("inf")
            for _ in range(2):
                t0 = time.perf_counter()
                runner, m = jax.block_until_ready(update_chunk(runner, cfg.num_updates))
                best = min(best, time.perf_counter() - t0)
            rate = cfg.steps_per_update * cfg.updates_per_chunk * args.seeds / best
            report(
                f"train {args.algorithm} {spec}, {n} envs"
                + (f" x {args.seeds} seeds" + (" (vmapped)" if args.vmap_seeds else "") if args.seeds > 1 else ""),
                rate,
                base,
                "steps/s",
                f"{1e6 / rate / 60:.1f} min per 1M env steps; first chunk (compile + run) {comp:.1f}s",
            )


if __name__ == "__main__":
    main()
