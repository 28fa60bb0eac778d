"""A simulated robot among trees: the paper's Fig. 6 (Sec. V-D) without Gazebo.

``python -m gsljax.robot --policy greedy | --checkpoint RUN --seed S --duration 800 --out DIR`` drops a
unicycle robot into a 50 m × 50 m world with random trees (circles) that its path search knows, over the gas field
of a paper scenario (Sec. V-A) scaled to the area (14 × 14 cells of 3.57 m). A :class:`gsljax.field.mission.Mission`
picks the next cell; its centre is the waypoint; a collision-free path to it is searched on an occupancy grid
with the trees inflated by the robot's radius and a margin (SciPy's ``csgraph.dijkstra``, 8-connected); a
pure-pursuit follower drives it within the speed and turn-rate limits; on arrival the robot measures the gas
(the truth in the cell it stands in, plus optional noise) and the mission updates its model. A waypoint the
path search cannot reach (inside an inflated tree, cut off, or not reached in ``waypoint_timeout_s``) is marked
unreachable and another is asked for.

Writes ``DIR/mission.json`` (``area``, ``trees`` ``[[x, y, r]]``, ``trajectory`` ``[[t, x, y]]`` at 2 Hz,
``waypoints``, per measurement ``time_s`` and ``emd`` (EMD of the source estimate to the truth, in cells, the
scores' Sinkhorn), ``max_speed_mps``, the config) and ``DIR/mission.png`` laid out like Fig. 6 (truth, EMD over
time, the estimate with the trajectory and the trees). ``--missions N`` runs seeds ``S … S+N-1`` and reports
the EMD at 120 s and at the end (mean ± standard error) in ``DIR/missions.json``.

Needs SciPy (``pip install 'gsljax[robot]'``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from gsljax import figures
from gsljax.config import convert_fields
from gsljax.physics.world import Area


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


class PathSearch:
    """Shortest collision-free paths on an occupancy grid (cells of ``resolution_m``; a cell is occupied
    when its centre is within ``r + robot_radius + margin`` of a tree), 8-connected, by SciPy's Dijkstra."""

    def __init__(self, size: float, trees: np.ndarray, config: RobotConfig):
        from scipy.sparse import coo_matrix

        self.res = config.resolution_m
        self.n = int(math.ceil(size / self.res))
        c = (np.arange(self.n) + 0.5) * self.res
        gx, gy = np.meshgrid(c, c, indexing="ij")
        occ = np.zeros((self.n, self.n), bool)
        for x, y, r in trees:
            occ |= (gx - x) ** 2 + (gy - y) ** 2 < (r + config.robot_radius_m + config.margin_m) ** 2
        self.occupied = occ
        idx = np.arange(self.n * self.n).reshape(self.n, self.n)
        rows, cols, w = [], [], []
        for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
            a = idx[max(0, -dx) : self.n - max(0, dx), max(0, -dy) : self.n - max(0, dy)]
            b = idx[max(0, dx) : self.n - max(0, -dx), max(0, dy) : self.n - max(0, -dy)]
            ok = ~occ.ravel()[a.ravel()] & ~occ.ravel()[b.ravel()]
            rows.append(a.ravel()[ok])
            cols.append(b.ravel()[ok])
            w.append(np.full(ok.sum(), self.res * math.hypot(dx, dy)))
        r, cl, ww = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
        m = self.n * self.n
        self.graph = coo_matrix((np.concatenate([ww, ww]), (np.concatenate([r, cl]), np.concatenate([cl, r]))),
                                shape=(m, m)).tocsr()  # fmt: skip

    def _node(self, p) -> tuple[int, int]:
        i = np.clip((np.asarray(p) / self.res).astype(int), 0, self.n - 1)
        return int(i[0]), int(i[1])

    def free(self, p) -> bool:
        return not self.occupied[self._node(p)]

    def path(self, start, goal) -> np.ndarray | None:
        """Waypoints ``(k, 2)`` from near ``start`` to ``goal`` (metres), or ``None`` if there is none."""
        from scipy.sparse.csgraph import dijkstra

        g = self._node(goal)
        if self.occupied[g]:
            return None
        s = self._node(start)
        if self.occupied[s]:  # the robot brushed the inflated margin: start from the nearest free cell
            free = np.argwhere(~self.occupied)
            s = tuple(free[np.argmin(((free - np.array(s)) ** 2).sum(-1))])
        si, gi = s[0] * self.n + s[1], g[0] * self.n + g[1]
        dist, pred = dijkstra(self.graph, indices=si, return_predecessors=True)
        if not np.isfinite(dist[gi]):
            return None
        nodes = [gi]
        while nodes[-1] != si:
            nodes.append(pred[nodes[-1]])
        nodes = np.array(nodes[::-1])
        pts = (np.stack([nodes // self.n, nodes % self.n], -1) + 0.5) * self.res
        pts[-1] = goal
        if self.free(start):
            pts[0] = start  # from where the robot is, not from its path-search cell's centre
        return self._shortcut(pts)

    def _segment_free(self, a, b) -> bool:
        steps = max(2, int(np.ceil(np.hypot(*(b - a)) / (self.res / 2))) + 1)
        pts = a + np.linspace(0.0, 1.0, steps)[:, None] * (b - a)
        i = np.clip((pts / self.res).astype(int), 0, self.n - 1)
        return not self.occupied[i[:, 0], i[:, 1]].any()

    def _shortcut(self, pts: np.ndarray) -> np.ndarray:
        """The grid path with every corner dropped that a straight free segment can skip (line of sight)."""
        out, i = [pts[0]], 0
        while i < len(pts) - 1:
            j = len(pts) - 1
            while j > i + 1 and not self._segment_free(pts[i], pts[j]):
                j -= 1
            out.append(pts[j])
            i = j
        # Densified (a point every half cell) so that the follower's lookahead slides along each segment.
        dense = [out[0]]
        for a, b in zip(out[:-1], out[1:], strict=True):
            k = max(1, int(np.ceil(np.hypot(*(b - a)) / (self.res / 2))))
            dense.extend(a + np.arange(1, k + 1)[:, None] / k * (b - a))
        return np.asarray(dense)


def forest(seed: int, config: RobotConfig, start=None):
    """``(scenario, trees (n, 3), start (2,))``: a paper scenario on ``config.grid`` cells and trees that keep
    clear of its start cell's centre (the default start; a ``start`` given instead may hit a tree)."""
    import jax

    from gsljax.physics import scenario

    sc_cfg = scenario.ScenarioConfig(shape=(config.grid, config.grid))
    scen = jax.tree.map(np.asarray, scenario.sample(jax.random.PRNGKey(seed), sc_cfg))
    area = Area(config.size_m, config.size_m, (config.grid, config.grid))
    home = np.asarray(area.centre(scen.start), float)
    start = home if start is None else area.check_points(start, "start")
    rng = np.random.default_rng(seed)
    trees = []
    while len(trees) < config.trees:
        x, y = rng.uniform(0, config.size_m, 2)
        r = rng.uniform(*config.tree_radius_m)
        if math.hypot(x - home[0], y - home[1]) > r + config.robot_radius_m + config.margin_m + 1.0:
            trees.append((x, y, r))
    return scen, np.array(trees, float).reshape(-1, 3), start


def run_mission(seed: int, config: RobotConfig, policy: str, duration: float, start=None, mission_class=None) -> dict:
    """One mission; returns what ``mission.json`` holds, plus the arrays the figure needs. ``mission_class``:
    something with :class:`gsljax.field.mission.Mission`'s constructor, ``observe``, ``next_waypoint``,
    ``mark_unreachable``, ``rates`` and ``estimate`` (default: that class; ``benchmarks/robot.py`` passes a
    NumPy one)."""
    import jax.numpy as jnp

    from gsljax import metrics
    from gsljax.field.mission import Mission

    scen, trees, start = forest(seed, config, start)
    area = Area(config.size_m, config.size_m, (config.grid, config.grid))
    for x, y, r in trees:
        if math.hypot(start[0] - x, start[1] - y) < r + config.robot_radius_m:
            raise ValueError(f"start {tuple(start)} m lies inside the tree at ({x:.2f}, {y:.2f}) m, radius {r:.2f} m")
    k = config.diffusivity
    wind = np.asarray(scen.wind) * k / area.cell_size  # the scenario's model wind, in m/s
    search = PathSearch(config.size_m, trees, config)
    xs, ys = area.centres()
    blocked = [(x, y) for x in xs for y in ys if not search.free((x, y))]
    mission = (mission_class or Mission)(area=(config.size_m, config.size_m), grid=area.shape, wind=wind,
                                         diffusivity=k, policy=policy, blocked=blocked, start=start,
                                         max_rate=k * 1.0, seed=seed)  # fmt: skip
    rng = np.random.default_rng(seed + 1)

    def measure(p):
        c = area.cell_of(p)
        return float(scen.f[c[0], c[1]] + config.noise * rng.standard_normal())

    pose = np.array([start[0], start[1], rng.uniform(-math.pi, math.pi)])
    t, traj, times, estimates, waypoints, unreachable = 0.0, [[0.0, *start]], [], [], [], 0
    mission.observe(*start, measure(start))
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
            d = np.hypot(*(path - pose[:2]).T)
            progress = max(progress, int(np.argmin(d[progress:])) + progress)
            ahead = np.nonzero(d[progress:] > config.lookahead_m)[0]
            target = path[progress + ahead[0]] if ahead.size else path[-1]
            alpha = (math.atan2(target[1] - pose[1], target[0] - pose[0]) - pose[2] + math.pi) % (2 * math.pi) - math.pi
            omega = float(np.clip(2.0 * alpha, -config.max_turn_rate, config.max_turn_rate))
            speed = config.max_speed_mps * max(0.0, math.cos(alpha)) ** 2 if abs(alpha) < math.pi / 3 else 0.0
            speed = min(speed, np.hypot(*(goal - pose[:2])) / config.dt_s)
            new = pose + config.dt_s * np.array([speed * math.cos(pose[2]), speed * math.sin(pose[2]), omega])
            if trees.size and np.min(np.hypot(trees[:, 0] - new[0], trees[:, 1] - new[1]) - trees[:, 2]) < (
                config.robot_radius_m
            ):
                new[:2] = pose[:2]  # a step into a tree is never taken: turn on the spot instead
            new[:2] = np.clip(new[:2], 0.0, config.size_m)
            pose = new
            t += config.dt_s
            if t >= next_log - 1e-9:
                traj.append([round(t, 3), float(pose[0]), float(pose[1])])
                next_log += 0.5
        if not arrived:
            if t < duration:
                mission.mark_unreachable(*goal)
                unreachable += 1
            continue
        mission.observe(*pose[:2], measure(pose[:2]))
        times.append(round(t, 3))
        estimates.append(mission.source_map() / k)
    # One batched EMD, padded to a multiple of 64 estimates so that missions of any length share a program.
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
        "trees": trees.round(4).tolist(),
        "start": [float(start[0]), float(start[1])],
        "trajectory": traj,
        "waypoints": waypoints,
        "unreachable_waypoints": unreachable,
        "time_s": times,
        "emd": emd,
        "emd_at_120s": emd_at(times, emd, 120.0),
        "emd_final": emd[-1],
        "duration_s": duration,
        "max_speed_mps": config.max_speed_mps,
        "wind_mps": wind.tolist(),
        "sources": [
            {"x": area.centre(c)[0], "y": area.centre(c)[1], "strength": float(scen.u[c[0], c[1]])}
            for c in np.asarray(scen.source_cells)[: int(scen.n_sources)]
        ],  # fmt: skip
        "estimated_sources": est.sources,
        "config": dataclasses.asdict(config),
        "_u_true": np.asarray(scen.u),
        "_u_est": est.source_map / k,
    }


def emd_at(times, emd, t: float) -> float:
    """The EMD of the estimate after the latest measurement at or before ``t`` seconds."""
    i = int(np.searchsorted(np.asarray(times), t, side="right")) - 1
    return float(emd[max(i, 0)])


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m gsljax.robot", description=__doc__.split("\n\n")[0])
    who = ap.add_mutually_exclusive_group()
    who.add_argument("--policy", default=None, help="greedy (default), random, lookahead (H = 3) or infotaxis")
    who.add_argument("--checkpoint", metavar="RUN", help="a trained run (python -m gsljax.train --out)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--missions", type=int, default=1, help="run seeds seed .. seed+N-1 and summarise")
    ap.add_argument("--duration", type=float, default=800.0, help="seconds per mission")
    ap.add_argument("--start", nargs=2, type=float, metavar=("X", "Y"), help="start point (m); default: the "
                    "scenario's start cell")  # fmt: skip
    ap.add_argument("--noise", type=float, default=0.0, help="measurement noise std (the field's unit)")
    ap.add_argument("--trees", type=int, default=RobotConfig.trees)
    ap.add_argument("--max-speed", type=float, default=RobotConfig.max_speed_mps, help="m/s")
    ap.add_argument("--out", required=True, metavar="DIR")
    args = ap.parse_args(argv)
    from gsljax import cache
    from gsljax import config as config_lib

    policy = args.checkpoint or args.policy or "greedy"
    try:
        import scipy.sparse.csgraph  # noqa: F401
    except ImportError:
        ap.error("the path search needs SciPy: pip install 'gsljax[robot]'")
    try:
        cache.enable()
        if args.missions < 1 or not args.duration > 0:
            raise ValueError("--missions must be >= 1 and --duration > 0")
        cfg = RobotConfig(trees=args.trees, noise=args.noise, max_speed_mps=args.max_speed)
        out = config_lib.check_output_dir(args.out, "--out")
        results = []
        t0 = time.perf_counter()
        for i in range(args.missions):
            results.append(run_mission(args.seed + i, cfg, policy, args.duration, args.start))
            if args.missions > 1:
                print(f"mission {i + 1}/{args.missions}: EMD at 120 s {results[-1]['emd_at_120s']:.3f}, "
                      f"at {args.duration:.0f} s {results[-1]['emd_final']:.3f}", file=sys.stderr)  # fmt: skip
    except ValueError as err:
        ap.error(str(err))
    wall = time.perf_counter() - t0
    first = results[0]
    (out / "mission.json").write_text(json.dumps({k: v for k, v in first.items() if not k.startswith("_")}))
    figures.robot_mission(first, out / "mission.png")
    line = f"{Path(policy).name}: {len(first['time_s'])} measurements in {args.duration:.0f} s"
    if args.missions > 1:
        e120 = np.array([r["emd_at_120s"] for r in results])
        efin = np.array([r["emd_final"] for r in results])
        from gsljax.metrics import standard_error as se

        summary = {
            "policy": policy,
            "missions": args.missions,
            "seeds": [args.seed, args.seed + args.missions - 1],
            "duration_s": args.duration,
            "emd_at_120s": {"mean": float(e120.mean()), "se": se(e120)},
            "emd_final": {"mean": float(efin.mean()), "se": se(efin)},
            "per_mission": [
                {
                    "seed": r["seed"],
                    "emd_at_120s": r["emd_at_120s"],
                    "emd_final": r["emd_final"],
                    "measurements": len(r["time_s"]),
                }
                for r in results
            ],  # fmt: skip
            "wall_s": wall,
        }
        (out / "missions.json").write_text(json.dumps(summary, indent=1))
        line = (f"{Path(policy).name}: EMD at 120 s {e120.mean():.3f} ± {se(e120):.3f}, at {args.duration:.0f} s "
                f"{efin.mean():.3f} ± {se(efin):.3f} over {args.missions} missions ({wall:.1f} s)")  # fmt: skip
    else:
        line += f", EMD at 120 s {first['emd_at_120s']:.3f}, at the end {first['emd_final']:.3f} ({wall:.1f} s)"
    print(line)
    print(f"wrote {out / 'mission.json'} and mission.png" + (" and missions.json" if args.missions > 1 else ""))
    return results


if __name__ == "__main__":
    main()
