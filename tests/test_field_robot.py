"""The simulated robot (gsljax.field.robot): path search, follower, missions and the CLI."""

import json

import numpy as np
import pytest

from gsljax import robot as robot_cli
from gsljax.field import navigation, robot
from gsljax.physics.obstacles import Obstacles

CFG = robot.RobotConfig()


def _clearance(points, trees):
    """The smallest distance from any point to any tree's edge (metres)."""
    p = np.asarray(points)[:, None, :2]
    return float((np.hypot(*(p - trees[None, :, :2]).transpose(2, 0, 1)) - trees[None, :, 2]).min())


def test_path_search_paths_go_around_trees_and_refuse_the_impossible():
    trees = np.array([[25.0, 25.0, 5.0]])
    search = CFG.path_search(trees, None)
    path = search.path(np.array([10.0, 25.0]), np.array([40.0, 25.0]))
    assert np.allclose(path[0], [10, 25]) and np.allclose(path[-1], [40, 25])
    assert _clearance(path, trees) >= CFG.robot_radius_m + CFG.margin_m - search.res  # inflated, to a cell
    length = np.hypot(*np.diff(path, axis=0).T).sum()
    straight_around = 2 * np.hypot(15.0, 5.0 + CFG.robot_radius_m + CFG.margin_m)
    assert 30.0 < length < straight_around + 2.0  # around the tree, not a detour
    ring = np.array([[40 + 4 * np.cos(a), 40 + 4 * np.sin(a), 1.2] for a in np.linspace(0, 2 * np.pi, 16)])
    assert CFG.path_search(ring, None).path(np.array([5.0, 5.0]), np.array([40.0, 40.0])) is None
    assert search.path(np.array([5.0, 5.0]), np.array([25.0, 25.0])) is None  # inside the tree


def test_a_mission_keeps_clear_of_trees_within_the_robots_limits(tmp_path):
    out = tmp_path / "m"
    robot_cli.main(["--policy", "greedy", "--seed", "3", "--duration", "60", "--trees", "25", "--out", str(out)])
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
    _, trees, _, _ = robot.world(0, CFG)
    x, y, _ = trees[0]
    for args, match in (
        (["--start", str(x), str(y)], "lies inside the tree"),
        (["--start", "60", "1"], "start (60, 1) m lies outside the area"),
        (["--missions", "0"], "--missions must be >= 1"),
        (["--noise", "-1"], "noise"),
        (["--checkpoint", str(tmp_path / "nope")], "neither a policy"),
        (["--map-blind"], "--map-blind: only with --layout rooms"),
        (["--wind", "auto", "--wind-turn", "10"], "the 'auto' wind is told nothing to turn"),
        (["--wind-turn", "200"], "wind_turn_deg: must be in [-180, 180]"),
    ):
        with pytest.raises(SystemExit):
            robot_cli.main(args + ["--seed", "0", "--duration", "5", "--out", str(tmp_path / "o")])
        assert match in capsys.readouterr().err, args
    with pytest.raises(ValueError, match="tree_radius_m"):
        robot.RobotConfig(tree_radius_m=(2.0, 1.0))
    with pytest.raises(ValueError, match="RobotConfig.layout: one of open, rooms"):
        robot.RobotConfig(layout="cave")


def _crosses(p, q, segs):
    """Whether the segment p-q (points (n, 2)) properly crosses any of ``segs`` (k, 4): (n,) booleans."""
    a, b = segs[None, :, :2], segs[None, :, 2:]
    p, q = p[:, None], q[:, None]

    def side(o, u, v):
        du, dv = u - o, v - o
        return np.sign(du[..., 0] * dv[..., 1] - du[..., 1] * dv[..., 0])

    return ((side(p, q, a) * side(p, q, b) < 0) & (side(a, b, p) * side(a, b, q) < 0)).any(-1)


def test_walls_are_the_floors_closed_faces_and_paths_go_through_the_door():
    # A wall on the faces x = 2|3 for y = 0..4 but y = 2 (the door), and one blocked cell (4, 4): its four faces.
    ob = Obstacles.open((6, 6))
    ob = ob.replace(wall_x=ob.wall_x.at[2, :5].set(True).at[2, 2].set(False), blocked=ob.blocked.at[4, 4].set(True))
    segs = navigation.wall_segments(ob, 2.0)
    want = {(6.0, 2.0 * y, 6.0, 2.0 * y + 2) for y in (0, 1, 3, 4)}
    want |= {(8.0, 8.0, 8.0, 10.0), (10.0, 8.0, 10.0, 10.0), (8.0, 8.0, 10.0, 8.0), (8.0, 10.0, 10.0, 10.0)}
    assert {tuple(r) for r in segs.tolist()} == want and len(segs) == len(want)
    assert navigation.wall_segments(None, 2.0).shape == (0, 4)
    # The distance to the segments against a dense sampling of their points.
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 12, (50, 2))
    t = np.linspace(0, 1, 2001)[:, None]
    dense = np.concatenate([s[:2] + t * (s[2:] - s[:2]) for s in segs])
    brute = np.hypot(*(pts[:, None] - dense[None]).transpose(2, 0, 1)).min(1)
    assert np.allclose(navigation.segment_distance(pts, segs).min(1), brute, atol=2e-3)
    # From one side of the wall to the other: through the door (the wall line crossed at y in (4, 6)), no segment
    # crossed, never within the inflation of a wall (to the search's cell).
    cfg = robot.RobotConfig(size_m=12.0, resolution_m=0.25, robot_radius_m=0.3, margin_m=0.2)
    search = cfg.path_search(np.zeros((0, 3)), segs)
    path = search.path(np.array([1.0, 1.0]), np.array([11.0, 1.0]))
    assert path is not None and np.allclose(path[-1], [11, 1])
    assert not _crosses(path[:-1], path[1:], segs).any()
    at = np.nonzero(np.diff(np.sign(path[:, 0] - 6.0)))[0]
    assert len(at) == 1 and 4.0 < path[at[0], 1] < 6.0
    assert navigation.clearance(path[1:-1], np.zeros((0, 3)), segs).min() >= cfg.inflate_m - search.res
    # Without the door the other side is out of reach.
    sealed = navigation.wall_segments(ob.replace(wall_x=ob.wall_x.at[2, :].set(True)), 2.0)
    assert cfg.path_search(np.zeros((0, 3)), sealed).path(np.array([1.0, 1.0]), np.array([11.0, 1.0])) is None


@pytest.mark.slow
def test_a_mission_in_a_building_drives_through_doors_and_learns_the_wind(tmp_path):
    out = tmp_path / "b"
    robot_cli.main(["--policy", "greedy", "--seed", "3", "--duration", "120", "--layout", "rooms", "--out", str(out)])
    res = json.loads((out / "mission.json").read_text())
    walls, traj, trees = np.asarray(res["walls"]), np.asarray(res["trajectory"]), np.asarray(res["trees"])
    assert res["layout"] == "rooms" and len(walls) > 0
    assert navigation.clearance(traj[:, 1:], trees, walls).min() >= CFG.robot_radius_m - 1e-9
    assert not _crosses(traj[:-1, 1:], traj[1:, 1:], walls).any()  # never through a wall
    # The model told the walls: no waypoint lies across a wall from the one before it.
    wp = np.asarray(res["waypoints"])
    mid = (wp[:-1] + wp[1:]) / 2
    assert navigation.clearance(mid, trees[:0], walls).min() > 0.1 and len(wp) >= 5
    assert res["estimate_wind_mps"] == res["told_wind_mps"] == pytest.approx(res["wind_mps"], rel=1e-5)
    # A told wind 40° off, learnt: after 30 readings the wind steps away from the told one (to the truth's side).
    cfg = robot.RobotConfig(wind="learn", wind_turn_deg=40.0)
    r = robot.run_mission(3, cfg, "greedy", 200.0)
    assert len(r["time_s"]) >= 45
    ang = {k: np.degrees(np.arctan2(r[k][1], r[k][0])) for k in ("wind_mps", "told_wind_mps", "estimate_wind_mps")}
    off = lambda k: abs((ang[k] - ang["wind_mps"] + 180) % 360 - 180)  # noqa: E731
    assert off("told_wind_mps") == pytest.approx(40.0, abs=1e-3) and off("estimate_wind_mps") < 35.0


@pytest.mark.slow
def test_several_missions_are_summarised(tmp_path):
    out = tmp_path / "s"
    robot_cli.main(["--policy", "random", "--missions", "3", "--seed", "5", "--duration", "130", "--out", str(out)])
    s = json.loads((out / "missions.json").read_text())
    assert s["missions"] == 3 and len(s["per_mission"]) == 3 and s["seeds"] == [5, 7]
    e = np.array([m["emd_at_120s"] for m in s["per_mission"]])
    assert np.isclose(s["emd_at_120s"]["mean"], e.mean()) and np.isclose(s["emd_at_120s"]["se"], e.std(ddof=1) / 3**0.5)
