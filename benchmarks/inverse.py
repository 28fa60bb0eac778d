"""SBL inverse-model throughput: one-shot iterations and incremental updates vs the dense NumPy joint solve."""

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

from _common import machine, report, time_jax, time_py
from gsljax import inverse, scenario

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
from tests.helpers import dense_posterior  # noqa: E402  (the §5a oracle doubles as the baseline)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--grid", type=int, default=14)
    ap.add_argument("--steps", type=int, default=60, help="measurements per scenario")
    args = ap.parse_args()
    print("machine:", machine())
    n, b, t_len = args.grid, args.batch, args.steps
    shape = (n, n)
    cfg = inverse.SBLConfig()
    scen = jax.vmap(scenario.sample, in_axes=(0, None))(
        jax.random.split(jax.random.PRNGKey(0), b), scenario.ScenarioConfig(shape=shape)
    )
    rng = np.random.default_rng(0)
    cells = jnp.asarray(np.stack([rng.integers(0, n, (b, t_len)), rng.integers(0, n, (b, t_len))], -1), jnp.int32)
    values = scen.f[jnp.arange(b)[:, None], cells[..., 0], cells[..., 1]]

    # ONE-SHOT: estimate() runs config.iterations full iterations; report per iteration.
    est = jax.jit(lambda c, v, w: inverse.estimate(c, v, w, shape, config=cfg))
    comp, t = time_jax(est, cells, values, scen.wind, repeats=3)
    per_iter = t / (b * cfg.iterations)

    cn, vn, wn = np.asarray(cells), np.asarray(values), np.asarray(scen.wind)

    def dense(i):
        dense_posterior(cn[i], vn[i], wn[i], shape, 1.0, cfg.tau_s, cfg.tau_m)

    base = time_py(dense, b)
    report(
        f"inverse one-shot {n}x{n} batch {b} (per iter)",
        1 / per_iter,
        1 / base,
        "scen-iter/s",
        f"{per_iter * 1e6:.0f} us/scenario/iteration; compile {comp:.1f}s",
    )

    # INCREMENTAL: one update() = a new measurement, the Gaussian posterior, γ every prior_every calls.
    state0 = jax.vmap(lambda w: inverse.init(w, shape, config=cfg))(scen.wind)
    upd = jax.vmap(inverse.update_unchecked)

    @jax.jit
    def run(state, cells, values):
        def body(s, x):
            return upd(s, x[0], x[1]), None

        s, _ = jax.lax.scan(body, state, (jnp.swapaxes(cells, 0, 1)[:10], jnp.swapaxes(values, 0, 1)[:10]))
        return s.post.f_mean

    comp, t = time_jax(run, state0, cells, values, repeats=3)
    per_upd = t / (b * 10)
    report(
        f"inverse incremental {n}x{n} batch {b} (per update)",
        1 / per_upd,
        1 / base,
        "updates/s",
        f"{per_upd * 1e6:.0f} us/scenario/update; baseline = one dense joint solve",
    )


if __name__ == "__main__":
    main()
