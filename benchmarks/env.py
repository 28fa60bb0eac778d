"""Environment throughput: env-steps/s with random actions, per reward and batch size, vs a NumPy loop.

gsljax: ``jax.vmap(env.step)`` scanned over ``--steps`` steps inside one ``jax.jit`` (compile excluded).
Baseline: the same task written plainly in NumPy/SciPy, one environment at a time (banded-form
posterior with a dense ``Q⁻¹``, ``spsolve`` for the forward model at reset, POT for the EMD reward).
"""

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import numpy as np

from _common import dense_posterior, machine, random_steps, refresh, report, sparse_operator, time_jax
from gsljax import devices
from gsljax.env import REWARDS, EnvConfig, GasSourceEnv
from gsljax.evaluation.evaluate import load_env_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def gsljax_rate(reward, batch, steps, observation, config: EnvConfig = EnvConfig(), inside: bool = False):
    """env-steps/s and compile seconds of ``steps`` random-move steps scanned in one program, the batch split
    over the CPU devices where there are several (one by default); ``inside``: moves that would leave the area
    turned back, so episodes run to ``T_max`` (what a learnt wind's steps, from the 30th reading on, need)."""
    env = GasSourceEnv(dataclasses.replace(config, reward=reward, observation=observation))
    keys = devices.shard_batch(jax.random.split(jax.random.PRNGKey(0), batch))
    _, state = jax.jit(jax.vmap(env.reset))(keys)
    comp, t = time_jax(random_steps(env, batch, steps, inside), state, jax.random.PRNGKey(1), repeats=3)
    return batch * steps / t, comp


class NumpyEnv:
    """One environment in plain NumPy/SciPy, same task and inverse-model schedule as gsljax.env."""

    def __init__(self, cfg: EnvConfig, reward: str, rng):
        import ot
        from scipy.sparse.linalg import spsolve

        self.cfg, self.reward, self.rng, self.ot, self.spsolve = cfg, reward, rng, ot, spsolve
        nx, ny = cfg.shape
        xy = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1).reshape(-1, 2)
        self.cost = np.sqrt(((xy[:, None] - xy[None]) ** 2).sum(-1))
        self.reset()

    def reset(self):
        cfg, rng = self.cfg, self.rng
        nx, ny = cfg.shape
        sc = cfg.scenario
        n = rng.integers(sc.min_sources, sc.max_sources + 1)
        b = sc.border
        flat = rng.choice((nx - 2 * b) * (ny - 2 * b), n, replace=False)
        self.u = np.zeros(nx * ny)
        self.u[(flat // (ny - 2 * b) + b) * ny + flat % (ny - 2 * b) + b] = rng.uniform(0.1, 1.0, n)
        wind = rng.uniform(-1, 1, 2)
        a = sparse_operator(wind, cfg.shape)
        self.a = a.toarray()
        self.f = self.spsolve(a, self.u)
        self.gamma = np.full(nx * ny, cfg.inverse.gamma0)
        self.counts = np.zeros(nx * ny)
        self.sums = np.zeros(nx * ny)
        self.visited = np.zeros(nx * ny, bool)
        self.pos = np.array([rng.integers(0, nx), rng.integers(0, ny)])
        self.n, self.t = 0, 0
        self.err = self._measure()

    def _measure(self):
        inv = self.cfg.inverse
        c = self.pos[0] * self.cfg.shape[1] + self.pos[1]
        self.visited[c] = True
        self.counts[c] += 1
        self.sums[c] += self.f[c]
        self.n += 1
        sig, mu, u_mean, u_var = dense_posterior(self.a, self.gamma, self.counts, self.sums, inv.tau_s, inv.tau_m)
        if self.n % inv.prior_every == 0:
            post = (sig, mu, u_mean, u_var)
            self.gamma, post = refresh(self.a, self.gamma, self.counts, self.sums, inv.tau_s, inv.tau_m, post, inv)
            sig, mu, u_mean, u_var = post
        if self.reward == "sources":
            a = np.maximum(u_mean, 0)
            a = a / a.sum() if a.sum() > 0 else np.full(a.size, 1 / a.size)
            return self.ot.emd2(a, self.u / self.u.sum(), self.cost)
        if self.reward == "uncertainty":
            return np.diag(sig).sum()
        return np.abs(mu - self.f).sum()

    def step(self, action):
        move = [(1, 0), (-1, 0), (0, 1), (0, -1)][action]
        target = self.pos + move
        if self.t >= self.cfg.t_max or (target < 0).any() or (target >= self.cfg.shape).any():
            self.reset()
            return -1.0
        c = target[0] * self.cfg.shape[1] + target[1]
        fresh = not self.visited[c]
        self.pos, self.t = target, self.t + 1
        err = self._measure()
        r = max(self.err - err + 0.1, 0.1) if fresh else 0.0
        self.err = err
        return r


def vector_rate(reward, batch, observation, steps=20):
    """env-steps/s of ``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")``: NumPy actions in,
    NumPy observations, rewards, flags and info out, one jitted vmapped step per call (warm-up excluded)."""
    import gymnasium

    import gsljax.gym

    venv = gymnasium.make_vec(
        gsljax.gym.ENV_ID,
        num_envs=batch,
        vectorization_mode="vector_entry_point",
        reward=reward,
        observation=observation,
    )
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = rng.integers(0, 4, (steps, batch))
    t0 = time.perf_counter()
    venv.step(acts[0])  # compile
    comp = time.perf_counter() - t0
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for a in acts:
            obs, *_ = venv.step(a)
        best = min(best, time.perf_counter() - t0)
    venv.close()
    return batch * steps / best, comp


def numpy_rate(reward, n_envs=8, budget_s=4.0, config: EnvConfig = EnvConfig()):
    rng = np.random.default_rng(0)
    envs = [NumpyEnv(config, reward, rng) for _ in range(n_envs)]
    t0, steps = time.perf_counter(), 0
    while time.perf_counter() - t0 < budget_s:
        for e in envs:
            e.step(int(rng.integers(0, 4)))
            steps += 1
    return steps / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[256, 1024, 4096])
    ap.add_argument("--rewards", nargs="+", default=sorted(REWARDS), choices=sorted(REWARDS))
    ap.add_argument("--steps", type=int, default=20, help="env steps per timed call (scan length)")
    ap.add_argument(
        "--inside", action="store_true", help="random moves kept inside the area: episodes run to T_max (200 steps)"
    )
    ap.add_argument("--observation", default="compact")
    ap.add_argument("--vector", action="store_true", help="also the Gymnasium vector env (needs the [gym] extra)")
    ap.add_argument(
        "--devices", type=int, default=1, help="CPU devices to split the batch over (the trainer uses one per core)"
    )
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides, env.KEY=VALUE")
    args = ap.parse_args()
    jax.config.update("jax_num_cpu_devices", args.devices)  # before anything touches a device
    config = load_env_config(overrides=args.set)
    print("machine:", machine(), f"({args.devices} CPU devices)", " ".join(args.set))
    for reward in args.rewards:
        base = numpy_rate(reward, config=config)
        for b in args.batch:
            rate, comp = gsljax_rate(reward, b, args.steps, args.observation, config, args.inside)
            report(
                f"env step, reward {reward}, batch {b}",
                rate,
                base,
                "steps/s",
                f"{1e6 / rate:.0f} us/env-step; compile {comp:.1f}s; obs {args.observation}",
            )
            if args.vector:
                v_rate, v_comp = vector_rate(reward, b, args.observation, args.steps)
                print(
                    f"  gymnasium vector env, batch {b}: {v_rate:10.1f} steps/s = {rate / v_rate:.2f}x the pure "
                    f"env's time per step (host round-trip included); compile {v_comp:.1f}s"
                )


if __name__ == "__main__":
    main()
