"""SBL inverse-model throughput: one-shot iterations and incremental updates, beside two NumPy/SciPy
baselines in the same run: the dense joint solve of docs/model.md §5a (the tests' oracle) and the careful
banded-LAPACK iteration of §5b (``_common.banded_posterior``), with, for the incremental route, the same
schedule in SciPy (dense ``Σ_f`` downdated by Sherman–Morrison, a banded iteration on every γ refresh)."""

import os

# The baselines work on one 196 × 196 matrix at a time, where OpenBLAS's threads only contend with XLA's
# (measured beside a training run: 327 ms per banded iteration with its default threads, 2.1 ms with one).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402

import jax
import jax.numpy as jnp
import numpy as np

from _common import banded_posterior, gamma_update, machine, report, sparse_operator, time_jax, time_py
from gsljax import inverse
from gsljax.physics import scenario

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
    # The baselines' model: a constant noise; the default: the noise's terms learnt from the innovations (§5k).
    cfg = inverse.SBLConfig(learn_relative_noise=False, learn_shot_noise=False, learn_additive_noise=False)
    learnt = inverse.SBLConfig()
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

    est_l = jax.jit(lambda c, v, w: inverse.estimate(c, v, w, shape, config=learnt))
    comp_l, t_l = time_jax(est_l, cells, values, scen.wind, repeats=3)
    report(
        f"inverse one-shot {n}x{n} batch {b} (whole estimate), the noise learnt",
        b / t_l,
        b / t,
        "estimates/s",
        f"{t_l / b * 1e6:.0f} us/scenario against {t / b * 1e6:.0f} with a constant noise "
        f"({t_l / t:.2f}x: a pass over the {t_len} readings first); compile {comp_l:.1f}s",
    )

    cn, vn, wn = np.asarray(cells), np.asarray(values), np.asarray(scen.wind)

    def dense(i):
        dense_posterior(cn[i], vn[i], wn[i], shape, 1.0, cfg.tau_s, cfg.tau_m)

    base = time_py(dense, b)
    report(
        f"inverse one-shot {n}x{n} batch {b} (per iter)",
        1 / per_iter,
        1 / base,
        "scen-iter/s",
        f"{per_iter * 1e6:.0f} us/scenario/iteration; compile {comp:.1f}s; baseline = one dense joint solve",
    )
    # THE EVIDENCE (§5l): log p(o | γ0, wind) per scenario, against one SBL iteration (the posterior it reuses).
    ev = jax.jit(lambda c, v, w: inverse.log_evidence(c, v, w, shape, config=cfg))
    comp_e, t_e = time_jax(ev, cells, values, scen.wind, repeats=3)

    def dense_evidence(i):  # the readings' T x T covariance S A⁻¹ D A⁻ᵀ Sᵀ + I/τm, by slogdet and solve (NumPy)
        s = float(np.abs(vn[i]).max())
        a_inv = np.linalg.inv(sparse_operator(wn[i], shape).toarray())
        rows = a_inv[cn[i][:, 0] * n + cn[i][:, 1]] * np.sqrt(cfg.gamma0 + 1 / cfg.tau_s)
        cov = rows @ rows.T + np.eye(t_len) / cfg.tau_m
        o = vn[i] / s
        np.linalg.slogdet(cov), np.linalg.solve(cov, o)

    base_e = time_py(dense_evidence, min(b, 128))
    report(
        f"inverse log_evidence {n}x{n} batch {b}",
        b / t_e,
        1 / base_e,
        "scenarios/s",
        f"{t_e / b * 1e6:.0f} us/scenario, {t_e / b / per_iter:.2f}x one SBL iteration; compile {comp_e:.1f}s; "
        "baseline = the dense Gaussian of the readings (NumPy)",
    )
    # THE WIND LEARNT (§5m): the one-shot estimate with learn_wind (nine steps of six evidences each, from the 30th
    # reading) against the same without, both with the constant noise; the 60 readings clear wind_start.
    wind_cfg = dataclasses.replace(cfg, learn_wind=True)
    est_w = jax.jit(lambda c, v, w: inverse.estimate(c, v, w, shape, config=wind_cfg))
    comp_w, t_w = time_jax(est_w, cells, values, scen.wind, repeats=3)
    report(
        f"inverse one-shot {n}x{n} batch {b} (whole estimate), the wind learnt",
        b / t_w,
        b / t,
        "estimates/s",
        f"{t_w / b * 1e6:.0f} us/scenario against {t / b * 1e6:.0f} told ({t_w / t:.2f}x); compile {comp_w:.1f}s",
    )
    ops = [sparse_operator(wn[i], shape) for i in range(min(b, 256))]  # A depends on the wind only: not timed
    flat = cn[..., 0] * n + cn[..., 1]
    sums = [np.bincount(flat[i], vn[i], n * n) for i in range(len(ops))]
    counts = [np.bincount(flat[i], None, n * n).astype(float) for i in range(len(ops))]
    g0 = np.full(n * n, cfg.gamma0)

    def banded(i):
        j = i % len(ops)
        banded_posterior(ops[j], g0, counts[j], sums[j], cfg.tau_s, cfg.tau_m, n)

    base_band = time_py(banded, b)
    report(
        f"inverse one-shot {n}x{n} batch {b} (per iter)",
        1 / per_iter,
        1 / base_band,
        "scen-iter/s",
        f"baseline = one banded-LAPACK iteration ({base_band * 1e3:.2f} ms)",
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
    state_l = jax.vmap(lambda w: inverse.init(w, shape, config=learnt))(scen.wind)
    _, t_l = time_jax(run, state_l, cells, values, repeats=3)
    report(
        f"inverse incremental {n}x{n} batch {b} (per update), the noise learnt",
        b * 10 / t_l,
        1 / per_upd,
        "updates/s",
        f"{t_l / (b * 10) * 1e6:.0f} us/scenario/update against {per_upd * 1e6:.0f} with a constant noise",
    )
    k = 10

    def scipy_updates(i):
        j = i % len(ops)
        sm_updates(ops[j], cn[j, :k], vn[j, :k], g0, cfg, n)

    base_sm = time_py(scipy_updates, b // 8) / k
    report(
        f"inverse incremental {n}x{n} batch {b} (per update)",
        1 / per_upd,
        1 / base_sm,
        "updates/s",
        f"baseline = the same schedule in SciPy ({base_sm * 1e6:.0f} us per update)",
    )


def sm_updates(a, cells, values, gamma, cfg, ny):
    """The incremental route of docs/model.md §5d in NumPy/SciPy, measurement by measurement from the
    prior: the first measurement and the one after each γ refresh factorise (``banded_posterior``), the
    others downdate a dense ``Σ_f`` (Sherman–Morrison, ``O(C²)``) and ``diag(A Σ_f Aᵀ)``. Returns the last
    ``(μ_f, h)``."""
    c = a.shape[0]
    counts, sums = np.zeros(c), np.zeros(c)
    tau_s, tau_m = cfg.tau_s, cfg.tau_m
    stale, sig = True, None
    for t, ((x, y), o) in enumerate(zip(cells, values, strict=True)):
        cell = x * ny + y
        counts[cell] += 1
        sums[cell] += o
        if stale:
            low, mu, u_mean, u_var = banded_posterior(a, gamma, counts, sums, tau_s, tau_m, ny)
            sig = low + np.tril(low, -1).T
            ratio = gamma / (gamma + 1 / tau_s)  # ρ = γ/d of §5b, fixed until the next refresh
            stale = False
        else:
            w = sig[:, cell].copy()
            beta = tau_m / (1 + tau_m * w[cell])
            mu += beta * (o - mu[cell]) * w
            sig -= beta * np.outer(w, w)
            u_mean = ratio * (a @ mu)
            u_var -= ratio**2 * beta * (a @ w) ** 2
        if (t + 1) % cfg.prior_every == 0:
            for _ in range(cfg.refresh_iterations - 1):  # the refresh's further SBL iterations
                gamma = gamma_update(gamma, u_mean, u_var, cfg.overrelax)
                low, mu, u_mean, u_var = banded_posterior(a, gamma, counts, sums, tau_s, tau_m, ny)
                sig = low + np.tril(low, -1).T
            gamma = gamma_update(gamma, u_mean, u_var, cfg.overrelax)
            stale = True
    return mu, np.diagonal(sig)


if __name__ == "__main__":
    main()
