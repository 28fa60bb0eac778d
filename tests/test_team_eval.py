"""Teams scored (``python -m gsljax.evaluate --robots``): the time to a quarter and its paired bootstrap, one robot
scored as the one-robot evaluator scores it, the CLI end to end."""

import dataclasses
import json
import re

import numpy as np
import pytest
import yaml

from gsljax import cache, policies
from gsljax.env import EnvConfig, GasSourceEnv
from gsljax.evaluation import scores
from gsljax.evaluation import team as team_eval
from gsljax.evaluation.evaluate import main as evaluate_main
from gsljax.evaluation.rollout import rollout
from gsljax.physics.scenario import ScenarioConfig

CFG = EnvConfig(ScenarioConfig(shape=(6, 5), border=1, max_sources=2), observation="compact", t_max=12)


def test_time_to_a_quarter_is_the_first_step_below_it():
    e = np.array([[1.0, 0.5, 0.2, 0.1], [1.0, 0.9, 0.8, 0.7], [2.0, 0.49, 0.6, 0.1]])
    start = np.array([1.0, 1.0, 2.0])
    np.testing.assert_array_equal(team_eval.time_to(e, start), [2.0, np.inf, 1.0])
    np.testing.assert_array_equal(team_eval.time_to(e, start, 0.1), [np.inf, np.inf, 3.0])


def test_an_episode_whose_start_finds_the_sources_scores_one():
    e = np.array([[0.0, 0.0, 0.0, 0.0], [2.0, 1.0, 0.5, 0.5]])
    roll = {"e_source": e, "e_con": e + 1.0, "t_end": np.array([3, 3]), "nonfinite": np.zeros(2, bool)}
    roll["left_grid"] = np.zeros(2, bool)
    res = scores.summarise("x", roll, 3, 0, CFG)
    assert res["scores"]["E_source"] == [1.0, 2.0] and res["E_source_zero_start_episodes"] == 1
    assert res["scores"]["E_con"] == [4.0, pytest.approx(1 + 2 / 3 + 1.5 / 3 * 2)]


def test_median_ratio_and_its_bootstrap():
    rng = np.random.default_rng(0)
    one = rng.integers(10, 40, 400).astype(float)
    half = one / 2
    q = team_eval.median_ratio(half, one)
    assert q["mean"] == pytest.approx(0.5) and q["se"] < 1e-9  # paired: exactly half in every resample
    noisy = one * rng.uniform(0.3, 0.7, one.size)
    q = team_eval.median_ratio(noisy, one)
    boot = [np.median(noisy[r]) / np.median(one[r]) for r in np.random.default_rng(1).integers(0, 400, (400, 400))]
    assert q["se"] == pytest.approx(np.std(boot, ddof=1), rel=0.25)  # an independent bootstrap of the same thing
    never = np.full(400, np.inf)
    assert np.isnan(team_eval.median_ratio(never, one)["mean"])


@pytest.fixture(scope="module")
def scored():
    cache.enable()  # as the CLI runs: its stored programs, and the CLI's test reuses them
    options = {"greedy": {"length": 1.0}, "coordinated_greedy": {"length": 1.0}}  # as the CLI passes them
    names = ["greedy", "coordinated_greedy"]
    return team_eval.score_teams(CFG, [2], names, episodes=12, seed=3, options=options, progress=False)


@pytest.mark.slow  # its own rollout program of the one-robot environment
def test_one_robot_is_scored_as_the_one_robot_evaluator_scores_it(scored):
    env = GasSourceEnv(dataclasses.replace(CFG, reward="model_free"))
    roll = rollout(env, policies.make("greedy", env.config), 12, seed=3, progress=False)
    one = scored["teams"][1]["greedy"]
    e = np.asarray(roll["e_source"])
    np.testing.assert_allclose(one["curve_steps"], (e / e[:, :1]).mean(0), rtol=1e-4)
    want = team_eval.time_to(e, e[:, 0])
    got = np.array([np.inf if t is None else t for t in one["time_to_quarter"]["per_episode"]])
    np.testing.assert_array_equal(got, want)
    # Coordinated Greedy of one robot is Greedy: the same scores.
    np.testing.assert_allclose(
        scored["teams"][1]["coordinated_greedy"]["scores"]["E_source"], one["scores"]["E_source"]
    )


def test_teams_share_the_one_robot_threshold(scored):
    two = scored["teams"][2]["coordinated_greedy"]
    start = np.asarray(scored["teams"][1]["greedy"]["curve_steps"])[0]
    assert start == pytest.approx(1.0)
    assert two["curve_steps"][0] <= 1.0 + 1e-6  # two start readings know at least as much as one, on average
    assert two["time_to_quarter"]["ratio_to_one"]["mean"] > 0
    assert "vs_coordinated_greedy" in scored["teams"][2]["greedy"]
    assert scored["reference"] == "coordinated_greedy" and scored["robots"] == [1, 2]


def test_the_cli_scores_teams_and_refuses_what_it_cannot(scored, tmp_path, capsys):
    # The fixture's settings: its rollout programs, already compiled in this process.
    out = tmp_path / "teams.json"
    grid = [
        "--set",
        "env.scenario.shape=[6, 5]",
        "--set",
        "env.scenario.border=1",
        "--set",
        "env.scenario.max_sources=2",
    ]
    args = ["--robots", "2", "--episodes", "12", "--seed", "3", "--policy", "greedy", "coordinated_greedy", "--quiet"]
    args += grid + ["--set", "env.observation=compact", "--set", "env.t_max=12"]
    evaluate_main(args + ["--out", str(out)])
    result = json.loads(out.read_text())
    assert set(result["teams"]) == {"1", "2"} and set(result["teams"]["2"]) == {"greedy", "coordinated_greedy"}
    for r in ("1", "2"):
        for name in ("greedy", "coordinated_greedy"):
            assert result["teams"][r][name]["scores"] == scored["teams"][int(r)][name]["scores"]
    assert "t¼ steps" in capsys.readouterr().out and (tmp_path / "teams_teams.png").stat().st_size > 10_000
    with pytest.raises(SystemExit):
        evaluate_main(["--robots", "31"] + grid + ["--out", str(out)])
    assert "do not fit" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate_main(["--policy", "sweep", "--out", str(out)])
    assert "team policy" in capsys.readouterr().err


def test_trained_runs_are_refused_unless_one_per_size_in_one_world(tmp_path, capsys):
    # Only the runs' config.yaml is read before these refusals: nothing trained or compiled.
    from gsljax import config as config_lib
    from gsljax.training import run as train
    from tests.conftest import TINY

    def run(name, *sets):
        out = tmp_path / name
        out.mkdir()
        cfg = config_lib.to_dict(train.load_config(None, TINY + list(sets)))
        (out / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
        return str(out)

    one, two, other, long = run("one"), run("two", "env.robots=2"), run("b", "env.robots=2"), run("l", "env.t_max=9")
    base = ["--robots", "2", "--out", str(tmp_path / "x.json"), "--quiet", "--checkpoint"]
    for runs, message in (
        ([one, two, other], r"two runs of 2 robot\(s\)"),
        ([two, long], "differs from .* in env.t_max"),
        ([one, "--grid", "7"], "drop --config/--grid"),
    ):
        with pytest.raises(SystemExit):
            evaluate_main(base + runs)
        assert re.search(message, capsys.readouterr().err), message
    with pytest.raises(SystemExit):
        evaluate_main(["--checkpoint", one, two, "--out", str(tmp_path / "x.json")])
    assert "several only with --robots" in capsys.readouterr().err
    with pytest.raises(ValueError, match="also baseline names"):
        team_eval.score_teams(CFG, [2], ["greedy"], 2, trained={2: {"greedy": (None, None)}}, progress=False)
    with pytest.raises(ValueError, match="nothing to score at R = 1"):
        team_eval.score_teams(CFG, [2], [], 2, trained={2: {"agent": (None, None)}}, progress=False)
