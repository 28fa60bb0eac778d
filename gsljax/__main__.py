"""``python -m gsljax``: simulate scenarios, localise their sources with the SBL model, print the scores."""

from __future__ import annotations

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from gsljax import cache, devices, inverse, metrics
from gsljax import config as config_lib
from gsljax.physics import scenario


def _demo(keys_s, keys_w, *, sc_cfg, sbl_cfg, steps):
    """One program: scenarios, random walks, their measurements, the one-shot estimate and its scores."""
    n = keys_s.shape[0]
    scen = jax.vmap(scenario.sample, in_axes=(0, None))(keys_s, sc_cfg)
    walks = jax.vmap(scenario.random_walk, in_axes=(0, 0, None, None))(keys_w, scen.start, steps, sc_cfg.shape)
    values = scen.f[jnp.arange(n)[:, None], walks[..., 0], walks[..., 1]]
    post = inverse.estimate(walks, values, scen.wind, sc_cfg.shape, config=sbl_cfg)
    emd = metrics.emd(post.u_mean, scen.u)
    rel = metrics.l2_error(post.f_mean, scen.f) / metrics.l2_error(jnp.zeros_like(scen.f), scen.f)
    prior = metrics.emd(jnp.zeros_like(scen.u), scen.u)  # no information: uniform estimate
    return emd, rel, prior


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m gsljax", description=__doc__)
    ap.add_argument("--scenarios", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=100, help="measurements per scenario (random walk)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", help="YAML with optional 'scenario:' and 'inverse:' sections (configs/core.yaml)")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a key, e.g. inverse.tau_s=100"
    )
    args = ap.parse_args(argv)
    if args.scenarios < 1 or args.steps < 1:
        ap.error("--scenarios and --steps must be >= 1")
    try:
        cache.enable()
        sections = {"scenario": scenario.ScenarioConfig, "inverse": inverse.SBLConfig}
        cfgs = config_lib.load_sections(sections, args.config, args.set)
    except ValueError as err:
        ap.error(str(err))
    sc_cfg, sbl_cfg = cfgs["scenario"], cfgs["inverse"]
    inverse.enable_float64_if_needed(sc_cfg.shape, announce=True)
    devices.use_cpu_cores()  # before anything touches a device
    # Each device its own scenarios (shard_map), as in the trainer and the evaluator.
    fn = devices.per_device(functools.partial(_demo, sc_cfg=sc_cfg, sbl_cfg=sbl_cfg, steps=args.steps))
    run = cache.program("demo", fn, static=(sc_cfg, sbl_cfg, args.steps))
    k_s, k_w = jax.random.split(jax.random.PRNGKey(args.seed))
    keys = devices.shard_batch((jax.random.split(k_s, args.scenarios), jax.random.split(k_w, args.scenarios)))
    t0 = time.perf_counter()
    emd, rel, prior = (np.asarray(a) for a in run(*keys))
    dt = time.perf_counter() - t0
    se = metrics.standard_error
    print(
        f"{args.scenarios} scenarios on {sc_cfg.shape[0]}x{sc_cfg.shape[1]}, {args.steps} random-walk measurements each"
    )
    print(f"  scenarios, SBL estimate ({sbl_cfg.iterations} iterations) and scores, incl. compile: {dt:.2f} s")
    print(f"  EMD(u_hat, u)        {emd.mean():.3f} ± {se(emd):.3f} cells   (uniform guess: {prior.mean():.3f})")
    print(f"  ||f_hat - f|| / ||f|| {rel.mean():.3f} ± {se(rel):.3f}")


if __name__ == "__main__":
    main()
