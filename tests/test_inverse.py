"""SBL inverse model against the dense joint oracle (docs/model.md §5a), incremental == one-shot, recovery."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import inverse
from gsljax.inverse import banded
from gsljax.physics import forward
from tests.helpers import CONSTANT_NOISE, dense_incremental, dense_posterior, dense_sbl, random_batch, rel_err

FIELDS = ("f_mean", "f_var", "u_mean", "u_var", "gamma")


def _log(rng, shape, t, revisits=True):
    nx, ny = shape
    cells = np.stack([rng.integers(0, nx, t), rng.integers(0, ny, t)], -1)
    if revisits:
        cells[t // 2] = cells[0]  # at least one revisit
    return cells, rng.uniform(0, 1, t)


@functools.partial(jax.jit, static_argnames="shape")
def _gaussian_posterior(cells, vals, wind, gamma, tau_s, tau_m, shape):
    """The banded Gaussian posterior (gsljax.inverse.banded) for fixed γ with traced precisions: one compile per
    grid."""
    coef = forward.stencil(wind, shape)
    hit = jax.nn.one_hot(cells[:, 0] * shape[1] + cells[:, 1], shape[0] * shape[1])
    counts, sums = hit.sum(0).reshape(shape), (hit * vals[:, None]).sum(0).reshape(shape)
    return banded.sbl_iteration(coef, counts, sums, gamma, tau_s, tau_m, inverse.SBLConfig.overrelax)


@pytest.mark.parametrize("shape", [(5, 4), (1, 3), (2, 2), (3, 1), (6, 7)])
def test_gaussian_posterior_matches_dense_oracle(shape):
    for tau_s, tau_m in [(1.0, 10.0), (10.0, 100.0), (100.0, 1e4)]:
        rng = np.random.default_rng(hash((shape, tau_s)) % 2**32)
        cells, vals = _log(rng, shape, 9)
        wind = rng.uniform(-1.5, 1.5, 2)
        gamma = rng.uniform(0.01, 2.0, shape)
        post = _gaussian_posterior(
            jnp.asarray(cells),
            jnp.asarray(vals, jnp.float32),
            jnp.asarray(wind, jnp.float32),
            jnp.asarray(gamma, jnp.float32),
            tau_s,
            tau_m,
            shape,
        )
        ref = dense_posterior(cells, vals, wind, shape, gamma, tau_s, tau_m)
        for k in FIELDS:
            assert rel_err(getattr(post, k), ref[k]) < 2e-4, (tau_s, k)
    # The public one-shot route, once: estimate with one iteration is the same posterior.
    cfg = inverse.SBLConfig(
        **CONSTANT_NOISE,
        tau_s=tau_s,
        tau_m=tau_m,
        iterations=1,
    )
    one = inverse.estimate(
        jnp.asarray(cells), jnp.asarray(vals), jnp.asarray(wind), shape, config=cfg, gamma=gamma, scale=1.0
    )
    for k in FIELDS:
        assert rel_err(getattr(one, k), ref[k]) < 2e-4, k


@pytest.mark.parametrize("boundary", [{"x_lo": "neumann"}, {"y_lo": "wall", "y_hi": "wall"}])
def test_oracle_with_walls_and_mask(boundary):
    rng = np.random.default_rng(3)
    shape = (6, 5)
    cells, vals = _log(rng, shape, 12)
    mask = rng.uniform(size=12) < 0.7
    vals_in = np.where(mask, vals, np.nan)  # masked slots may hold garbage
    wind = np.array([0.4, -0.6])
    cfg = inverse.SBLConfig(
        **CONSTANT_NOISE,
        tau_s=10.0,
        tau_m=50.0,
        gamma0=0.5,
        iterations=4,
    )
    post = inverse.estimate(
        jnp.asarray(cells),
        jnp.asarray(vals_in),
        jnp.asarray(wind),
        shape,
        mask=jnp.asarray(mask),
        config=cfg,
        boundary=boundary,
    )
    # The default unit: the largest |o| of the unmasked measurements (docs/model.md §5f).
    ref = dense_sbl(cells, vals, wind, shape, 0.5, 10.0, 50.0, 4, boundary=boundary, mask=mask, scale="auto")
    for k in FIELDS:
        assert rel_err(getattr(post, k), ref[k]) < 1e-3, k


@pytest.mark.parametrize("iterations", [1, 3, 8])
def test_iterations_match_dense_sbl(iterations):
    rng = np.random.default_rng(iterations)
    shape = (5, 6)
    cells, vals = _log(rng, shape, 15)
    wind = np.array([-0.7, 0.3])
    cfg = inverse.SBLConfig(
        **CONSTANT_NOISE,
        tau_s=20.0,
        tau_m=200.0,
        gamma0=1.0,
        iterations=iterations,
    )
    post = inverse.estimate(jnp.asarray(cells), jnp.asarray(vals * 30.0), jnp.asarray(wind), shape, config=cfg)
    ref = dense_sbl(cells, vals * 30.0, wind, shape, 1.0, 20.0, 200.0, iterations, scale="auto")
    for k in FIELDS:
        assert rel_err(getattr(post, k), ref[k]) < 2e-3, k


def test_no_measurements_is_the_prior():
    shape = (4, 5)
    wind = np.array([0.5, 0.5])
    cfg = inverse.SBLConfig(
        **CONSTANT_NOISE,
        tau_s=5.0,
        gamma0=1.0,
        iterations=1,
    )
    post = inverse.estimate(jnp.zeros((0, 2), jnp.int32), jnp.zeros((0,)), jnp.asarray(wind), shape, config=cfg)
    a = forward.operator_dense(wind, shape)
    # Prior: A f = u + r, u ~ N(0, γ0 I), r ~ N(0, I/τs)  =>  Cov f = A⁻¹ (γ0 + 1/τs) A⁻ᵀ.
    cov = np.linalg.inv(a) @ np.linalg.inv(a).T * (1.0 + 1 / 5.0)
    np.testing.assert_allclose(np.asarray(post.f_var).ravel(), np.diag(cov), rtol=1e-4)
    assert float(jnp.abs(post.f_mean).max()) == 0.0


# The incremental tests share one grid and config, so they share the compiled update (single and vmapped).
INC_SHAPE = (5, 6)
INC = inverse.SBLConfig(
    **CONSTANT_NOISE,
    tau_s=30.0,
    tau_m=300.0,
    prior_every=3,
)


def test_incremental_equals_one_shot():
    rng = np.random.default_rng(7)
    shape = INC_SHAPE
    cfg = INC
    wind = jnp.array([0.8, -0.2])
    cells, vals = _log(rng, shape, 11)
    state = inverse.init(wind, shape, config=cfg, scale=1.0)
    gamma_used = np.asarray(state.gamma)
    for t in range(11):
        state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
        ref = dense_posterior(cells[: t + 1], vals[: t + 1], np.asarray(wind), shape, gamma_used, 30.0, 300.0)
        post = inverse.posterior(state)
        for k in ("f_mean", "f_var", "u_mean", "u_var"):
            assert rel_err(getattr(post, k), ref[k]) < 1e-3, (t, k)
        if (t + 1) % 3 == 0:
            np.testing.assert_allclose(state.gamma, ref["gamma"], rtol=2e-3, atol=1e-7)
            gamma_used = np.asarray(state.gamma)
        else:
            np.testing.assert_array_equal(state.gamma, gamma_used)
    # And the one-shot estimate from the same γ reproduces the incremental posterior.
    one_cfg = inverse.SBLConfig(
        **CONSTANT_NOISE,
        tau_s=30.0,
        tau_m=300.0,
        iterations=1,
    )
    one = inverse.estimate(
        jnp.asarray(cells), jnp.asarray(vals), wind, shape, config=one_cfg, gamma=jnp.asarray(gamma_used), scale=1.0
    )
    np.testing.assert_allclose(one.f_mean, inverse.posterior(state).f_mean, rtol=1e-4, atol=1e-6)


def test_invalid_update_leaves_state():
    state = inverse.init(jnp.array([0.1, 0.2]), INC_SHAPE, config=INC)
    new = inverse.update(state, jnp.array([1, 1]), 0.5, valid=False)
    np.testing.assert_array_equal(new.counts, state.counts)
    assert int(new.n_updates) == 0


def test_planted_sources_recovered_with_full_coverage():
    # Every cell measured without noise: the SBL source map puts its mass on the planted cells.
    rng = np.random.default_rng(11)
    shape = (14, 14)
    for trial in range(3):
        u = np.zeros(shape)
        planted = [(int(rng.integers(2, 12)), int(rng.integers(2, 12))) for _ in range(3)]
        for x, y in planted:
            u[x, y] = rng.uniform(0.3, 1.0)
        wind = rng.uniform(-1, 1, 2)
        f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(wind)))
        cells = np.array([[x, y] for x in range(14) for y in range(14)])
        post = inverse.estimate(jnp.asarray(cells), jnp.asarray(f[cells[:, 0], cells[:, 1]]), jnp.asarray(wind), shape)
        est = np.asarray(post.u_mean)
        mass = np.maximum(est, 0)
        on_sources = sum(mass[x, y] for x, y in set(planted))
        assert on_sources / mass.sum() > 0.9, trial
        np.testing.assert_allclose(np.asarray(post.f_mean), f, atol=0.02 * f.max())


def test_vmap_equals_loop_and_batching():
    rng = np.random.default_rng(5)
    shape = (5, 5)
    b = 4
    cells = np.stack([_log(rng, shape, 8)[0] for _ in range(b)])
    vals = rng.uniform(0, 1, (b, 8))
    winds = rng.uniform(-1, 1, (b, 2))
    cfg = inverse.SBLConfig(**CONSTANT_NOISE, iterations=3)
    batched = inverse.estimate(jnp.asarray(cells), jnp.asarray(vals), jnp.asarray(winds), shape, config=cfg)
    vm = jax.vmap(lambda c, v, w: inverse.estimate(c, v, w, shape, config=cfg))(
        jnp.asarray(cells), jnp.asarray(vals), jnp.asarray(winds)
    )
    for i in range(b):
        one = inverse.estimate(jnp.asarray(cells[i]), jnp.asarray(vals[i]), jnp.asarray(winds[i]), shape, config=cfg)
        for k in FIELDS:
            np.testing.assert_allclose(getattr(batched, k)[i], getattr(one, k), rtol=1e-4, atol=1e-6)
            np.testing.assert_allclose(getattr(vm, k)[i], getattr(one, k), rtol=1e-4, atol=1e-6)
    # The incremental model under vmap == loop: test_vmapped_updates_with_mixed_phases_equal_loop.


def test_float64_agrees_with_oracle_tightly():
    rng = np.random.default_rng(9)
    shape = (5, 6)
    cells, vals = _log(rng, shape, 10)
    wind = np.array([1.2, -0.8])
    gamma = rng.uniform(0.01, 1.0, shape)
    with jax.enable_x64(True):
        post = inverse.estimate(
            jnp.asarray(cells),
            jnp.asarray(vals, jnp.float64),
            jnp.asarray(wind, jnp.float64),
            shape,
            config=inverse.SBLConfig(
                **CONSTANT_NOISE,
                tau_s=100.0,
                tau_m=1e4,
                iterations=1,
            ),
            gamma=jnp.asarray(gamma, jnp.float64),
            scale=1.0,
        )
        assert post.f_mean.dtype == jnp.float64
    ref = dense_posterior(cells, vals, wind, shape, gamma, 100.0, 1e4)
    for k in FIELDS:
        assert rel_err(getattr(post, k), ref[k]) < 1e-9, k


def test_rank_one_updates_match_dense_schedule_default_config():
    # Default (float32-stressing) hyperparameters on the paper's grid: a 40-step walk with revisits.
    # Between γ refreshes the posterior is a Sherman-Morrison update of the last factorisation.
    rng = np.random.default_rng(3)
    shape = (14, 14)
    cfg = inverse.SBLConfig(**CONSTANT_NOISE)
    wind = np.array([0.7, -0.4])
    pos, cells = np.array([7, 7]), []
    for _ in range(40):
        cells.append(pos.copy())
        pos = np.clip(pos + [(1, 0), (-1, 0), (0, 1), (0, -1)][rng.integers(4)], 0, 13)
    cells = np.array(cells)
    u = np.zeros(shape)
    u[4, 9], u[10, 3] = 0.8, 0.5
    f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(wind)))
    vals = f[cells[:, 0], cells[:, 1]]
    refs = dense_incremental(cells, vals, wind, shape, cfg.gamma0, cfg.tau_s, cfg.tau_m, cfg.prior_every)
    state = inverse.init(jnp.asarray(wind), shape, config=cfg, scale=1.0)  # the paper's units
    chain = []
    for t in range(40):
        state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
        chain.append(int(state.chain_len))
        for k in ("f_mean", "f_var", "u_mean", "u_var"):  # float32 round-off: 2.2e-4 on an AMD EPYC, < 2e-4 on Intel
            assert rel_err(getattr(state.post, k), refs[t][k]) < 5e-4, (t, k)
    # One refactorisation per γ refresh, rank-one updates in between.
    assert chain[:7] == [t % cfg.prior_every for t in range(7)]


def test_vmapped_updates_with_mixed_phases_equal_loop():
    # Scenarios skip measurements at random, so within the batch some are due for a refactorisation
    # and others take a rank-one update on the same call (the where_apply batching rule).
    rng = np.random.default_rng(8)
    shape = INC_SHAPE
    b, steps = 7, 14
    cfg = INC
    winds, cells, vals, valid = random_batch(rng, b, steps, shape)
    states = jax.vmap(lambda w: inverse.init(w, shape, config=cfg))(jnp.asarray(winds))
    upd = jax.jit(jax.vmap(inverse.update_unchecked))
    mixed = 0
    for t in range(steps):
        mixed += len(set(np.asarray(states.stale)[valid[:, t]].tolist())) > 1
        states = upd(states, jnp.asarray(cells[:, t]), jnp.asarray(vals[:, t]), jnp.asarray(valid[:, t]))
    assert mixed >= 3
    for i in range(b):
        s = inverse.init(jnp.asarray(winds[i]), shape, config=cfg)
        for t in range(steps):
            s = inverse.update(s, jnp.asarray(cells[i, t]), vals[i, t], valid=bool(valid[i, t]))
        for k in FIELDS:
            np.testing.assert_allclose(getattr(states.post, k)[i], getattr(s.post, k), rtol=2e-4, atol=1e-6)
        assert int(states.n_updates[i]) == int(valid[i].sum())


def test_float32_refuses_grids_it_cannot_solve_and_float64_solves_them():
    """Beyond FLOAT32_MAX_SIDE the float32 factorisation goes wrong (NaN at 20 × 20): a clear error
    instead, and the same code in float64 matches the dense oracle there."""
    shape = (20, 20)
    rng = np.random.default_rng(3)
    u = np.zeros(shape)
    u[5, 7], u[13, 12] = 0.8, 0.4
    wind = np.array([0.6, -0.4])
    f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(wind)), np.float64)
    cells = np.stack([rng.integers(0, 20, 60), rng.integers(0, 20, 60)], -1)
    vals = f[cells[:, 0], cells[:, 1]]
    with pytest.raises(ValueError, match="JAX_ENABLE_X64"):
        inverse.estimate(jnp.asarray(cells), jnp.asarray(vals, jnp.float32), jnp.asarray(wind, jnp.float32), shape)
    with pytest.raises(ValueError, match="JAX_ENABLE_X64"):
        inverse.init(jnp.asarray(wind, jnp.float32), shape)
    cfg = inverse.SBLConfig(**CONSTANT_NOISE, iterations=6)
    with jax.enable_x64(True):
        post = inverse.estimate(
            jnp.asarray(cells), jnp.asarray(vals, jnp.float64), jnp.asarray(wind, jnp.float64), shape, config=cfg
        )
        assert post.f_mean.dtype == jnp.float64
    ref = dense_sbl(cells, vals, wind, shape, cfg.gamma0, cfg.tau_s, cfg.tau_m, cfg.iterations, scale="auto")
    for k in FIELDS:
        assert rel_err(getattr(post, k), ref[k]) < 1e-6, (k, rel_err(getattr(post, k), ref[k]))


def test_incremental_with_the_data_scale_matches_dense_schedule():
    # The default unit follows the data: the largest |o| so far. Values that grow by orders of
    # magnitude along the walk (far from a source, then at it) raise the unit many times, between and
    # at γ refreshes; each posterior must be the dense oracle's for that step's unit (tests/helpers.py).
    rng = np.random.default_rng(21)
    shape = INC_SHAPE
    cfg = INC
    wind = np.array([0.5, -0.3])
    cells, _ = _log(rng, shape, 12)
    vals = np.geomspace(1e-3, 40.0, 12) * rng.uniform(0.5, 1.0, 12)
    vals[[2, 7]] = 0.0, vals[5] / 2  # a zero and a value below the running maximum
    refs = dense_incremental(cells, vals, wind, shape, cfg.gamma0, cfg.tau_s, cfg.tau_m, cfg.prior_every, scale="auto")
    state = inverse.init(jnp.asarray(wind), shape, config=cfg)
    for t in range(12):
        state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
        np.testing.assert_allclose(float(state.scale), np.abs(vals[: t + 1]).max(), rtol=1e-6)
        for k in ("f_mean", "f_var", "u_mean", "u_var"):
            assert rel_err(getattr(state.post, k), refs[t][k]) < 1e-3, (t, k)
