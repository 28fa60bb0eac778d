"""A simulated robot among trees: the paper's Fig. 6 (Sec. V-D) without Gazebo.

``python -m gsljax.robot --policy greedy | --checkpoint RUN --seed S --duration 800 --out DIR`` drops a
unicycle robot into a 50 m × 50 m world with random trees (circles) that its path search knows, over the gas field
of a paper scenario (Sec. V-A) scaled to the area (14 × 14 cells of 3.57 m). A :class:`gsljax.field.mission.Mission`
picks the next cell; its centre is the waypoint; a collision-free path to it is searched on an occupancy grid
with the trees inflated by the robot's radius and a margin (SciPy's ``csgraph.dijkstra``, 8-connected); a
pure-pursuit follower drives it within the speed and turn-rate limits; on arrival the robot measures the gas
(the truth in the cell it stands in, plus optional noise) and the mission updates its model. A waypoint the
path search cannot reach (inside an inflated tree, cut off, or not reached in ``waypoint_timeout_s``) is marked
unreachable and another is asked for. ``--layout rooms`` makes the world a building (the gas in its walls, the
robot through its doors, the mission told the walls unless ``--map-blind``); ``--wind learn`` / ``auto`` /
``--wind-turn DEG`` give the mission a wind to learn (docs/field.md). ``--robots R``: a fleet of them
(:mod:`gsljax.field.fleet`).

Writes ``DIR/mission.json`` (``area``, ``trees`` ``[[x, y, r]]``, ``trajectory`` ``[[t, x, y]]`` at 2 Hz,
``waypoints``, per measurement ``time_s`` and ``emd`` (EMD of the source estimate to the truth, in cells, the
scores' Sinkhorn), ``max_speed_mps``, the config) and ``DIR/mission.png`` laid out like Fig. 6 (truth, EMD over
time, the estimate with the trajectory and the trees). ``--missions N`` runs seeds ``S … S+N-1`` and reports
the EMD at 120 s and at the end (mean ± standard error) in ``DIR/missions.json``.

Needs SciPy (``pip install 'gsljax[robot]'``).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from gsljax import inverse, policies
from gsljax.config import convert_fields
from gsljax.field.navigation import PathSearch, clearance, wall_segments
from gsljax.physics.scenario import ROOMS_MAX_WIND
from gsljax.physics.world import Area
from gsljax.rl import agent

LAYOUTS = ("open", "rooms")
WIND_MODES = ("told", "learn", "auto")
# In a building a tree's edge keeps this far from every wall: the robot's inflated footprint beside the wall's
# leaves a passage of at least a metre (twice robot_radius + margin, 1.8 m, plus 1 m), so no tree closes a door.
WALL_CLEARANCE_M = 2.8


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """The simulated world and robot (SI units).

    Attributes:
        size_m: the square area's side (the paper: 50 m).
        grid: cells per side (the paper's 14).
        trees: number of trees; ``tree_radius_m``: their radii are uniform on this interval.
        robot_radius_m: the robot's footprint; ``margin_m``: extra clearance the path search keeps.
        max_speed_mps, max_turn_rate: the unicycle's limits (m/s, rad/s).
        dt_s: the simulation step; ``arrive_m``: distance at which a waypoint counts as reached.
        lookahead_m: the pure-pursuit lookahead; ``resolution_m``: the path search's occupancy grid.
        diffusivity: ``K`` (m²/s) that maps the scenario's wind to m/s (docs/model.md §9).
        noise: standard deviation of the measurement noise (the field's unit).
        waypoint_timeout_s: a waypoint not reached in this time is marked unreachable.
        layout: ``"open"`` (the paper's: trees only) or ``"rooms"``: a building of four rooms with two doors each
            (:func:`gsljax.physics.obstacles.rooms`, the wind at most ``ROOMS_MAX_WIND``): the gas flows in its
            walls, the robot drives through its doors, and trees keep ``WALL_CLEARANCE_M`` from every wall.
        map_known: in ``"rooms"``, the mission's model is told the walls (``Mission(obstacles=)``, docs/model.md
            §2); false: map-blind (the open area's model; the robot still drives around the walls).
        wind: ``"told"`` (the model told the scenario's wind, turned by ``wind_turn_deg``), ``"learn"`` (that
            told wind the centre of a prior, learnt from the readings: ``SBLConfig.learn_wind``, docs/model.md
            §5m) or ``"auto"`` (no wind told: learnt from nothing, ``Mission(wind="auto")``).
        wind_turn_deg: the told wind turned by this many degrees (an anemometer or forecast off; 0: the truth's).
    """

    size_m: float = 50.0
    grid: int = 14
    trees: int = 12
    tree_radius_m: tuple[float, float] = (0.5, 1.5)
    robot_radius_m: float = 0.4
    margin_m: float = 0.5
    max_speed_mps: float = 1.0
    max_turn_rate: float = 1.0
    dt_s: float = 0.1
    arrive_m: float = 0.3
    lookahead_m: float = 0.6
    resolution_m: float = 0.5
    diffusivity: float = 1.0
    noise: float = 0.0
    waypoint_timeout_s: float = 60.0
    layout: str = "open"
    map_known: bool = True
    wind: str = "told"
    wind_turn_deg: float = 0.0

    def __post_init__(self):
        convert_fields(
            self,
            positive=(
                "size_m",
                "robot_radius_m",
                "max_speed_mps",
                "max_turn_rate",
                "dt_s",
                "arrive_m",
                "lookahead_m",
                "resolution_m",
                "diffusivity",
                "waypoint_timeout_s",
            ),  # fmt: skip
            non_negative=("margin_m", "noise"),
        )
        lo, hi = self.tree_radius_m
        if not 0 < lo <= hi:
            raise ValueError(f"RobotConfig.tree_radius_m: need 0 < low <= high, got {self.tree_radius_m}")
        if self.grid < 5 or self.trees < 0:
            raise ValueError(f"RobotConfig: grid must be >= 5 and trees >= 0, got {self.grid}, {self.trees}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"RobotConfig.layout: one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        if self.wind not in WIND_MODES:
            raise ValueError(f"RobotConfig.wind: one of {', '.join(WIND_MODES)}, got {self.wind!r}")
        if not (math.isfinite(self.wind_turn_deg) and abs(self.wind_turn_deg) <= 180):
            raise ValueError(f"RobotConfig.wind_turn_deg: must be in [-180, 180] degrees, got {self.wind_turn_deg!r}")
        if self.wind == "auto" and self.wind_turn_deg:
            raise ValueError("RobotConfig.wind_turn_deg: the 'auto' wind is told nothing to turn")

    @property
    def inflate_m(self) -> float:
        """How far the path search keeps the robot's centre from a tree or a wall."""
        return self.robot_radius_m + self.margin_m

    def path_search(self, trees, walls) -> PathSearch:
        """The :class:`gsljax.field.navigation.PathSearch` of this robot among ``trees`` and ``walls``."""
        return PathSearch(self.size_m, trees, self.inflate_m, self.resolution_m, walls)


def world(seed: int, config: RobotConfig, start=None):
    """``(scenario, trees (n, 3), walls (k, 4), start (2,))``: a paper scenario on ``config.grid`` cells (in
    ``"rooms"``, a building's: the gas in its walls), its walls as segments in metres
    (:func:`gsljax.field.navigation.wall_segments`; none in the open layout) and trees that keep clear of the
    start cell's centre (the default start; a ``start`` given instead may hit a tree) and, in a building, of the
    walls."""
    import jax

    from gsljax.physics import scenario

    rooms = config.layout == "rooms"
    sc_cfg = scenario.ScenarioConfig(
        shape=(config.grid, config.grid),
        layout=config.layout,
        **({"max_wind": ROOMS_MAX_WIND} if rooms else {}),
    )
    scen = jax.tree.map(np.asarray, scenario.sample(jax.random.PRNGKey(seed), sc_cfg))
    area = Area(config.size_m, config.size_m, (config.grid, config.grid))
    walls = wall_segments(scen.obstacles, area.cell_size)
    home = np.asarray(area.centre(scen.start), float)
    start = home if start is None else area.check_points(start, "start")
    rng = np.random.default_rng(seed)
    trees = []
    while len(trees) < config.trees:
        x, y = rng.uniform(0, config.size_m, 2)
        r = rng.uniform(*config.tree_radius_m)
        if math.hypot(x - home[0], y - home[1]) <= r + config.inflate_m + 1.0:
            continue
        if rooms and clearance([(x, y)], np.zeros((0, 3)), walls)[0] < r + WALL_CLEARANCE_M:
            continue
        trees.append((x, y, r))
    return scen, np.array(trees, float).reshape(-1, 3), walls, start


def mission_wind(true_wind, config: RobotConfig):
    """The wind the mission is told (m/s): the true one ``true_wind`` (m/s) turned by ``wind_turn_deg``, or
    ``"auto"`` for ``config.wind == "auto"``."""
    if config.wind == "auto":
        return "auto"
    w, a = np.asarray(true_wind, float), math.radians(config.wind_turn_deg)
    return np.array([w[0] * math.cos(a) - w[1] * math.sin(a), w[0] * math.sin(a) + w[1] * math.cos(a)])


def model_config(policy, config: RobotConfig):
    """The mission's :class:`gsljax.inverse.SBLConfig`: ``None`` (the policy's own: the default, or a trained
    run's) unless ``config.wind`` is ``"learn"``, then that with ``learn_wind`` on."""
    if config.wind != "learn":
        return None
    base = inverse.SBLConfig() if str(policy) in policies.POLICIES else agent.load_config(Path(policy)).env.inverse
    return dataclasses.replace(base, learn_wind=True)


@dataclasses.dataclass(frozen=True)
class Site:
    """A mission's world (:func:`site`): the scenario, its trees ``(n, 3)`` and walls ``(k, 4)`` (m), the area,
    the path search, the true and the told wind (m/s), the cells no waypoint may lie in (their centres in an
    inflated obstacle), and the floor the model is told (or ``None``)."""

    scenario: object
    trees: np.ndarray
    walls: np.ndarray
    area: Area
    search: PathSearch
    true_wind: np.ndarray
    wind: object
    blocked: list
    floor: object

    def check_start(self, start, config: RobotConfig) -> None:
        """Refuses a ``start`` (m) inside a tree or within the robot's radius of a wall."""
        for x, y, r in self.trees:
            if math.hypot(start[0] - x, start[1] - y) < r + config.robot_radius_m:
                raise ValueError(f"start {tuple(start)} m lies inside the tree at ({x:.2f}, {y:.2f}) m, radius "
                                 f"{r:.2f} m")  # fmt: skip
        if clearance([start], self.trees[:0], self.walls)[0] < config.robot_radius_m:
            raise ValueError(f"start {tuple(start)} m lies within the robot's radius ({config.robot_radius_m:g} m) "
                             "of a wall")  # fmt: skip

    def measure(self, p, rng, noise: float) -> float:
        """The gas at ``p`` (m): the truth in its cell plus Gaussian noise of std ``noise`` drawn from ``rng``."""
        c = self.area.cell_of(p)
        return float(self.scenario.f[c[0], c[1]] + noise * rng.standard_normal())

    def mission(self, config: RobotConfig, policy, seed: int, start, robots: int = 1, mission_class=None):
        """The :class:`gsljax.field.mission.Mission` (or ``mission_class``) of this world for ``robots``."""
        from gsljax.field.mission import Mission

        k = config.diffusivity
        fleet = {} if robots == 1 else {"robots": robots}
        return (mission_class or Mission)(area=(config.size_m, config.size_m), grid=self.area.shape, wind=self.wind,
                                          diffusivity=k, policy=policy, blocked=self.blocked, start=start,
                                          max_rate=k * 1.0, seed=seed, config=model_config(policy, config),
                                          obstacles=self.floor, **fleet)  # fmt: skip


def site(seed: int, config: RobotConfig, start=None) -> tuple[Site, np.ndarray]:
    """``(site, start)``: the world of :func:`world` with what a mission in it needs; ``start`` checked."""
    scen, trees, walls, start = world(seed, config, start)
    area = Area(config.size_m, config.size_m, (config.grid, config.grid))
    true_wind = np.asarray(scen.wind, float) * config.diffusivity / area.cell_size  # the model wind, in m/s
    search = config.path_search(trees, walls)
    xs, ys = area.centres()
    blocked = [(x, y) for x in xs for y in ys if not search.free((x, y))]
    floor = scen.obstacles if config.layout == "rooms" and config.map_known else None
    here = Site(scen, trees, walls, area, search, true_wind, mission_wind(true_wind, config), blocked, floor)
    here.check_start(start, config)
    return here, start


def report(seed: int, policy, duration: float, config: RobotConfig, where: Site, mission, times, estimates,
           **own) -> dict:  # fmt: skip
    """What ``mission.json`` holds of a mission (one robot's or a fleet's) in ``where``: the EMD of each estimate
    (``estimates``, in the model's unit, at ``times`` s) to the truth, the world, the final estimate; plus
    ``own`` (the trajectories, waypoints) and the arrays the figure needs (keys starting with ``_``)."""
    import jax.numpy as jnp

    from gsljax import metrics

    # One batched EMD, padded to a multiple of 64 estimates so that missions of any length share a program.
    scen, area, k = where.scenario, where.area, config.diffusivity
    n = len(estimates)
    est_u = np.stack(estimates + [estimates[-1]] * (-n % 64))
    emd = np.asarray(metrics.emd(jnp.asarray(est_u), jnp.asarray(np.broadcast_to(scen.u, est_u.shape))))
    emd = emd[:n].tolist()
    est = mission.estimate()
    return {
        "seed": seed,
        "policy": policy,
        "area": [config.size_m, config.size_m],
        "grid": list(area.shape),
        "trees": where.trees.round(4).tolist(),
        "layout": config.layout,
        "walls": where.walls.round(4).tolist(),
        **own,
        "time_s": times,
        "emd": emd,
        "emd_at_120s": emd_at(times, emd, 120.0),
        "emd_final": emd[-1],
        "duration_s": duration,
        "max_speed_mps": config.max_speed_mps,
        "wind_mps": where.true_wind.tolist(),
        "told_wind_mps": None if isinstance(where.wind, str) else np.asarray(where.wind).tolist(),
        "estimate_wind_mps": None if est.wind is None else list(est.wind),
        "sources": [
            {"x": area.centre(c)[0], "y": area.centre(c)[1], "strength": float(scen.u[c[0], c[1]])}
            for c in np.asarray(scen.source_cells)[: int(scen.n_sources)]
        ],  # fmt: skip
        "estimated_sources": est.sources,
        "config": dataclasses.asdict(config),
        "_u_true": np.asarray(scen.u),
        "_u_est": est.source_map / k,
    }


def run_mission(seed: int, config: RobotConfig, policy: str, duration: float, start=None, mission_class=None) -> dict:
    """One mission; returns what ``mission.json`` holds, plus the arrays the figure needs. ``mission_class``:
    something with :class:`gsljax.field.mission.Mission`'s constructor, ``observe``, ``next_waypoint``,
    ``mark_unreachable``, ``rates`` and ``estimate`` (default: that class; ``benchmarks/robot.py`` passes a
    NumPy one)."""
    where, start = site(seed, config, start)
    trees, walls, search, k = where.trees, where.walls, where.search, config.diffusivity
    mission = where.mission(config, policy, seed, start, mission_class=mission_class)
    rng = np.random.default_rng(seed + 1)
    pose = np.array([start[0], start[1], rng.uniform(-math.pi, math.pi)])
    t, traj, times, estimates, waypoints, unreachable = 0.0, [[0.0, *start]], [], [], [], 0
    mission.observe(*start, where.measure(start, rng, config.noise))
    times.append(0.0)
    estimates.append(mission.rates() / k)
    next_log = 0.5
    while t < duration:
        try:
            goal = np.array(mission.next_waypoint())
        except RuntimeError:
            break  # boxed in: nothing reachable
        path = search.path(pose[:2], goal)
        if path is None:
            mission.mark_unreachable(*goal)
            unreachable += 1
            continue
        waypoints.append(goal.tolist())
        t_goal, progress, arrived = t, 0, False
        while t < duration and t - t_goal < config.waypoint_timeout_s:
            if np.hypot(*(goal - pose[:2])) < config.arrive_m:
                arrived = True
                break
            before = pose[:2].copy()
            pose, progress = pursue(pose, path, progress, goal, config)
            if clearance([pose[:2]], trees, walls)[0] < config.robot_radius_m:
                pose[:2] = before  # a step into a tree or a wall is never taken: turn on the spot instead
            t += config.dt_s
            if t >= next_log - 1e-9:
                traj.append([round(t, 3), float(pose[0]), float(pose[1])])
                next_log += 0.5
        if not arrived:
            if t < duration:
                mission.mark_unreachable(*goal)
                unreachable += 1
            continue
        mission.observe(*pose[:2], where.measure(pose[:2], rng, config.noise))
        times.append(round(t, 3))
        estimates.append(mission.source_map() / k)
    return report(seed, policy, duration, config, where, mission, times, estimates,
                  start=[float(start[0]), float(start[1])], trajectory=traj, waypoints=waypoints,
                  unreachable_waypoints=unreachable)  # fmt: skip


def pursue(pose, path, progress: int, goal, config: RobotConfig):
    """One ``config.dt_s`` of the pure-pursuit follower: ``(pose, progress)`` after it, the unicycle ``pose``
    ``(x, y, heading)`` steered towards the point of ``path`` ``(k, 2)`` a lookahead ahead of the nearest one at or
    after index ``progress`` (its speed falls with the heading error, nil beyond 60°, and never overshoots
    ``goal``), clipped to the area. Obstacles are the caller's: a step it refuses keeps the old position."""
    d = np.hypot(*(path - pose[:2]).T)
    progress = max(progress, int(np.argmin(d[progress:])) + progress)
    ahead = np.nonzero(d[progress:] > config.lookahead_m)[0]
    target = path[progress + ahead[0]] if ahead.size else path[-1]
    alpha = (math.atan2(target[1] - pose[1], target[0] - pose[0]) - pose[2] + math.pi) % (2 * math.pi) - math.pi
    omega = float(np.clip(2.0 * alpha, -config.max_turn_rate, config.max_turn_rate))
    speed = config.max_speed_mps * max(0.0, math.cos(alpha)) ** 2 if abs(alpha) < math.pi / 3 else 0.0
    speed = min(speed, np.hypot(*(goal - pose[:2])) / config.dt_s)
    new = pose + config.dt_s * np.array([speed * math.cos(pose[2]), speed * math.sin(pose[2]), omega])
    new[:2] = np.clip(new[:2], 0.0, config.size_m)
    return new, progress


def emd_at(times, emd, t: float) -> float:
    """The EMD of the estimate after the latest measurement at or before ``t`` seconds."""
    i = int(np.searchsorted(np.asarray(times), t, side="right")) - 1
    return float(emd[max(i, 0)])
