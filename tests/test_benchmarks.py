"""The benchmarks' own yardsticks: their NumPy/SciPy baselines compute the model they are timed against, and
the profile's flop counter agrees with XLA's cost analysis where XLA sees every iteration."""

import jax
import jax.numpy as jnp
import numpy as np

from gsljax import inverse
from tests.helpers import benchmark, dense_incremental, dense_posterior, rel_err
from tests.test_inverse import _log


def test_benchmark_scipy_baselines_are_the_model():
    """benchmarks/inverse.py's yardsticks compute the model they are timed against: the banded-LAPACK
    iteration (one posterior, every output) and its SciPy incremental schedule (Sherman–Morrison between
    γ refreshes) equal the dense oracle, on the paper's grid and a non-square one."""
    common, bench_inverse = benchmark("_common"), benchmark("inverse")
    cfg = inverse.SBLConfig()
    rng = np.random.default_rng(3)
    for shape, wind in (((14, 14), np.array([0.5, -0.3])), ((7, 5), np.array([-1.2, 0.8]))):
        a = common.sparse_operator(wind, shape)
        cells, vals = _log(rng, shape, 12)
        c = shape[0] * shape[1]
        flat = cells[:, 0] * shape[1] + cells[:, 1]
        gamma = rng.uniform(0.01, 1.0, c)
        counts, sums = np.bincount(flat, None, c).astype(float), np.bincount(flat, vals, c)
        low, mu, u_mean, u_var = common.banded_posterior(a, gamma, counts, sums, 1000.0, 1e4, shape[1])
        ref = dense_posterior(cells, vals, wind, shape, gamma.reshape(shape), 1000.0, 1e4)
        for got, want in ((mu, "f_mean"), (np.diagonal(low), "f_var"), (u_mean, "u_mean"), (u_var, "u_var")):
            assert rel_err(got.reshape(shape), ref[want]) < 1e-10, want
        mu, h = bench_inverse.sm_updates(a, cells, vals, np.full(c, cfg.gamma0), cfg, shape[1])
        last = dense_incremental(cells, vals, wind, shape, cfg.gamma0, cfg.tau_s, cfg.tau_m, cfg.prior_every)[-1]
        assert rel_err(mu.reshape(shape), last["f_mean"]) < 1e-9
        assert rel_err(h.reshape(shape), last["f_var"]) < 1e-9


def test_loop_flops_counts_every_iteration():
    """breakdown.loop_flops: a scanned program counts as its unrolled twin, which XLA's cost analysis counts
    in full (it counts a loop body once); vmapped products, elementwise ops and a cond's dearer branch as
    XLA does; a while loop's count is flagged a lower bound."""
    bd = benchmark("breakdown")
    x = jnp.linspace(0.0, 1.0, 14 * 14).reshape(14, 14)

    def chain(a, unroll):
        return jax.lax.scan(lambda c, _: (c @ a, None), a, None, length=14, unroll=unroll)[0]

    scanned, exact = bd.loop_flops(lambda a: chain(a, 1), x)
    xla_unrolled, _ = bd.cost(lambda a: chain(a, True), x)
    xla_scanned, _ = bd.cost(lambda a: chain(a, 1), x)
    assert exact and scanned == 14 * 2 * 14**3 == xla_unrolled
    assert xla_scanned < scanned / 10  # the undercount the counter exists for
    b = jnp.stack([x, 2 * x, 3 * x])
    assert bd.loop_flops(jax.vmap(jnp.matmul), b, b)[0] == bd.cost(jax.vmap(jnp.matmul), b, b)[0] == 3 * 2 * 14**3
    f, _ = bd.loop_flops(lambda a: jnp.exp(a) * a + a.sum(), x)
    assert f == 3 * 196 + 196  # exp, mul, add per element; the sum reads 196
    f, _ = bd.loop_flops(lambda a, p: jax.lax.cond(p, lambda: a @ a, lambda: a + 1.0), x, True)
    assert f == 2 * 14**3

    def thrice(a):
        return jax.lax.while_loop(lambda c: c[1] < 3, lambda c: (c[0] @ a, c[1] + 1), (a, 0))[0]

    f, exact = bd.loop_flops(thrice, x)
    assert not exact and f >= 2 * 14**3
