"""End-to-end training throughput (collect + GAE + update) per observation, and compile time.

gsljax: one jitted chunk of ``--updates`` A2C/PPO updates (``num_envs × num_steps`` env steps each),
compile excluded. Baseline: the plain NumPy/SciPy environment loop of ``benchmarks/env.py`` (env steps
alone, no learning), run in the same process.
"""

import argparse
import time

import jax
from env import numpy_rate

from _common import machine, report
from gsljax import actor_critic, train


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
    args = ap.parse_args()
    print("machine:", machine())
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
                ],
            )
            init, update_chunk = actor_critic.make_chunks(cfg)
            runner = jax.block_until_ready(init(jax.random.PRNGKey(0)))
            t0 = time.perf_counter()
            runner, m = jax.block_until_ready(update_chunk(runner))
            comp = time.perf_counter() - t0
            best = float("inf")
            for _ in range(2):
                t0 = time.perf_counter()
                runner, m = jax.block_until_ready(update_chunk(runner))
                best = min(best, time.perf_counter() - t0)
            rate = cfg.steps_per_update * cfg.updates_per_chunk / best
            report(
                f"train {args.algorithm} {spec}, {n} envs",
                rate,
                base,
                "steps/s",
                f"{1e6 / rate / 60:.1f} min per 1M env steps; first chunk (compile + run) {comp:.1f}s",
            )


if __name__ == "__main__":
    main()
