"""Reading a recorded ROS 2 bag (gsljax.field.bag.read: deserialise, pair each reading with the interpolated
pose) against reading the same readings from the replay's CSV (gsljax.field.replay.read_log), readings/s.

    python benchmarks/bag.py [--readings 10000]

The bag: ``--readings`` GasSensor messages at 4 Hz and AMCL poses at 10 Hz of a robot driving a lawnmower path
over a 50 m square, written with rosbags in each storage format (sqlite3, MCAP); best of three reads each.
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from gsljax.field import bag, replay
from gsljax.physics.world import Area


def stamp(store, t: float):
    """A ``builtin_interfaces/msg/Time`` of ``t`` seconds."""
    sec = int(np.floor(t))
    return store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))


def pose_message(store, msgtype: str, t: float, xy, frame: str = "map"):
    """A pose at ``xy`` (m) stamped ``t``, level, as ``msgtype`` (one of :data:`gsljax.field.bag.POSE_TYPES`)."""
    ty = store.types
    header = ty["std_msgs/msg/Header"](stamp=stamp(store, t), frame_id=frame)
    point = ty["geometry_msgs/msg/Point"](x=float(xy[0]), y=float(xy[1]), z=0.0)
    level = ty["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0)
    pose = ty["geometry_msgs/msg/Pose"](position=point, orientation=level)
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return ty[msgtype](header=header, pose=pose)
    cov = ty["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
    if msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped":
        return ty[msgtype](header=header, pose=cov)
    still = ty["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0)
    twist = ty["geometry_msgs/msg/TwistWithCovariance"](
        twist=ty["geometry_msgs/msg/Twist"](linear=still, angular=still), covariance=np.zeros(36)
    )
    return ty[msgtype](header=header, child_frame_id="base_link", pose=cov, twist=twist)


def gas_message(store, t: float, raw: float, units: int = 3, calib=(0.0, 0.0)):
    """An ``olfaction_msgs/msg/GasSensor`` reading ``raw`` in ``units`` (3: ppm) stamped ``t``, a PID's."""
    header = store.types["std_msgs/msg/Header"](stamp=stamp(store, t), frame_id="pid")
    return store.types[bag.GAS_SENSOR](header=header, technology=51, manufacturer=0, mpn=0, raw=float(raw),
                                       raw_units=units, raw_air=0.0, calib_a=calib[0], calib_b=calib[1])  # fmt: skip


def write(path, readings: int, plugin) -> None:
    store = bag.typestore()
    duration = readings / 4.0
    t_pose, t_gas = 0.01 + np.arange(0.0, duration + 1, 0.1), 0.03 + np.arange(readings) / 4.0
    amcl = "geometry_msgs/msg/PoseWithCovarianceStamped"

    def where(t):  # a lawnmower path: 0.5 m/s along x, a 5 m step in y every 100 s
        leg, s = np.divmod(t, 100.0)
        x = np.where(leg % 2 == 0, 0.5 * s, 50.0 - 0.5 * s)
        return x, (5.0 * leg) % 50.0

    with Writer(path, version=9, storage_plugin=plugin) as w:
        pc = w.add_connection("/amcl_pose", amcl, typestore=store)
        gc = w.add_connection("/PID/Sensor_reading", bag.GAS_SENSOR, typestore=store)
        events = [(t, 0) for t in t_pose] + [(t, 1) for t in t_gas]
        for t, kind in sorted(events):
            if kind == 0:
                w.write(pc, int(t * 1e9), store.serialize_cdr(pose_message(store, amcl, t, where(t)), amcl))
            else:
                msg = gas_message(store, t, np.sin(t) ** 2)
                w.write(gc, int(t * 1e9), store.serialize_cdr(msg, bag.GAS_SENSOR))


def best_of(fn, repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--readings", type=int, default=10_000)
    args = ap.parse_args()
    area = Area(50.0, 50.0, (14, 14))
    n = args.readings
    with tempfile.TemporaryDirectory() as tmp:
        for plugin in (StoragePlugin.SQLITE3, StoragePlugin.MCAP):
            path = Path(tmp) / plugin.name.lower()
            write(path, n, plugin)
            readings = bag.read(path, "/amcl_pose", "/PID/Sensor_reading")
            assert readings.value.size == n
            secs = best_of(lambda p=path: bag.read(p, "/amcl_pose", "/PID/Sensor_reading"))
            print(f"bag.read, {plugin.name.lower():7s}: {n} readings (+{int(n * 2.5)} poses) in {secs:.3f} s, "
                  f"{n / secs:,.0f} readings/s")  # fmt: skip
        log = replay.from_bag(readings, area)
        csv = Path(tmp) / "log.csv"
        replay.write_log(log, csv)
        secs = best_of(lambda: replay.read_log(csv, area))
        print(f"replay.read_log of the same readings as CSV (the baseline): {secs:.3f} s, {n / secs:,.0f} readings/s")


if __name__ == "__main__":
    main()
