"""Chooses the SBL defaults (τs, τm, γ0, K) by recovery error on held-out simulated scenarios.

Each scenario is measured along a random walk of T steps (revisits allowed, noise-free as in the paper);
we report the mean EMD(û, u) of the source map (docs/model.md §5j) and the relative L2 error of f̂, both with
standard errors. The sweep runs the
paper's model in the simulator's units (``scale=1.0``); the last rows run the chosen defaults in the
data's own unit (``scale=None``, the library's default; docs/model.md §5f).
"""

import argparse
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from gsljax import inverse, metrics
from gsljax.physics import scenario


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenarios", type=int, default=256)
    ap.add_argument("--steps", type=int, nargs="+", default=[30, 100])
    ap.add_argument("--seed", type=int, default=12345, help="held out: training/evaluation never use it")
    ap.add_argument("--defaults-only", action="store_true", help="only the defaults, in both units")
    d = inverse.SBLConfig()
    ap.add_argument("--overrelax", type=float, default=d.overrelax, help="the γ update's ω (docs/model.md §5d)")
    ap.add_argument("--significance", type=float, default=d.significance, help="the source map's k (§5j)")
    args = ap.parse_args()
    cfg_s = scenario.ScenarioConfig()
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.scenarios)
    scen = jax.vmap(scenario.sample, in_axes=(0, None))(keys, cfg_s)
    print(f"{'tau_s':>7} {'tau_m':>7} {'gamma0':>6} {'K':>3} {'T':>4}   EMD(u) ± se      relL2(f) ± se")
    grid = [(*row, 1.0) for row in itertools.product([10.0, 100.0, 1000.0], [1e2, 1e4], [1.0, 0.1], [3, 10, 30])]
    grid.append((d.tau_s, d.tau_m, d.gamma0, d.iterations, None))
    if args.defaults_only:
        grid = [(d.tau_s, d.tau_m, d.gamma0, d.iterations, 1.0), grid[-1]]
    for tau_s, tau_m, g0, k, unit in grid:
        if unit is None:
            print("the defaults in the data's own unit (scale=None):")
        cfg = inverse.SBLConfig(
            tau_s=tau_s, tau_m=tau_m, gamma0=g0, iterations=k, overrelax=args.overrelax, significance=args.significance
        )
        for steps in args.steps:
            walk_keys = jax.random.split(jax.random.PRNGKey(1), args.scenarios)
            cells = jax.vmap(scenario.random_walk, in_axes=(0, 0, None, None))(
                walk_keys, scen.start, steps, cfg_s.shape
            )
            vals = scen.f[jnp.arange(args.scenarios)[:, None], cells[..., 0], cells[..., 1]]
            post = inverse.estimate(cells, vals, scen.wind, cfg_s.shape, config=cfg, scale=unit)
            e = np.asarray(metrics.emd(inverse.source_map(post.u_mean, post.u_var, cfg.significance), scen.u))
            l2 = np.asarray(metrics.l2_error(post.f_mean, scen.f) / metrics.l2_error(0 * scen.f, scen.f))
            if not np.isfinite(e).all():
                print(f"{tau_s:7g} {tau_m:7g} {g0:6g} {k:3d} {steps:4d}   non-finite")
                continue
            se = metrics.standard_error
            print(
                f"{tau_s:7g} {tau_m:7g} {g0:6g} {k:3d} {steps:4d}   {e.mean():.3f} ± {se(e):.3f}   "
                f"{l2.mean():.3f} ± {se(l2):.3f}"
            )


if __name__ == "__main__":
    main()
