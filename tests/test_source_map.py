"""The source map an estimate reports and is scored by (gsljax.inverse.maps, docs/model.md §5j): against the
dense float64 posterior, its invariants, vmap against a loop, and where it is used (the sources reward, the
evaluator's scores, the replay and the mission)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import inverse, metrics
from gsljax.env import rewards
from gsljax.inverse.maps import source_map
from tests.helpers import CONSTANT_NOISE, dense_incremental

SHAPE = (6, 6)


def _noisy_walk(seed, steps):
    """A random walk's cells and readings of a two-source field plus noise (the oracle's own forward model)."""
    rng = np.random.default_rng(seed)
    pos, cells = np.array([3, 3]), []
    for _ in range(steps):
        cells.append(pos.copy())
        step = [(1, 0), (-1, 0), (0, 1), (0, -1)][rng.integers(4)]
        pos = np.clip(pos + step, 0, np.array(SHAPE) - 1)
    cells = np.array(cells)
    return cells, 0.3 + 0.7 * rng.uniform(0, 1, steps) ** 2 + 0.05 * rng.standard_normal(steps)


def _by_hand(u, var, k):
    """The map of §5j from a dense posterior: ``u`` where ``u > k·sd``, else 0; none kept: ``max(u, 0)``."""
    kept = np.where(u > k * np.sqrt(np.maximum(var, 0.0)), u, 0.0)
    return kept if np.any(kept > 0) else np.maximum(u, 0.0)


@pytest.mark.parametrize("k", [0.25, 1.0])
def test_source_map_of_the_incremental_posterior_matches_the_dense_oracle(k):
    cells, vals = _noisy_walk(0, 25)
    wind = np.array([0.5, -0.2])
    cfg = inverse.SBLConfig(
        **CONSTANT_NOISE,
        tau_s=30.0,
        tau_m=300.0,
        prior_every=3,
        significance=k,
    )
    ref = dense_incremental(cells, vals, wind, SHAPE, cfg.gamma0, cfg.tau_s, cfg.tau_m, 3, scale="auto")[-1]
    state = inverse.init(jnp.asarray(wind), SHAPE, config=cfg)
    for c, v in zip(cells, vals, strict=True):
        state = inverse.update(state, jnp.asarray(c), v)
    got = np.asarray(source_map(state.post.u_mean, state.post.u_var, k))
    want = _by_hand(ref["u_mean"], ref["u_var"], k)
    # Away from the threshold (float32 against float64) the two maps keep the same cells at the same rates.
    margin = np.abs(ref["u_mean"] - k * np.sqrt(ref["u_var"])) > 1e-3 * np.abs(ref["u_mean"]).max()
    assert margin.mean() > 0.9
    np.testing.assert_allclose(got[margin], want[margin], rtol=2e-3, atol=1e-4 * np.abs(want).max())
    # The test can fail: the map drops cells the mean's positive part keeps, and keeps some.
    positive = ref["u_mean"] > 0
    assert np.any(positive & (want == 0)) and np.any(want > 0)


def test_source_map_invariants():
    rng = np.random.default_rng(1)
    u, var = rng.standard_normal((3, 4, 5)), rng.uniform(0.1, 2.0, (3, 4, 5))
    u[2] = -np.abs(u[2]) + 0.01 * var[2] ** 0.5  # no cell significant: falls back to max(u, 0)
    for k in (0.0, 0.5, 2.0):
        got = np.asarray(source_map(u, var, k))
        for i in range(3):  # batched = one map at a time (the fallback is per map)
            np.testing.assert_allclose(got[i], _by_hand(u[i], var[i], k), rtol=1e-6)
            np.testing.assert_allclose(np.asarray(source_map(u[i], var[i], k)), got[i], rtol=1e-6)
        # Unit-free: rates times c, variances times c², the map times c.
        np.testing.assert_allclose(np.asarray(source_map(7.0 * u, 49.0 * var, k)), 7.0 * got, rtol=1e-5)
        assert np.all(got >= 0)
    np.testing.assert_allclose(np.asarray(source_map(u, var, 0.0)), np.maximum(u, 0.0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(source_map(u, var, 2.0))[2], np.maximum(u[2], 0.0))
    # Under jit and vmap, the same maps.
    jitted = jax.jit(jax.vmap(lambda a, b: source_map(a, b, 0.5)))(jnp.asarray(u), jnp.asarray(var))
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(source_map(u, var, 0.5)), rtol=1e-6)


@pytest.mark.parametrize("bad", [-0.1, 3.5, float("nan"), "x"])
def test_significance_is_checked(bad):
    with pytest.raises(ValueError, match="significance"):
        inverse.SBLConfig(**CONSTANT_NOISE, significance=bad)


def test_sources_reward_and_scores_use_the_source_map(small_env):
    # The sources reward's error and the evaluator's e_source are the EMD of the reported map, not the mean's.
    from gsljax.evaluation.rollout import _errors

    env = small_env
    _, state = env.reset(jax.random.PRNGKey(3))
    for t in range(12):
        _, state, *_ = env.step(jax.random.PRNGKey(t), state, jnp.asarray(t % 4))
    post, scen = state.sbl.post, state.scenario
    u, var = np.asarray(post.u_mean, np.float64), np.asarray(post.u_var, np.float64)
    k = float(np.clip(np.median((u / np.sqrt(var))[u > 0]), 0.05, 3.0))  # keeps about half the positive cells
    cfg = dataclasses.replace(env.config, inverse=dataclasses.replace(env.config.inverse, significance=k))
    u_map = _by_hand(u, var, k)
    assert np.any((u > 0) & (u_map == 0)) and np.any(u_map > 0)  # the map is not the mean's (could fail)
    want = float(metrics.emd(jnp.asarray(u_map, jnp.float32), scen.u))
    got, _ = _errors(state, metrics.SCORES, significance=k)
    assert abs(float(got) - want) < 1e-4 * max(want, 1.0)
    got = rewards.sources_error(scen, post, cfg)
    u32 = jnp.asarray(u_map, jnp.float32)
    want_dual = metrics.emd_unchecked(u32, scen.u, cfg.scenario.max_sources, cfg.emd)
    assert abs(float(got) - float(want_dual)) < 1e-5 * max(float(want_dual), 1.0)
    assert abs(float(want_dual) - float(rewards.sources_error(scen, post, env.config))) > 1e-3  # and it matters


def test_replay_and_mission_report_the_source_map(tmp_path):
    # The field's estimates carry the map (world units) and take their candidate sources from it.
    from gsljax.field import replay
    from gsljax.field.mission import Mission
    from gsljax.physics.world import Area

    rng = np.random.default_rng(5)
    pts, c = rng.uniform(0.5, 14.5, (30, 2)), rng.uniform(0.0, 2.0, 30) ** 2
    kw = dict(area=(15.0, 15.0), grid=(6, 6), wind=(0.3, 0.1), diffusivity=2.0)
    cfg = inverse.SBLConfig(**CONSTANT_NOISE, significance=0.5)
    m = Mission(**kw, config=cfg)
    for p, v in zip(pts, c, strict=True):
        m.observe(*p, v)
    rows = "\n".join(f"{i},{p[0]},{p[1]},{v}" for i, (p, v) in enumerate(zip(pts, c, strict=True)))
    (tmp_path / "log.csv").write_text("t,x,y,value\n" + rows + "\n")
    area = Area(15.0, 15.0, (6, 6))
    for est in (m.estimate(), replay.estimate(replay.read_log(tmp_path / "log.csv", area), area, (0.3, 0.1), 2.0, cfg)):
        want = _by_hand(est.u_mean, est.u_var, 0.5)  # rates and their variances in world units: unit-free
        np.testing.assert_allclose(est.source_map, want, rtol=1e-6, atol=1e-12)
        assert np.any((est.u_mean > 0) & (want == 0))
        assert est.sources and all(est.source_map[tuple(s["cell"])] > 0 for s in est.sources)
    np.testing.assert_allclose(m.source_map(), m.estimate().source_map)
