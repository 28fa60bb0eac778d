"""EMD throughput and accuracy: gsljax's solvers (batched) vs POT's exact ot.emd2 per pair.

Two kinds of inputs: synthetic estimates (the truth blurred, shifted and noised) and the estimates episodes
actually produce (SBL posteriors along random walks of 0-150 steps), where the estimate converges to the
truth and a solver's absolute error starts to matter. Both solvers run the settings the library uses
(``gsljax.metrics`` defaults): OTT Sinkhorn (the scores' convention, docs/model.md §6) and the exact dual.
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import ot

from _common import machine, report, time_jax, time_py
from gsljax import inverse, metrics
from gsljax.physics import scenario


def synthetic(n, b, rng):
    true = np.zeros((b, n, n))
    for i in range(b):
        for _ in range(rng.integers(1, 6)):
            true[i, rng.integers(2, n - 2), rng.integers(2, n - 2)] = rng.uniform(0.1, 1)
    est = np.roll(true, 1, axis=1) * 0.6 + 0.4 * true + rng.normal(0, 0.03, true.shape)
    return est, true


def episode_estimates(n, b, rng):
    """SBL source estimates after random walks of 0..150 steps from each scenario's start."""
    cfg = scenario.ScenarioConfig(shape=(n, n))
    scen = jax.vmap(scenario.sample, (0, None))(jax.random.split(jax.random.PRNGKey(0), b), cfg)
    t_len = 151
    moves = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])
    cells = np.clip(np.asarray(scen.start)[:, None] + np.cumsum(moves[rng.integers(0, 4, (b, t_len))], 1), 0, n - 1)
    cells = np.concatenate([np.asarray(scen.start)[:, None], cells[:, :-1]], 1)
    values = np.take_along_axis(np.asarray(scen.f).reshape(b, -1), cells[..., 0] * n + cells[..., 1], 1)
    mask = np.arange(t_len)[None] <= rng.integers(0, t_len, b)[:, None]
    # scale=1.0: the environment's unit (its strongest source), so these are the estimates episodes produce.
    post = inverse.estimate(
        jnp.asarray(cells), jnp.asarray(values), scen.wind, (n, n), mask=jnp.asarray(mask), scale=1.0
    )
    return np.asarray(post.u_mean), np.asarray(scen.u)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--grid", type=int, default=14)
    args = ap.parse_args()
    print("machine:", machine())
    print(
        f"sinkhorn: epsilon={metrics.EPSILON} (x{metrics.EPS_INIT} at start, decay {metrics.EPS_DECAY}), "
        f"iterations={metrics.ITERATIONS}; dual: epsilon ladder {metrics.DUAL_EPS_INIT} -> "
        f"{metrics.DUAL_EPSILON:.4f}, {metrics.DUAL_ITERATIONS} rungs of 2 Newton steps; "
        f"truth_support={metrics.TRUTH_SUPPORT}"
    )
    n, b = args.grid, args.batch
    rng = np.random.default_rng(0)
    inputs = {"synthetic": synthetic(n, b, rng), "episode estimates": episode_estimates(n, b, rng)}
    coords = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2).astype(float)
    cost = ot.dist(coords, coords, metric="euclidean")

    def norm(u):
        p = np.maximum(u, 0).ravel()
        return p / p.sum() if p.sum() > 0 else np.full(p.size, 1 / p.size)

    est, true = inputs["synthetic"]

    def exact_full(i):
        return ot.emd2(norm(est[i]), norm(true[i]), cost)

    def exact_reduced(i):
        bt = np.maximum(true[i], 0).ravel()
        idx = np.nonzero(bt)[0]
        return ot.emd2(bt[idx] / bt[idx].sum(), norm(est[i]), cost[idx])

    base_full = time_py(exact_full, b)
    base_red = time_py(exact_reduced, b)
    refs = {k: np.array([ot.emd2(norm(e), norm(t), cost) for e, t in zip(*v, strict=True)]) for k, v in inputs.items()}
    for solver in metrics.SOLVERS:
        e, t_ = (jnp.asarray(x, jnp.float32) for x in inputs["synthetic"])
        comp, t = time_jax(lambda a, c, s=solver: metrics.emd(a, c, solver=s), e, t_, repeats=5)
        report(
            f"emd {solver} {n}x{n} batch {b} vs POT full CxC", b / t, 1 / base_full, "pairs/s", f"(compile {comp:.1f}s)"
        )
        report(
            f"emd {solver} {n}x{n} batch {b} vs POT k x C",
            b / t,
            1 / base_red,
            "pairs/s",
            f"({t / b * 1e6:.1f} us/pair)",
        )
        for name, (ei, ti) in inputs.items():
            got = np.asarray(metrics.emd(jnp.asarray(ei, jnp.float32), jnp.asarray(ti, jnp.float32), solver=solver))
            ref = refs[name]
            rel = np.abs(got - ref) / np.maximum(ref, 0.1)
            ab = np.abs(got - ref)
            print(
                f"  accuracy on {name:<18}: relative (floor 0.1 cell) p50 {np.percentile(rel, 50):.4f} "
                f"p99 {np.percentile(rel, 99):.4f} max {rel.max():.4f}; absolute p99 {np.percentile(ab, 99):.4f} "
                f"max {ab.max():.4f} cells; mean exact EMD {ref.mean():.2f}"
            )


if __name__ == "__main__":
    main()
