"""``python -m gsljax.ros`` against a fake rosbridge (tests/rosbridge_fake.py: a WebSocket server on 127.0.0.1 backed
by a simulated robot), driven by the real ``roslibpy`` client in a subprocess: goals at cell centres in the map
frame, an aborted and an unanswered goal never sent again, measurements that equal the truth where the robot
stood (never one taken while driving), the estimate published for RViz, a dropped connection survived with no
measurement lost, the source found; and the one-line errors (exit 2) of a missing topic, a wrong type, no robot."""

import csv
import json
import socket
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from gsljax.physics import forward
from tests.conftest import subprocess_env
from tests.rosbridge_fake import ANEMOMETER_TOPIC, DRIVING, FakeRosbridge

SHAPE, ORIGIN, SOURCE, WIND = (8, 6), (-3.0, 2.0), (6, 3), (0.3, 0.1)  # 1 m cells; K = 1 m²/s


def _field():
    u = np.zeros(SHAPE)
    u[SOURCE] = 1.0
    return np.asarray(forward.solve(jnp.asarray(u), jnp.asarray(WIND)), np.float64)


def _run(url, out, *extra, timeout=240, policy="greedy"):
    cmd = [sys.executable, "-m", "gsljax.ros", "--rosbridge", url, "--policy", policy, "--area", "8", "6",
           "--grid", "8", "6", "--wind", *map(str, WIND), "--diffusivity", "1", "--origin", *map(str, ORIGIN),
           "--out", str(out), *extra]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=subprocess_env())


@pytest.mark.slow  # a live mission end to end: the CLI's process compiles its mission (~20 s)
def test_a_live_mission_through_rosbridge(tmp_path):
    f = _field()
    start = np.array(ORIGIN) + (1.5, 1.5)
    srv = FakeRosbridge(f, 1.0, ORIGIN, start, abort={3}, silent={5}, drop_after_goal=7, drop_during_goal=10)
    try:
        r = _run(srv.url, tmp_path / "m", "--dwell", "0.15", "--waypoints", "24", "--goal-timeout", "1.0",
                 "--learn-wind")  # fmt: skip
    finally:
        srv.close()
    assert r.returncode == 0, r.stderr[-3000:]
    record = json.loads((tmp_path / "m" / "mission.json").read_text())
    goals = record["goals"]
    assert len(goals) == 24 and len(srv.goals) == 24 + 1  # the goal the dropped connection caught, sent again
    assert goals[9]["resent"] == 1 and goals[9]["status"] == "succeeded" and srv.goals[9] == srv.goals[10]
    for g in goals:  # at the centre of a cell, in the map frame
        centre = (np.array(g["goal_map_m"]) - ORIGIN) / 1.0 - 0.5
        np.testing.assert_allclose(centre, np.round(centre), atol=1e-9)
        np.testing.assert_allclose(g["goal_map_m"], np.array(g["waypoint_m"]) + ORIGIN, atol=1e-12)
    assert goals[2]["status"] == "aborted" and goals[2]["error_code"] == 203 and goals[2]["error_msg"]
    assert goals[4]["status"] == "timeout"
    for k in (2, 4):  # unreachable: never asked for again
        assert all(g["waypoint_m"] != goals[k]["waypoint_m"] for g in goals[k + 1 :])
    # The connection dropped right after the 7th goal's result (the dwell done again) and while the 10th drove (sent
    # again): reconnected both times, no measurement lost.
    assert record["connection_losses"] == 2 and srv.connections == 3 and goals[6]["status"] == "succeeded"
    reached = sum(g["status"] == "succeeded" for g in goals)
    rows = list(csv.DictReader(open(tmp_path / "m" / "measurements.csv")))
    assert len(rows) == len(record["measurements"]) == 1 + reached  # the start and every goal reached
    for row in rows:  # the truth of the cell the robot stood in, never a reading taken while driving
        x, y, v = float(row["x"]), float(row["y"]), float(row["value"])
        assert v < DRIVING
        assert v == pytest.approx(f[int(x), int(y)], rel=1e-6)
    # The estimate for RViz: the source map as an OccupancyGrid on the area's cells, the sources as JSON.
    grids = [m for t, m in srv.published if t == "/gsljax/source_map"]
    assert len(grids) == len(rows) and srv.advertised["/gsljax/source_map"] == "nav_msgs/msg/OccupancyGrid"
    info = grids[-1]["info"]
    assert (info["width"], info["height"], info["resolution"]) == (8, 6, 1.0)
    assert (info["origin"]["position"]["x"], info["origin"]["position"]["y"]) == ORIGIN
    data = np.array(grids[-1]["data"]).reshape(6, 8).T  # row-major in y
    summary = json.loads((tmp_path / "m" / "sources.json").read_text())
    best = summary["sources"][0]
    assert data.max() == 100 and tuple(np.unravel_index(np.argmax(data), SHAPE)) == tuple(best["cell"])
    listed = json.loads([m for t, m in srv.published if t == "/gsljax/sources"][-1]["data"])
    assert listed[0]["x_map"] == pytest.approx(best["x"] + ORIGIN[0]) and listed[0]["cell"] == best["cell"]
    assert tuple(best["cell"]) == SOURCE and summary["gas_units"] == ["ppm"]  # the source found
    np.testing.assert_allclose(summary["estimate_wind_mps"], WIND, atol=0.1)  # learnt from the true one told
    assert summary["wind_learnt"] and summary["readings"] == len(rows) and summary["inverse"]["learn_wind"]
    assert summary["cells_visited"] == len({(int(float(r["x"])), int(float(r["y"]))) for r in rows})


def test_a_missing_topic_is_one_line_and_exit_2(tmp_path):
    srv = FakeRosbridge(_field(), 1.0, ORIGIN, np.array(ORIGIN) + 1.5, topics={"/amcl_pose": "geometry_msgs/msg/"
                        "PoseWithCovarianceStamped", "/scan": "sensor_msgs/msg/LaserScan"})  # fmt: skip
    try:
        r = _run(srv.url, tmp_path / "m", "--pose-timeout", "5", timeout=120)
    finally:
        srv.close()
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--gas-topic /PID/Sensor_reading: no such topic on the robot; its topics: /amcl_pose" in r.stderr
    assert "/scan (sensor_msgs/msg/LaserScan)" in r.stderr and not list((tmp_path / "m").iterdir())


@pytest.mark.slow  # three more CLI processes
def test_a_wrong_type_no_rosbridge_and_no_pose_are_one_line_and_exit_2(tmp_path):
    topics = {"/amcl_pose": "sensor_msgs/msg/Imu", "/PID/Sensor_reading": "std_msgs/msg/Float64"}
    srv = FakeRosbridge(_field(), 1.0, ORIGIN, np.array(ORIGIN) + 1.5, topics=topics)
    try:
        r = _run(srv.url, tmp_path / "a", "--pose-timeout", "5", timeout=120)
    finally:
        srv.close()
    assert r.returncode == 2 and "--pose-topic /amcl_pose is sensor_msgs/msg/Imu, expected one of" in r.stderr
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        url = f"ws://127.0.0.1:{s.getsockname()[1]}"
    r = _run(url, tmp_path / "b", "--pose-timeout", "1", timeout=120)
    assert r.returncode == 2 and f"--rosbridge {url}: no connection within 1 s" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    quiet = FakeRosbridge(_field(), 1.0, ORIGIN, np.array(ORIGIN) + 1.5, quiet_pose=True)
    try:
        r = _run(quiet.url, tmp_path / "c", "--pose-timeout", "1", timeout=120)
    finally:
        quiet.close()
    assert r.returncode == 2 and "no pose on /amcl_pose within 1 s" in r.stderr, r.stderr


@pytest.mark.slow  # two CLI processes with their missions
def test_a_gas_topic_that_falls_silent_or_reads_no_gas_stops_the_mission(tmp_path):
    """The gas topic falls silent at the third goal: the robot does not stand for ever (one line, exit 2, the
    files of what was measured kept). A sensor reporting °C: every message counted as no concentration, the reason
    named."""
    srv = FakeRosbridge(_field(), 1.0, ORIGIN, np.array(ORIGIN) + 1.5, silent_after_goal=3)
    try:
        r = _run(srv.url, tmp_path / "a", "--dwell", "0.15", "--waypoints", "400", "--pose-timeout", "1")
    finally:
        srv.close()
    assert r.returncode == 2 and "no gas reading on /PID/Sensor_reading for" in r.stderr, r.stderr[-2000:]
    assert len(r.stderr.strip().splitlines()) == 1
    record = json.loads((tmp_path / "a" / "mission.json").read_text())
    assert len(record["measurements"]) == 3 and record["gas_rejected"] == 0  # the start and the first two goals
    hot = FakeRosbridge(_field(), 1.0, ORIGIN, np.array(ORIGIN) + 1.5, gas_units=100)
    try:
        r = _run(hot.url, tmp_path / "b", "--dwell", "0.15", "--pose-timeout", "1")
    finally:
        hot.close()
    assert r.returncode == 2 and "message(s) were no concentration" in r.stderr, r.stderr[-2000:]
    assert "raw_units 100 (°C) is not a gas reading" in r.stderr


@pytest.mark.slow  # a CLI process with its mission
def test_the_wind_from_the_robots_anemometer_and_its_map(tmp_path):
    """The pose as odometry. ``--wind anemometer``: the mean of the anemometer's readings over the first dwell,
    turned from the robot's frame (the robot facing 120°) into ``map``, is the wind the mission is told; ``--map``:
    the robot's map in ``map`` (its origin (-4, 1) m, 0.25 m pixels) placed by ``--origin``: its one obstacle is
    area cell (2, 2)."""
    img = np.full((32, 40), 254, np.uint8)  # 10 x 8 m; rows from the top
    img[32 - 16 : 32 - 12, 12:16] = 0  # map x -1..0 m, y 4..5 m = area x 2..3 m, y 2..3 m: cell (2, 2)
    (tmp_path / "map.pgm").write_bytes(b"P5\n40 32\n255\n" + img.tobytes())
    (tmp_path / "map.yaml").write_text("image: map.pgm\nresolution: 0.25\norigin: [-4.0, 1.0, 0.0]\nnegate: 0\n"
                                       "occupied_thresh: 0.65\nfree_thresh: 0.196\n")  # fmt: skip
    wind = (0.25, -0.15)
    topics = {"/amcl_pose": "nav_msgs/msg/Odometry", "/PID/Sensor_reading": "olfaction_msgs/msg/GasSensor"}
    srv = FakeRosbridge(_field(), 1.0, ORIGIN, np.array(ORIGIN) + 1.5, wind=wind, yaw=np.radians(120), topics=topics)
    cmd = ["--wind", "anemometer", "--anemometer-topic", ANEMOMETER_TOPIC, "--dwell", "0.2", "--waypoints", "2",
           "--map", str(tmp_path / "map.yaml")]  # fmt: skip
    try:
        r = _run(srv.url, tmp_path / "w", *cmd)
    finally:
        srv.close()
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((tmp_path / "w" / "sources.json").read_text())
    np.testing.assert_allclose(summary["anemometer_wind_mps"], wind, atol=1e-6)
    np.testing.assert_allclose(summary["wind_mps"], wind, atol=1e-6)
    np.testing.assert_allclose(summary["model_wind_cells"], np.array(wind) * 1.0 / 1.0, atol=1e-6)  # w h / K
    assert json.loads((tmp_path / "w" / "mission.json").read_text())["pose_topic"] == [
        "/amcl_pose",
        "nav_msgs/msg/Odometry",
    ]
    # Placed by --origin (the map's own origin would put its obstacle in (3, 3)).
    assert summary["map"]["blocked"] == [[2, 2]] and summary["map"]["blocked_cells"] == 1


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--dwell", "0"], "--dwell: must be a finite number > 0, got 0.0"),
        (["--goal-timeout", "nan"], "--goal-timeout: must be a finite number > 0"),
        (["--waypoints", "-1"], "--waypoints: must be >= 0, got -1"),
        (["--wind", "anemometer"], "--wind anemometer: give the --anemometer-topic"),
        (["--rosbridge", "http://robot:9090"], "--rosbridge: expected ws://HOST:PORT, got 'http://robot:9090'"),
        (["--robots", "r1", "/r1/"], "--robots: a namespace given twice: r1 /r1/"),
        (["--robots", "r1", "2d"], "--robots: '2d' is no ROS namespace"),
        (["--robots", "a", "b", "c", "--rosbridge", "ws://h:1", "ws://h:2"], "one per robot (3), got 2"),
    ],
)
def test_bad_options_are_one_line_and_exit_2_before_connecting(tmp_path, capsys, extra, match):
    from gsljax.field import live

    base = ["--rosbridge", "ws://127.0.0.1:9", "--policy", "greedy", "--area", "8", "6", "--grid", "8", "6",
            "--wind", "0.3", "0.1", "--diffusivity", "1", "--out", str(tmp_path / "m")]  # fmt: skip
    assert live.main(base + extra) == 2
    err = capsys.readouterr().err
    assert match in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.slow  # a CLI process with a fleet's mission
def test_a_fleet_through_one_rosbridge_one_namespace_per_robot(tmp_path):
    """Three robots under /r0, /r1, /r2 of one rosbridge, coordinated Greedy: each robot's goals sent to its own
    action, each measurement the truth where that robot stood, never a robot arriving where another stands."""
    f = _field()
    fleet = {f"r{i}": np.array(ORIGIN) + (1.5 + 2 * i, 1.5) for i in range(3)}
    srv = FakeRosbridge(f, 1.0, ORIGIN, None, fleet=fleet, abort={4})
    try:
        r = _run(srv.url, tmp_path / "m", "--dwell", "0.15", "--waypoints", "5", "--goal-timeout", "2",
                 "--robots", "r0", "r1", "r2", policy="coordinated_greedy")  # fmt: skip
    finally:
        srv.close()
    assert r.returncode == 0, r.stderr[-3000:]
    record = json.loads((tmp_path / "m" / "mission.json").read_text())
    assert record["robots"] == ["r0", "r1", "r2"] and [t for t, _ in record["pose_topic"]] == [
        "/r0/amcl_pose", "/r1/amcl_pose", "/r2/amcl_pose"]  # fmt: skip
    assert len(srv.goals) == 15 and all(len(g) == 5 for g in srv.by_robot.values())
    assert not srv.shared  # no robot ever arrived in a cell another stood in
    for g in record["goals"]:  # each goal reached the robot that was sent: the fake's goals by namespace
        assert g["goal_map_m"] in [t for t, _ in srv.by_robot[g["robot"]]]
    assert sum(g["status"] == "aborted" for g in record["goals"]) == 1
    goals = record["goals"]  # the robots drive at once, not in turn: two robots' goals overlap in time
    assert any(a["robot"] != b["robot"] and a["sent_s"] < b["done_s"] and b["sent_s"] < a["done_s"]
               for a in goals for b in goals)  # fmt: skip
    rows = record["measurements"]
    reached = sum(g["status"] == "succeeded" for g in record["goals"])
    assert len(rows) == 3 + reached and {m["robot"] for m in rows[:3]} == {"r0", "r1", "r2"}
    for m in rows:  # the truth of the cell that robot stood in, never one taken while driving
        assert m["value"] < DRIVING and m["value"] == pytest.approx(f[int(m["x_m"]), int(m["y_m"])], rel=1e-6)
    for name in fleet:  # each robot's own readings walk from its start to neighbouring cells
        cells = [(int(m["x_m"]), int(m["y_m"])) for m in rows if m["robot"] == name]
        assert cells[0] == (1 + 2 * int(name[1]), 1) and len(cells) >= 3
    csv_rows = list(csv.DictReader(open(tmp_path / "m" / "measurements.csv")))
    assert len(csv_rows) == len(rows)  # one joint log in the replay's format
    assert json.loads((tmp_path / "m" / "sources.json").read_text())["readings"] == len(rows)
