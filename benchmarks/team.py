"""Team throughput: readings/s of ``R``-robot teams (``TeamEnv``) against ``R`` times as many one-robot environments.

gsljax: ``jax.vmap(env.step)`` scanned over ``--steps`` steps in one ``jax.jit`` (compile excluded), moves kept
on the grid (episodes run to ``T_max``, as a trained team's do), ``--teams`` teams of ``R`` robots against
``R · --teams`` one-robot environments: the same readings per step (a team step reads ``R`` times, each a rank-one
update of one shared posterior). Issue 43's budget: the team at least 0.8× the one-robot environments' readings/s.
Baseline: the NumPy/SciPy one-robot environment of ``benchmarks/env.py`` (one environment at a time), readings/s.

``--decisions``: team decisions/s of coordinated Greedy and the joint lookahead (``joint_lookahead``, H = 1, 2;
beam 64) on ``--teams`` teams mid-episode, beside a NumPy joint lookahead (dense ``Σ = Q⁻¹``, the same beam robot
by robot, one team at a time).
"""

import argparse
import dataclasses
import functools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from env import numpy_rate

from _common import machine, report, time_jax, time_py
from gsljax.env import EnvConfig, GasSourceEnv, TeamEnv
from gsljax.env.marl import avail_actions
from gsljax.evaluation.evaluate import load_env_config
from gsljax.grid import MOVES
from gsljax.physics import forward
from gsljax.policies import team

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def steps(env, batch: int, n_steps: int):
    """Jitted ``run(state, key)``: ``n_steps`` steps of ``batch`` environments (teams or single robots) with random
    moves among those that stay on the grid and enter no held cell."""
    shape = env.config.shape
    team = isinstance(env, TeamEnv)

    @jax.jit
    def run(state, key):
        def body(s, k):
            k_a, k_s = jax.random.split(k)
            st = s if team else s.replace(pos=s.pos[:, None])
            ok = jax.vmap(avail_actions, in_axes=(0, None))(st, shape)
            actions = jnp.argmax(jax.random.uniform(k_a, ok.shape) + ok, -1)
            actions = actions if team else actions[:, 0]
            obs, s, r, *_ = jax.vmap(env.step)(jax.random.split(k_s, batch), s, actions)
            return s, r + obs.reshape(batch, -1).sum(-1)

        return jax.lax.scan(body, state, jax.random.split(key, n_steps))

    return run


def readings_per_s(env, batch: int, n_steps: int) -> tuple[float, float]:
    """``(readings/s, compile s)``: ``batch`` environments of ``env`` stepped ``n_steps`` times."""
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    _, state = jax.jit(jax.vmap(env.reset))(keys)
    comp, t = time_jax(steps(env, batch, n_steps), state, jax.random.PRNGKey(1), repeats=3)
    robots = env.config.robots
    return batch * robots * n_steps / t, comp


def numpy_joint_lookahead(config, state, i, *, horizon: int, beam: int) -> tuple:
    """One decision of ``joint_lookahead`` (var_f) for team ``i`` in NumPy: the dense ``Σ``, a beam of ``beam``
    partial plans robot by robot, each node its own downdated ``Σ``; the first team step of the best plan."""
    nx, ny = config.shape
    sbl = jax.tree.map(lambda x: np.asarray(x[i]), state.sbl)
    a = forward.operator_dense(np.asarray(state.scenario.wind[i]), (nx, ny), boundary=config.scenario.boundary)
    d = sbl.gamma.ravel() + 1.0 / config.inverse.tau_s
    sigma = np.linalg.inv(a.T @ (a / d[:, None]) + config.inverse.tau_m * np.diag(sbl.counts.ravel()))
    pos0 = np.asarray(state.pos[i])
    robots, tau = len(pos0), config.inverse.tau_m
    nodes = [(0.0, pos0, sigma, ())]
    for level in range(horizon * robots):
        r, kids = level % robots, []
        for score, pos, s, plan in nodes:
            for k in range(4):
                p = pos[r] + MOVES[k]
                if not (0 <= p[0] < nx and 0 <= p[1] < ny) or any((pos[o] == p).all() for o in range(robots) if o != r):
                    continue
                c = p[0] * ny + p[1]
                w = s[:, c]
                beta = tau / (1.0 + tau * w[c])
                q = pos.copy()
                q[r] = p
                kids.append((score + beta * w @ w, q, s - beta * np.outer(w, w), plan + (k,)))
        nodes = sorted(kids, key=lambda n: -n[0])[:beam]
    return nodes[0][3][:robots]


def decisions(base, robots, teams: int):
    """Team decisions/s of coordinated Greedy and the joint lookahead, and the NumPy joint lookahead's."""
    for r in robots:
        env = TeamEnv(dataclasses.replace(base, robots=r))
        keys = jax.random.split(jax.random.PRNGKey(0), teams)
        obs, state = jax.jit(jax.vmap(env.reset))(keys)
        greedy = jax.jit(jax.vmap(team.make("coordinated_greedy", env.config)))
        step = jax.jit(jax.vmap(env.step))
        for t in range(8):  # mid-episode: the chain in use
            k = jax.random.split(jax.random.PRNGKey(10 + t), teams)
            obs, state, *_ = step(k, state, greedy(k, obs, state))
        one = functools.partial(numpy_joint_lookahead, env.config, state, horizon=1, beam=64)
        per_np = time_py(one, teams, budget_s=5.0)
        for name, opts in (("coordinated_greedy", {}), ("joint_lookahead", {"horizon": 1}),
                           ("joint_lookahead", {"horizon": 2})):  # fmt: skip
            fn = jax.jit(jax.vmap(team.make(name, env.config, **opts)))
            comp, sec = time_jax(fn, keys, obs, state, repeats=3)
            label = f"R={r}: {name}" + (f" H={opts['horizon']}" if opts else "")
            report(label, teams / sec, 1 / per_np, "decisions/s", f"(compile {comp:.1f} s; baseline NumPy H=1)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[2, 3, 4])
    ap.add_argument("--teams", type=int, default=256, help="teams per batch (one-robot envs: R times as many)")
    ap.add_argument("--steps", type=int, default=20, help="team steps per timed call (scan length)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="env.KEY=VALUE overrides")
    ap.add_argument("--decisions", action="store_true", help="time the team policies' decisions instead")
    args = ap.parse_args()
    base = load_env_config(None, None, args.set or ["env.observation=egocentric_model"])
    print(machine())
    if args.decisions:
        return decisions(base, args.robots, args.teams)
    print(f"grid {base.shape}, observation {base.observation}, reward {base.reward}, {args.steps} steps per call")
    np_rate = numpy_rate(base.reward, config=EnvConfig(base.scenario, base.inverse, t_max=base.t_max))
    for r in args.robots:
        cfg = dataclasses.replace(base, robots=r)
        team, t_comp = readings_per_s(TeamEnv(cfg), args.teams, args.steps)
        single, s_comp = readings_per_s(GasSourceEnv(base), args.teams * r, args.steps)
        report(f"R={r}: {args.teams} teams", team, np_rate, "readings/s", f"(compile {t_comp:.1f} s)")
        report(f"R={r}: {args.teams * r} one-robot envs", single, np_rate, "readings/s", f"(compile {s_comp:.1f} s)")
        print(f"R={r}: team / one-robot envs = {team / single:.2f}x readings/s (budget >= 0.8x)")


if __name__ == "__main__":
    main()
