"""Where the time of one env step and one training update goes: each part timed alone, beside its flops and
bytes (XLA's own cost analysis of the compiled part), at the default run's config.

Parts of a step, each jitted over ``--batch`` environments (per-row µs = batch time / batch): the rank-one
posterior update, the refactorisation, the observation, the reward's error, the scenario draw, the whole
reset of a new episode, and the whole step; parts of a training update (the default ``TrainConfig``): the
network forward over the rollout batch, one PPO minibatch gradient, GAE, the whole update, the running
evaluation of a chunk and a 1000-episode final scoring (one policy). ``--xla`` repeats the whole step in
subprocesses under XLA CPU options (threads, devices). Timings are best-of-N with compile excluded.
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from _common import machine, random_steps, time_jax
from gsljax.env import EnvConfig, GasSourceEnv
from gsljax.evaluation import rollout
from gsljax.inverse import incremental
from gsljax.physics import scenario
from gsljax.rl import actor_critic, agent
from gsljax.training import run as train

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def cost(fn, *args) -> tuple[float, float]:
    """XLA's flop and byte counts of ``jax.jit(fn)(*args)`` (nan where the backend reports none)."""
    try:
        ca = jax.jit(fn).lower(*args).compile().cost_analysis()
    except Exception:  # noqa: BLE001 - a backend without cost analysis
        return float("nan"), float("nan")
    if isinstance(ca, list | tuple):
        ca = ca[0] if ca else {}
    return float(ca.get("flops", float("nan"))), float(ca.get("bytes accessed", float("nan")))


_ELEMENTWISE = {
    "add", "sub", "mul", "div", "max", "min", "neg", "abs", "sign", "sqrt", "rsqrt", "exp", "exp2", "log",
    "log1p", "expm1", "pow", "integer_pow", "square", "tanh", "logistic", "erf", "erf_inv", "atan2", "sin",
    "cos", "rem", "floor", "ceil", "round",
}  # fmt: skip


def loop_flops(fn, *args) -> tuple[float, bool]:
    """Flops of ``fn(*args)`` counted on its jaxpr with every loop's trip count: ``2·M·N·K`` per matrix
    product (batch dimensions included), one per output element of an arithmetic primitive, the input size
    of a reduction; a ``scan`` body times its length, a ``cond`` its dearest branch. XLA's cost analysis
    counts a loop body once (a 14-step scan of 14 × 14 products: 5.5 kflop, against 76.8 kflop unrolled),
    which undercounts every part built on ``lax.scan``. A ``while_loop``'s trip count depends on the data
    (``batching.where_apply``'s chunks): its body is counted once and the second value is ``False`` (then
    the count is a lower bound)."""
    import math

    def walk(jaxpr) -> tuple[float, bool]:
        total, exact = 0.0, True
        for eqn in jaxpr.eqns:
            name = eqn.primitive.name
            if name == "dot_general":
                (lc, _), _ = eqn.params["dimension_numbers"]
                k = math.prod(eqn.invars[0].aval.shape[i] for i in lc)
                total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * k
                continue
            if name in _ELEMENTWISE:
                total += math.prod(eqn.outvars[0].aval.shape)
                continue
            if name.startswith("reduce_") or name in ("argmax", "argmin", "cumsum", "cumprod", "cummax"):
                total += math.prod(eqn.invars[0].aval.shape)
                continue
            subs = []
            for value in eqn.params.values():
                for v in value if isinstance(value, tuple | list) else (value,):
                    inner = getattr(v, "jaxpr", v)  # ClosedJaxpr -> Jaxpr
                    if hasattr(inner, "eqns"):
                        subs.append(walk(inner))
            if not subs:
                continue
            if name == "cond":
                total += max(f for f, _ in subs)
                exact &= all(e for _, e in subs)
            elif name == "scan":
                total += eqn.params["length"] * sum(f for f, _ in subs)
                exact &= all(e for _, e in subs)
            elif name == "while":
                total += sum(f for f, _ in subs)
                exact = False
            else:
                total += sum(f for f, _ in subs)
                exact &= all(e for _, e in subs)
        return total, exact

    return walk(jax.make_jaxpr(fn)(*args).jaxpr)


def part(rows, name, fn, args, per, repeats=5, note=""):
    """Times ``fn(*args)`` jitted and records it per ``per`` items: XLA's flops and bytes, the flops with
    the loops' trip counts (:func:`loop_flops`; ``≥`` where a ``while_loop`` leaves it a lower bound) and the
    GFLOP/s from those. With ``FLOPS_ONLY`` nothing is compiled or timed (the counts need only the jaxpr)."""
    lflops, exact = loop_flops(fn, *args)
    bound = "" if exact else "≥"
    if FLOPS_ONLY:
        rows.append({"part": name, "loop_kflop_per_item": lflops / per / 1e3, "loop_count_exact": exact})
        print(f"{name:<46} {bound}{lflops / per / 1e3:9.1f} kflop (loops' trip counts)", flush=True)
        return
    f = jax.jit(fn)
    comp, t = time_jax(f, *args, repeats=repeats)
    flops, nbytes = cost(fn, *args)
    rows.append(
        {
            "part": name,
            "us_per_item": 1e6 * t / per,
            "kflop_per_item": flops / per / 1e3,
            "kbyte_per_item": nbytes / per / 1e3,
            "gflop_s": flops / t / 1e9,
            "loop_kflop_per_item": lflops / per / 1e3,
            "loop_count_exact": exact,
            "loop_gflop_s": lflops / t / 1e9,
            "compile_s": comp,
            "note": note,
        }
    )
    r = rows[-1]
    print(
        f"{name:<46} {r['us_per_item']:9.2f} µs   {r['kflop_per_item']:9.1f} kflop (XLA)   "
        f"{bound}{r['loop_kflop_per_item']:9.1f} kflop (loops)   {r['kbyte_per_item']:8.1f} kB"
        f"   {bound}{r['loop_gflop_s']:6.2f} GFLOP/s   {note}",
        flush=True,
    )


FLOPS_ONLY = False


def batch_state(env, batch, steps=37, seed=0):
    """A batch part-way through episodes (random moves: mixed chain lengths and γ phases)."""
    _, state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(seed), batch))
    return jax.block_until_ready(random_steps(env, batch, steps)(state, jax.random.PRNGKey(seed + 1))[0])


def env_parts(rows, cfg: EnvConfig, batch: int):
    env = GasSourceEnv(cfg)
    state = batch_state(env, batch)
    cells = jnp.clip(state.pos + jnp.array([1, 0]), 0, jnp.array(cfg.shape) - 1)
    values = state.scenario.f[jnp.arange(batch), cells[:, 0], cells[:, 1]]
    pending = jax.vmap(incremental.record_unchecked)(state.sbl, cells, values)
    part(
        rows, "rank-one posterior update (Sherman-Morrison)", jax.vmap(incremental._sherman_morrison), (pending,), batch
    )
    part(rows, "  of which the column solve Q^-1 e", _column, (pending, cells), batch)
    part(rows, "refactorisation (block LDL^T + selected inverse)", jax.vmap(incremental._refactor), (pending,), batch)
    part(rows, f"observation ({cfg.observation})", jax.vmap(env.get_obs), (state,), batch)
    part(rows, "error: concentration (L1)", jax.vmap(lambda s: env._error(s.scenario, s.sbl.post)), (state,), batch)
    src = GasSourceEnv(EnvConfig(reward="sources"))
    part(
        rows,
        "error: sources (EMD, exact dual)",
        jax.vmap(lambda s: src._error(s.scenario, s.sbl.post)),
        (state,),
        batch,
    )
    keys = jax.random.split(jax.random.PRNGKey(3), batch)
    part(rows, "scenario draw (incl. forward solve)", jax.vmap(lambda k: scenario.sample_unchecked(k, cfg.scenario)),
         (keys,), batch)  # fmt: skip
    part(rows, "new episode (draw + factorisation + obs + error)", jax.vmap(env._first, in_axes=(0, None)),
         (keys, env.default_params), batch)  # fmt: skip
    actions = jax.random.randint(jax.random.PRNGKey(4), (batch,), 0, 4)
    part(rows, "whole step (random moves, ~3% of rows reset)", jax.vmap(env._step, in_axes=(0, 0, 0, None)),
         (keys, state, actions, env.default_params), batch)  # fmt: skip


def _column(pending, cells):
    from gsljax.inverse.banded import sigma_column

    ny = pending.counts.shape[-1]
    nx = pending.counts.shape[-2]
    e = jax.nn.one_hot(cells[:, 0] * ny + cells[:, 1], nx * ny, dtype=pending.gamma.dtype).reshape(-1, nx, ny)
    return jax.vmap(sigma_column)(pending.p_inv, pending.l, e)


def train_parts(rows, overrides=()):
    cfg = train.load_config(None, list(overrides))
    init, update = actor_critic.make_update(cfg)
    net, obs_ndim = actor_critic.network(cfg)
    runner = jax.block_until_ready(jax.jit(init)(jax.random.PRNGKey(0)))
    n_env, n_steps = cfg.num_envs, cfg.num_steps
    params = runner.train_state.params
    from gsljax.rl import networks

    def apply(p, obs):
        return net.apply(p, networks.add_channel(obs, obs_ndim))

    part(rows, f"network forward ({n_env} observations)", apply, (params, runner.obs), n_env)
    mb = n_env * n_steps // cfg.ppo_minibatches
    obs_mb = jnp.concatenate([runner.obs] * (-(-mb // n_env)))[:mb]

    def grad(p, obs):
        def loss(p):
            logits, value = apply(p, obs)
            return jnp.sum(logits) + jnp.sum(value)

        return jax.grad(loss)(p)

    part(rows, f"network forward+backward (minibatch of {mb})", grad, (params, obs_mb), mb)
    r = jax.random.normal(jax.random.PRNGKey(1), (n_steps, n_env))
    e = jax.random.uniform(jax.random.PRNGKey(2), (n_steps, n_env)) < 0.01
    part(rows, f"GAE ({n_steps} x {n_env})", lambda r, e: actor_critic.gae(r, r, e, r[0], 0.99, 0.95, r),
         (r, e), n_steps * n_env)  # fmt: skip
    part(rows, f"whole update ({cfg.algorithm}, {n_env} x {n_steps} env steps)", lambda s: update(s, None)[1],
         (runner,), n_env * n_steps, repeats=3)  # fmt: skip
    # The running evaluation of every chunk (eval_episodes, Sinkhorn scores) and a final scoring of one policy.
    env = rollout.scoring_env(cfg.env)
    pol = agent.policy(cfg)
    host = agent.host_params(params)
    for episodes, label in ((cfg.eval_episodes, "running evaluation of a chunk"), (1000, "final scoring, one policy")):
        if FLOPS_ONLY:
            break
        rollout.rollout(env, pol, episodes, progress=False, policy_params=host)  # compile
        t0 = time.perf_counter()
        rollout.rollout(env, pol, episodes, progress=False, policy_params=host)
        t = time.perf_counter() - t0
        rows.append({"part": f"{label} ({episodes} episodes x {cfg.env.t_max} steps)", "s": t,
                     "us_per_item": 1e6 * t / (episodes * cfg.env.t_max)})  # fmt: skip
        print(f"{rows[-1]['part']:<46} {t:9.2f} s    ({rows[-1]['us_per_item']:.1f} µs per episode-step)", flush=True)
    per_chunk = cfg.steps_per_update * cfg.updates_per_chunk
    print(f"(a chunk is {cfg.updates_per_chunk} updates = {per_chunk} env steps; {cfg.num_chunks} chunks)")


XLA_VARIANTS = {
    "default": {},
    "one intra-op thread": {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"},
    "2 CPU devices, batch sharded": {"GSLJAX_PROFILE_DEVICES": "2"},
    "2 CPU devices, one thread each": {
        "GSLJAX_PROFILE_DEVICES": "2",
        "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
    },
}


def xla_options(batch, observation):
    out = {}
    for name, env_vars in XLA_VARIANTS.items():
        env = {**os.environ, **env_vars}
        code = (
            "import os, sys; sys.path.insert(0, 'benchmarks');"
            "n = os.environ.get('GSLJAX_PROFILE_DEVICES');"
            "import jax; n and jax.config.update('jax_num_cpu_devices', int(n));"
            f"from env import gsljax_rate; print(gsljax_rate('concentration', {batch}, 20, {observation!r})[0])"
        )
        res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=_ROOT)
        try:
            out[name] = float(res.stdout.strip().splitlines()[-1])
            print(f"XLA CPU option: {name:<34} {out[name]:10.1f} env-steps/s", flush=True)
        except (IndexError, ValueError):
            print(f"XLA CPU option: {name}: failed\n{res.stderr[-2000:]}", flush=True)
    return out


_ROOT = str(Path(__file__).resolve().parents[1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--observation", default="egocentric_model")
    ap.add_argument("--no-train", action="store_true", help="skip the training update's parts")
    ap.add_argument("--xla", action="store_true", help="also the whole step under XLA CPU options (subprocesses)")
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--flops-only", action="store_true", help="only count each part's flops (no compile or timing)")
    args = ap.parse_args()
    global FLOPS_ONLY
    FLOPS_ONLY = args.flops_only
    print("machine:", machine())
    rows = []
    env_parts(rows, EnvConfig(observation=args.observation), args.batch)
    if not args.no_train:
        train_parts(rows)
    if args.xla:
        rows.append({"part": "xla options", "env_steps_per_s": xla_options(args.batch, args.observation)})
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
