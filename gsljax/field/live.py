"""``python -m gsljax.ros``: a gas source localisation mission on a live ROS 2 robot through rosbridge.

    python -m gsljax.ros --rosbridge ws://HOST:9090 (--policy NAME | --checkpoint RUN) --area W H --grid NX NY
        --wind WX WY --diffusivity K --origin X0 Y0 [--pose-topic /amcl_pose] [--gas-topic /PID/Sensor_reading]
        [--dwell 2] [--waypoints N] --out DIR

A :class:`gsljax.field.mission.Mission` picks each next cell; its centre goes to Nav2 as a ``NavigateToPose`` goal
in ``map`` (the area's lower-left corner at ``--origin``). On success the robot dwells ``--dwell`` seconds and the
mission observes the mean of the gas readings that arrived while it stood there (never one taken while driving),
at the pose it stood at; a goal aborted, cancelled or unanswered within ``--goal-timeout`` marks that cell
unreachable and another is asked for. After each measurement the estimate is published: the source map as
``nav_msgs/OccupancyGrid`` (``--map-topic``) and the candidate sources as JSON in ``std_msgs/String``
(``--sources-topic``), for RViz. A lost connection is reconnected and the mission goes on where it was: the goal
or the dwell it interrupted is done again, no measurement lost. ``DIR/measurements.csv`` is the log in the
replay's format, ``DIR/sources.json`` the estimate, ``DIR/mission.json`` the goals with their statuses and times.

No rosbridge, a missing topic, a wrong type or no pose within ``--pose-timeout`` is a one-line error, exit 2.
Needs ``roslibpy`` (``pip install 'gsljax[ros]'``); the robot runs ``rosbridge_server`` (port 9090) and rosapi.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from gsljax import config as config_lib
from gsljax import inverse
from gsljax.field.mission import Mission
from gsljax.field.replay import Log, map_report, report, write_log
from gsljax.field.rosbridge import SUCCEEDED, Link, LinkError, occupancy_grid, sources_message
from gsljax.grid import check_positive
from gsljax.physics.occupancy import obstacles_for
from gsljax.physics.world import Area
from gsljax.rl import agent


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m gsljax.ros", description=__doc__.split("\n\n")[0])
    ap.add_argument("--rosbridge", required=True, metavar="ws://HOST:PORT")
    who = ap.add_mutually_exclusive_group(required=True)
    who.add_argument("--policy", help="a baseline: greedy, lookahead, infotaxis, ...")
    who.add_argument("--checkpoint", metavar="RUN", help="a trained run's directory")
    ap.add_argument("--area", nargs=2, type=float, required=True, metavar=("W", "H"), help="metres")
    ap.add_argument("--grid", nargs=2, type=int, required=True, metavar=("NX", "NY"))
    ap.add_argument(
        "--wind",
        nargs="+",
        required=True,
        metavar="WX WY | auto | anemometer",
        help="m/s; auto: learnt; anemometer: the mean of --anemometer-topic over the first dwell",
    )
    ap.add_argument("--anemometer-topic", help="olfaction_msgs/msg/Anemometer readings (the robot's frame)")
    ap.add_argument("--anemometer-in-map", action="store_true", help="its wind_direction is in map, not the robot's")
    ap.add_argument("--learn-wind", action="store_true", help="the told wind a prior, learnt (docs/model.md §5m)")
    ap.add_argument("--diffusivity", type=float, required=True, metavar="K", help="m^2/s")
    ap.add_argument("--origin", nargs=2, type=float, default=(0.0, 0.0), metavar=("X0", "Y0"),
                    help="the area's lower-left corner in the map frame (m)")  # fmt: skip
    ap.add_argument("--pose-topic", default="/amcl_pose")
    ap.add_argument("--gas-topic", default="/PID/Sensor_reading")
    ap.add_argument("--action", default="/navigate_to_pose", help="Nav2's NavigateToPose action")
    ap.add_argument("--dwell", type=float, default=2.0, metavar="S", help="stop and measure this long (s)")
    ap.add_argument("--waypoints", type=int, default=100, metavar="N", help="goals to send")
    ap.add_argument("--max-rate", type=float, help="the strongest emission rate expected (a trained agent's)")
    ap.add_argument("--map", metavar="PATH", help="walls and obstacles: the robot's ROS map_server YAML (map frame)")
    ap.add_argument("--goal-timeout", type=float, default=120.0, metavar="S")
    ap.add_argument("--pose-timeout", type=float, default=10.0, metavar="S")
    ap.add_argument("--reconnect-timeout", type=float, default=60.0, metavar="S")
    ap.add_argument("--map-topic", default="/gsljax/source_map")
    ap.add_argument("--sources-topic", default="/gsljax/sources")
    ap.add_argument("--out", required=True, metavar="DIR")
    return ap


def main(argv=None):
    ap = parser()
    args = ap.parse_args(argv)
    try:
        for name in ("dwell", "goal_timeout", "pose_timeout", "reconnect_timeout"):
            check_positive("--" + name.replace("_", "-"), getattr(args, name))
        if args.waypoints < 0:
            raise ValueError(f"--waypoints: must be >= 0, got {args.waypoints}")
        out = config_lib.check_output_dir(args.out, "--out")
        if args.wind == ["anemometer"] and not args.anemometer_topic:
            raise ValueError("--wind anemometer: give the --anemometer-topic")
        wind = args.wind[0] if args.wind in (["auto"], ["anemometer"]) else tuple(float(a) for a in args.wind)
        origin = np.asarray(args.origin, float)
        link = Link(args.rosbridge, args.pose_topic, args.gas_topic, timeout=args.pose_timeout,
                    anemometer_topic=args.anemometer_topic, anemometer_in_map=args.anemometer_in_map)  # fmt: skip
    except (ValueError, LinkError, ImportError) as err:
        print(f"python -m gsljax.ros: error: {err}", file=sys.stderr)
        return 2
    try:
        return _run(args, link, out, wind, origin)
    except (ValueError, LinkError) as err:
        print(f"python -m gsljax.ros: error: {err}", file=sys.stderr)
        return 2
    finally:
        link.close()


def _run(args, link: Link, out: Path, wind, origin) -> int:
    floor = None
    if args.map:  # the robot's map in its own frame: the area's corner at --origin in it
        floor = obstacles_for(args.map, Area(*args.area, tuple(args.grid)), offset=tuple(origin))
    config = None
    if args.learn_wind:  # the policy's own model, the wind learnt
        base = inverse.SBLConfig() if args.policy else agent.load_config(Path(args.checkpoint)).env.inverse
        config = dataclasses.replace(base, learn_wind=True)
    start = np.asarray(link.wait_pose(args.pose_timeout)) - origin
    measured_wind = None
    if wind == "anemometer":  # the robot stands one dwell at its start: the mean wind then is the one told
        begin = time.monotonic()
        time.sleep(args.dwell)
        measured_wind = link.wind_between(begin, time.monotonic())
        if measured_wind is None:
            raise LinkError(f"no reading on --anemometer-topic {args.anemometer_topic} within {args.dwell:g} s")
        wind = measured_wind
    mission = Mission(area=tuple(args.area), grid=tuple(args.grid), wind=wind, diffusivity=args.diffusivity,
                      policy=args.checkpoint or args.policy, start=start, max_rate=args.max_rate,
                      obstacles=floor, config=config)  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    rows, goals = [], []

    def write(est):
        _write(out, args, mission, est, rows, goals, link, origin, measured_wind)

    def measure():
        """Dwell, then observe the mean of the readings that arrived meanwhile, at the pose stood at."""
        while True:
            link.wait_connected(args.reconnect_timeout)
            drops, begin = link.drops, time.monotonic()
            time.sleep(args.dwell)
            end = time.monotonic()
            values = link.readings_between(begin, end)
            if link.drops == drops and values:
                break  # else the link dropped meanwhile, or nothing arrived: stand and measure again
            if link.drops == drops and end - t0 > args.pose_timeout and not link.readings:
                raise LinkError(f"no gas reading on {args.gas_topic} within {end - t0:.3g} s")
        x, y = np.asarray(link.wait_pose(args.pose_timeout)) - origin
        value = float(np.mean(values))
        mission.observe(x, y, value)
        rows.append((end - t0, x, y, value, len(values)))
        est = mission.estimate()
        link.publish(args.map_topic, "nav_msgs/msg/OccupancyGrid",
                     occupancy_grid(est.source_map, mission.area.cell_size, origin))  # fmt: skip
        link.publish(args.sources_topic, "std_msgs/msg/String", sources_message(est.sources, origin))
        write(est)

    measure()
    for _ in range(args.waypoints):
        wx, wy = mission.next_waypoint()
        gx, gy = wx + origin[0], wy + origin[1]
        sent, resent = time.monotonic() - t0, 0
        while True:
            link.wait_connected(args.reconnect_timeout)
            result = link.navigate(gx, gy, args.goal_timeout, args.action)
            if result["status"] != "dropped":
                break
            resent += 1  # the connection was lost while the robot drove: the same goal again
        goals.append({"waypoint_m": [wx, wy], "goal_map_m": [gx, gy], "sent_s": sent,
                      "done_s": time.monotonic() - t0, "resent": resent, **result})  # fmt: skip
        if result["code"] == SUCCEEDED:
            measure()
        else:
            mission.mark_unreachable(wx, wy)
            write(mission.estimate())
    print(f"{len(rows)} measurements, {sum(g['code'] == SUCCEEDED for g in goals)} of {len(goals)} goals reached"
          f" ({link.drops} connection losses); wrote {out}/measurements.csv, sources.json, mission.json")  # fmt: skip
    return 0


def _write(out: Path, args, mission: Mission, est, rows, goals, link: Link, origin, measured_wind) -> None:
    """Rewrites the three files: the measurements, the estimate ``est`` (``sources.json``), the goals."""
    a = np.asarray(rows, float).reshape(-1, 5)
    write_log(Log(a[:, 0], a[:, 1], a[:, 2], a[:, 3], np.arange(1, len(a) + 1)), out / "measurements.csv")
    auto = args.wind == ["auto"]
    summary = {
        "rosbridge": args.rosbridge,
        **report(
            est,
            mission.area,
            a[:, 1:3],
            (0.0, 0.0) if auto else mission.wind,
            args.diffusivity,
            mission.config,
            0.1,
            auto,
        ),  # fmt: skip
        "origin_m": list(origin),
        "anemometer_wind_mps": measured_wind,
        "map": map_report(mission.obstacles, args.map, args.origin),
        "gas_units": sorted(link.units),
    }
    (out / "sources.json").write_text(json.dumps(summary, indent=1))
    record = {
        "rosbridge": args.rosbridge,
        "policy": args.checkpoint or args.policy,
        "pose_topic": [args.pose_topic, link.pose_type],
        "gas_topic": [args.gas_topic, link.gas_type],
        "dwell_s": args.dwell,
        "connection_losses": link.drops,
        "measurements": [
            {"t_s": t, "x_m": x, "y_m": y, "value": v, "readings_averaged": int(n)} for t, x, y, v, n in rows
        ],  # fmt: skip
        "goals": goals,
    }
    (out / "mission.json").write_text(json.dumps(record, indent=1))
