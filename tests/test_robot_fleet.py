"""The simulated fleet (gsljax.field.fleet, ``python -m gsljax.robot --robots R``): no two robots collide, each
keeps clear of the trees, readings where the shared mission sends them, and the path search's ``avoid``."""

import json
import types

import numpy as np
import pytest

from gsljax import robot as robot_cli
from gsljax.field import fleet, navigation, robot

CFG = robot.RobotConfig()


def _pairwise_min(trajectories) -> float:
    """The closest two robots' centres came at the logged times (m)."""
    tr = np.asarray(trajectories)[:, :, 1:]  # (R, T, 2): every robot logged at the same times
    d = np.hypot(*(tr[:, None] - tr[None]).transpose(3, 0, 1, 2))
    i, j = np.triu_indices(len(tr), 1)
    return float(d[i, j].min())


def test_a_fleet_mission_keeps_its_robots_apart_and_clear_of_trees(tmp_path):
    out = tmp_path / "f"
    robot_cli.main(["--robots", "3", "--seed", "3", "--duration", "60", "--trees", "25", "--out", str(out)])
    res = json.loads((out / "mission.json").read_text())
    assert res["robots"] == 3 and res["policy"] == "coordinated_greedy"  # a fleet's default
    trees, tr = np.asarray(res["trees"]), np.asarray(res["trajectories"])
    assert tr.shape[0] == 3 and (np.diff(tr[:, :, 0], axis=0) == 0).all()  # logged together at 2 Hz
    for r in range(3):
        assert navigation.clearance(tr[r, :, 1:], trees, np.zeros((0, 4))).min() >= CFG.robot_radius_m - 1e-9
        speed = np.hypot(*np.diff(tr[r, :, 1:], axis=0).T) / np.diff(tr[r, :, 0])
        assert speed.max() <= CFG.max_speed_mps * (1 + 1e-6)
    assert _pairwise_min(tr) >= 2 * CFG.robot_radius_m and res["min_separation_m"] >= 2 * CFG.robot_radius_m
    # The readings: every robot reads its start, then one per arrival; their cells never shared at any time, each
    # robot's next cell a neighbour of its last.
    who, times = np.asarray(res["robot"]), np.asarray(res["time_s"])
    assert (who[:3] == [0, 1, 2]).all() and (times[:3] == 0).all() and (np.diff(times) >= 0).all()
    assert np.bincount(who).tolist() == res["measurements_per_robot"] and min(res["measurements_per_robot"]) >= 4
    cell = lambda p: tuple(np.floor(np.asarray(p) / (50 / 14)).astype(int))  # noqa: E731
    starts = [cell(p) for p in res["starts"]]
    assert len(set(starts)) == 3
    for r in range(3):
        wp = [starts[r]] + [cell(p) for p in res["waypoints"][r]]
        arrived = wp[: int((who == r).sum())]  # the last waypoint may not have been reached
        assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 for a, b in zip(arrived[:-1], arrived[1:], strict=True))
    assert len(res["emd"]) == len(times) and np.isfinite(res["emd"]).all()
    assert (out / "mission.png").stat().st_size > 10_000


class _HeadOn:
    """A mission that sends each of two robots far beyond the other and back (a real one never crosses them):
    they meet head-on on the line between their starts."""

    def __init__(self, *, start, grid, **_):
        self.starts, self.legs, self.reads, self.shape = np.asarray(start, float), [0, 0], [], tuple(grid)

    def observe(self, x, y, value, t=None, *, robot):
        self.reads.append((robot, x, y))

    def next_waypoint(self, *, robot):
        self.legs[robot] += 1
        here, other = self.starts[robot], self.starts[1 - robot]
        return tuple(np.clip(other + 3 * (other - here), 2.0, 23.0) if self.legs[robot] % 2 else here)

    def mark_unreachable(self, x, y, *, robot):
        raise AssertionError(f"robot {robot} gave up ({x}, {y})")

    def source_map(self):
        return np.zeros(self.shape)

    def estimate(self):
        return types.SimpleNamespace(wind=None, sources=[], source_map=np.zeros(self.shape))


def test_robots_meeting_head_on_wait_then_pass_each_other():
    made = []
    cfg = robot.RobotConfig(size_m=25.0, grid=7, trees=0)
    res = fleet.run_fleet(0, cfg, "greedy", 60.0, 2, mission_class=lambda **kw: made.append(_HeadOn(**kw)) or made[-1])
    assert res["replans"] >= 1  # they met and one planned around the other
    # Both got past the other to the far goal (on the other side of the other's start) and back, never closer
    # than the step rule allows.
    reads = np.array([(r, x) for r, x, _ in made[0].reads])
    s = np.asarray(res["starts"])[:, 0]
    for r in (0, 1):
        xs = reads[reads[:, 0] == r, 1]
        assert len(xs) >= 3 and np.any(np.sign(xs - s[1 - r]) == np.sign(s[1 - r] - s[r]))
    assert res["min_separation_m"] >= 2 * cfg.robot_radius_m + fleet.GAP_M - 1e-9
    assert _pairwise_min(res["trajectories"]) >= 2 * cfg.robot_radius_m + fleet.GAP_M - 1e-9


def test_paths_avoid_the_other_robots():
    search = CFG.path_search(np.zeros((0, 3)), None)
    a, b, other = np.array([10.0, 25.0]), np.array([40.0, 25.0]), (25.0, 25.0, CFG.robot_radius_m)
    straight = search.path(a, b)
    assert navigation.clearance(straight, np.array([other]), np.zeros((0, 4))).min() < 0  # through it
    around = search.path(a, b, avoid=[other])
    assert np.allclose(around[[0, -1]], [a, b])
    assert navigation.clearance(around, np.array([other]), np.zeros((0, 4))).min() >= CFG.inflate_m - search.res
    assert search.path(a, np.array([25.5, 25.0]), avoid=[other]) is None  # the goal beside the other robot
    assert np.array_equal(search.path(a, b), straight)  # avoid is for that path only


def test_bad_fleets_are_refused(tmp_path, capsys):
    for args, match in (
        (["--robots", "0"], "--robots must be >= 1"),
        (["--robots", "2", "--start", "5", "5"], "--start: one robot's"),
        (["--policy", "coordinated_greedy"], "coordinates a fleet"),
    ):
        with pytest.raises(SystemExit):
            robot_cli.main(args + ["--seed", "0", "--duration", "5", "--out", str(tmp_path / "o")])
        assert match in capsys.readouterr().err, args
    with pytest.raises(ValueError, match="does not fit the area's 14 x 14 cells"):
        fleet.run_fleet(0, CFG, "greedy", 5.0, 197)
    with pytest.raises(ValueError, match="a fleet has >= 2 robots"):
        fleet.run_fleet(0, CFG, "greedy", 5.0, 1)
