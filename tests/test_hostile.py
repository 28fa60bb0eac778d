"""Hostile inputs, kept (issue: reliability): the model at any measurement scale, no negative variances,
no silent NaN. Each case here failed before the fix it names; the oracles are the float64 dense model
(tests/helpers.py) and the model's exact invariances."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import inverse
from gsljax.inverse import banded
from gsljax.physics import forward, scenario
from tests.helpers import dense_incremental, dense_sbl, rel_err

FIELDS = ("f_mean", "f_var", "u_mean", "u_var", "gamma")
# Units from 1e-6 to 1e6, including ones that are not powers of two (those scale floats exactly).
SCALES = (1e-6, 3.7e-4, 1.0, 71.0, 1e6)
SHAPE = (8, 7)


def _walk(seed, shape, steps):
    """A paper scenario measured along a random walk (values in the simulator's units, max ~0.5)."""
    cfg = scenario.ScenarioConfig(shape=shape, border=1)
    s = scenario.sample(jax.random.PRNGKey(seed), cfg)
    cells = scenario.random_walk(jax.random.PRNGKey(seed + 1), s.start, steps, shape)
    return cells, s.f[cells[:, 0], cells[:, 1]], s.wind


def _power(post, c):
    """The posterior an equivariant model gives for ``o / c``: means / c, variances and γ / c²."""
    return {k: getattr(post, k) / (c if k.endswith("mean") else c**2) for k in FIELDS}


def test_one_shot_estimate_is_equivariant_to_the_measurement_unit():
    cells, vals, wind = _walk(0, SHAPE, 60)
    ref = inverse.estimate(cells, vals, wind, SHAPE)
    batch = inverse.estimate(  # every unit at once: one compiled program
        jnp.broadcast_to(cells, (len(SCALES),) + cells.shape),
        jnp.asarray(SCALES, jnp.float32)[:, None] * vals,
        wind,
        SHAPE,
    )
    for i, c in enumerate(SCALES):
        got = _power(jax.tree.map(lambda a, i=i: a[i], batch), c)
        for k in FIELDS:
            # float32 round-off through 30 iterations: up to 1.3e-5 (u_var at c = 1e-6) on some x86 CPUs
            # (2026-12-18), 1.1e-5 with XLA's default flags, below 1e-5 on others
            assert rel_err(got[k], getattr(ref, k)) < 6e-5, (c, k)  # 3.2e-5 with the over-relaxed γ (§5d)


def test_incremental_model_is_equivariant_to_the_measurement_unit():
    cells, vals, wind = _walk(2, SHAPE, 15)
    scales = jnp.asarray(SCALES, jnp.float32)
    states = inverse.init(jnp.broadcast_to(wind, (len(SCALES), 2)), SHAPE)
    # The environment's route: a fixed unit that scales with the data (its strongest source) is the same.
    fixed = inverse.init(jnp.broadcast_to(wind, (len(SCALES), 2)), SHAPE, scale=0.8 * scales)
    for t in range(15):  # three γ refreshes
        states = inverse.update(states, jnp.broadcast_to(cells[t], (len(SCALES), 2)), scales * vals[t])
        fixed = inverse.update(fixed, jnp.broadcast_to(cells[t], (len(SCALES), 2)), scales * vals[t])
    i1 = SCALES.index(1.0)
    for post in (states.post, fixed.post):
        ref = jax.tree.map(lambda a: a[i1], post)
        for i, c in enumerate(SCALES):
            got = _power(jax.tree.map(lambda a, i=i: a[i], post), c)
            for k in FIELDS:
                assert rel_err(got[k], getattr(ref, k)) < 1e-4, (c, k)


@pytest.mark.parametrize("c", [1e-6, 1e6])
def test_scaled_measurements_match_the_float64_oracle(c):
    # Wind near the central scheme's limit, a wall, and a unit far from 1: float32 against float64 dense.
    rng = np.random.default_rng(4)
    shape = (6, 5)
    wind = np.array([1.9, -1.2])
    boundary = {"y_lo": "wall"}
    u = np.zeros(shape)
    u[2, 3], u[4, 1] = 0.9, 0.4
    f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(wind), boundary=boundary), np.float64)
    cells = np.stack([rng.integers(0, 6, 25), rng.integers(0, 5, 25)], -1)
    vals = c * f[cells[:, 0], cells[:, 1]]
    cfg = inverse.SBLConfig(iterations=5, prior_every=5)
    post = inverse.estimate(jnp.asarray(cells), jnp.asarray(vals, jnp.float32), jnp.asarray(wind), shape,
                            config=cfg, boundary=boundary)  # fmt: skip
    ref = dense_sbl(cells, vals, wind, shape, cfg.gamma0, cfg.tau_s, cfg.tau_m, 5, boundary=boundary, scale="auto")
    for k in FIELDS:
        assert rel_err(getattr(post, k), ref[k]) < 2e-3, k
    state = inverse.init(jnp.asarray(wind), shape, config=cfg, boundary=boundary)
    for t in range(len(cells)):
        state = inverse.update(state, jnp.asarray(cells[t]), vals[t])
    refs = dense_incremental(
        cells, vals, wind, shape, cfg.gamma0, cfg.tau_s, cfg.tau_m, 5, scale="auto", boundary=boundary
    )
    for k in ("f_mean", "f_var", "u_mean", "u_var"):
        assert rel_err(getattr(state.post, k), refs[-1][k]) < 2e-3, k


def test_many_measurements_of_a_large_value_in_one_cell_stay_finite():
    # Was: 200 measurements of 1e6 in one cell gave NaN in 81-90 % of the entries.
    cells = jnp.tile(jnp.array([[3, 3]]), (200, 1))
    wind = jnp.array([0.5, 0.3])
    post = inverse.estimate(cells, jnp.full(200, 1e6), wind, SHAPE)
    state = inverse.init(wind, SHAPE)
    upd = jax.jit(inverse.update_unchecked)
    for _ in range(200):
        state = upd(state, jnp.array([3, 3]), jnp.float32(1e6))
    for p in (post, state.post):
        for k in FIELDS:
            assert bool(jnp.all(jnp.isfinite(getattr(p, k)))), k
        assert float(p.f_var.min()) > 0
        np.testing.assert_allclose(float(p.f_mean[3, 3]), 1e6, rtol=1e-3)


@pytest.mark.slow
def test_variances_are_never_negative_and_respect_their_floor():
    # Was: negative Var(f) from float32 round-off in the rank-one downdates (-3.6e-4 on 15 x 15 within 40
    # steps of these walks; -8e-5 at 14 x 14 elsewhere). Var(f_c) >= 1/Q_cc exactly (the variance given
    # every other cell), Var(u_c) >= γ_c/(1 + τs γ_c); checked after every measurement.
    n, steps, shape = 64, 40, (15, 15)
    tau_s = inverse.SBLConfig().tau_s
    cfg_s = scenario.ScenarioConfig(shape=shape)
    scen = jax.vmap(scenario.sample, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(5), n), cfg_s)
    walks = jax.vmap(scenario.random_walk, in_axes=(0, 0, None, None))(
        jax.random.split(jax.random.PRNGKey(6), n), scen.start, steps, shape
    )
    vals = scen.f[jnp.arange(n)[:, None], walks[..., 0], walks[..., 1]]

    def floors_hold(p, unit):
        g = p.gamma / unit[:, None, None] ** 2  # the γ of the unit-scaled model
        var_u = p.u_var / unit[:, None, None] ** 2
        return float(p.f_var.min()) > 0 and bool(jnp.all(var_u >= 0.999 * g / (1 + tau_s * g)))

    assert floors_hold(inverse.estimate(walks, vals, scen.wind, shape), jax.vmap(banded.data_scale)(vals))
    state = inverse.init(scen.wind, shape, scale=1.0)
    step = jax.jit(jax.vmap(inverse.update_unchecked))
    for t in range(steps):
        state = step(state, walks[:, t], vals[:, t])
        assert floors_hold(state.post, jnp.ones(n)), t


@pytest.mark.parametrize("value", [1e20, 1e-20, 3e15])
def test_measurements_the_dtype_cannot_carry_are_refused(value):
    # Was: values >= ~1e20 gave all-NaN posteriors. Their variances (~value²) overflow float32; a log whose
    # largest value is below ~7e-16 would make a unit whose variances underflow.
    with pytest.raises(ValueError, match="outside what float32 can carry"):
        inverse.estimate(jnp.array([[1, 1]]), jnp.array([value]), jnp.zeros(2), SHAPE)
    with pytest.raises(ValueError, match="scale"):
        inverse.init(jnp.zeros(2), SHAPE, scale=value)
    if value > 1:
        with pytest.raises(ValueError, match="outside what float32 can carry"):
            inverse.update(inverse.init(jnp.zeros(2), SHAPE), jnp.array([1, 1]), value)
    lo, hi = banded.scale_range(jnp.float32)
    assert lo < 1e-15 and hi > 1e15  # the documented range covers 1e-6 .. 1e6 with room


def test_a_reading_of_almost_nothing_sets_no_unit():
    # Was (found by the soak of the data's unit): a first reading of 2e-20 far upwind became the unit, and
    # the variances (unit² = 4e-40) underflowed to 0. Such a value is kept, but does not set the unit.
    state = inverse.init(jnp.array([0.2, -1.9]), SHAPE)
    state = inverse.update(state, jnp.array([0, 6]), 2e-20)
    assert float(state.scale) == 0.0 and float(state.post.f_var.min()) > 0
    for t, v in enumerate((0.3, 0.7, 0.5)):
        state = inverse.update(state, jnp.array([3, t]), v)
    assert float(state.scale) == pytest.approx(0.7) and float(state.post.f_var.min()) > 0
    # The one-shot unit likewise: the largest value that can be a unit.
    assert float(banded.data_scale(jnp.array([2e-20, 0.3, 0.7, 0.5]))) == pytest.approx(0.7)
    assert float(banded.data_scale(jnp.array([2e-20, 0.0]))) == 1.0


def test_a_bad_scale_is_refused():
    for bad, msg in ((0.0, "> 0"), (-1.0, "> 0"), (float("nan"), "finite"), (jnp.ones(3), "broadcast")):
        with pytest.raises(ValueError, match=msg):
            inverse.estimate(jnp.array([[1, 1]]), jnp.array([0.5]), jnp.zeros(2), SHAPE, scale=bad)
    with pytest.raises(ValueError, match="fixed scale"):
        inverse.init(jnp.zeros(2), SHAPE, gamma=jnp.ones(SHAPE))


# --- The environment's inputs -------------------------------------------------------------------------


def test_env_refuses_bad_actions_outside_jit_and_flags_them_inside(small_env):
    env = small_env
    obs, state = env.reset(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    # Was: 4, 7, -1, 100 moved like 3, and 0.9 like 0.
    for bad in (4, 7, -1, 100, 0.9, True, "up", jnp.array([0, 1])[None] + 4):
        with pytest.raises(ValueError, match="action"):
            env.step(key, state, bad)
    a = env.step(key, state, 2)
    b = env.step(key, state, np.int64(2))
    c = env.step(key, state, 2.0)  # an integral float is the integer
    for other in (b, c):
        np.testing.assert_array_equal(other[1].pos, a[1].pos)
    assert not bool(a[5]["invalid_action"])
    # Inside jit the action cannot be checked: it is clamped into range and flagged.
    step = jax.jit(env.step)
    for bad, like in ((7, 3), (-1, 0)):
        _, s_bad, _, _, _, info = step(key, state, jnp.int32(bad))
        _, s_like, *_ = step(key, state, jnp.int32(like))
        assert bool(info["invalid_action"])
        np.testing.assert_array_equal(s_bad.pos, s_like.pos)


@pytest.mark.parametrize(
    "field, value, msg",
    [("noise_std", float("nan"), "finite"), ("noise_std", -0.1, ">= 0"), ("lower_bound", 0.0, "> 0"),
     ("mf_baseline", float("inf"), "finite"), ("leave_penalty", "x", "number"), ("fresh_bonus", -0.01, ">= 0")],
)  # fmt: skip
def test_env_params_are_validated(small_env, field, value, msg):
    from gsljax.env import EnvParams

    params = EnvParams().replace(**{field: value})
    _, state = small_env.reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=f"EnvParams.{field}.*{msg}"):
        small_env.reset(jax.random.PRNGKey(0), params)
    with pytest.raises(ValueError, match=f"EnvParams.{field}"):
        small_env.step(jax.random.PRNGKey(0), state, 0, params)
    with pytest.raises(ValueError, match="EnvParams"):
        small_env.step(jax.random.PRNGKey(0), state, 0, {"noise_std": 0.0})


# --- NaN never hides ----------------------------------------------------------------------------------


def test_the_emd_of_a_non_finite_estimate_is_nan_also_inside_jit():
    # Was: inside jit a NaN estimate scored as the uniform map (finite rewards and E_source).
    from gsljax import metrics

    true = jnp.zeros((2, 6, 6)).at[:, 2, 3].set(1.0)
    est = jnp.ones((2, 6, 6)).at[0, 1, 1].set(jnp.nan)
    for solver in ("sinkhorn", "dual"):
        opts = metrics.EMDOptions(solver)
        got = jax.jit(lambda e, t, o=opts: metrics.emd_unchecked(e, t, 5, o))(est, true)
        assert np.isnan(got[0]) and np.isfinite(got[1]), solver
        one = jax.jit(jax.vmap(lambda e, t, o=opts: metrics.emd_unchecked(e, t, 5, o)))(est, true)
        np.testing.assert_array_equal(np.isnan(one), [True, False])
    with pytest.raises(ValueError, match="u_est.*finite"):  # outside jit: a clear error first
        metrics.emd(est[0], true[0])


def test_episode_score_validates_its_inputs():
    from gsljax import metrics

    e = jnp.array([2.0, 1.0, 0.5, 9.0])
    with pytest.raises(ValueError, match="integers"):
        metrics.episode_score(e, 2.7, 4)  # was: 2.075
    with pytest.raises(ValueError, match="NaN or inf"):
        metrics.episode_score(e.at[1].set(jnp.nan), 2, 4)
    with pytest.raises(ValueError, match="NaN or inf"):
        metrics.episode_score(e.at[2].set(jnp.inf), 2, 4)
    with pytest.raises(ValueError, match="t_end.*shape"):
        metrics.episode_score(jnp.ones((3, 4)), jnp.array([1, 2]), 4)
    # Entries after t_end are ignored, NaN or not (the evaluator holds the last value; others may pad).
    assert float(metrics.episode_score(e.at[3].set(jnp.nan), 2, 4)) == pytest.approx(2.25)


def test_scores_count_non_finite_episodes_and_never_average_them_in():
    from gsljax.env import EnvConfig
    from gsljax.evaluation import scores

    rng = np.random.default_rng(0)
    e = rng.uniform(0.5, 2.0, (6, 5))
    roll = {"e_source": e.copy(), "e_con": e.copy(), "t_end": np.full(6, 4), "left_grid": np.zeros(6, bool),
            "nonfinite": np.array([False, True, False, False, False, False])}  # fmt: skip
    roll["e_source"][1, 3] = np.nan
    res = scores.summarise("x", roll, 4, 0, EnvConfig())
    assert res["nonfinite_episodes"] == 1
    assert np.isnan(res["E_source"]["mean"]) and np.isnan(res["E_con"]["mean"])
    ok = np.array([0, 2, 3, 4, 5])
    want = np.asarray(jax.vmap(lambda a: jnp.sum(a) / a[0])(jnp.asarray(e[ok])))
    assert res["E_source"]["finite_mean"] == pytest.approx(float(want.mean()), rel=1e-5)
    assert np.all(np.isfinite(res["per_step"]["e_source"]))


# --- Configs accept only what the model solves ----------------------------------------------------------


@pytest.mark.parametrize(
    "make, msg",
    [
        (lambda: scenario.ScenarioConfig(max_strength=float("inf")), r"max_strength: must be finite"),
        (lambda: scenario.ScenarioConfig(max_strength=2e12), r"max_strength: must be finite and <= 1e\+12"),
        (lambda: inverse.SBLConfig(tau_s=1e8), r"tau_s: must be in \[0.01, 1e\+07\]"),
        (lambda: inverse.SBLConfig(tau_m=1e9), r"tau_m: must be in \[10, 1e\+08\]"),
        (lambda: inverse.SBLConfig(tau_m=1.0), r"tau_m: must be in"),
        (lambda: inverse.SBLConfig(gamma0=1e-7), r"gamma0: must be in \[1e-06, 1000\]"),
        # Was: accepted; the true f reached 4.5e6 at wind 1 and 27 of 256 one-shot estimates were non-finite.
        (lambda: scenario.ScenarioConfig(boundary={"x_lo": "wall", "y_lo": "wall", "y_hi": "wall"}), "trap the gas"),
    ],
)
def test_configs_refuse_what_the_model_cannot_solve(make, msg):
    # Was: accepted, then NaN (max_strength=inf; tau_s 1e7 / tau_m 1e9 / gamma0 1e-6 in the old units).
    with pytest.raises(ValueError, match=msg):
        make()


def test_yaml_inf_strength_is_refused(tmp_path):
    from gsljax import config as config_lib

    path = tmp_path / "c.yaml"
    path.write_text("scenario:\n  max_strength: .inf\n")
    with pytest.raises(ValueError, match="max_strength: must be finite"):
        config_lib.load_sections({"scenario": scenario.ScenarioConfig}, path)


@pytest.mark.slow
def test_the_environment_is_equivariant_to_the_strength_unit():
    # Was: strengths x 1000 gave non-finite estimates in 19 of 256 episodes. The environment's model measures
    # in units of max_strength, so scaled scenarios give the same observations and scaled posteriors.
    from gsljax.env import EnvConfig, GasSourceEnv

    base = scenario.ScenarioConfig(shape=(6, 5), border=1, max_sources=2)
    big = scenario.ScenarioConfig(shape=(6, 5), border=1, max_sources=2, min_strength=100.0, max_strength=1000.0)
    envs = [GasSourceEnv(EnvConfig(sc, observation="compact_model", t_max=12)) for sc in (base, big)]
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    outs = []
    for env in envs:
        obs, state = jax.vmap(env.reset)(keys)
        step = jax.jit(jax.vmap(env.step))
        for t in range(10):
            obs, state, *_ = step(keys + t, state, jnp.full(8, t % 4))
        outs.append((obs, state.sbl.post))
    (obs0, p0), (obs1, p1) = outs
    np.testing.assert_allclose(obs1, obs0, rtol=1e-4, atol=1e-5)
    for k in FIELDS:
        assert rel_err(getattr(p1, k) / (1e3 if k.endswith("mean") else 1e6), getattr(p0, k)) < 1e-4, k


# --- The command lines: one-line errors (exit code 2) before any work ---------------------------------


def test_cli_user_mistakes_are_one_line_errors(tmp_path, capsys):
    from gsljax.evaluation import evaluate
    from gsljax.training import run as train

    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("lr: [1, 2\n")
    blocked = tmp_path / "file"
    blocked.write_text("")  # a file where a directory is needed
    cases = [
        (train.main, ["--seeds", "0"], "--seeds: must be >= 1"),  # was: silently one seed
        (train.main, ["--config", str(bad_yaml)], "not valid YAML at line 2"),
        (train.main, ["--config", str(tmp_path / "none.yaml")], "cannot read the config"),
        (train.main, ["--set", "lr="], "TrainConfig.lr: expected a number"),
        (train.main, ["--out", str(blocked / "run")], "--out: cannot write to"),
        # Was: a traceback, and only after the whole rollout.
        (evaluate.main, ["--policy", "random", "--out", str(blocked / "r.json")], "--out: cannot write to"),
        (evaluate.main, ["--policy", "random", "--out", str(tmp_path)], "is a directory"),
        (evaluate.main, ["--checkpoint", str(tmp_path)], "no config.yaml"),
    ]
    for main, args, msg in cases:
        with pytest.raises(SystemExit) as exit_info:
            main(args + ["--quiet"])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and msg in err, (args, err)
        assert "Traceback" not in err and len(err.strip().splitlines()[-1]) < 400


def test_batch_mismatches_name_the_arguments():
    # Was: "Incompatible shapes for broadcasting" naming no argument.
    from gsljax import metrics

    cases = [
        (lambda: forward.solve(jnp.zeros((3, 5, 5)), jnp.zeros((4, 2))), r"u and wind: batch shapes \(3,\)"),
        (lambda: metrics.emd(jnp.ones((3, 5, 5)), jnp.ones((4, 5, 5))), r"u_est and u_true: batch shapes"),
        (lambda: inverse.estimate(jnp.zeros((3, 2, 2), int), jnp.zeros((3, 2)), jnp.zeros((4, 2)), (5, 5)),
         r"cells and wind: batch shapes"),
        (lambda: inverse.estimate(jnp.zeros((3, 2, 2), int), jnp.zeros((3, 2)), jnp.zeros((3, 2)), (5, 5),
                                  gamma=jnp.ones((4, 5, 5))), r"gamma: shape \(4, 5, 5\) does not broadcast"),
        (lambda: inverse.init(jnp.zeros((3, 2)), (5, 5), scale=jnp.ones(4)), r"scale: shape \(4,\) does not broadcast"),
    ]  # fmt: skip
    for make, msg in cases:
        with pytest.raises(ValueError, match=msg):
            make()
