"""EMD against POT's exact solver, L1/L2, episode scores by hand, and scenario sampling."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import ot
import pytest

from gsljax import inverse, metrics
from gsljax.physics import forward, scenario

RNG = np.random.default_rng(0)
SHAPE = (14, 14)
COORDS = np.stack(np.meshgrid(np.arange(14), np.arange(14), indexing="ij"), -1).reshape(-1, 2).astype(float)
COST = ot.dist(COORDS, COORDS, metric="euclidean")


def _exact(est, true):
    def norm(u):
        p = np.maximum(u, 0).ravel()
        return p / p.sum() if p.sum() > 0 else np.full(p.size, 1 / p.size)

    return ot.emd2(norm(est), norm(true), COST)


def _truth(k):
    t = np.zeros(SHAPE)
    for _ in range(k):
        t[RNG.integers(2, 12), RNG.integers(2, 12)] = RNG.uniform(0.1, 1)
    return t


def _cases():
    cases = []
    for _ in range(30):
        t = _truth(int(RNG.integers(1, 6)))
        cases.append((RNG.normal(0, 0.1, SHAPE) + 0.5 * (t > 0), t))  # random noisy estimate
        cases.append((np.roll(t, int(RNG.integers(-3, 4)), axis=int(RNG.integers(0, 2))), t))  # shifted
        blob = np.exp(-((COORDS[:, 0] - RNG.uniform(2, 11)) ** 2 + (COORDS[:, 1] - RNG.uniform(2, 11)) ** 2) / 4)
        cases.append((blob.reshape(SHAPE), t))  # blob
    t = _truth(3)
    cases.append((t.copy(), t))  # identical
    cases.append((-np.abs(RNG.normal(size=SHAPE)), t))  # no positive mass -> uniform
    return cases


def test_emd_against_exact_pot():
    cases = _cases()
    est = np.stack([c[0] for c in cases])
    true = np.stack([c[1] for c in cases])
    got = np.asarray(metrics.emd(jnp.asarray(est), jnp.asarray(true)))
    ref = np.array([_exact(e, t) for e, t in cases])
    rel = np.abs(got - ref) / np.maximum(ref, 0.1)
    assert np.percentile(rel, 99) <= 0.03, np.percentile(rel, 99)
    assert rel.max() < 0.12
    # identical maps: distance ~0 (entropic bias only)
    assert got[-2] < 0.1


def test_emd_dual_is_a_tight_lower_bound_on_the_exact_value():
    cases = _cases()
    est = jnp.asarray(np.stack([c[0] for c in cases]))
    true = jnp.asarray(np.stack([c[1] for c in cases]))
    ref = np.array([_exact(e, t) for e, t in cases])
    got = np.asarray(metrics.emd(est, true, solver="dual"))
    # weak duality: any potentials give a value <= the exact EMD (float32 round-off aside)
    assert np.all(got <= ref + 1e-4 * np.maximum(ref, 1.0)), (got - ref).max()
    rel = (ref - got) / np.maximum(ref, 0.1)
    assert np.percentile(rel, 99) <= 0.03, np.percentile(rel, 99)
    assert abs(got[-2]) < 1e-3  # identical maps: exactly 0, no entropic blur
    # more rungs of Newton steps converge further (the error with 12 rungs is far below that with 2)
    err = [np.mean(ref - np.asarray(metrics.emd(est, true, solver="dual", iterations=n))) for n in (2, 12)]
    assert err[1] < 0.2 * err[0] and err[1] < 1e-3, err


def test_emd_on_inverse_model_estimates_dual_beats_sinkhorn():
    """The estimates episodes produce (SBL posteriors along random walks): where Sinkhorn's blur shows."""
    cfg = scenario.ScenarioConfig()
    scen = jax.vmap(scenario.sample, (0, None))(jax.random.split(jax.random.PRNGKey(5), 24), cfg)
    rng = np.random.default_rng(1)
    steps = rng.integers(0, 4, (24, 80))
    moves = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])
    cells = np.clip(np.asarray(scen.start)[:, None] + np.cumsum(moves[steps], 1), 0, 13)
    values = np.take_along_axis(np.asarray(scen.f).reshape(24, -1), cells[..., 0] * 14 + cells[..., 1], 1)
    # In the environment's unit (its strongest source, 1): the estimates its episodes produce.
    post = inverse.estimate(jnp.asarray(cells), jnp.asarray(values), scen.wind, SHAPE, scale=1.0)
    est, true = np.asarray(post.u_mean), np.asarray(scen.u)
    ref = np.array([_exact(e, t) for e, t in zip(est, true, strict=True)])
    dual = np.asarray(metrics.emd(post.u_mean, scen.u, solver="dual"))
    sink = np.asarray(metrics.emd(post.u_mean, scen.u))
    assert np.all(dual <= ref + 1e-4) and np.max(ref - dual) < 0.03, np.max(ref - dual)
    assert np.max(np.abs(sink - ref)) > np.max(ref - dual)


def test_emd_single_source_moved_by_d():
    a = np.zeros(SHAPE)
    a[3, 4] = 0.7
    for dx, dy in [(0, 1), (0, 5), (3, 4), (6, 0), (7, 7)]:
        b = np.zeros(SHAPE)
        b[3 + dx, 4 + dy] = 0.2
        d = float(metrics.emd(jnp.asarray(b), jnp.asarray(a)))
        assert d == pytest.approx(np.hypot(dx, dy), rel=0.01, abs=0.02)
        d = float(metrics.emd(jnp.asarray(b), jnp.asarray(a), solver="dual"))
        assert d == pytest.approx(np.hypot(dx, dy), rel=1e-5, abs=1e-5)


def test_emd_symmetry_and_full_mode():
    for _ in range(5):
        a, b = _truth(3), _truth(4)
        ab = float(metrics.emd(jnp.asarray(a), jnp.asarray(b)))
        ba = float(metrics.emd(jnp.asarray(b), jnp.asarray(a)))
        full = float(metrics.emd(jnp.asarray(a), jnp.asarray(b), truth_support=None, iterations=200))
        assert ab == pytest.approx(ba, rel=0.02, abs=0.02)
        assert full == pytest.approx(_exact(a, b), rel=0.03, abs=0.03)


def test_emd_vmap_equals_loop():
    est = jnp.asarray(RNG.uniform(-0.2, 1, (4,) + SHAPE))
    true = jnp.asarray(np.stack([_truth(2) for _ in range(4)]))
    for solver in metrics.SOLVERS:
        batched = metrics.emd(est, true, solver=solver)
        vm = jax.vmap(functools.partial(metrics.emd, solver=solver))(est, true)
        loop = jnp.stack([metrics.emd(est[i], true[i], solver=solver) for i in range(4)])
        np.testing.assert_allclose(batched, loop, rtol=1e-5)
        np.testing.assert_allclose(vm, loop, rtol=1e-5)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"solver": "exact"}, "unknown EMD solver"),
        ({"solver": "dual", "truth_support": None}, "needs a truth_support"),
        ({"solver": "dual", "iterations": 0}, "iterations"),
        ({"epsilon": float("nan")}, "epsilon"),
        ({"epsilon": -1.0}, "epsilon"),
    ],
)
def test_emd_rejects_bad_settings(kwargs, match):
    t = jnp.asarray(_truth(2))
    with pytest.raises(ValueError, match=match):
        metrics.emd(t, t, **kwargs)


def test_emd_rejects_a_truth_without_mass_under_a_support():
    with pytest.raises(ValueError, match="no positive mass"):
        metrics.emd(jnp.asarray(_truth(2)), jnp.zeros(SHAPE))


def test_l1_l2():
    a = jnp.asarray(RNG.normal(size=(3, 5, 4)))
    b = jnp.asarray(RNG.normal(size=(3, 5, 4)))
    np.testing.assert_allclose(metrics.l1_error(a, b), np.abs(np.asarray(a - b)).sum((1, 2)), rtol=1e-6)
    np.testing.assert_allclose(
        metrics.l2_error(a, b), np.linalg.norm(np.asarray(a - b).reshape(3, -1), axis=1), rtol=1e-6
    )


def test_episode_score_by_hand():
    e = jnp.array([[4.0, 3.0, 2.0, 1.0, 7.0, 7.0], [2.0, 2.0, 2.0, 2.0, 2.0, 1.0]])
    # first: ends at t'=3 -> (4+3+2+1 + 1*(5-3)) / 4 = 3.0 ; second: runs to T_max=5 -> (11)/2
    got = metrics.episode_score(e, jnp.array([3, 5]), 5)
    np.testing.assert_allclose(got, [12.0 / 4.0, 11.0 / 2.0])
    # constant error never improving scores T_max + 1
    assert float(metrics.episode_score(jnp.ones(11), 10, 10)) == 11.0


def test_paired_comparison_exact_cases():
    """a = c b exactly: the ratio is c with no error, the difference (c - 1) mean(b) with |c - 1| se(b);
    non-finite episodes are dropped from both and counted; mismatched inputs are refused."""
    b = np.random.default_rng(1).gamma(4.0, 8.0, 300)
    p = metrics.paired(1.25 * b, b)
    np.testing.assert_allclose(p["ratio"]["mean"], 1.25, rtol=1e-12)
    assert p["ratio"]["se"] < 1e-12
    np.testing.assert_allclose(p["difference"]["mean"], 0.25 * b.mean(), rtol=1e-12)
    np.testing.assert_allclose(p["difference"]["se"], 0.25 * b.std(ddof=1) / np.sqrt(b.size), rtol=1e-12)
    assert (p["episodes"], p["excluded"]) == (300, 0)
    a = 1.25 * b
    a[3], b2 = np.nan, b.copy()
    b2[7] = np.inf
    q = metrics.paired(a, b2)
    assert (q["episodes"], q["excluded"]) == (298, 2)
    keep = np.ones(300, bool)
    keep[[3, 7]] = False
    np.testing.assert_allclose(q["difference"]["mean"], 0.25 * b[keep].mean(), rtol=1e-12)
    empty = metrics.paired([np.nan], [1.0])
    assert empty["episodes"] == 0 and np.isnan(empty["difference"]["mean"]) and np.isnan(empty["ratio"]["se"])
    with pytest.raises(ValueError, match="same length"):
        metrics.paired(b, b[:-1])
    with pytest.raises(ValueError, match="1-D"):
        metrics.paired(b.reshape(30, 10), b.reshape(30, 10))


def test_paired_standard_errors_are_the_sampling_spread():
    """Correlated scores b ~ N(30, 10²), a = 0.9 b + N(0, 2²) on n = 200 episodes, 3000 replicates: the
    paired difference's true standard error is √((0.1² 10² + 2²) / n) = 0.158 (the unpaired one would be
    √((9.06² + 10²) / n) ≈ 0.95) and the ratio's, to first order, √(2² / n) / 30 = 0.00471 (a - 0.9 b is
    the noise alone). The reported errors match these and the replicates' spread within a few per cent."""
    rng = np.random.default_rng(2)
    n, reps = 200, 3000
    b = rng.normal(30.0, 10.0, (reps, n))
    a = 0.9 * b + rng.normal(0.0, 2.0, (reps, n))
    out = [metrics.paired(x, y) for x, y in zip(a, b, strict=True)]
    diff = np.array([o["difference"]["mean"] for o in out])
    ratio = np.array([o["ratio"]["mean"] for o in out])
    se_diff = np.array([o["difference"]["se"] for o in out])
    se_ratio = np.array([o["ratio"]["se"] for o in out])
    np.testing.assert_allclose(np.sqrt(np.mean(se_diff**2)), np.sqrt(5.0 / n), rtol=0.02)
    np.testing.assert_allclose(np.sqrt(np.mean(se_ratio**2)), 2.0 / np.sqrt(n) / 30.0, rtol=0.03)
    np.testing.assert_allclose(diff.std(), np.sqrt(5.0 / n), rtol=0.05)  # a replicate spread, ±~1.3 %
    np.testing.assert_allclose(ratio.std(), 2.0 / np.sqrt(n) / 30.0, rtol=0.05)
    np.testing.assert_allclose(diff.mean(), -3.0, atol=4 * np.sqrt(5.0 / n / reps))
    np.testing.assert_allclose(ratio.mean(), 0.9, atol=4 * 2.0 / np.sqrt(n) / 30.0 / np.sqrt(reps) + 1e-4)
    unpaired = np.hypot(a.std(axis=1, ddof=1), b.std(axis=1, ddof=1)) / np.sqrt(n)
    assert np.all(unpaired > 4 * se_diff)


def test_scenario_matches_paper_ranges():
    cfg = scenario.ScenarioConfig()
    s = jax.vmap(scenario.sample, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(1), 512), cfg)
    n = np.asarray(s.n_sources)
    assert n.min() == 1 and n.max() == 5
    u = np.asarray(s.u)
    assert ((u > 0).sum((1, 2)) == n).all()  # distinct cells
    pos = u > 0
    assert not pos[:, :2].any() and not pos[:, -2:].any() and not pos[:, :, :2].any() and not pos[:, :, -2:].any()
    vals = u[pos]
    assert vals.min() >= 0.1 and vals.max() <= 1.0
    w = np.asarray(s.wind)
    assert np.abs(w).max() <= 1.0 and np.abs(w).max() > 0.9
    st = np.asarray(s.start)
    assert st.min() == 0 and st[:, 0].max() == 13 and st[:, 1].max() == 13
    # the true field solves the forward model
    np.testing.assert_allclose(s.f[7], forward.solve(s.u[7], s.wind[7]), rtol=1e-5, atol=1e-7)
    # source cells agree with the map
    for i in range(5):
        cells = np.asarray(s.source_cells[i, : n[i]])
        assert np.all(u[i, cells[:, 0], cells[:, 1]] > 0)


def test_scenario_is_deterministic_in_key():
    a = scenario.sample(jax.random.PRNGKey(3))
    b = scenario.sample(jax.random.PRNGKey(3))
    c = scenario.sample(jax.random.PRNGKey(4))
    np.testing.assert_array_equal(a.u, b.u)
    assert not np.array_equal(np.asarray(a.u), np.asarray(c.u))


def test_random_walk_stays_on_grid_and_moves_one_cell():
    path = np.asarray(scenario.random_walk(jax.random.PRNGKey(0), jnp.array([0, 13]), 500, (14, 14)))
    assert path.shape == (500, 2) and tuple(path[0]) == (0, 13)
    assert path.min() >= 0 and path.max() <= 13
    assert (np.abs(np.diff(path, axis=0)).sum(1) == 1).all()
