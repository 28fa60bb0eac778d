"""How well the evidence recovers the wind's direction from a log, against the number of readings (issue 41).

For each scenario of the default distribution (14 × 14, 1-5 sources, wind components up to 1): a random walk
of ``T`` readings of the true field with noise of std ``--noise`` (of the strongest source's unit), a told wind
turned from the true one by ``--told-error`` degrees (either sign), and candidates: the told wind turned by
-45°..45° in 5° steps. Each candidate's one-shot estimate (the paper's constant noise, its own learnt γ) is
scored by its evidence (``gsljax.inverse.log_evidence`` at that γ, docs/model.md §5l), plus a Gaussian prior on
the turn with ``--prior-sd`` degrees (the told wind's uncertainty; 0: none); the most probable candidate is the
selection. Reported per ``T``: the selected direction's error (median and mean absolute, degrees) and the source
map's EMD (cells) with the told wind, the selected one and the true one (the oracle), mean ± standard error,
paired over the same scenarios. Not a timing benchmark: every candidate is a full estimate (19 per scenario).

    python benchmarks/wind_evidence.py --scenarios 64 --steps 25 50 100 200 --told-error 30 [--prior-sd 20]
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from _common import machine
from gsljax import inverse, metrics
from gsljax.physics import scenario


def rotate(w, deg):
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.stack([c * w[..., 0] - s * w[..., 1], s * w[..., 0] + c * w[..., 1]], -1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", type=int, default=64)
    ap.add_argument("--steps", type=int, nargs="+", default=[25, 50, 100, 200])
    ap.add_argument("--told-error", type=float, default=30.0, help="degrees between the told and the true wind")
    ap.add_argument("--noise", type=float, default=0.01, help="reading noise std (units of the strongest source)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--prior-sd", type=float, default=0.0, help="the told direction's uncertainty (degrees; 0: a flat prior)"
    )
    args = ap.parse_args()
    print("machine:", machine())
    cfg = inverse.SBLConfig(learn_additive_noise=False, learn_shot_noise=False, learn_relative_noise=False)
    sc = scenario.ScenarioConfig()
    n = args.scenarios
    scen = jax.vmap(lambda k: scenario.sample_unchecked(k, sc))(jax.random.split(jax.random.PRNGKey(args.seed), n))
    rng = np.random.default_rng(args.seed)
    sign = rng.choice([-1.0, 1.0], n)
    true_w = np.asarray(scen.wind, np.float64)
    told = rotate(true_w, sign * args.told_error)
    offsets = np.arange(-45, 46, 5.0)
    k = len(offsets)
    cand = np.stack([rotate(told, o) for o in offsets], 1)  # (n, K, 2)
    # Candidates a grid cannot carry (|v| > 2 after turning) do not occur: |v| <= 1.42 and turning keeps |v|.

    @jax.jit
    def score(cells, values, winds):
        post = inverse.estimate(cells, values, winds, sc.shape, config=cfg, scale=sc.max_strength)
        ev = inverse.log_evidence(cells, values, winds, sc.shape, config=cfg, scale=sc.max_strength, gamma=post.gamma)
        return ev, post.u_mean

    for t_len in args.steps:
        keys = jax.random.split(jax.random.PRNGKey(args.seed + t_len), n)
        walks = jax.vmap(scenario.random_walk, in_axes=(0, 0, None, None))(keys, scen.start, t_len, sc.shape)
        values = scen.f[jnp.arange(n)[:, None], walks[..., 0], walks[..., 1]]
        values = values + args.noise * sc.max_strength * jnp.asarray(rng.standard_normal(values.shape), values.dtype)
        c = jnp.repeat(walks[:, None], k, 1)
        v = jnp.repeat(values[:, None], k, 1)
        ev, u = score(c, v, jnp.asarray(cand, values.dtype))
        log_post = np.asarray(ev, np.float64)
        if args.prior_sd > 0:  # the told direction as a Gaussian prior on the candidates' turn
            log_post = log_post - 0.5 * (offsets / args.prior_sd) ** 2
        best = np.argmax(log_post, 1)
        sel_err = np.abs(offsets[best] + sign * args.told_error)  # the selected wind's angle from the truth
        truth = np.asarray(scen.u)
        u_sel = np.asarray(u)[np.arange(n), best]
        u_told = np.asarray(u)[:, k // 2]
        post_true = inverse.estimate(walks, values, scen.wind, sc.shape, config=cfg, scale=sc.max_strength)
        emd = {
            "told": np.asarray(metrics.emd(jnp.asarray(u_told), jnp.asarray(truth))),
            "selected": np.asarray(metrics.emd(jnp.asarray(u_sel), jnp.asarray(truth))),
            "true": np.asarray(metrics.emd(post_true.u_mean, jnp.asarray(truth))),
        }
        se = {key: e.std(ddof=1) / np.sqrt(n) for key, e in emd.items()}
        d = emd["selected"] - emd["told"]
        print(
            f"T={t_len:4d}: selected direction off by {np.median(sel_err):.0f}° (median), {sel_err.mean():.1f}° "
            "(mean); "
            f"EMD told {emd['told'].mean():.2f} ± {se['told']:.2f}, selected {emd['selected'].mean():.2f} ± "
            f"{se['selected']:.2f}, true {emd['true'].mean():.2f} ± {se['true']:.2f} cells; selected − told "
            f"{d.mean():+.2f} ± {d.std(ddof=1) / np.sqrt(n):.2f}"
        )


if __name__ == "__main__":
    main()
