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


def write(path, readings: int, plugin) -> None:
    store = bag.typestore()
    ty = store.types
    duration = readings / 4.0
    t_pose, t_gas = 0.01 + np.arange(0.0, duration + 1, 0.1), 0.03 + np.arange(readings) / 4.0

    def where(t):  # a lawnmower path: 0.5 m/s along x, a 5 m step in y every 100 s
        leg, s = np.divmod(t, 100.0)
        x = np.where(leg % 2 == 0, 0.5 * s, 50.0 - 0.5 * s)
        return x, (5.0 * leg) % 50.0

    def stamp(t):
        return ty["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int((t % 1) * 1e9))

    with Writer(path, version=9, storage_plugin=plugin) as w:
        pc = w.add_connection("/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped", typestore=store)
        gc = w.add_connection("/PID/Sensor_reading", bag.GAS_SENSOR, typestore=store)
        events = [(t, 0) for t in t_pose] + [(t, 1) for t in t_gas]
        for t, kind in sorted(events):
            header = ty["std_msgs/msg/Header"](stamp=stamp(t), frame_id="map")
            if kind == 0:
                x, y = where(t)
                point = ty["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0)
                level = ty["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0)
                pose = ty["geometry_msgs/msg/Pose"](position=point, orientation=level)
                msg = ty["geometry_msgs/msg/PoseWithCovarianceStamped"](
                    header=header, pose=ty["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
                )
                w.write(pc, int(t * 1e9), store.serialize_cdr(msg, "geometry_msgs/msg/PoseWithCovarianceStamped"))
            else:
                msg = ty[bag.GAS_SENSOR](header=header, technology=51, manufacturer=0, mpn=0, raw=float(np.sin(t) ** 2),
                                         raw_units=3, raw_air=0.0, calib_a=0.0, calib_b=0.0)  # fmt: skip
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
