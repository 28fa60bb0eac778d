"""Cost of a world that is not the model (gsljax.truth): env-steps/s of the default environment in each world,
beside the matched world in the same run, and the filament plume's filament-steps/s against NumPy.

gsljax: ``jax.vmap(env.step)`` scanned over ``--steps`` steps in one ``jax.jit`` (compile excluded, the batch
split over the CPU devices), with two kinds of moves: random ones (episodes end when the robot leaves the grid,
after ~15 moves: a reset, and the filament plume's spin-up, every few steps) and random moves kept inside the
grid (episodes of ``T_max`` = 200 moves, as a trained agent's or Greedy's). Baseline: the same filament hop
(docs/model.md §10) in NumPy, vectorised over every environment's filaments at once.

    python benchmarks/truth.py [--batch 1024] [--steps 20]
"""

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import machine, random_steps, time_jax  # noqa: E402
from gsljax import devices  # noqa: E402
from gsljax.env import EnvConfig, GasSourceEnv  # noqa: E402
from gsljax.truth import TruthConfig  # noqa: E402

WORLDS = {
    "matched": TruthConfig(),
    "wind 30 deg + diffusivity 2^0.5 + 1 wall": TruthConfig(wind_direction=30, diffusivity=0.5, walls=1),
    "refine 2": TruthConfig(refine=2),
    "sensor: lag 1, gain 0.2, noise 0.05": TruthConfig(lag=1.0, gain_noise=0.2, noise=0.05),
    "filaments, instantaneous": TruthConfig(plume="filaments"),
    "filaments, dwell 1": TruthConfig(plume="filaments", dwell=1.0),
    "filaments, meander 20 deg, dwell 1": TruthConfig(plume="filaments", dwell=1.0, meander=20.0),
}


def rate(world, batch, steps, inside=False):
    env = GasSourceEnv(EnvConfig(truth=world))
    keys = devices.shard_batch(jax.random.split(jax.random.PRNGKey(0), batch))
    _, state = jax.jit(jax.vmap(env.reset))(keys)
    run = random_steps(env, batch, steps, inside=inside)
    if inside:  # into the episodes' steady mix of ages (a reset every 200 moves), outside the timing
        for i in range(EnvConfig().t_max // steps):
            state = run(state, jax.random.PRNGKey(100 + i))[0]
    comp, t = time_jax(run, state, jax.random.PRNGKey(1), repeats=3)
    return batch * steps / t, comp


def numpy_filament_rate(batch, filaments, steps=20):
    """Filament steps per second of the §10 hop in NumPy for ``batch × filaments`` filaments."""
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 14, (batch, filaments, 2))
    mass = rng.random((batch, filaments))
    v = rng.uniform(-1, 1, (batch, 2))
    moves = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [0, 0]])
    dt = 0.25
    t0 = time.perf_counter()
    for _ in range(steps):
        p = dt * np.stack([1 + v[:, 0] / 2, 1 - v[:, 0] / 2, 1 + v[:, 1] / 2, 1 - v[:, 1] / 2], -1)
        r = rng.random((batch, filaments))
        move = (r[..., None] >= np.cumsum(p, -1)[:, None, :]).sum(-1)
        target = cells + moves[move]
        out = np.any((target < 0) | (target >= 14), -1)
        cells = np.where(out[..., None], cells, target)
        mass = np.where(out, 0.0, mass)
    return batch * filaments * steps / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    devices.use_cpu_cores()
    print(f"# {machine()}, {jax.device_count()} devices, batch {args.batch}, the default env (egocentric_model)")
    base = base_in = None
    print(f"{'':>38}  random moves (episodes of ~15)         moves kept in the grid (episodes of 200)")
    for name, world in WORLDS.items():
        r, comp = rate(world, args.batch, args.steps)
        r_in, _ = rate(world, args.batch, args.steps, inside=True)
        base, base_in = base or r, base_in or r_in
        print(
            f"{name:>38}: {r:9.0f} env-steps/s ({base / r:4.2f}x the matched cost)   "
            f"{r_in:9.0f} env-steps/s ({base_in / r_in:4.2f}x)   compile {comp:.0f} s"
        )
    slots = TruthConfig().slots() * EnvConfig().scenario.max_sources
    fil = TruthConfig().steps(TruthConfig().move_time)
    r = rate(WORLDS["filaments, instantaneous"], args.batch, args.steps)[0]
    print(f"filaments: {slots} per environment, {fil} steps per move: {r * slots * fil / 1e6:.1f} M filament-steps/s")
    np_rate = numpy_filament_rate(args.batch, slots)
    print(f"NumPy, vectorised over {args.batch} x {slots} filaments: {np_rate / 1e6:.1f} M filament-steps/s")


if __name__ == "__main__":
    main()
