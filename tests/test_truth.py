"""The world that is not the model (gsljax.truth): mismatched parameters against the dense operator, the
filament plume's time mean against the steady model, the sensor's statistics, and the environment around
them (docs/model.md §10)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import inverse, truth
from gsljax.env import EnvConfig, GasSourceEnv
from gsljax.grid import Boundary
from gsljax.physics import forward, scenario
from tests.helpers import rel_err

SHAPE = (6, 5)
WIND = np.array([0.7, -0.4])


def _sources(shape=SHAPE):
    u = np.zeros(shape)
    u[2, 2], u[3, 1] = 0.8, 0.3
    return u


def _mismatch(angle=0.0, speed=1.0, ratio=1.0, walls=(False,) * 4):
    return truth.Mismatch(jnp.asarray(angle), jnp.asarray(speed), jnp.asarray(ratio), jnp.asarray(walls), jnp.ones(3))


def _dense(u, wind, shape, boundary="dirichlet"):
    a = forward.operator_dense(np.asarray(wind, np.float64), shape, boundary=boundary)
    return np.linalg.solve(a, np.asarray(u, np.float64).ravel()).reshape(shape)


def test_config_checks_name_the_field():
    for kw, name in [
        ({"wind_speed": 0.5}, "wind_speed"),
        ({"diffusivity": 1.5}, "diffusivity"),
        ({"walls": 3}, "walls"),
        ({"refine": 5}, "refine"),
        ({"plume": "puffs"}, "plume"),
        ({"dwell": 1.0}, "meander and dwell"),
        ({"filament_dt": 0.5}, "filament_dt"),
        ({"noise": -1.0}, "noise"),
        ({"saturation": 0.0}, "saturation"),
        ({"lag": "abc"}, "lag"),
    ]:
        with pytest.raises(ValueError, match=name):
            truth.TruthConfig(**kw)
    assert truth.TruthConfig().matched and truth.TruthConfig(randomize=True, move_time=3.0).matched
    assert not truth.TruthConfig(noise=0.01).matched and not truth.TruthConfig(plume="filaments").matched
    assert truth.TruthConfig(lag="2").lag == 2.0  # converts, as every config


def test_draws_at_and_up_to_the_strengths():
    keys = jax.random.split(jax.random.PRNGKey(0), 400)
    cfg = truth.TruthConfig(wind_direction=30, wind_speed=0.2, diffusivity=0.5, walls=2)
    fixed = jax.vmap(truth.draw, in_axes=(0, None))(keys, cfg)
    np.testing.assert_allclose(np.abs(np.asarray(fixed.angle)), math.radians(30), rtol=1e-6)
    np.testing.assert_allclose(np.abs(np.asarray(fixed.speed) - 1), 0.2, rtol=1e-5)
    np.testing.assert_allclose(np.abs(np.log2(np.asarray(fixed.ratio))), 0.5, rtol=1e-5)
    assert (np.asarray(fixed.walls).sum(-1) == 2).all()
    assert 0.4 < float((np.asarray(fixed.angle) > 0).mean()) < 0.6  # both signs
    assert len({tuple(w) for w in np.asarray(fixed.walls)}) == 6  # every pair of sides
    rand = jax.vmap(truth.draw, in_axes=(0, None))(keys, dataclasses.replace(cfg, randomize=True))
    a = np.abs(np.asarray(rand.angle))
    assert a.max() <= math.radians(30) + 1e-6 and a.min() < math.radians(3) and a.max() > math.radians(27)
    assert set(np.asarray(rand.walls).sum(-1).tolist()) == {0, 1, 2}
    np.testing.assert_array_equal(fixed.sensor, 1.0)  # the sensor as configured
    frac = np.asarray(rand.sensor)  # randomised: uniform fractions, independent of each other and of the rest
    assert frac.min() >= 0 and frac.max() <= 1
    np.testing.assert_allclose(frac.mean(0), 0.5, atol=0.05)
    assert abs(np.corrcoef(frac[:, 0], frac[:, 2])[0, 1]) < 0.15 and abs(np.corrcoef(frac[:, 0], a)[0, 1]) < 0.15


def test_the_told_wind_is_the_true_one_turned_and_scaled():
    m = _mismatch(angle=math.radians(25), speed=1.2)
    told = np.asarray(truth.told_wind(jnp.asarray(WIND), m))
    np.testing.assert_allclose(np.linalg.norm(told), 1.2 * np.linalg.norm(WIND), rtol=1e-6)
    cos = told @ WIND / np.linalg.norm(told) / np.linalg.norm(WIND)
    np.testing.assert_allclose(np.degrees(np.arccos(cos)), 25, rtol=1e-4)
    assert WIND[0] * told[1] - WIND[1] * told[0] > 0  # counter-clockwise


def test_traced_walls_are_the_static_boundary():
    walls = {"x_lo": "neumann", "y_hi": "neumann"}
    got = truth.stencil_with_walls(jnp.asarray(WIND), SHAPE, Boundary(), jnp.array([True, False, False, True]))
    np.testing.assert_allclose(
        np.asarray(got), np.asarray(forward.stencil(jnp.asarray(WIND), SHAPE, Boundary.parse(walls))), rtol=1e-6
    )
    # a wall the static boundary has already is not doubled
    both = truth.stencil_with_walls(
        jnp.asarray(WIND), SHAPE, Boundary.parse(walls), jnp.array([True, True, False, True])
    )
    three = Boundary.parse({"x_lo": "neumann", "x_hi": "neumann", "y_hi": "neumann"})
    np.testing.assert_allclose(
        np.asarray(both), np.asarray(forward.stencil(jnp.asarray(WIND), SHAPE, three)), rtol=1e-6
    )


@pytest.mark.parametrize("ratio", [0.6, 1.0, 1.8])
def test_steady_truth_with_another_diffusivity_and_walls_equals_the_dense_solve(ratio):
    u = _sources()
    m = _mismatch(ratio=ratio, walls=(False, True, False, False))
    cfg = truth.TruthConfig(diffusivity=0.9, walls=1)
    got = truth.steady_field(jnp.asarray(u, jnp.float32), jnp.asarray(WIND, jnp.float32), m, cfg, Boundary())
    # -K' Δc + w·∇c = q with K' = ρK: in the model's units -Δf + (v/ρ)·∇f = u/ρ
    ref = _dense(u / ratio, WIND / ratio, SHAPE, {"x_hi": "neumann"})
    assert rel_err(got, ref) < 1e-5


def test_a_finer_truth_is_the_fine_dense_solve_read_at_the_centres():
    u = _sources()
    for k in (2, 3):
        cfg = truth.TruthConfig(refine=k)
        got = np.asarray(
            truth.steady_field(
                jnp.asarray(u, jnp.float32), jnp.asarray(WIND, jnp.float32), _mismatch(), cfg, Boundary()
            )
        )
        fine_u = np.kron(u, np.ones((k, k))) / k**2  # the same emission density on cells k times smaller
        fine = _dense(fine_u, WIND / k, (SHAPE[0] * k, SHAPE[1] * k))
        # the centre of coarse cell i is fine index i*k + (k-1)/2: the middle cell (odd k) or the four around it
        lo = (k - 1) // 2
        if k % 2:
            ref = fine[lo::k, lo::k]
        else:
            ref = (
                fine[lo::k, lo::k]
                + fine[lo + 1 :: k, lo::k]
                + fine[lo::k, lo + 1 :: k]
                + fine[lo + 1 :: k, lo + 1 :: k]
            ) / 4
        assert rel_err(got, ref) < 1e-4, k
        # and it is a different field from the model's (discretisation mismatch), though close to it
        coarse = _dense(u, WIND, SHAPE)
        assert 0.02 < rel_err(got, coarse) < 0.5, (k, rel_err(got, coarse))


def _plume_mean(cfg, walls, steps, seed=0, boundary=None):
    """The time mean of the plume's concentration on every cell over ``steps`` steps after its spin-up."""
    u = jnp.asarray(_sources(), jnp.float32)
    cells = jnp.array([[2, 2], [3, 1], [0, 0]], jnp.int32)
    m = _mismatch(walls=walls)
    k = cfg.refine
    plume = truth.start_plume(
        jax.random.PRNGKey(seed),
        u,
        cells,
        jnp.asarray(2),
        jnp.asarray(WIND, jnp.float32),
        m,
        cfg,
        SHAPE,
        boundary or Boundary(),
    )
    grid = [(x, y) for x in range(SHAPE[0]) for y in range(SHAPE[1])]

    def one(p, key):
        p = truth.plume._hop(key, p, m, cfg, (SHAPE[0] * k, SHAPE[1] * k))
        return p, jnp.stack([truth.concentration(p, jnp.array(c), k) for c in grid])

    run = jax.jit(lambda p, ks: jax.lax.scan(one, p, ks)[1])
    values = np.asarray(run(plume, jax.random.split(jax.random.PRNGKey(seed + 1), steps)))
    return values.mean(0).reshape(SHAPE), values.reshape(steps, *SHAPE)


def test_the_filament_plumes_time_mean_is_the_steady_field():
    """Without meander the filaments hop with the model's operator as their generator, so their mean density
    is A⁻¹u exactly (up to the dropped old filaments, < 0.5 %): the time mean converges to it as 1/√T."""
    cfg = truth.TruthConfig(plume="filaments", release_every=1)
    walls = (False, False, True, False)  # an unknown wall at y_lo, beside the scenarios' own wall at x_lo
    ref = _dense(_sources(), WIND, SHAPE, {"x_lo": "neumann", "y_lo": "neumann"})
    static = Boundary.parse({"x_lo": "neumann"})
    mean_short, _ = _plume_mean(cfg, walls, 500, boundary=static)
    mean, values = _plume_mean(cfg, walls, 8000, boundary=static)
    err, err_short = rel_err(mean, ref), rel_err(mean_short, ref)
    assert err < 0.05, err
    assert err < err_short  # it converges
    # instantaneous readings are intermittent: near the plume's edge mostly nothing, sometimes much more
    x, y = 5, 4
    assert (values[:, x, y] == 0).mean() > 0.5 and values[:, x, y].max() > 3 * ref[x, y]


def test_meander_changes_the_plumes_mean():
    cfg = truth.TruthConfig(plume="filaments", release_every=1, meander=90.0, meander_time=8.0)
    mean, _ = _plume_mean(cfg, (False,) * 4, 4000)
    ref = _dense(_sources(), WIND, SHAPE)
    assert rel_err(mean, ref) > 0.08  # (measured 0.14-0.17; 0.014-0.023 without meander at 4000 steps)


def test_lag_noise_gain_and_saturation():
    env_cfg = EnvConfig(scenario.ScenarioConfig(shape=SHAPE, border=1, max_sources=2), observation="compact")
    unit = env_cfg.conc_scale * env_cfg.scenario.max_strength
    scen = scenario.sample(jax.random.PRNGKey(3), env_cfg.scenario)
    f = np.asarray(scen.f)
    path = jnp.array([[1, 1], [2, 1], [2, 2], [3, 2], [3, 1], [2, 1]], jnp.int32)

    def readings(cfg, key):
        s, world, v0 = truth.episode(key, scen.replace(start=path[0]), cfg, Boundary(), unit)

        def one(w, xs):
            k, c = xs
            w, v = truth.measure(k, w, s, c, cfg, unit)
            return w, v

        _, vs = jax.lax.scan(one, world, (jax.random.split(key, len(path) - 1), path[1:]))
        return np.concatenate([[float(v0)], np.asarray(vs)])

    # a first-order response: r_t = c_t + (r_{t-1} - c_t) e^{-Δt/τ}, settled at the start
    cfg = truth.TruthConfig(lag=1.5, move_time=1.0)
    got = readings(cfg, jax.random.PRNGKey(0))
    c = f[path[:, 0], path[:, 1]]
    want = [c[0]]
    for ct in c[1:]:
        want.append(ct + (want[-1] - ct) * math.exp(-1.0 / 1.5))
    np.testing.assert_allclose(got, want, rtol=1e-5)

    # noise and gain: their statistics over many episodes at the start cell
    keys = jax.random.split(jax.random.PRNGKey(1), 4000)
    start = jax.jit(
        jax.vmap(lambda k, cfg: truth.episode(k, scen, cfg, Boundary(), unit)[2], in_axes=(0, None)), static_argnums=1
    )
    c0 = f[tuple(np.asarray(scen.start))]
    v = np.asarray(start(keys, truth.TruthConfig(noise=0.1)))
    np.testing.assert_allclose(v.mean(), c0, atol=4 * 0.1 * unit / np.sqrt(len(v)))
    np.testing.assert_allclose(v.std(), 0.1 * unit, rtol=0.05)
    g = np.asarray(start(keys, truth.TruthConfig(gain_noise=0.3)))
    np.testing.assert_allclose(g.mean() / c0, 1.0, atol=0.03)  # mean 1
    np.testing.assert_allclose(np.log(g / c0).std(), 0.3, rtol=0.05)
    sat = np.asarray(start(keys[:10], truth.TruthConfig(saturation=0.5 * c0 / unit)))
    np.testing.assert_allclose(sat, 0.5 * c0, rtol=1e-6)
    # randomised: each episode's noise std is s·noise with s ~ U[0, 1], so E[(v - c)²] = noise² unit² / 3,
    # and the gain's log, s·σ·Z - s²σ²/2, has mean square σ²/3 + σ⁴/20 (a fixed σ would fail either)
    v = np.asarray(start(keys, truth.TruthConfig(noise=0.1, randomize=True)))
    np.testing.assert_allclose(np.sqrt(np.mean((v - c0) ** 2)), 0.1 * unit / np.sqrt(3), rtol=0.05)
    g = np.asarray(start(keys, truth.TruthConfig(gain_noise=0.3, randomize=True)))
    np.testing.assert_allclose(np.sqrt(np.mean(np.log(g / c0) ** 2)), np.sqrt(0.09 / 3 + 0.3**4 / 20), rtol=0.05)
    # a randomised lag: the recursion with this episode's time constant s·τ
    cfg = truth.TruthConfig(lag=1.5, move_time=1.0, randomize=True)
    key = jax.random.PRNGKey(0)
    tau = 1.5 * float(truth.draw(jax.random.split(key, 3)[0], cfg).sensor[2])
    got = readings(cfg, key)
    want = [c[0]]
    for ct in c[1:]:
        want.append(ct + (want[-1] - ct) * math.exp(-1.0 / tau))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert np.abs(np.asarray(want) - readings(truth.TruthConfig(lag=1.5), key)).max() > 1e-3  # another τ than 1.5


def test_the_environment_in_a_mismatched_world():
    """The robot's model runs on the told wind; the scenario's f is the truth's mean field; vmap == loop with
    a plume and a lag; the matched config leaves the environment as it was (no world state)."""
    base = EnvConfig(scenario.ScenarioConfig(shape=SHAPE, border=1, max_sources=2), t_max=6, observation="compact")
    cfg = dataclasses.replace(
        base, truth=truth.TruthConfig(wind_direction=30, diffusivity=0.5, plume="filaments", lag=1.0, release_every=4)
    )
    env, plain = GasSourceEnv(cfg), GasSourceEnv(base)
    key = jax.random.PRNGKey(4)
    _, s = env.reset(key)
    _, p = plain.reset(key)
    assert p.truth is None and s.truth is not None
    np.testing.assert_array_equal(np.asarray(s.scenario.u), np.asarray(p.scenario.u))  # the same episode's sources
    m = s.truth.mismatch
    np.testing.assert_allclose(np.asarray(s.scenario.wind), np.asarray(truth.told_wind(p.scenario.wind, m)), rtol=1e-6)
    ref = _dense(np.asarray(p.scenario.u) / float(m.ratio), np.asarray(p.scenario.wind) / float(m.ratio), SHAPE)
    assert rel_err(s.scenario.f, ref) < 1e-4
    np.testing.assert_array_equal(np.asarray(s.sbl.coef), np.asarray(forward.stencil(s.scenario.wind, SHAPE)))

    n = 3
    keys = jax.random.split(jax.random.PRNGKey(5), n)
    _, sb = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.jit(jax.vmap(env.step))
    singles = [env.reset(k)[1] for k in keys]
    for t in range(8):
        a = jnp.array([0, 2, 3])[jnp.arange(n)] if t % 2 else jnp.array([1, 3, 2])
        ks = jax.random.split(jax.random.PRNGKey(50 + t), n)
        ob, sb, rb, *_ = step(ks, sb, a)
        for i in range(n):
            o, singles[i], r, *_ = env.step(ks[i], singles[i], int(a[i]))
            np.testing.assert_allclose(np.asarray(ob[i]), np.asarray(o), rtol=1e-4, atol=1e-6)
            np.testing.assert_allclose(float(rb[i]), float(r), rtol=1e-3, atol=1e-6)


def test_walls_on_the_map_are_the_models_operator():
    """``walls_known``: the robot's model runs on the truth's operator — the static zero-flux boundary of the
    episode's walled side (an independent stencil), its posterior the incremental model's with that boundary on
    the same readings, and a learnt wind's basis that boundary's."""
    base = EnvConfig(scenario.ScenarioConfig(shape=SHAPE, border=1, max_sources=2), t_max=6, observation="compact")
    cfg = dataclasses.replace(base, truth=truth.TruthConfig(walls=1), walls_known=True)
    env = GasSourceEnv(cfg)
    sides = ("x_lo", "x_hi", "y_lo", "y_hi")
    seen = set()
    for seed in range(6):
        key = jax.random.PRNGKey(seed)
        _, s = env.reset(key)
        side = sides[int(np.argmax(np.asarray(s.truth.mismatch.walls)))]
        seen.add(side)
        walled = Boundary.parse({side: "neumann"})
        np.testing.assert_allclose(np.asarray(s.sbl.coef), np.asarray(forward.stencil(s.scenario.wind, SHAPE, walled)),
                                   rtol=1e-6, atol=1e-7)  # fmt: skip
        if seed == 0:  # the posterior along a few moves: the incremental model told the walled side
            ref = inverse.init(s.scenario.wind, SHAPE, config=cfg.inverse, scale=cfg.scenario.max_strength,
                               boundary={side: "neumann"})  # fmt: skip
            ref = inverse.update(ref, s.pos, s.reading)
            for t, a in enumerate((0, 2, 0, 3)):
                _, s, *_ = env.step(jax.random.PRNGKey(100 + t), s, a)
                ref = inverse.update(ref, s.pos, s.reading)
            for name in ("f_mean", "u_mean", "u_var"):
                want = getattr(inverse.posterior(ref), name)
                assert rel_err(getattr(s.sbl.post, name), want) < 1e-4, name
    assert len(seen) >= 2  # the walled side varies between episodes
    # A learnt wind steps the walled operator: its basis the walled boundary's (docs/model.md §5m).
    learnt = GasSourceEnv(dataclasses.replace(cfg, inverse=inverse.SBLConfig(learn_wind=True)))
    _, s = learnt.reset(jax.random.PRNGKey(0))
    side = sides[int(np.argmax(np.asarray(s.truth.mismatch.walls)))]
    want = inverse.wind_basis(SHAPE, Boundary.parse({side: "neumann"}))
    np.testing.assert_allclose(np.asarray(s.sbl.wind_basis), np.asarray(want), atol=1e-6)


@pytest.mark.slow  # a CLI end to end (training, evaluation, the study): the slow tier's kind
def test_robustness_cli_strength_zero_is_the_matched_evaluation(tmp_path, capsys):
    """Every axis's strength 0 is one evaluation, equal to gsljax.evaluation.evaluate's of the matched world on the same
    episodes; the JSON holds a row per (axis, strength, policy) and the figure is written."""
    import json

    import yaml

    from gsljax import policies
    from gsljax.evaluation import evaluate, robustness, rollout, scores

    env_yaml = {
        "env": {"scenario": {"shape": [5, 5], "border": 1, "max_sources": 1}, "t_max": 6, "observation": "compact"}
    }
    (tmp_path / "env.yaml").write_text(yaml.safe_dump(env_yaml))
    out = tmp_path / "rob"
    robustness.main(["--policy", "greedy", "random", "--episodes", "4", "--axes", "noise", "wind_direction",
                     "--strengths", "noise=0.2", "wind_direction=0", "--config", str(tmp_path / "env.yaml"),
                     "--out", str(out), "--quiet"])  # fmt: skip
    payload = json.loads((out / "robustness.json").read_text())
    rows = {(r["axis"], r["strength"], r["policy"]): r for r in payload["rows"]}
    # Two worlds (the matched one, shared by both axes at strength 0, and noise 0.2): each policy's rollout
    # compiles per world, so a third would add two compiles and check nothing more.
    worlds = {("noise", 0.0), ("noise", 0.2), ("wind_direction", 0.0)}
    assert set(rows) == {(*w, p) for w in worlds for p in ("greedy", "random")}
    for w in worlds:  # random against Greedy in the same world, episode by episode
        g, r = rows[(*w, "greedy")], rows[(*w, "random")]
        assert "vs" not in g and r["vs"]["policy"] == "greedy" and len(r["scores"]["E_source"]) == 4
        np.testing.assert_allclose(
            r["vs"]["E_source"]["difference"]["mean"], r["E_source"]["mean"] - g["E_source"]["mean"], rtol=1e-9
        )
        np.testing.assert_allclose(
            r["vs"]["E_con"]["ratio"]["mean"], r["E_con"]["mean"] / g["E_con"]["mean"], rtol=1e-9
        )
    assert rows["noise", 0.0, "greedy"]["E_source"] == rows["wind_direction", 0.0, "greedy"]["E_source"]
    assert rows["noise", 0.2, "greedy"]["truth"] == {"noise": 0.2}
    cfg = evaluate.load_env_config(str(tmp_path / "env.yaml"))
    env = rollout.scoring_env(cfg)
    res = scores.summarise(
        "greedy", rollout.rollout(env, policies.make("greedy", cfg), 4, 0, progress=False), 6, 0, cfg
    )
    # the study rolls Greedy out beside Random in one program: the same rollout to float32 round-off
    for k in ("mean", "se"):
        np.testing.assert_allclose(rows["noise", 0.0, "greedy"]["E_source"][k], res["E_source"][k], rtol=1e-5)
    assert rows["noise", 0.2, "greedy"]["E_source"]["mean"] != res["E_source"]["mean"]  # the world changed
    assert (out / "robustness.png").stat().st_size > 1000
    md = (out / "robustness.md").read_text()
    e = rows["noise", 0.2, "greedy"]["E_source"]
    assert f"| noise | 0.2 | {e['mean']:.2f} ± {e['se']:.2f} |" in md
    d = rows["noise", 0.2, "random"]["vs"]["E_source"]["difference"]
    assert "minus greedy's on the same episodes" in md and f"| noise | 0.2 | {d['mean']:+.2f} ± {d['se']:.2f} |" in md
    with pytest.raises(SystemExit):
        robustness.main(["--policy", "greedy", "--strengths", "diffusivity=2", "--out", str(out)])
    assert "diffusivity at strength 2" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        robustness.main(["--policy", "greedy", "random", "--versus", "oracle", "--out", str(out)])
    assert "--versus: 'oracle' must be one of" in capsys.readouterr().err
    # The lookahead's criterion reaches the planner: one move ahead on Greedy's windowed uncertainty is Greedy.
    robustness.main(["--policy", "greedy", "lookahead", "--horizon", "1", "--criterion", "window", "--episodes", "4",
                     "--axes", "noise", "--strengths", "noise=0.2", "--config", str(tmp_path / "env.yaml"),
                     "--out", str(tmp_path / "w"), "--quiet"])  # fmt: skip
    rows = json.loads((tmp_path / "w" / "robustness.json").read_text())["rows"]
    for strength in (0.0, 0.2):
        g, look = ({r["policy"]: r for r in rows if r["strength"] == strength}[n] for n in ("greedy", "lookahead"))
        assert look["scores"]["E_source"] == g["scores"]["E_source"]
