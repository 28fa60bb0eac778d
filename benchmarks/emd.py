"""EMD throughput and accuracy: OTT Sinkhorn (batched) vs POT's exact ot.emd2 per pair."""

import argparse

import jax.numpy as jnp
import numpy as np
import ot

from _common import machine, report, time_jax, time_py
from gsljax import metrics


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--grid", type=int, default=14)
    args = ap.parse_args()
    print("machine:", machine())
    print(
        f"settings: epsilon={metrics.EPSILON} (x{metrics.EPS_INIT} at start, decay {metrics.EPS_DECAY}), "
        f"iterations={metrics.ITERATIONS}, truth_support={metrics.TRUTH_SUPPORT}"
    )
    n, b = args.grid, args.batch
    rng = np.random.default_rng(0)
    true = np.zeros((b, n, n))
    for i in range(b):
        for _ in range(rng.integers(1, 6)):
            true[i, rng.integers(2, n - 2), rng.integers(2, n - 2)] = rng.uniform(0.1, 1)
    # Estimates like the SBL's: the truth blurred, shifted and noised.
    est = np.roll(true, 1, axis=1) * 0.6 + 0.4 * true + rng.normal(0, 0.03, true.shape)
    coords = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2).astype(float)
    cost = ot.dist(coords, coords, metric="euclidean")

    def norm(u):
        p = np.maximum(u, 0).ravel()
        return p / p.sum() if p.sum() > 0 else np.full(p.size, 1 / p.size)

    def exact_full(i):
        return ot.emd2(norm(est[i]), norm(true[i]), cost)

    def exact_reduced(i):
        bt = np.maximum(true[i], 0).ravel()
        idx = np.nonzero(bt)[0]
        return ot.emd2(bt[idx] / bt[idx].sum(), norm(est[i]), cost[idx])

    ref = np.array([exact_full(i) for i in range(min(b, 512))])
    base_full = time_py(exact_full, b)
    base_red = time_py(exact_reduced, b)
    e, t_ = jnp.asarray(est, jnp.float32), jnp.asarray(true, jnp.float32)
    comp, t = time_jax(lambda a, c: metrics.emd(a, c), e, t_, repeats=3)
    got = np.asarray(metrics.emd(e, t_))[: len(ref)]
    rel = np.abs(got - ref) / np.maximum(ref, 0.1)
    report(f"emd sinkhorn {n}x{n} batch {b} vs POT full CxC", b / t, 1 / base_full, "pairs/s", f"(compile {comp:.1f}s)")
    report(f"emd sinkhorn {n}x{n} batch {b} vs POT k x C", b / t, 1 / base_red, "pairs/s")
    print(
        f"accuracy vs exact: p50 {np.percentile(rel, 50):.4f}  p99 {np.percentile(rel, 99):.4f}  max {rel.max():.4f} "
        "(relative error, floor 0.1 cell)"
    )


if __name__ == "__main__":
    main()
