"""World units (gsljax.physics.world) and the replay of a measurement log (gsljax.field.replay)."""

import json
import re

import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import inverse
from gsljax.field import replay
from gsljax.physics import forward
from gsljax.physics.world import Area
from tests.helpers import CONSTANT_NOISE, dense_sbl, rel_err

AREA = Area(45.0, 30.0, (9, 6))  # 5 m square cells on a non-square grid


def test_units_against_a_hand_computed_case():
    assert AREA.cell_size == 5.0 and AREA.shape == (9, 6)
    pts = [[0.0, 0.0], [4.999, 5.0], [45.0, 30.0], [22.5, 17.2], [44.99, 0.01]]
    assert AREA.cell_of(pts).tolist() == [[0, 0], [0, 1], [8, 5], [4, 3], [8, 0]]
    xs, ys = AREA.centres()
    np.testing.assert_allclose(xs, 2.5 + 5 * np.arange(9))
    np.testing.assert_allclose(ys, 2.5 + 5 * np.arange(6))
    assert AREA.centre((4, 3)) == (22.5, 17.5)
    # v = w h / K: 1 m/s on 5 m cells with K = 10 m^2/s is 0.5 cells per model time unit.
    np.testing.assert_allclose(AREA.model_wind([1.0, -0.5], 10.0), [0.5, -0.25])
    np.testing.assert_allclose(AREA.rate(2.0, 10.0), 20.0)  # q = u K
    np.testing.assert_allclose(AREA.model_strength(20.0, 10.0), 2.0)


def test_the_model_in_cells_is_the_physical_equation_in_metres():
    """-K ∇²f + w·∇f = s on an h-spaced grid, written out in metres, equals the cell model's A f = u with
    v = w h / K and u = s h² / K (docs/model.md §9)."""
    k, h, w = 3.0, AREA.cell_size, np.array([0.4, -0.2])
    rng = np.random.default_rng(0)
    f = rng.uniform(size=AREA.shape)
    fp = np.pad(f, 1)  # Dirichlet: zero outside
    lap = (fp[2:, 1:-1] + fp[:-2, 1:-1] + fp[1:-1, 2:] + fp[1:-1, :-2] - 4 * f) / h**2
    grad = np.stack([(fp[2:, 1:-1] - fp[:-2, 1:-1]) / (2 * h), (fp[1:-1, 2:] - fp[1:-1, :-2]) / (2 * h)])
    s = -k * lap + w[0] * grad[0] + w[1] * grad[1]
    v = AREA.model_wind(w, k)
    coef = np.asarray(forward.stencil(jnp.asarray(v), AREA.shape, xp=np), np.float64)
    u = forward.apply_stencil(jnp.asarray(coef), jnp.asarray(f))
    np.testing.assert_allclose(np.asarray(u), s * h**2 / k, rtol=1e-5, atol=1e-6)


def test_bad_areas_points_and_winds_are_refused_clearly():
    with pytest.raises(ValueError, match="cells must be square.*grid \\(9, 6\\)"):
        Area(45.0, 31.0, (9, 6))
    with pytest.raises(ValueError, match="area width"):
        Area(-1.0, 30.0, (9, 6))
    with pytest.raises(ValueError, match=r"point \(46, 3\) m lies outside the area \[0, 45\] x \[0, 30\]"):
        AREA.cell_of([[1.0, 1.0], [46.0, 3.0]])
    with pytest.raises(ValueError, match="must be finite"):
        AREA.cell_of([np.nan, 1.0])
    with pytest.raises(ValueError, match="above the model's limit 2; use cells of at most 2 m"):
        AREA.model_wind([5.0, 0.0], 5.0)  # 5 m/s on 5 m cells with K = 5: v = 5
    with pytest.raises(ValueError, match="diffusivity"):
        AREA.model_wind([0.1, 0.0], 0.0)


def _write(path, rows, header="t,x,y,value"):
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return path


@pytest.mark.parametrize(
    "row, match",
    [
        ("3,1.0,2.0", "line 3: 3 fields where the header has 4"),
        ("3,1.0,abc,0.2", "line 3: y = 'abc' is not a number"),
        ("3,1.0,2.0,nan", "line 3: value = nan is not finite"),
        ("3,1.0,2.0,inf", "line 3: value = inf is not finite"),
        ("3,50.0,2.0,0.1", r"line 3: point \(50, 2\) m lies outside the area"),
    ],
)
def test_bad_rows_are_refused_with_their_line_or_skipped(tmp_path, row, match):
    log = _write(tmp_path / "log.csv", ["1,1.0,1.0,0.5", row, "", "4,2.0,2.0,0.25"])
    with pytest.raises(ValueError, match=match):
        replay.read_log(log, AREA)
    got = replay.read_log(log, AREA, skip_bad=True)
    assert got.value.tolist() == [0.5, 0.25] and got.lines.tolist() == [2, 5]
    assert len(got.skipped) == 1 and got.skipped[0][0] == 3


def test_headers_and_empty_logs(tmp_path):
    with pytest.raises(ValueError, match=r"lacks \['value'\]"):
        replay.read_log(_write(tmp_path / "a.csv", ["1,1,1,1"], header="t,x,y,conc"), AREA)
    with pytest.raises(ValueError, match="empty log"):
        replay.read_log(_write(tmp_path / "b.csv", [], header=""), AREA)
    with pytest.raises(ValueError, match="no valid reading"):
        replay.read_log(_write(tmp_path / "c.csv", []), AREA)
    with pytest.raises(ValueError, match="cannot read"):
        replay.read_log(tmp_path / "missing.csv", AREA)
    # Columns in any order, extra columns ignored.
    got = replay.read_log(_write(tmp_path / "d.csv", ["0.2,9,1.5,2.5,0"], header="value,wind,x,y,t"), AREA)
    assert (got.x[0], got.y[0], got.value[0], got.t[0]) == (1.5, 2.5, 0.2, 0.0)


SMALL = ["--set", "inverse.tau_s=20", "--set", "inverse.tau_m=200", "--set", "inverse.gamma0=1",
         "--set", "inverse.iterations=6", "--set", "inverse.learn_relative_noise=false",
         "--set", "inverse.learn_shot_noise=false",
         "--set", "inverse.learn_additive_noise=false"]  # fmt: skip


def test_replay_of_a_known_scenario_matches_the_dense_reference_and_estimate(tmp_path):
    """A log of a known scenario (off-centre points, revisits, a non-square grid) replayed by the CLI gives
    the float64 dense reference model of the same measurements, and `inverse.estimate` of them."""
    k, wind = 4.0, np.array([0.3, 0.2])  # m^2/s, m/s
    v = AREA.model_wind(wind, k)
    u = np.zeros(AREA.shape)
    u[3, 2], u[6, 4] = 1.0, 0.6
    f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(v)), np.float64)
    rng = np.random.default_rng(1)
    pts = rng.uniform([0, 0], [45, 30], size=(70, 2))
    pts = np.concatenate([pts, pts[:15] + rng.uniform(-0.3, 0.3, (15, 2)).clip(0)])  # revisits
    pts = np.clip(pts, 0, [45, 30])
    cells = AREA.cell_of(pts)
    values = f[cells[:, 0], cells[:, 1]] * 7.0  # a sensor unit 7x the model's
    rows = [f"{0.5 * i},{float(p[0])!r},{float(p[1])!r},{float(values[i])!r}" for i, p in enumerate(pts)]
    log = _write(tmp_path / "log.csv", rows)
    out = tmp_path / "out"
    replay.main([str(log), "--area", "45", "30", "--grid", "9", "6", "--wind", *map(str, wind),
                 "--diffusivity", str(k), "--out", str(out), *SMALL])  # fmt: skip
    got = np.load(out / "estimate.npz")
    ref = dense_sbl(cells, values, v, AREA.shape, 1.0, 20.0, 200.0, 6, scale="auto")
    assert rel_err(got["f_mean"], ref["f_mean"]) < 2e-3 and rel_err(got["f_var"], ref["f_var"]) < 2e-3
    assert rel_err(got["u_mean"], k * ref["u_mean"]) < 2e-3 and rel_err(got["u_var"], k**2 * ref["u_var"]) < 2e-3
    cfg = inverse.SBLConfig(
        **CONSTANT_NOISE,
        tau_s=20.0,
        tau_m=200.0,
        gamma0=1.0,
        iterations=6,
    )
    post = inverse.estimate(jnp.asarray(cells), jnp.asarray(values), jnp.asarray(v), AREA.shape, config=cfg)
    np.testing.assert_allclose(got["f_mean"], post.f_mean, rtol=1e-6)
    np.testing.assert_allclose(got["u_mean"], k * np.asarray(post.u_mean), rtol=1e-6)
    np.testing.assert_allclose(got["x"], AREA.centres()[0])
    summary = json.loads((out / "sources.json").read_text())
    assert summary["readings"] == 85 and summary["skipped"] == [] and summary["grid"] == [9, 6]
    best = summary["sources"][0]
    assert best["cell"] == [3, 2] and (best["x"], best["y"]) == (17.5, 12.5) and best["relative"] == 1.0
    assert all(s["rate"] > 0 and s["rate_sd"] >= 0 for s in summary["sources"])
    assert (out / "map.png").stat().st_size > 5000
    np.testing.assert_allclose(summary["noise_sd"], np.abs(values).max() / np.sqrt(200.0), rtol=1e-5)  # assumed
    # a noisy sensor, the precision learnt (docs/model.md §5h): the dense EM's posterior and noise level
    noisy = values + 0.2 * np.abs(values).max() * rng.normal(size=values.shape)  # above the cap: 1/√200 = 7 %
    rows = [f"{0.5 * i},{float(p[0])!r},{float(p[1])!r},{float(noisy[i])!r}" for i, p in enumerate(pts)]
    replay.main([str(_write(tmp_path / "noisy.csv", rows)), "--area", "45", "30", "--grid", "9", "6", "--wind",
                 *map(str, wind), "--diffusivity", str(k), "--out", str(tmp_path / "learnt"), *SMALL,
                 "--set", "inverse.learn_tau_m=true", "--no-figure"])  # fmt: skip
    got = np.load(tmp_path / "learnt" / "estimate.npz")
    ref = dense_sbl(cells, noisy, v, AREA.shape, 1.0, 20.0, 200.0, 6, scale="auto", learn_tau_m=True)
    assert rel_err(got["f_mean"], ref["f_mean"]) < 2e-3 and rel_err(got["u_mean"], k * ref["u_mean"]) < 2e-3
    learnt = json.loads((tmp_path / "learnt" / "sources.json").read_text())["noise_sd"]
    np.testing.assert_allclose(learnt, 1.0 / np.sqrt(ref["tau_m"]), rtol=2e-3)
    assert learnt > 1.5 * np.abs(noisy).max() / np.sqrt(200.0)  # above the cap's noise level: it was learnt
    # a gain error (log-normal, σ 0.4) with the defaults: the relative noise learnt (docs/model.md §5k), reported,
    # and the maps inverse.estimate's with the default config
    gained = values * np.exp(0.4 * rng.normal(size=values.shape))
    rows = [f"{0.5 * i},{float(p[0])!r},{float(p[1])!r},{float(gained[i])!r}" for i, p in enumerate(pts)]
    replay.main([str(_write(tmp_path / "gain.csv", rows)), "--area", "45", "30", "--grid", "9", "6", "--wind",
                 *map(str, wind), "--diffusivity", str(k), "--out", str(tmp_path / "gain"), "--no-figure"])  # fmt: skip
    got = np.load(tmp_path / "gain" / "estimate.npz")
    post = inverse.estimate(jnp.asarray(cells), jnp.asarray(gained), jnp.asarray(v), AREA.shape)
    np.testing.assert_allclose(got["u_mean"], k * np.asarray(post.u_mean), rtol=1e-5, atol=1e-9)
    reported = json.loads((tmp_path / "gain" / "sources.json").read_text())
    assert reported["relative_noise"] == pytest.approx(float(post.relative_noise))
    assert 0.1 < reported["relative_noise"] < 1.0
    # the other learnt terms reported in the measurements' units: the shot noise, and the constant noise's sd
    assert reported["shot_noise"] == pytest.approx(float(post.shot_noise), rel=1e-5, abs=1e-12)
    assert reported["noise_sd"] == pytest.approx(1.0 / np.sqrt(float(post.tau_m)), rel=1e-5)


def test_replay_cli_refuses_bad_input_with_one_line(tmp_path, capsys):
    log = _write(tmp_path / "log.csv", ["1,1.0,1.0,0.5", "2,1.0,99.0,0.5"])
    base = [str(log), "--area", "45", "30", "--grid", "9", "6", "--wind", "0.1", "0", "--diffusivity", "2"]
    for extra, match in (
        (["--out", str(tmp_path / "o")], "line 3: point (1, 99) m lies outside"),
        (["--out", str(tmp_path / "o"), "--grid", "9", "7"], "cells must be square"),
        (["--out", str(tmp_path / "o"), "--wind", "3", "0"], "above the model's limit"),
        (["--out", str(tmp_path / "o"), "--set", "inverse.tau_x=1"], "tau_x"),
        (["--out", str(tmp_path / "o"), "--wind", "north"], "or 'auto' to learn it"),
        (["--out", str(tmp_path / "o"), "--wind", "0.1"], "(wx, wy) in m/s, or 'auto'"),
    ):
        with pytest.raises(SystemExit):
            replay.main(base + extra)
        assert match in capsys.readouterr().err
    summary = replay.main(base + ["--out", str(tmp_path / "o"), "--skip-bad", "--no-figure"] + SMALL)
    assert summary["readings"] == 1 and summary["skipped"][0]["line"] == 3


@pytest.mark.slow  # an integration check (a mission / the CLI with a map): the slow tier
def test_replay_with_a_ros_map(tmp_path, capsys):
    """`--map map.yaml`: the CLI's estimate is `inverse.estimate` with the map's obstacles (dense-checked in
    tests/test_inverse_obstacles.py), reported in sources.json; a reading inside an obstacle is refused."""
    from gsljax.physics.occupancy import load_map

    # A 45 x 30 m floor at 0.5 m per pixel, the area's corner at (10, 5) m on it: a wall at x = 25 m
    # (map frame 35 m) with a 5 m door at y = 10-15 m, a blocked block at x, y = 5-10, 20-25 m.
    img = np.full((80, 120), 254, np.uint8)  # [row from the top, column]; the map covers 60 x 40 m
    img[:, 69:71] = 0
    img[80 - 40 : 80 - 30, 69:71] = 254  # the door: map y 15-20 m = area y 10-15 m
    img[80 - 60 : 80 - 50, 30:40] = 0  # map (15-20, 25-30) m = area (5-10, 20-25) m: cell (1, 4)
    (tmp_path / "floor.pgm").write_bytes(b"P5\n120 80\n255\n" + img.tobytes())
    (tmp_path / "floor.yaml").write_text(
        "image: floor.pgm\nresolution: 0.5\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\n"
        "free_thresh: 0.196\n"
    )
    obstacles = load_map(tmp_path / "floor.yaml").obstacles(AREA, offset=(10.0, 5.0))
    assert np.argwhere(np.asarray(obstacles.blocked)).tolist() == [[1, 4]]
    assert np.flatnonzero(~np.asarray(obstacles.wall_x)[4]).tolist() == [2]  # the door, cell row y = 2
    k, wind = 4.0, np.array([0.3, 0.2])
    v = AREA.model_wind(wind, k)
    u = np.zeros(AREA.shape)
    u[2, 1] = 1.0
    f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(v), obstacles=obstacles))
    rng = np.random.default_rng(2)
    pts = rng.uniform([0, 0], [45, 30], size=(60, 2))
    cells = AREA.cell_of(pts)
    keep = ~np.asarray(obstacles.blocked)[cells[:, 0], cells[:, 1]]
    pts, cells = pts[keep], cells[keep]
    values = f[cells[:, 0], cells[:, 1]]
    rows = [f"{0.5 * i},{float(p[0])!r},{float(p[1])!r},{float(values[i])!r}" for i, p in enumerate(pts)]
    log = _write(tmp_path / "log.csv", rows)
    base = [str(log), "--area", "45", "30", "--grid", "9", "6", "--wind", *map(str, wind), "--diffusivity", str(k)]
    summary = replay.main(base + ["--out", str(tmp_path / "o"), "--map", str(tmp_path / "floor.yaml"),
                                  "--map-offset", "10", "5", *SMALL])  # fmt: skip
    got = np.load(tmp_path / "o" / "estimate.npz")
    cfg = inverse.SBLConfig(**CONSTANT_NOISE, tau_s=20.0, tau_m=200.0, gamma0=1.0, iterations=6)
    post = inverse.estimate(jnp.asarray(cells), jnp.asarray(values), jnp.asarray(v), AREA.shape, config=cfg,
                            obstacles=obstacles)  # fmt: skip
    np.testing.assert_allclose(got["u_mean"], k * np.asarray(post.u_mean), rtol=1e-6, atol=1e-12)
    assert got["u_mean"][1, 4] == 0
    assert summary["map"]["blocked_cells"] == 1 and summary["map"]["offset_m"] == [10.0, 5.0]
    assert summary["sources"][0]["cell"] == [2, 1]
    assert (tmp_path / "o" / "map.png").stat().st_size > 5000  # with the walls drawn
    # A reading inside the block, and an offset without a map: refused in one line.
    bad = _write(tmp_path / "bad.csv", rows + ["99,7.5,22.5,0.1"])
    for args, match in (
        ([str(bad)] + base[1:] + ["--map", str(tmp_path / "floor.yaml"), "--map-offset", "10", "5"],
         r"reading \d+ at \(7.5, 22.5\) m lies in blocked cell \(1, 4\)"),
        (base + ["--map-offset", "10", "5"], "--map-offset: places a --map"),
        (base + ["--map", str(tmp_path / "none.yaml")], "none.yaml: no such file"),
    ):  # fmt: skip
        with pytest.raises(SystemExit):
            replay.main(args + ["--out", str(tmp_path / "x"), "--no-figure", *SMALL])
        assert re.search(match, capsys.readouterr().err)


@pytest.mark.slow  # an integration check (the CLI learning the wind): the slow tier
def test_replay_learns_the_wind_from_nothing_or_a_wrong_one(tmp_path, capsys):
    """A 14 × 14 m area, the wind (0.8, 0.4) m/s at K = 1 m²/s, two sources, 200 random-walk readings with noise
    of 1 % of the largest: ``--wind auto`` (none told) learns it within 0.1 m/s; told 37° off and 11 % slow,
    ``--learn-wind`` ends nearer the truth than told; both find the two sources' cells (docs/model.md §5m)."""
    import jax

    from gsljax.physics import scenario

    area = Area(14.0, 14.0, (14, 14))
    wind = np.array([0.8, 0.4])
    u = np.zeros(area.shape)
    u[5, 7], u[9, 3] = 1.0, 0.6
    f = np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(area.model_wind(wind, 1.0))), np.float64)
    walk = np.asarray(scenario.random_walk(jax.random.PRNGKey(3), jnp.array([2, 2]), 200, area.shape))
    noise = 0.01 * np.random.default_rng(0).standard_normal(len(walk))
    xs, ys = area.centres()
    rows = [f"{t},{float(xs[i])!r},{float(ys[j])!r},{float(f[i, j] + noise[t])!r}" for t, (i, j) in enumerate(walk)]
    log = str(_write(tmp_path / "log.csv", rows))
    base = [log, "--area", "14", "14", "--grid", "14", "14", "--diffusivity", "1", "--no-figure"]
    auto = replay.main(base + ["--wind", "auto", "--out", str(tmp_path / "auto")])
    assert auto["wind_mps"] == "auto" and auto["wind_learnt"]
    assert np.linalg.norm(np.subtract(auto["estimate_wind_mps"], wind)) < 0.1
    assert "none told" in capsys.readouterr().out
    told = (0.4, 0.8)
    learnt = replay.main(base + ["--wind", *map(str, told), "--learn-wind", "--out", str(tmp_path / "told")])
    off = np.linalg.norm(np.subtract(told, wind))
    assert np.linalg.norm(np.subtract(learnt["estimate_wind_mps"], wind)) < off / 2
    for summary in (auto, learnt):
        assert {tuple(s["cell"]) for s in summary["sources"][:2]} == {(5, 7), (9, 3)}
