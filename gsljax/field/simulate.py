"""``python -m gsljax.robot``: the simulated robot (:mod:`gsljax.field.robot`) or fleet (:mod:`gsljax.field.fleet`,
``--robots R``) among trees, one mission or several (``--missions N``), written as ``mission.json``,
``mission.png`` and ``missions.json`` (``--help``; docs/field.md, docs/teams.md)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from gsljax import figures
from gsljax.field import fleet, robot


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m gsljax.robot", description=robot.__doc__.split("\n\n")[0])
    who = ap.add_mutually_exclusive_group()
    who.add_argument("--policy", default=None, help="greedy (default), random, lookahead (H = 3) or infotaxis; "
                     "a fleet: also coordinated_greedy (its default)")  # fmt: skip
    who.add_argument("--checkpoint", metavar="RUN", help="a trained run (python -m gsljax.train --out)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--missions", type=int, default=1, help="run seeds seed .. seed+N-1 and summarise")
    ap.add_argument("--duration", type=float, default=800.0, help="seconds per mission")
    ap.add_argument("--start", nargs=2, type=float, metavar=("X", "Y"), help="start point (m); default: the "
                    "scenario's start cell")  # fmt: skip
    ap.add_argument("--noise", type=float, default=0.0, help="measurement noise std (the field's unit)")
    ap.add_argument("--trees", type=int, default=robot.RobotConfig.trees)
    ap.add_argument("--max-speed", type=float, default=robot.RobotConfig.max_speed_mps, help="m/s")
    ap.add_argument("--layout", choices=robot.LAYOUTS, default=robot.RobotConfig.layout, help="open (trees only, "
                    "the paper's) or rooms: a building of four rooms with two doors each, the gas in its "
                    "walls")  # fmt: skip
    ap.add_argument("--map-blind", action="store_true", help="with --layout rooms: the model is not told the walls "
                    "(the robot still drives around them)")  # fmt: skip
    ap.add_argument("--wind", choices=robot.WIND_MODES, default=robot.RobotConfig.wind, help="told (the scenario's "
                    "wind, turned by --wind-turn), learn (that wind a prior, learnt from the readings) or auto (none "
                    "told)")  # fmt: skip
    ap.add_argument("--wind-turn", type=float, default=0.0, metavar="DEG", help="the told wind turned by DEG "
                    "degrees (an anemometer off)")  # fmt: skip
    ap.add_argument("--robots", type=int, default=1, metavar="R", help="a fleet of R robots on one shared "
                    "posterior, none colliding (gsljax.field.fleet; docs/teams.md)")  # fmt: skip
    ap.add_argument("--out", required=True, metavar="DIR")
    args = ap.parse_args(argv)
    from gsljax import cache
    from gsljax import config as config_lib

    policy = args.checkpoint or args.policy or ("greedy" if args.robots == 1 else "coordinated_greedy")
    try:
        import scipy.sparse.csgraph  # noqa: F401
    except ImportError:
        ap.error("the path search needs SciPy: pip install 'gsljax[robot]'")
    try:
        cache.enable()
        if args.missions < 1 or not args.duration > 0:
            raise ValueError("--missions must be >= 1 and --duration > 0")
        if args.robots < 1:
            raise ValueError(f"--robots must be >= 1, got {args.robots}")
        if args.robots > 1 and args.start is not None:
            raise ValueError("--start: one robot's; a fleet starts at the scenario's start cell and the free cells "
                             "nearest it")  # fmt: skip
        if args.map_blind and args.layout != "rooms":
            raise ValueError("--map-blind: only with --layout rooms (the open layout has no walls to tell)")
        cfg = robot.RobotConfig(trees=args.trees, noise=args.noise, max_speed_mps=args.max_speed, layout=args.layout,
                                map_known=not args.map_blind, wind=args.wind,
                                wind_turn_deg=args.wind_turn)  # fmt: skip
        out = config_lib.check_output_dir(args.out, "--out")
        results = []
        t0 = time.perf_counter()
        for i in range(args.missions):
            if args.robots == 1:
                results.append(robot.run_mission(args.seed + i, cfg, policy, args.duration, args.start))
            else:
                results.append(fleet.run_fleet(args.seed + i, cfg, policy, args.duration, args.robots))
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
            "robots": args.robots,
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
