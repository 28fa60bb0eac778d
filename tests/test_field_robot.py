"""The simulated robot (gsljax.field.robot): path search, follower, missions and the CLI."""

import json

import numpy as np
import pytest

from gsljax.field import robot

CFG = robot.RobotConfig()


def _clearance(points, trees):
    """The smallest distance from any point to any tree's edge (metres)."""
    p = np.asarray(points)[:, None, :2]
    return float((np.hypot(*(p - trees[None, :, :2]).transpose(2, 0, 1)) - trees[None, :, 2]).min())


def test_path_search_paths_go_around_trees_and_refuse_the_impossible():
    trees = np.array([[25.0, 25.0, 5.0]])
    search = robot.PathSearch(50.0, trees, CFG)
    path = search.path(np.array([10.0, 25.0]), np.array([40.0, 25.0]))
    assert np.allclose(path[0], [10, 25]) and np.allclose(path[-1], [40, 25])
    assert _clearance(path, trees) >= CFG.robot_radius_m + CFG.margin_m - search.res  # inflated, to a cell
    length = np.hypot(*np.diff(path, axis=0).T).sum()
    straight_around = 2 * np.hypot(15.0, 5.0 + CFG.robot_radius_m + CFG.margin_m)
    assert 30.0 < length < straight_around + 2.0  # around the tree, not a detour
    ring = np.array([[40 + 4 * np.cos(a), 40 + 4 * np.sin(a), 1.2] for a in np.linspace(0, 2 * np.pi, 16)])
    assert robot.PathSearch(50.0, ring, CFG).path(np.array([5.0, 5.0]), np.array([40.0, 40.0])) is None
    assert search.path(np.array([5.0, 5.0]), np.array([25.0, 25.0])) is None  # inside the tree


def test_a_mission_keeps_clear_of_trees_within_the_robots_limits(tmp_path):
    out = tmp_path / "m"
    robot.main(["--policy", "greedy", "--seed", "3", "--duration", "60", "--trees", "25", "--out", str(out)])
    res = json.loads((out / "mission.json").read_text())
    trees = np.asarray(res["trees"])
    traj = np.asarray(res["trajectory"])
    assert trees.shape == (25, 3) and traj.shape[1] == 3
    assert _clearance(traj[:, 1:], trees) >= CFG.robot_radius_m - 1e-9  # no point of the path inside a tree
    assert (traj[:, 1:] >= 0).all() and (traj[:, 1:] <= 50).all()
    dt = np.diff(traj[:, 0])
    assert (dt <= 0.5 + 1e-6).all() and traj[-1, 0] >= 59.5  # >= 2 Hz to the end
    speed = np.hypot(*np.diff(traj[:, 1:], axis=0).T) / dt
    assert speed.max() <= CFG.max_speed_mps * (1 + 1e-6)
    times, emd = np.asarray(res["time_s"]), np.asarray(res["emd"])
    assert times[0] == 0 and (np.diff(times) > 0).all() and len(emd) == len(times) >= 5
    assert np.isfinite(emd).all() and res["emd_final"] == emd[-1]
    assert res["emd_at_120s"] == emd[-1]  # a 60 s mission: its last estimate stands at 120 s
    # Every measurement was taken on arrival at a waypoint (the centre of a cell next to the previous one).
    wp = np.asarray(res["waypoints"])
    steps = np.abs(np.diff(np.floor(wp / (50 / 14)), axis=0)).sum(-1)
    assert (steps == 1).all()
    assert (out / "mission.png").stat().st_size > 10_000


def test_emd_at_takes_the_latest_estimate():
    assert robot.emd_at([0.0, 50.0, 130.0], [3.0, 2.0, 1.0], 120.0) == 2.0
    assert robot.emd_at([0.0, 50.0, 130.0], [3.0, 2.0, 1.0], 130.0) == 1.0


def test_bad_input_is_refused(tmp_path, capsys):
    _, trees, _ = robot.forest(0, CFG)
    x, y, _ = trees[0]
    for args, match in (
        (["--start", str(x), str(y)], "lies inside the tree"),
        (["--start", "60", "1"], "start (60, 1) m lies outside the area"),
        (["--missions", "0"], "--missions must be >= 1"),
        (["--noise", "-1"], "noise"),
        (["--checkpoint", str(tmp_path / "nope")], "neither a policy"),
    ):
        with pytest.raises(SystemExit):
            robot.main(args + ["--seed", "0", "--duration", "5", "--out", str(tmp_path / "o")])
        assert match in capsys.readouterr().err, args
    with pytest.raises(ValueError, match="tree_radius_m"):
        robot.RobotConfig(tree_radius_m=(2.0, 1.0))


@pytest.mark.slow
def test_several_missions_are_summarised(tmp_path):
    out = tmp_path / "s"
    robot.main(["--policy", "random", "--missions", "3", "--seed", "5", "--duration", "130", "--out", str(out)])
    s = json.loads((out / "missions.json").read_text())
    assert s["missions"] == 3 and len(s["per_mission"]) == 3 and s["seeds"] == [5, 7]
    e = np.array([m["emd_at_120s"] for m in s["per_mission"]])
    assert np.isclose(s["emd_at_120s"]["mean"], e.mean()) and np.isclose(s["emd_at_120s"]["se"], e.std(ddof=1) / 3**0.5)
