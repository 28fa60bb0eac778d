"""The robot's costs: one 800 s mission, many missions, ``observe`` + ``next_waypoint``, a 10 000-row replay.

gsljax: ``gsljax.field.robot.run_mission`` with ``gsljax.field.mission.Mission`` (one jitted incremental SBL update per
reading, one jitted policy call per waypoint), after a first mission has compiled everything. Baseline: the
same mission loop (same path search, follower and measurements) with a plain NumPy mission: the environment's
model schedule with a dense posterior per reading (``np.linalg.inv`` of the 196 × 196 precision, γ every 5th
reading) and Greedy's windowed uncertainty in NumPy.
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import dense_posterior, machine, refresh
from gsljax import cache, inverse
from gsljax.field import replay, robot
from gsljax.field.mission import Mission
from gsljax.physics import forward
from gsljax.physics.world import Area


class NumpyMission:
    """Greedy on the SBL model in plain NumPy, with :class:`gsljax.field.mission.Mission`'s interface."""

    def __init__(self, area, grid, wind, diffusivity, policy="greedy", *, blocked=(), start=None, max_rate=None,
                 seed=0, config=None, obstacles=None):  # fmt: skip
        assert policy == "greedy" and obstacles is None
        self.area, self.k = Area(*area, tuple(grid)), float(diffusivity)
        self.cfg = config or inverse.SBLConfig()
        nx, ny = self.area.shape
        v = self.area.model_wind(wind, self.k)
        rows, cols, vals = forward.operator_coo(v, (nx, ny))
        self.a = np.zeros((nx * ny, nx * ny))
        self.a[rows, cols] = vals
        self.scale = max_rate / self.k
        self.gamma = np.full(nx * ny, self.cfg.gamma0 * self.scale**2)
        self.counts, self.sums = np.zeros(nx * ny), np.zeros(nx * ny)
        self.free = np.ones((nx, ny), bool)
        for p in blocked:
            self.free[tuple(self.area.cell_of(p))] = False
        self.pos = self.area.cell_of(start)
        self.n, self.f_var, self.u_mean = 0, np.zeros((nx, ny)), np.zeros((nx, ny))
        self.rng = np.random.default_rng(seed)
        g = np.exp(-((np.arange(nx)[:, None] - np.arange(nx)[None]) ** 2) / 2.0)
        self.kx, self.ky = g, np.exp(-((np.arange(ny)[:, None] - np.arange(ny)[None]) ** 2) / 2.0)

    def observe(self, x, y, value):
        nx, ny = self.area.shape
        self.pos = self.area.cell_of([x, y])
        c = self.pos[0] * ny + self.pos[1]
        self.counts[c] += 1
        self.sums[c] += value
        self.n += 1
        s2 = self.scale**2
        tau_s, tau_m = self.cfg.tau_s / s2, self.cfg.tau_m / s2
        sig, _, u_mean, u_var = dense_posterior(self.a, self.gamma, self.counts, self.sums, tau_s, tau_m)
        if self.n % self.cfg.prior_every == 0:
            post = (sig, None, u_mean, u_var)
            self.gamma, post = refresh(self.a, self.gamma, self.counts, self.sums, tau_s, tau_m, post, self.cfg)
            sig, _, u_mean, u_var = post
        self.f_var, self.u_mean = np.diag(sig).reshape(nx, ny), u_mean.reshape(nx, ny)

    def next_waypoint(self):
        region = self.kx @ self.f_var @ self.ky
        best, score = None, -np.inf
        for d in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = self.pos + d
            if (n >= 0).all() and (n < self.area.shape).all() and self.free[tuple(n)]:
                s = region[tuple(n)] + 1e-9 * self.rng.uniform()
                best, score = (n, s) if s > score else (best, score)
        if best is None:
            raise RuntimeError("boxed in")
        return self.area.centre(best)

    def mark_unreachable(self, x, y):
        self.free[tuple(self.area.cell_of([x, y]))] = False

    def rates(self):
        return self.u_mean * self.k

    def estimate(self):
        u = self.rates()
        z = np.zeros_like(u)
        return replay.Estimate(z, self.f_var, u, z, *self.area.centres(), self.area.candidates(u, z))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--missions", type=int, default=100)
    ap.add_argument("--baseline-missions", type=int, default=2)
    args = ap.parse_args()
    print("machine:", machine())
    cache.enable()
    cfg = robot.RobotConfig()
    t0 = time.perf_counter()
    robot.run_mission(0, cfg, "greedy", 800.0)
    print(f"first 800 s mission (compiles): {time.perf_counter() - t0:.2f} s")
    times, counts = [], []
    for s in range(1, 4):
        t0 = time.perf_counter()
        res = robot.run_mission(s, cfg, "greedy", 800.0)
        times.append(time.perf_counter() - t0)
        counts.append(len(res["time_s"]))
    print(f"one 800 s mission after compilation: {np.median(times):.2f} s (median of 3; {np.mean(counts):.0f} "
          "measurements each)")  # fmt: skip
    base = []
    for s in range(1, 1 + args.baseline_missions):
        t0 = time.perf_counter()
        robot.run_mission(s, cfg, "greedy", 800.0, mission_class=NumpyMission)
        base.append(time.perf_counter() - t0)
    print(f"  NumPy mission (dense posterior per reading), same loop: {np.median(base):.2f} s "
          f"({np.median(base) / np.median(times):.1f}x slower)")  # fmt: skip
    t0 = time.perf_counter()
    for s in range(args.missions):
        robot.run_mission(100 + s, cfg, "greedy", 800.0)
    print(f"{args.missions} missions of 800 s: {time.perf_counter() - t0:.1f} s")
    m = Mission((50, 50), (14, 14), (0.1, 0.05), 1.0, "greedy", start=(25, 25))
    rng = np.random.default_rng(0)
    m.observe(25, 25, 0.1)
    m.next_waypoint()
    t0 = time.perf_counter()
    for _ in range(500):
        m.observe(*rng.uniform(0, 50, 2), rng.uniform(0, 0.3))
        m.next_waypoint()
    print(f"observe + next_waypoint: {(time.perf_counter() - t0) / 500 * 1e3:.2f} ms per call (500 calls)")
    nm = NumpyMission((50, 50), (14, 14), (0.1, 0.05), 1.0, start=(25, 25), max_rate=1.0)
    t0 = time.perf_counter()
    for _ in range(50):
        nm.observe(*rng.uniform(0, 50, 2), rng.uniform(0, 0.3))
        nm.next_waypoint()
    print(f"  NumPy: {(time.perf_counter() - t0) / 50 * 1e3:.2f} ms per call")
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "log.csv"
        pts, vals = rng.uniform(0, 50, (10_000, 2)), rng.uniform(0, 1, 10_000)
        log.write_text("t,x,y,value\n" + "\n".join(f"{i * 0.1},{p[0]},{p[1]},{v}" for i, (p, v) in
                                                   enumerate(zip(pts, vals, strict=True))))  # fmt: skip
        area = Area(50.0, 50.0, (14, 14))
        replay.estimate(replay.read_log(log, area), area, (0.4, 0.2), 2.0)  # compile
        t0 = time.perf_counter()
        est = replay.estimate(replay.read_log(log, area), area, (0.4, 0.2), 2.0)
        print(f"replay of a 10 000-row log (read, check, estimate; compiled): {time.perf_counter() - t0:.2f} s, "
              f"{len(est.sources)} candidate sources")  # fmt: skip


if __name__ == "__main__":
    main()
