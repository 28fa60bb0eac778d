"""Decisions per second of the planners (lookahead at H = 1..4, infotaxis) beside Greedy, batched over
environments on 14 x 14, and a NumPy baseline of the same lookahead (dense Σ = Q⁻¹, then the same rank-one
tree per environment), in the same run.

    python benchmarks/planners.py [--batch 1000] [--horizons 1 2 3 4] [--agent RUN_DIR]
"""

import argparse
import itertools

import jax
import numpy as np

from _common import machine, time_jax, time_py
from gsljax import devices, policies
from gsljax.env import EnvConfig, GasSourceEnv
from gsljax.grid import MOVES
from gsljax.physics import forward


def states(env, batch, steps=23):
    """``batch`` environments after ``steps`` Greedy moves (a mid-episode posterior, chain in use)."""
    obs, state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
    greedy = jax.jit(jax.vmap(policies.make("greedy", env.config)))
    step = jax.jit(jax.vmap(env.step))
    for t in range(steps):
        keys = jax.random.split(jax.random.PRNGKey(t), batch)
        obs, state, *_ = step(keys, state, greedy(keys, obs, state))
    return obs, state


def numpy_lookahead(env, state, i, horizon):
    """One decision of ``lookahead`` (var_f) for environment ``i`` in NumPy: dense Σ, every sequence."""
    cfg = env.config
    nx, ny = cfg.shape
    sbl = jax.tree.map(lambda x: np.asarray(x[i]), state.sbl)
    a = forward.operator_dense(np.asarray(state.scenario.wind[i]), (nx, ny), boundary=cfg.scenario.boundary)
    d = sbl.gamma.ravel() + 1.0 / cfg.inverse.tau_s
    q = a.T @ (a / d[:, None]) + cfg.inverse.tau_m * np.diag(sbl.counts.ravel())
    sigma = np.linalg.inv(q)  # not _common.dense_posterior: that also forms Var(u), 4x this decision's time
    pos = np.asarray(state.pos[i])
    best = np.full(4, -np.inf)
    for moves in itertools.product(range(4), repeat=horizon):
        s, score, p = sigma, 0.0, pos.copy()
        for m in moves:
            p = p + MOVES[m]
            if not (0 <= p[0] < nx and 0 <= p[1] < ny):
                score = -np.inf
                break
            c = p[0] * ny + p[1]
            w = s[:, c]
            beta = cfg.inverse.tau_m / (1.0 + cfg.inverse.tau_m * w[c])
            score += beta * w @ w
            s = s - beta * np.outer(w, w)
        best[moves[0]] = max(best[moves[0]], score)
    return int(np.argmax(best))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--horizons", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--devices", type=int, default=None, help="CPU devices (default: one per core)")
    ap.add_argument("--agent", metavar="RUN", help="also time a trained agent's decision (a train --out dir)")
    args = ap.parse_args()
    if args.devices:
        jax.config.update("jax_num_cpu_devices", args.devices)  # before anything touches a device
    else:
        devices.use_cpu_cores(batch=args.batch)  # one per core, as the evaluator
    env = GasSourceEnv(EnvConfig(observation="compact"))
    obs, state = states(env, args.batch)
    keys = jax.random.split(jax.random.PRNGKey(1), args.batch)
    print(f"# {machine()}, {len(jax.devices())} devices; batch {args.batch}, 14 x 14, after 23 Greedy moves")
    print("| policy | decisions/s | µs/decision | compile s |")
    print("|---|---|---|---|")
    runs = [("greedy", {})] + [("lookahead", {"horizon": h}) for h in args.horizons] + [("infotaxis", {})]
    for name, opts in runs:
        fn = jax.jit(devices.vmap(policies.make(name, env.config, **opts)))
        compile_s, sec = time_jax(fn, keys, obs, state, repeats=3)
        label = name + (f" H={opts['horizon']}" if opts else "")
        print(f"| {label} | {args.batch / sec:,.0f} | {sec / args.batch * 1e6:.1f} | {compile_s:.1f} |")
    if args.agent:
        from gsljax.rl import agent

        tcfg, params = agent.load(args.agent)
        params = devices.replicate(agent.Seeds.of(tcfg).split(params)[0], args.batch)
        a_env = GasSourceEnv(tcfg.env)
        a_obs, a_state = states(a_env, args.batch)
        act = agent.policy(tcfg)
        fn = jax.jit(devices.vmap(act, in_axes=(0, 0, 0, None)))
        compile_s, sec = time_jax(fn, keys, a_obs, a_state, params, repeats=3)
        label = f"trained agent ({tcfg.env.observation}, {tcfg.network} network; observation built by the step)"
        print(f"| {label} | {args.batch / sec:,.0f} | {sec / args.batch * 1e6:.1f} | {compile_s:.1f} |")
    for h in args.horizons:
        if h > 3:
            continue  # 256 sequences x 196² per decision in NumPy: minutes for a handful
        per = time_py(lambda i, h=h: numpy_lookahead(env, state, i, h), args.batch, budget_s=5.0)
        print(f"| NumPy lookahead H={h} (dense Σ, one environment at a time) | {1 / per:,.0f} | {per * 1e6:.0f} | |")


if __name__ == "__main__":
    main()
