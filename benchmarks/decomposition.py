"""Where a real sensor's error comes from (issue 40, docs/model.md §10 "Where the estimate loses"): the
environment's estimate against what the same readings could support.

Greedy plays ``--episodes`` evaluation episodes (seed ``--seed``) in each world (``AXIS=STRENGTH`` of the
robustness study; ``matched`` for none) with the environment's defaults. At each checkpoint ``t`` the script
scores (``E_t``: the mean EMD in cells between the reported source map, docs/model.md §5j, and the true
sources, both normalised, the scores' Sinkhorn, ± its standard error over the episodes):

- ``env``: the environment's own incremental estimate after ``t`` moves (a γ refresh per ``prior_every``
  readings, ``--set`` options applied); ``env, --versus``: the same with the ``--versus`` options instead
  (Greedy's own walk with that estimate);
- ``one-shot K``: the paper's one-shot SBL on the same ``t + 1`` readings, ``K`` full iterations, in float64
  (the model's assumed precision ``τm``, a constant noise): what the incremental schedule loses;
- ``one-shot, σr = s``: the same told a relative noise ``s`` (``--relative``, docs/model.md §5k): what the best
  constant ``σr`` could reach (for the gain axis ``--relative`` includes the sensor's own, ``√(e^{σ²} − 1)``);
- ``one-shot K, learnt noise`` (``--learnt``): the one-shot model with the environment's learnt noise terms
  (docs/model.md §5k: learnt by one pass over the readings, then ``K`` iterations with them): what the same
  noise model reaches with every reading at once;
- ``true noise``: the same with ``τm`` set to the sensor's true precision (worlds with additive noise): what a
  model told the noise would reach;
- ``known lag``: the same on the readings deconvolved with the sensor's known first-order lag (worlds with
  ``lag``), ``c_t = (y_t - k y_(t-1)) / (1 - k)``, ``k = exp(-move_time / lag)``.

    python benchmarks/decomposition.py --worlds matched noise=0.01 noise=0.05 lag=1 gain=0.2 --episodes 32

The last column approximates each row's ``E_source`` from the checkpoints (the trapezoid rule over ``t``).
"""

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import machine  # noqa: E402
from gsljax import inverse, metrics, policies  # noqa: E402
from gsljax.env import EnvConfig, GasSourceEnv  # noqa: E402
from gsljax.evaluation.evaluate import load_env_config  # noqa: E402
from gsljax.evaluation.robustness import truth_at  # noqa: E402
from gsljax.evaluation.rollout import episode_keys  # noqa: E402
from gsljax.inverse import sensor  # noqa: E402
from gsljax.truth import TruthConfig  # noqa: E402


def play(config: EnvConfig, episodes: int, seed: int, checkpoints):
    """Greedy's episodes: ``(cells (E, T+1, 2), readings (E, T+1), u_true (E, nx, ny), wind (E, 2),
    env_emd {t: (E,)})``, every episode run to ``T_max`` (Greedy never leaves the grid)."""
    env = GasSourceEnv(config)
    policy = policies.make("greedy", config)
    keys = jax.random.split(episode_keys(seed), episodes)
    obs, state = jax.vmap(env.reset)(keys)
    support = state.scenario.source_cells.shape[-2]
    sig = config.inverse.significance  # every row scores the source map its config reports (§5j)

    def emd(st):
        post = st.sbl.post
        return metrics.emd_unchecked(inverse.source_map(post.u_mean, post.u_var, sig), st.scenario.u, support)

    def reading(st):
        return st.measured[st.pos[0], st.pos[1]]

    @jax.jit
    def step(key, obs, state):
        k_pol, k_env = jax.random.split(key)
        actions = jax.vmap(policy)(jax.random.split(k_pol, episodes), obs, state)
        obs, state, *_, info = jax.vmap(env.step)(jax.random.split(k_env, episodes), state, actions)
        final = info["final_state"]  # the episode's own state: at T_max the returned one is the next episode's
        return obs, state, final.pos, jax.vmap(reading)(final), jax.vmap(emd)(final)

    u_true, wind = state.scenario.u, state.scenario.wind
    cells, values, errors = [state.pos], [jax.vmap(reading)(state)], {0: jax.vmap(emd)(state)}
    for t in range(1, max(checkpoints) + 1):
        obs, state, pos, value, e = step(jax.random.fold_in(jax.random.PRNGKey(seed), t), obs, state)
        cells.append(pos)
        values.append(value)
        errors[t] = e
    return (
        np.stack(cells, 1),
        np.stack(values, 1),
        np.asarray(u_true),
        np.asarray(wind),
        {t: np.asarray(errors[t]) for t in checkpoints},
    )


def one_shot(cells, values, wind, shape, config, t, iterations, tau_m=None, relative=0.0, learnt=False):
    """The one-shot estimate's source map (§5j, ``config.inverse.significance``) from the first ``t + 1``
    readings, in float64 (the environment's fixed unit, the strongest source: ``scale = 1``), with a constant
    noise or the told relative noise ``relative``, or (``learnt``) the configuration's learnt noise terms (§5k)."""
    extra = {} if tau_m is None else {"tau_m": tau_m}
    if not learnt:
        off = dict(learn_relative_noise=False, learn_shot_noise=False, learn_additive_noise=False)
        extra.update(relative_noise=relative, **off)
    sbl = dataclasses.replace(config.inverse, iterations=iterations, **extra)
    mask = np.arange(cells.shape[1]) <= t
    with jax.enable_x64(True):
        post = inverse.estimate(
            jnp.asarray(cells),
            jnp.asarray(values, jnp.float64),
            jnp.asarray(wind, jnp.float64),
            shape,
            mask=jnp.broadcast_to(jnp.asarray(mask), cells.shape[:2]),
            config=sbl,
            scale=1.0,
        )
        return np.asarray(inverse.source_map(post.u_mean, post.u_var, sbl.significance), np.float32)


def deconvolved(values, world: TruthConfig):
    """Readings of a first-order sensor turned back into the concentrations it responded to
    (:func:`gsljax.inverse.sensor.undo_lag`; the first reading is settled)."""
    keep = sensor.lag_keep(world.move_time + world.dwell, world.lag)
    out = values.copy()
    out[:, 1:] = sensor.undo_lag(values[:, 1:], values[:, :-1], keep)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worlds", nargs="+", default=["matched", "noise=0.01", "noise=0.05", "lag=1", "gain=0.2"])
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoints", type=int, nargs="+", default=[0, 10, 25, 50, 100, 150, 200])
    ap.add_argument("--iterations", type=int, nargs="+", default=[30, 200], help="one-shot SBL iterations")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides, env.KEY=VALUE")
    ap.add_argument("--versus", nargs="*", default=None, metavar="KEY=VALUE", help="a second env row's overrides")
    ap.add_argument("--relative", type=float, nargs="*", default=[], help="told relative noises (one-shot rows)")
    ap.add_argument("--learnt", action="store_true", help="a one-shot row with the env's learnt noise terms")
    args = ap.parse_args()
    print(f"# {machine()}; {args.episodes} episodes, seed {args.seed}, Greedy; E_t ± s.e. (cells)")
    print("| world | estimate | " + " | ".join(f"t = {t}" for t in args.checkpoints) + " | ≈ E_source |")
    print("|---|---|" + "---|" * (len(args.checkpoints) + 1))
    for name in args.worlds:
        t0 = time.perf_counter()
        world = TruthConfig() if name == "matched" else truth_at(*_axis(name))
        config = dataclasses.replace(load_env_config(overrides=args.set), truth=world)
        cells, values, u_true, wind, env_emd = play(config, args.episodes, args.seed, args.checkpoints)
        rows = {"env": env_emd}
        if args.versus is not None:
            other = dataclasses.replace(load_env_config(overrides=args.versus), truth=world)
            rows[f"env, {' '.join(args.versus) or 'defaults'}"] = play(
                other, args.episodes, args.seed, args.checkpoints
            )[-1]
        variants = [(f"one-shot {k}", values, None, k, 0.0, False) for k in args.iterations]
        k_max = max(args.iterations)
        if args.learnt:
            variants.append((f"one-shot {k_max}, learnt noise", values, None, k_max, 0.0, True))
        if world.noise:
            std = world.noise * config.conc_scale * config.scenario.max_strength
            variants.append((f"true noise, one-shot {k_max}", values, 1.0 / std**2, k_max, 0.0, False))
        if world.lag:
            variants.append((f"known lag, one-shot {k_max}", deconvolved(values, world), None, k_max, 0.0, False))
        sigmas = list(args.relative)
        if world.gain_noise:
            sigmas.append(round(math.sqrt(math.expm1(world.gain_noise**2)), 3))  # the gain's relative std
        for s in sorted(set(sigmas)):
            variants.append((f"one-shot {k_max}, σr = {s:g}", values, None, k_max, s, False))
        for label, vals, tau_m, k, rel, learnt in variants:
            rows[label] = {}
            for t in args.checkpoints:
                u = one_shot(cells, vals, wind, config.shape, config, t, k, tau_m, rel, learnt)
                rows[label][t] = np.asarray(metrics.emd(jnp.asarray(u), jnp.asarray(u_true)))
        for label, errs in rows.items():
            cols = [
                f"{errs[t].mean():.2f} ± {errs[t].std(ddof=1) / math.sqrt(len(errs[t])):.2f}" for t in args.checkpoints
            ]
            print(f"| {name} | {label} | " + " | ".join(cols) + f" | {approx_score(errs, args.checkpoints)} |")
        print(f"# {name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)


def approx_score(errs: dict, checkpoints) -> str:
    """``E_source`` (eq. 17–18, ``Σ_t e[t] / e[0]``) from the checkpoints by the trapezoid rule, ± over the
    episodes; needs ``t = 0`` among them (else ``—``)."""
    ts = sorted(checkpoints)
    if ts[0] != 0:
        return "—"
    r = np.stack([errs[t] / errs[0] for t in ts], 1)  # (E, checkpoints), each episode by its own e[0]
    score = np.trapezoid(r, ts, axis=1) + (r[:, 0] + r[:, -1]) / 2
    return f"{score.mean():.1f} ± {score.std(ddof=1) / math.sqrt(len(score)):.1f}"


def _axis(item: str):
    axis, _, value = item.partition("=")
    return axis, float(value)


if __name__ == "__main__":
    main()
