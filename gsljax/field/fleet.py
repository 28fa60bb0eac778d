"""A simulated fleet among trees: ``python -m gsljax.robot --robots R`` (docs/teams.md, "A simulated fleet").

``R`` unicycle robots of :class:`gsljax.field.robot.RobotConfig` in one world (:func:`gsljax.field.robot.site`)
share one :class:`gsljax.field.mission.Mission` (``robots=R``): robot 0 starts where the one robot does, the others
at the centres of the free cells nearest it (:func:`starts`); every robot reads where it starts; each asks for its
next waypoint when it arrives (asynchronously, as a real fleet reports), so no waypoint is one another robot stands
in or heads for. Time runs in steps of ``dt_s`` for all robots at once; each robot in turn takes its pure-pursuit
step (:func:`gsljax.field.robot.pursue`) unless it would come within its radius of a tree or a wall, or closer than
``2 · robot_radius_m + GAP_M`` to another robot where that one now is — then it turns on the spot. So no two robots
ever come closer than ``2 · robot_radius_m``: they never collide. A robot held up by another for ``REPLAN_S``
plans its path again around the others (:meth:`gsljax.field.navigation.PathSearch.path`'s ``avoid``); a waypoint
not reached in ``waypoint_timeout_s`` is marked unreachable for that robot. A robot the others box in (the mission
sends it to its own cell) waits ``WAIT_S`` and asks again; one with no open neighbour at all stops for good.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsljax.field.navigation import clearance
from gsljax.field.robot import RobotConfig, Site, pursue, report, site

GAP_M = 0.2  # the closest two robots' edges come when one steps (metres)
REPLAN_S = 3.0  # a robot held up this long by another plans its path around the others
WAIT_S = 1.0  # a robot boxed in by the others asks again after this long


def starts(where: Site, robots: int, home) -> np.ndarray:
    """``(R, 2)`` start points (m): ``home`` for robot 0, then the centres of the cells nearest its cell (by
    distance between centres, ties in row-major order) that a waypoint may lie in (:attr:`Site.blocked`, the
    floor's blocked cells excluded)."""
    area = where.area
    nx, ny = area.shape
    if robots > nx * ny:
        raise ValueError(f"robots: a fleet of {robots} does not fit the area's {nx} x {ny} cells")
    first = tuple(area.cell_of(home))
    bad = {tuple(area.cell_of(p)) for p in where.blocked}
    if where.scenario.obstacles is not None:
        bad |= {tuple(c) for c in np.argwhere(np.asarray(where.scenario.obstacles.blocked))}
    cells = [(i, j) for i in range(nx) for j in range(ny) if (i, j) != first and (i, j) not in bad]
    cells.sort(key=lambda c: (c[0] - first[0]) ** 2 + (c[1] - first[1]) ** 2)
    if len(cells) < robots - 1:
        raise ValueError(f"robots: only {len(cells) + 1} free cells for a fleet of {robots}")
    return np.array([home] + [area.centre(c) for c in cells[: robots - 1]], float)


@dataclasses.dataclass
class _Robot:
    pose: np.ndarray
    mode: str = "ask"  # "ask": needs a waypoint; "drive"; "wait" (boxed in, until ``until``); "stop": stuck for good
    goal: np.ndarray | None = None
    path: np.ndarray | None = None
    progress: int = 0
    since: float = 0.0  # when the goal was given
    held: float = 0.0  # how long another robot has held it up
    until: float = 0.0


def _step_free(p, others: np.ndarray, where: Site, config: RobotConfig) -> bool:
    """Whether a robot may stand at ``p``: its radius clear of trees and walls, and ``2 · radius + GAP_M`` clear of
    every other robot where that one is now (``others`` ``(R-1, 2)``)."""
    if clearance([p], where.trees, where.walls)[0] < config.robot_radius_m:
        return False
    return bool(np.all(np.hypot(*(others - p).T) >= 2 * config.robot_radius_m + GAP_M))


def run_fleet(seed: int, config: RobotConfig, policy: str, duration: float, robots: int, mission_class=None) -> dict:
    """One mission of a fleet of ``robots``; returns what ``mission.json`` holds (``trajectories`` per robot,
    ``robot`` of every measurement, ``min_separation_m`` the closest two robots' centres came over the mission),
    plus the arrays the figure needs. ``policy``: as :class:`gsljax.field.mission.Mission`'s for a fleet."""
    if isinstance(robots, bool) or not isinstance(robots, int) or robots < 2:
        raise ValueError(f"robots: a fleet has >= 2 robots, got {robots!r} (one robot: run_mission)")
    where, home = site(seed, config)
    points = starts(where, robots, home)
    mission = where.mission(config, policy, seed, points, robots=robots, mission_class=mission_class)
    rng = np.random.default_rng(seed + 1)
    fleet = [_Robot(np.array([x, y, rng.uniform(-math.pi, math.pi)])) for x, y in points]
    k, dt = config.diffusivity, config.dt_s
    traj = [[[0.0, float(x), float(y)]] for x, y in points]
    times, estimates, who, waypoints, unreachable = [], [], [], [[] for _ in fleet], [0] * robots
    for r, (x, y) in enumerate(points):  # every robot reads where it starts
        mission.observe(x, y, where.measure((x, y), rng, config.noise), robot=r)
        times.append(0.0)
        who.append(r)
        estimates.append(mission.source_map() / k)
    t, next_log, closest, replans = 0.0, 0.5, math.inf, 0

    def give_up(r, b):
        mission.mark_unreachable(*b.goal, robot=r)
        unreachable[r] += 1
        b.mode = "ask"

    while t < duration:
        for r, b in enumerate(fleet):
            if b.mode == "wait" and t >= b.until - 1e-9:
                b.mode = "ask"
            for _ in range(4 * robots + 4):  # each refusal marks a neighbour: this ends with a goal, a wait or a stop
                if b.mode != "ask":
                    break
                try:
                    goal = np.array(mission.next_waypoint(robot=r))
                except RuntimeError:
                    b.mode = "stop"  # every neighbour is off the area, blocked or unreachable
                    break
                if tuple(where.area.cell_of(goal)) == tuple(where.area.cell_of(b.pose[:2])):
                    b.mode, b.until = "wait", t + WAIT_S  # the others hold every open neighbour
                    break
                b.goal = goal
                b.path = where.search.path(b.pose[:2], goal)
                if b.path is None:
                    give_up(r, b)
                    continue
                b.mode, b.progress, b.since, b.held = "drive", 0, t, 0.0
                waypoints[r].append(goal.tolist())
        for r, b in enumerate(fleet):
            if b.mode != "drive":
                continue
            if np.hypot(*(b.goal - b.pose[:2])) < config.arrive_m:
                mission.observe(*b.pose[:2], where.measure(b.pose[:2], rng, config.noise), robot=r)
                times.append(round(t, 3))
                who.append(r)
                estimates.append(mission.source_map() / k)
                b.mode = "ask"
                continue
            if t - b.since >= config.waypoint_timeout_s:
                give_up(r, b)
                continue
            others = np.array([o.pose[:2] for i, o in enumerate(fleet) if i != r])  # where they are now
            new, b.progress = pursue(b.pose, b.path, b.progress, b.goal, config)
            if not _step_free(new[:2], others, where, config):
                new[:2] = b.pose[:2]  # turn on the spot instead
            near = np.hypot(*(others - new[:2]).T).min() < 2 * config.robot_radius_m + GAP_M + 1.0
            b.held = b.held + dt if near and np.array_equal(new[:2], b.pose[:2]) else 0.0  # held up by another
            b.pose = new
            if b.held >= REPLAN_S:
                replans += 1
                circles = np.column_stack([others, np.full(len(others), config.robot_radius_m)])
                path = where.search.path(b.pose[:2], b.goal, avoid=circles)
                if path is None:
                    give_up(r, b)  # the others stand in the way: another waypoint
                else:
                    b.path, b.progress, b.held = path, 0, 0.0
        pos = np.array([b.pose[:2] for b in fleet])
        d = np.hypot(*(pos[:, None] - pos[None]).transpose(2, 0, 1))
        closest = min(closest, float(d[np.triu_indices(robots, 1)].min()))
        t += dt
        if t >= next_log - 1e-9:
            for r, b in enumerate(fleet):
                traj[r].append([round(t, 3), float(b.pose[0]), float(b.pose[1])])
            next_log += 0.5
    return report(seed, policy, duration, config, where, mission, times, estimates, robots=robots,
                  starts=points.tolist(), start=points[0].tolist(), trajectories=traj, robot=who,
                  waypoints=waypoints, unreachable_waypoints=unreachable,
                  measurements_per_robot=np.bincount(who, minlength=robots).tolist(),
                  min_separation_m=closest, replans=replans, stopped=[b.mode == "stop" for b in fleet])  # fmt: skip
