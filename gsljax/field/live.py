"""``python -m gsljax.ros``: a gas source localisation mission on a live ROS 2 robot through rosbridge.

    python -m gsljax.ros --rosbridge ws://HOST:9090 (--policy NAME | --checkpoint RUN) --area W H --grid NX NY
        --wind WX WY --diffusivity K --origin X0 Y0 [--pose-topic /amcl_pose] [--gas-topic /PID/Sensor_reading]
        [--dwell 2] [--waypoints N] [--robots NS1 NS2 ...] --out DIR

A :class:`gsljax.field.mission.Mission` picks each next cell; its centre goes to Nav2 as a ``NavigateToPose`` goal
in ``map`` (the area's lower-left corner at ``--origin``). On success the robot dwells ``--dwell`` seconds and the
mission observes the mean of the gas readings that arrived while it stood there (never one taken while driving),
at the pose it stood at; a goal aborted, cancelled or unanswered within ``--goal-timeout`` marks that cell
unreachable and another is asked for. After each measurement the estimate is published: the source map as
``nav_msgs/OccupancyGrid`` (``--map-topic``) and the candidate sources as JSON in ``std_msgs/String``
(``--sources-topic``), for RViz. A lost connection is reconnected and the mission goes on where it was: the goal
or the dwell it interrupted is done again, no measurement lost. ``DIR/measurements.csv`` is the log in the
replay's format, ``DIR/sources.json`` the estimate, ``DIR/mission.json`` the goals with their statuses and times.

A fleet (``--robots NS1 NS2 ...``, docs/teams.md): one :class:`gsljax.field.rosbridge.Link` per robot (``--rosbridge``
one for all, or one per robot), each robot's topics and action those named with ``/NS`` before them
(``/NS1/amcl_pose``, ``/NS1/navigate_to_pose``), one ``Mission(robots=R)``: every robot drives, dwells and asks for
its next waypoint on its own thread, the shared mission under one lock, so none waits for the others and none is
sent to a cell another stands in or heads for. ``--waypoints`` counts each robot's goals; the measurements and
goals say which robot. An error of one robot stops the fleet (naming the robot); one boxed in for good stops alone.

No rosbridge, a missing topic, a wrong type or no pose within ``--pose-timeout`` is a one-line error, exit 2.
Needs ``roslibpy`` (``pip install 'gsljax[ros]'``); the robot runs ``rosbridge_server`` (port 9090) and rosapi.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import threading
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
    ap.add_argument("--rosbridge", required=True, nargs="+", metavar="ws://HOST:PORT", help="the robot's; a fleet's: "
                    "one for all, or one per robot")  # fmt: skip
    ap.add_argument("--robots", nargs="+", metavar="NS", help="a fleet on one shared posterior (docs/teams.md): the "
                    "robots' namespaces, each robot's topics and action those below under /NS")  # fmt: skip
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
        names = namespaces(args.robots)
        if len(args.rosbridge) not in (1, len(names)):
            raise ValueError(f"--rosbridge: one for every robot, or one per robot ({len(names)}), got "
                             f"{len(args.rosbridge)}")  # fmt: skip
        urls = args.rosbridge * len(names) if len(args.rosbridge) == 1 else args.rosbridge
        for url in urls:  # every address checked before any connection
            Link.address(url)
    except (ValueError, LinkError, ImportError) as err:
        print(f"python -m gsljax.ros: error: {err}", file=sys.stderr)
        return 2
    links = []
    try:
        for i, (ns, url) in enumerate(zip(names, urls, strict=True)):
            pre = f"/{ns}" if ns else ""
            anemometer = pre + args.anemometer_topic if args.anemometer_topic and i == 0 else None
            links.append(Link(url, pre + args.pose_topic, pre + args.gas_topic, timeout=args.pose_timeout,
                              anemometer_topic=anemometer, anemometer_in_map=args.anemometer_in_map,
                              action=pre + args.action))  # fmt: skip
        return _run(args, links, names, out, wind, origin)
    except (ValueError, LinkError, ImportError) as err:
        print(f"python -m gsljax.ros: error: {err}", file=sys.stderr)
        return 2
    finally:
        for link in links:
            link.close()


def namespaces(given) -> list[str]:
    """The robots' namespaces (``--robots``), without their slashes; ``[""]`` for one robot without one.

    Raises:
        ValueError: a name ROS would refuse, or one given twice."""
    if not given:
        return [""]
    names = [str(ns).strip("/") for ns in given]
    for ns, raw in zip(names, given, strict=True):
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*", ns):
            raise ValueError(f"--robots: {raw!r} is no ROS namespace (letters, digits and underscores, not first a "
                             "digit)")  # fmt: skip
    if len(set(names)) < len(names):
        raise ValueError(f"--robots: a namespace given twice: {' '.join(given)}")
    return names


def _run(args, links: list[Link], names, out: Path, wind, origin) -> int:
    floor = None
    if args.map:  # the robot's map in its own frame: the area's corner at --origin in it
        floor = obstacles_for(args.map, Area(*args.area, tuple(args.grid)), offset=tuple(origin))
    config = None
    if args.learn_wind:  # the policy's own model, the wind learnt
        base = inverse.SBLConfig() if args.policy else agent.load_config(Path(args.checkpoint)).env.inverse
        config = dataclasses.replace(base, learn_wind=True)
    starts = np.array([np.asarray(link.wait_pose(args.pose_timeout)) - origin for link in links])
    measured_wind = None
    if wind == "anemometer":  # robot 0 stands one dwell at its start: the mean wind then is the one told
        begin = time.monotonic()
        time.sleep(args.dwell)
        measured_wind = links[0].wind_between(begin, time.monotonic())
        if measured_wind is None:
            raise LinkError(f"no reading on --anemometer-topic {args.anemometer_topic} within {args.dwell:g} s")
        wind = measured_wind
    fleet = {} if len(links) == 1 else {"robots": len(links)}
    mission = Mission(area=tuple(args.area), grid=tuple(args.grid), wind=wind, diffusivity=args.diffusivity,
                      policy=args.checkpoint or args.policy, start=starts[0] if not fleet else starts,
                      max_rate=args.max_rate, obstacles=floor, config=config, **fleet)  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    shared = _Shared(args, mission, links, names, out, origin, measured_wind)
    robots = [_Robot(r, link, shared) for r, link in enumerate(links)]
    if not fleet:
        robots[0].run()
    else:  # every robot on its own thread, the mission shared under one lock
        threads = [threading.Thread(target=r.run, name=f"gsljax robot {r.name}", daemon=True) for r in robots]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        if shared.error is not None:
            raise shared.error
    goals = shared.goals
    print(f"{len(shared.rows)} measurements, {sum(g['code'] == SUCCEEDED for g in goals)} of {len(goals)} goals "
          f"reached ({sum(link.drops for link in links)} connection losses); wrote {out}/measurements.csv, "
          "sources.json, mission.json")  # fmt: skip
    return 0


class _Shared:
    """What a mission's robots share: the mission (under :attr:`lock`), the measurements and goals so far, the
    files; the first error a robot met (the others then stop)."""

    def __init__(self, args, mission: Mission, links, names, out: Path, origin, measured_wind):
        self.args, self.mission, self.links, self.names = args, mission, links, names
        self.out, self.origin, self.measured_wind = out, origin, measured_wind
        self.lock, self.stop = threading.Lock(), threading.Event()
        self.rows, self.goals, self.error, self.t0 = [], [], None, time.monotonic()

    def write(self, est) -> None:
        """Rewrites the three files (the caller holds :attr:`lock`): the measurements, the estimate ``est``
        (``sources.json``), the goals."""
        args, mission, links, fleet = self.args, self.mission, self.links, len(self.links) > 1
        a = np.asarray([row[:5] for row in self.rows], float).reshape(-1, 5)
        write_log(Log(a[:, 0], a[:, 1], a[:, 2], a[:, 3], np.arange(1, len(a) + 1)), self.out / "measurements.csv")
        auto = args.wind == ["auto"]
        summary = {
            "rosbridge": args.rosbridge if fleet else args.rosbridge[0],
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
            "origin_m": list(self.origin),
            "anemometer_wind_mps": self.measured_wind,
            "map": map_report(mission.obstacles, args.map, args.origin),
            "gas_units": sorted(set().union(*(link.units for link in links))),
        }
        (self.out / "sources.json").write_text(json.dumps(summary, indent=1))
        record = {
            "rosbridge": summary["rosbridge"],
            "policy": args.checkpoint or args.policy,
            **({"robots": self.names} if fleet else {}),
            "pose_topic": [[link.pose_topic, link.pose_type] for link in links]
            if fleet
            else [links[0].pose_topic, links[0].pose_type],
            "gas_topic": [[link.gas_topic, link.gas_type] for link in links]
            if fleet
            else [links[0].gas_topic, links[0].gas_type],
            "dwell_s": args.dwell,
            "connection_losses": [link.drops for link in links] if fleet else links[0].drops,
            "gas_rejected": [link.rejected for link in links] if fleet else links[0].rejected,
            "measurements": [
                {
                    "t_s": t,
                    "x_m": x,
                    "y_m": y,
                    "value": v,
                    "readings_averaged": int(n),
                    **({"robot": self.names[r]} if fleet else {}),
                }
                for t, x, y, v, n, r in self.rows
            ],  # fmt: skip
            "goals": self.goals,
        }
        (self.out / "mission.json").write_text(json.dumps(record, indent=1))


class _Robot:
    """One robot of the mission: its goals and measurements in turn (``robot=`` its index in a fleet)."""

    def __init__(self, index: int, link: Link, shared: _Shared):
        self.index, self.link, self.shared = index, link, shared
        self.name = shared.names[index]
        self.who = {"robot": index} if len(shared.links) > 1 else {}

    def run(self) -> None:
        try:
            self._run()
        except Exception as err:  # a fleet's robot: the first error stops the others and is the mission's
            if len(self.shared.links) == 1:
                raise
            with self.shared.lock:
                if self.shared.error is None:
                    self.shared.error = (
                        type(err)(f"robot {self.name}: {err}") if isinstance(err, ValueError | LinkError) else err
                    )
            self.shared.stop.set()

    def _run(self) -> None:
        args, shared, mission, link = self.shared.args, self.shared, self.shared.mission, self.link
        self.measure()
        for _ in range(args.waypoints):
            if shared.stop.is_set():
                return
            with shared.lock:
                try:
                    wx, wy = mission.next_waypoint(**self.who)
                except RuntimeError as err:  # boxed in for good: this robot stops, a fleet's others go on
                    print(f"python -m gsljax.ros: robot {self.name} stops: {err}", file=sys.stderr)
                    return
            gx, gy = wx + shared.origin[0], wy + shared.origin[1]
            sent, resent = time.monotonic() - shared.t0, 0
            while True:
                link.wait_connected(args.reconnect_timeout)
                result = link.navigate(gx, gy, args.goal_timeout)
                if result["status"] != "dropped":
                    break
                resent += 1  # the connection was lost while the robot drove: the same goal again
            with shared.lock:
                shared.goals.append({**({"robot": self.name} if self.who else {}), "waypoint_m": [wx, wy],
                                     "goal_map_m": [gx, gy], "sent_s": sent, "done_s": time.monotonic() - shared.t0,
                                     "resent": resent, **result})  # fmt: skip
            if result["code"] == SUCCEEDED:
                self.measure()
            else:
                with shared.lock:
                    mission.mark_unreachable(wx, wy, **self.who)
                    shared.write(mission.estimate())

    def measure(self) -> None:
        """Dwell, then observe the mean of the readings that arrived meanwhile, at the pose stood at."""
        args, shared, link = self.shared.args, self.shared, self.link
        quiet = None  # since when the robot has stood without a usable gas reading (a dropped link aside)
        while True:
            link.wait_connected(args.reconnect_timeout)
            drops, begin = link.drops, time.monotonic()
            time.sleep(args.dwell)
            end = time.monotonic()
            values = link.readings_between(begin, end)
            if link.drops == drops and values:
                break  # else the link dropped meanwhile, or nothing arrived: stand and measure again
            if link.drops == drops:
                quiet = begin if quiet is None else quiet
                if end - quiet > args.pose_timeout:  # a silent gas topic: never stand for ever
                    raise LinkError(link.silent(end - quiet))
        x, y = np.asarray(link.wait_pose(args.pose_timeout)) - shared.origin
        value = float(np.mean(values))
        with shared.lock:
            shared.mission.observe(x, y, value, **self.who)
            shared.rows.append((end - shared.t0, x, y, value, len(values), self.index))
            est = shared.mission.estimate()
            link.publish(args.map_topic, "nav_msgs/msg/OccupancyGrid",
                         occupancy_grid(est.source_map, shared.mission.area.cell_size, shared.origin))  # fmt: skip
            link.publish(args.sources_topic, "std_msgs/msg/String", sources_message(est.sources, shared.origin))
            shared.write(est)
