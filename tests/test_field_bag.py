"""Recorded ROS 2 bags (gsljax.field.bag, `python -m gsljax.replay BAG`): bags the tests write with rosbags, in
both storage formats, with AMCL, odometry and stamped poses. Each reading's position against the robot's
analytic path (it drives at constant velocity, so the interpolation between poses is exact), a MOX reading in
ohms against MAPIRlab's formula, a gap in the pose stream, wrong topics, and the CLI's estimate against the CSV
replay of a log written by hand from that path."""

import json

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from gsljax.field import bag, replay
from gsljax.physics.world import Area
from tests.helpers import benchmark

AREA = Area(12.0, 9.0, (8, 6))  # 1.5 m cells
ORIGIN = (-3.0, 2.0)  # the area's lower-left corner in the map frame
V0, P0 = np.array([0.35, 0.2]), np.array([-2.0, 2.5])  # m/s, the map-frame start


def path_at(t):
    return P0 + np.outer(t, V0) if np.ndim(t) else P0 + t * V0


_bench = benchmark("bag")  # the benchmark's message builders: one writer of test bags
_pose, _gas = _bench.pose_message, _bench.gas_message


def write_bag(path, pose_times, gas, storage="sqlite3", pose_type="geometry_msgs/msg/PoseWithCovarianceStamped",
              extra_topic=True):  # fmt: skip
    """A rosbag2 at ``path``: poses of the analytic path at ``pose_times`` on /amcl_pose (or /odom), the gas
    messages ``gas`` ``[(t, msg, msgtype)]`` on /PID/Sensor_reading, and an unrelated /scan-like topic."""
    store = bag.typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    topic = "/odom" if pose_type == "nav_msgs/msg/Odometry" else "/amcl_pose"
    with Writer(path, version=9, storage_plugin=plugin) as w:
        pc = w.add_connection(topic, pose_type, typestore=store)
        gc = w.add_connection("/PID/Sensor_reading", gas[0][2], typestore=store)
        events = [(t, pc, _pose(store, pose_type, t, path_at(t)), pose_type) for t in pose_times]
        events += [(t, gc, m, ty) for t, m, ty in gas]
        if extra_topic:
            xc = w.add_connection("/battery", "std_msgs/msg/Float32", typestore=store)
            events += [(t, xc, store.types["std_msgs/msg/Float32"](data=12.0), "std_msgs/msg/Float32") for t in (1, 5)]
        for t, con, msg, ty in sorted(events, key=lambda e: e[0]):
            w.write(con, int(round((100.0 + t) * 1e9)), store.serialize_cdr(msg, ty))  # received 100 s later
    return path, topic


@pytest.mark.parametrize(
    "storage, pose_type",
    [("sqlite3", "geometry_msgs/msg/PoseWithCovarianceStamped"), ("mcap", "nav_msgs/msg/Odometry"),
     ("mcap", "geometry_msgs/msg/PoseStamped")],
)  # fmt: skip
def test_each_reading_is_at_the_pose_interpolated_at_its_stamp(tmp_path, storage, pose_type):
    store = bag.typestore()
    pose_times = 0.01 + np.arange(0.0, 20.0, 0.1)  # 10 Hz (a zero stamp would mean none)
    gas_t = 0.037 + np.arange(0.0, 19.5, 0.25)  # 4 Hz, between the poses
    values = 0.5 + np.sin(gas_t)
    gas = [(t, _gas(store, t, v), bag.GAS_SENSOR) for t, v in zip(gas_t, values, strict=True)]
    path, topic = write_bag(tmp_path / "b", pose_times, gas, storage, pose_type)
    for where in (path, *path.glob("*.mcap")):  # the bag's directory, or its bare MCAP file
        got = bag.read(where, topic, "/PID/Sensor_reading")
        np.testing.assert_allclose(np.stack([got.x, got.y], -1), path_at(gas_t), atol=1e-9)
        np.testing.assert_allclose(got.value, values, rtol=1e-15)
        np.testing.assert_allclose(got.t, gas_t - gas_t[0], atol=1e-9)
        assert got.start_s == pytest.approx(gas_t[0]) and got.index.tolist() == list(range(1, len(gas_t) + 1))
        assert got.units == ("ppm",) and got.gas_type == bag.GAS_SENSOR and got.pose_type == pose_type
    # In the area: less the origin; written back as a CSV log, the replay reads the same readings.
    log = replay.from_bag(got, AREA, ORIGIN)
    np.testing.assert_allclose(log.points, path_at(gas_t) - ORIGIN, atol=1e-9)
    replay.write_log(log, tmp_path / "log.csv")
    back = replay.read_log(tmp_path / "log.csv", AREA)
    for k in ("t", "x", "y", "value"):
        np.testing.assert_array_equal(getattr(back, k), getattr(log, k))


def test_sensor_units_ohms_and_plain_values(tmp_path):
    """A MOX reading in ohms becomes ppm by MAPIRlab's rule, (R / 50 kΩ / a)^(1/b); ppb and volts are kept in
    their unit (recorded); ohms without a calibration, temperatures and NaN are refused naming the message;
    std_msgs/Float64 readings (no header) take the time the bag received them."""
    store = bag.typestore()
    a, b = 0.8, -0.6
    gas = [(1.05, _gas(store, 1.05, 20_000.0, bag.OHM, (a, b)), bag.GAS_SENSOR),
           (1.55, _gas(store, 1.55, 7.5, 4), bag.GAS_SENSOR),
           (2.05, _gas(store, 2.05, 0.3, 1), bag.GAS_SENSOR)]  # fmt: skip
    path, topic = write_bag(tmp_path / "units", 0.01 + np.arange(0.0, 5.0, 0.1), gas)
    got = bag.read(path, topic, "/PID/Sensor_reading")
    np.testing.assert_allclose(got.value, [(20_000.0 / 50_000.0 / a) ** (1 / b), 7.5, 0.3], rtol=1e-12)
    assert got.units == ("V", "ppb", "ppm")
    for raw, units, calib, match in ((9e3, bag.OHM, (0.0, 0.0), "a reading in ohms needs calib_a > 0 and calib_b != 0"),
                                     (21.5, 100, (0.0, 0.0), r"raw_units 100 \(°C\) is not a gas reading"),
                                     (float("nan"), 3, (0.0, 0.0), "value nan is not finite")):  # fmt: skip
        bad = gas[:1] + [(1.3, _gas(store, 1.3, raw, units, calib), bag.GAS_SENSOR)]
        path, topic = write_bag(tmp_path / f"bad{units}{raw}", 0.01 + np.arange(0.0, 5.0, 0.1), bad)
        with pytest.raises(ValueError, match=r"/PID/Sensor_reading message 2 \(t = 1\.300 s\): " + match):
            bag.read(path, topic, "/PID/Sensor_reading")
        kept = bag.read(path, topic, "/PID/Sensor_reading", skip_bad=True)
        assert kept.index.tolist() == [1] and kept.skipped[0][0] == 2
    f64 = "std_msgs/msg/Float64"
    plain = [(t, store.types[f64](data=float(t) ** 2), f64) for t in (0.55, 1.25)]
    # No header: a Float64 reading is at the time the bag received it (100 s after its t here), so the poses are
    # stamped on that clock.
    path, topic = write_bag(tmp_path / "f64", 100.0 + np.arange(0.0, 3.0, 0.1), plain)
    got = bag.read(path, topic, "/PID/Sensor_reading")
    np.testing.assert_allclose(got.value, [0.55**2, 1.25**2])
    np.testing.assert_allclose(np.stack([got.x, got.y], -1), path_at(np.array([100.55, 101.25])), atol=1e-9)
    assert got.start_s == pytest.approx(100.55) and got.units == ("unknown",)


def test_a_gap_in_the_poses_wrong_topics_and_points_outside(tmp_path):
    store = bag.typestore()
    pose_times = np.concatenate([np.arange(0.1, 4.0, 0.1), np.arange(6.5, 10.0, 0.1)])  # none in (3.9, 6.5)
    gas_t = np.array([1.02, 3.95, 5.0, 7.03, 9.85, 12.0])
    gas = [(t, _gas(store, t, 0.1), bag.GAS_SENSOR) for t in gas_t]
    path, topic = write_bag(tmp_path / "gap", pose_times, gas, "mcap")
    with pytest.raises(ValueError, match=r"message 2 \(t = 3\.950 s\): the poses around it are 2\.6 s apart"):
        bag.read(path, topic, "/PID/Sensor_reading")
    got = bag.read(path, topic, "/PID/Sensor_reading", skip_bad=True)
    assert got.index.tolist() == [1, 4, 5] and [k for k, _ in got.skipped] == [2, 3, 6]
    assert "after the last pose" in got.skipped[2][1]
    assert bag.read(path, topic, "/PID/Sensor_reading", max_pose_gap=3.0, skip_bad=True).index.tolist() == [
        1,
        2,
        3,
        4,
        5,
    ]
    with pytest.raises(ValueError, match=r"no gas topic '/gas' in the bag; its topics: .*/amcl_pose \(geometry_msgs"):
        bag.read(path, topic, "/gas")
    with pytest.raises(ValueError, match="the pose topic /battery is std_msgs/msg/Float32, expected one of"):
        bag.read(path, "/battery", "/PID/Sensor_reading")
    (tmp_path / "junk.mcap").write_text("not a bag")
    with pytest.raises(ValueError, match="junk.mcap: cannot read the bag"):
        bag.read(tmp_path / "junk.mcap", topic, "/PID/Sensor_reading")
    with pytest.raises(ValueError, match="no such bag"):
        bag.read(tmp_path / "nothing", topic, "/PID/Sensor_reading")
    # Outside the area once placed: refused naming the message, or skipped with the bag's own.
    with pytest.raises(ValueError, match=r"message 5: the reading at \(1\.4475, 4\.47\) m in the pose frame"):
        replay.from_bag(got, Area(4.0, 3.0, (4, 3)), ORIGIN)
    log = replay.from_bag(got, Area(4.0, 3.0, (4, 3)), ORIGIN, skip_bad=True)
    assert log.lines.tolist() == [1, 4] and [k for k, _ in log.skipped] == [2, 3, 5, 6]


def test_the_replay_cli_on_a_bag_is_the_csv_replay_of_its_path(tmp_path, capsys):
    """`python -m gsljax.replay BAG --origin ... --to-csv`: the estimate equals the CSV replay of a log written by
    hand from the robot's analytic path; sources.json reports the bag; a CSV with bag options is refused."""
    from tests.test_field_replay import SMALL

    store = bag.typestore()
    gas_t = 0.011 + np.arange(0.0, 30.0, 0.5)
    values = 1.0 + 0.5 * np.cos(0.3 * gas_t)
    gas = [(t, _gas(store, t, v), bag.GAS_SENSOR) for t, v in zip(gas_t, values, strict=True)]
    path, topic = write_bag(tmp_path / "run", 0.005 + np.arange(0.0, 31.0, 0.2), gas, "mcap")
    pts = path_at(gas_t) - ORIGIN
    rows = "\n".join(
        f"{float(t)!r},{float(p[0])!r},{float(p[1])!r},{float(v)!r}"
        for t, p, v in zip(gas_t - gas_t[0], pts, values, strict=True)
    )
    (tmp_path / "hand.csv").write_text("t,x,y,value\n" + rows + "\n")
    base = ["--area", "12", "9", "--grid", "8", "6", "--wind", "0.2", "0.1", "--diffusivity", "0.5", "--no-figure",
            *SMALL]  # fmt: skip
    got = replay.main([str(path), "--origin", *map(str, ORIGIN), "--to-csv", str(tmp_path / "bag.csv"),
                       "--out", str(tmp_path / "b"), *base])  # fmt: skip
    want = replay.main([str(tmp_path / "hand.csv"), "--out", str(tmp_path / "c"), *base])
    a, b = np.load(tmp_path / "b" / "estimate.npz"), np.load(tmp_path / "c" / "estimate.npz")
    for k in ("f_mean", "f_var", "u_mean", "u_var"):
        np.testing.assert_allclose(a[k], b[k], rtol=1e-6, atol=1e-12)
    assert got["readings"] == want["readings"] == gas_t.size and got["sources"][0]["cell"] == want["sources"][0]["cell"]
    assert got["bag"]["gas_type"] == bag.GAS_SENSOR and got["bag"]["units"] == ["ppm"] and want["bag"] is None
    assert got["bag"]["origin_m"] == list(ORIGIN) and json.loads((tmp_path / "b" / "sources.json").read_text())["bag"]
    written = replay.read_log(tmp_path / "bag.csv", AREA)
    np.testing.assert_allclose(written.points, pts, atol=1e-9)
    for extra, match in ((["--gas-topic", "/nope"], "no gas topic '/nope'"),
                         (["--origin", "0", "0"], "outside the 12 x 9 m area")):  # fmt: skip
        with pytest.raises(SystemExit):
            replay.main([str(path), *extra, "--out", str(tmp_path / "x"), *base])
        assert match in capsys.readouterr().err
    with pytest.raises(SystemExit):
        replay.main(
            [str(tmp_path / "hand.csv"), "--to-csv", str(tmp_path / "y.csv"), "--out", str(tmp_path / "y"), *base]
        )
    assert "the log is a CSV already" in capsys.readouterr().err
