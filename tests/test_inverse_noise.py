"""A learnt measurement precision (SBLConfig.learn_tau_m, docs/model.md §5h) against the dense oracle's EM,
the noise level it recovers, and the environment with it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from gsljax import inverse, policies
from gsljax.env import EnvConfig, GasSourceEnv
from gsljax.physics import forward, scenario
from tests.helpers import CONSTANT_NOISE, dense_incremental, dense_sbl, rel_err

FIELDS = ("f_mean", "f_var", "u_mean", "u_var", "gamma")


def _noisy_log(rng, shape, t, sigma, wind):
    """A random log with revisits of a two-source field plus Gaussian noise of std ``sigma``."""
    nx, ny = shape
    u = np.zeros(shape)
    u[1, 2], u[nx - 2, ny - 2] = 1.0, 0.6
    f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(wind)), np.float64)
    cells = np.stack([rng.integers(0, nx, t), rng.integers(0, ny, t)], -1)
    cells[t // 2 :: 3] = cells[: len(cells[t // 2 :: 3])]  # revisits
    return cells, f[cells[:, 0], cells[:, 1]] + sigma * rng.normal(size=t), f


def test_one_shot_learnt_precision_matches_the_dense_em():
    rng = np.random.default_rng(0)
    shape, wind = (5, 6), np.array([0.6, -0.3])
    cells, vals, _ = _noisy_log(rng, shape, 24, 0.05, wind)
    vals = vals * 30.0  # the data's own unit: the precision is learnt in it
    cfg = inverse.SBLConfig(
        **CONSTANT_NOISE,
        tau_s=20.0,
        tau_m=1e4,
        gamma0=1.0,
        iterations=6,
        learn_tau_m=True,
    )
    post = inverse.estimate(jnp.asarray(cells), jnp.asarray(vals), jnp.asarray(wind), shape, config=cfg)
    ref = dense_sbl(cells, vals, wind, shape, 1.0, 20.0, 1e4, 6, scale="auto", learn_tau_m=True)
    for k in FIELDS:
        assert rel_err(getattr(post, k), ref[k]) < 3e-3, k
    s = np.abs(vals).max()
    np.testing.assert_allclose(float(post.tau_m), ref["tau_m"], rtol=3e-3)
    assert float(post.tau_m) * s**2 < 1e3  # learnt: far below the cap of 1e4 (normalised)
    # off (the default): the configured precision in the measurements' units, and another posterior
    off = inverse.estimate(
        jnp.asarray(cells),
        jnp.asarray(vals),
        jnp.asarray(wind),
        shape,
        config=dataclasses.replace(cfg, learn_tau_m=False),
    )
    np.testing.assert_allclose(float(off.tau_m), 1e4 / s**2, rtol=1e-6)
    assert rel_err(off.f_mean, post.f_mean) > 1e-2


def test_the_learnt_noise_level_is_the_sensors():
    """Every cell of an 8 × 8 grid read 5 times with noise of std σ (5 % of the top reading), 8 logs at once:
    the learnt ``1/√τm`` is σ to 15 % in each (320 readings: a sample std's own spread is 4 %) and to 6 %
    on average (EM's estimate runs ~3 % low: the fit absorbs some noise), and ``f̂`` beats the fixed
    τm's, which trusts the readings 25 times too much."""
    rng = np.random.default_rng(1)
    shape, wind = (8, 8), np.array([0.5, 0.2])
    nx, ny = shape
    grid = np.array([[x, y] for x in range(nx) for y in range(ny)] * 5)
    u = np.zeros(shape)
    u[2, 3] = 1.0
    f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(wind)), np.float64)
    sigma = 0.05 * f.max()
    vals = f[grid[:, 0], grid[:, 1]][None] + sigma * rng.normal(size=(8, len(grid)))
    cfg = inverse.SBLConfig(**CONSTANT_NOISE, learn_tau_m=True)
    cells = jnp.broadcast_to(jnp.asarray(grid), (8,) + grid.shape)
    post = inverse.estimate(cells, jnp.asarray(vals), jnp.asarray(wind), shape, config=cfg, scale=1.0)
    std = 1.0 / np.sqrt(np.asarray(post.tau_m))
    np.testing.assert_allclose(std, sigma, rtol=0.15)
    np.testing.assert_allclose(std.mean(), sigma, rtol=0.06)
    constant = inverse.SBLConfig(**CONSTANT_NOISE)
    fixed = inverse.estimate(cells, jnp.asarray(vals), jnp.asarray(wind), shape, config=constant, scale=1.0)
    err = lambda p: np.abs(np.asarray(p.f_mean) - f).mean()  # noqa: E731
    assert err(post) < 0.8 * err(fixed)


def test_incremental_learnt_precision_matches_the_dense_schedule_and_vmaps():
    rng = np.random.default_rng(2)
    shape, wind = (5, 4), np.array([-0.4, 0.5])
    cfg = inverse.SBLConfig(
        **CONSTANT_NOISE,
        tau_s=20.0,
        tau_m=1e4,
        gamma0=1.0,
        prior_every=3,
        learn_tau_m=True,
    )
    logs = [_noisy_log(rng, shape, 13, 0.08, wind)[:2] for _ in range(2)]
    refs = [dense_incremental(c, v, wind, shape, 1.0, 20.0, 1e4, 3, scale="auto", learn_tau_m=True) for c, v in logs]
    state = inverse.init(jnp.asarray(np.stack([wind, wind])), shape, config=cfg)  # a batch of two
    for t in range(13):
        cells = jnp.asarray(np.stack([c[t] for c, _ in logs]))
        state = inverse.update(state, cells, jnp.asarray([v[t] for _, v in logs]))
        for b in range(2):
            post = jax.tree.map(lambda x, b=b: x[b], state.post)
            for k in ("f_mean", "f_var", "u_mean", "u_var"):
                assert rel_err(getattr(post, k), refs[b][t][k]) < 2e-3, (t, b, k)
            np.testing.assert_allclose(float(post.tau_m), refs[b][t]["tau_m"], rtol=2e-3, err_msg=f"{t} {b}")
    s = max(np.abs(v).max() for _, v in logs)
    assert float(state.post.tau_m.max()) * s**2 < 1e4  # it moved off the cap
    # the batch row == the scenario alone
    alone = inverse.init(jnp.asarray(wind), shape, config=cfg)
    for t in range(13):
        alone = inverse.update(alone, jnp.asarray(logs[1][0][t]), logs[1][1][t])
    np.testing.assert_allclose(alone.post.f_mean, state.post.f_mean[1], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(alone.post.tau_m, state.post.tau_m[1], rtol=1e-5)


def test_the_environment_learns_its_sensors_noise():
    """With measurement noise of std σ, the environment's model (learn_tau_m) ends its episodes believing a
    noise std near σ (in the model's unit, the strongest source's: σ = 0.05·conc_scale); with noise-free
    readings it stays near the cap. The noise is the params' (traced), so both runs share one program; the
    truth's sensor adds the same noise (test_truth.py)."""
    base = EnvConfig(scenario.ScenarioConfig(shape=(8, 8), border=1, max_sources=2), t_max=60, observation="compact")
    env = GasSourceEnv(
        dataclasses.replace(
            base,
            inverse=dataclasses.replace(
                base.inverse,
                learn_tau_m=True,
                **CONSTANT_NOISE,
            ),
        )
    )

    @jax.jit
    def final_tau(params):
        def episode(key):
            obs, state = env.reset(key, params)

            def step(carry, k):
                state = carry
                # a random walk kept inside the grid: moves off it are replaced by their opposite
                a = jax.random.randint(k, (), 0, 4)
                a = jnp.where(policies.neighbours(state.pos, env.config.scenario.shape)[1][a], a, a ^ 1)
                _, state, _, _, _, _ = env.step(k, state, a, params)
                return state, None

            state, _ = jax.lax.scan(step, state, jax.random.split(key, 59))
            return state.sbl.tau

        return jax.vmap(episode)(jax.random.split(jax.random.PRNGKey(0), 16))

    sigma = 0.05 * base.conc_scale
    params = env.default_params
    std = 1.0 / np.sqrt(np.asarray(final_tau(params.replace(noise_std=jnp.float32(sigma)))))
    np.testing.assert_allclose(np.median(std), sigma, rtol=0.25)
    assert np.all(np.asarray(final_tau(params.replace(noise_std=jnp.float32(0.0)))) > 100)  # no noise: ~1e4
