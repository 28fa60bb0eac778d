"""Soak: episodes at every extreme of the configs the validators accept, counting non-finite values.

For each extreme, a batch of environments runs ``--steps`` steps of the Random policy that never leaves the
grid (so episodes run to ``T_max`` and the model sees its longest logs), auto-resetting; every step checks
the posterior (``f̂``, ``h``, ``û``, ``Var(u)``, ``γ``), the reward and the observation for NaN/inf and
negative variances. The extremes are the ends of every accepted range (docs/model.md §5f, SBLConfig.RANGES,
ScenarioConfig), the float32 grid limit, the wind limit, measurement noise, walls. Prints one line per
extreme and the totals; the result belongs in benchmarks/RESULTS.md ("Soak").
"""

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from _common import machine  # noqa: E402
from gsljax import policies  # noqa: E402
from gsljax.env import EnvConfig, EnvParams, GasSourceEnv  # noqa: E402
from gsljax.inverse import SBLConfig  # noqa: E402
from gsljax.physics.scenario import ScenarioConfig  # noqa: E402

S, I = ScenarioConfig, SBLConfig  # noqa: E741
R = SBLConfig.RANGES
EXTREMES = {
    "defaults": ({}, {}),
    "tau_s low": ({"inverse": I(tau_s=R["tau_s"][0])}, {}),
    "tau_s high": ({"inverse": I(tau_s=R["tau_s"][1])}, {}),
    "tau_m low": ({"inverse": I(tau_m=R["tau_m"][0])}, {}),
    "tau_m high": ({"inverse": I(tau_m=R["tau_m"][1])}, {}),
    "gamma0 low": ({"inverse": I(gamma0=R["gamma0"][0])}, {}),
    "gamma0 high": ({"inverse": I(gamma0=R["gamma0"][1])}, {}),
    "gamma every step": ({"inverse": I(prior_every=1)}, {}),
    "3 iterations per refresh, paper EM": ({"inverse": I(refresh_iterations=3, overrelax=1.0)}, {}),
    "strengths 1e-12..1e12": ({"scenario": S(min_strength=1e-12, max_strength=1e12)}, {}),
    "strengths 1e-6 fixed": ({"scenario": S(min_strength=1e-6, max_strength=1e-6)}, {}),
    "wind 2, Dirichlet": ({"scenario": S(max_wind=2.0)}, {}),
    "15 x 15 (float32 limit)": ({"scenario": S(shape=(15, 15))}, {}),
    "5 x 5, one source": ({"scenario": S(shape=(5, 5), border=1, max_sources=1)}, {}),
    "noise 0.1": ({}, {"noise_std": 0.1}),
    "one wall, wind 1.9": ({"scenario": S(boundary={"x_hi": "wall"}, max_wind=1.9)}, {}),
    "two opposite walls, wind 1": ({"scenario": S(boundary={"y_lo": "wall", "y_hi": "wall"})}, {}),
    "three walls, wind 0.1": (
        {"scenario": S(boundary={"x_lo": "wall", "y_lo": "wall", "y_hi": "wall"}, max_wind=0.1)},
        {},
    ),
}


def soak(name, env_kw, params_kw, batch, steps, t_max, seed):
    cfg = EnvConfig(t_max=t_max, observation="compact_model", **env_kw)
    env = GasSourceEnv(cfg)
    params = dataclasses.replace(EnvParams(), **params_kw)
    policy = jax.vmap(policies.random_policy(cfg, fallback="inside"))

    def bad(state, obs, reward):
        p = state.sbl.post
        n = sum(jnp.sum(~jnp.isfinite(a), axis=(-2, -1)) for a in (p.f_mean, p.f_var, p.u_mean, p.u_var, p.gamma))
        n = n + jnp.sum(p.f_var <= 0, axis=(-2, -1)) + jnp.sum(p.u_var <= 0, axis=(-2, -1))
        return n + ~jnp.isfinite(reward) + jnp.sum(~jnp.isfinite(obs).reshape(obs.shape[0], -1), -1)

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k0, batch), params)

        def body(carry, k):
            obs, state, n_bad, episodes = carry
            ka, ks = jax.random.split(k)
            act = policy(jax.random.split(ka, batch), obs, state)
            obs, state, r, term, trunc, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(ks, batch), state, act, params
            )
            return (obs, state, n_bad + jnp.sum(bad(state, obs, r)), episodes + jnp.sum(term | trunc)), None

        init = (obs, state, jnp.sum(bad(state, obs, jnp.zeros(batch))), jnp.zeros((), jnp.int32))
        (_, _, n_bad, episodes), _ = jax.lax.scan(body, init, jax.random.split(k1, steps))
        return n_bad, episodes

    t0 = time.perf_counter()
    n_bad, episodes = jax.device_get(run(jax.random.PRNGKey(seed)))
    return int(n_bad), int(episodes) + batch, time.perf_counter() - t0  # + the episodes still running


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=350, help="steps per extreme (episodes of t_max moves each)")
    ap.add_argument("--t-max", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", nargs="*", help="run these extremes only")
    args = ap.parse_args()
    print("machine:", machine())
    total_bad = total_eps = 0
    for name, (env_kw, params_kw) in EXTREMES.items():
        if args.only and name not in args.only:
            continue
        n_bad, eps, wall = soak(name, env_kw, params_kw, args.batch, args.steps, args.t_max, args.seed)
        total_bad += n_bad
        total_eps += eps
        print(
            f"{name:28s} {eps:7d} episodes  {n_bad:6d} non-finite or negative  ({wall:.0f} s incl. compile)", flush=True
        )
    print(f"total: {total_eps} episodes, {total_bad} non-finite or negative values")


if __name__ == "__main__":
    main()
