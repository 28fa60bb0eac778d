"""How policies fare when the world is not the model: each mismatch axis at several strengths.

``python -m gsljax.robustness --policy greedy lookahead --checkpoint RUN ... --episodes 500 --seed 0 --out DIR``
scores every policy on the same evaluation episodes (those of ``python -m gsljax.evaluate --seed S``) in worlds
that differ from the robot's model along one axis at a time (:data:`AXES`, docs/model.md §10). Strength 0 is
the matched world, the same evaluation for every axis. Writes ``DIR/robustness.json``::

    {"rows": [{"axis", "strength", "policy", "E_source": {"mean", "se"}, "E_con": {...}, "scores": {...},
               "truth": {...}, "vs": {"policy", "E_source": {"difference", "ratio"}, "E_con": ...}}], ...}

(``vs``: the row against ``--versus``'s policy, default Greedy, on the same episodes; docs/model.md §7.)

``DIR/robustness.png`` (``E_source`` against strength, one panel per axis, a line per policy) and
``DIR/robustness.md`` (the same as a table).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from gsljax import cache, devices, figures, inverse, policies
from gsljax import config as config_lib
from gsljax.evaluation import evaluate, rollout, scores
from gsljax.policies import planners
from gsljax.rl import agent
from gsljax.truth import TruthConfig

# axis -> (its strength's unit, the TruthConfig at strength s, default strengths; the first, 0, is the matched world)
AXES = {
    "wind_direction": (
        "told wind turned by (degrees)",
        lambda s: TruthConfig(wind_direction=s),
        (0, 15, 30, 60),
    ),
    "wind_speed": ("told speed error (relative)", lambda s: TruthConfig(wind_speed=s), (0, 0.1, 0.2, 0.35)),
    "diffusivity": (
        "log2(true / assumed diffusivity)",
        lambda s: TruthConfig(diffusivity=s),
        (0, 0.3, 0.6, 0.9),
    ),
    "walls": ("unknown walls", lambda s: TruthConfig(walls=int(s)), (0, 1, 2)),
    "known_walls": ("walls on the map, told", lambda s: TruthConfig(walls=int(s)), (0, 1, 2)),
    "refine": ("truth grid 1 + s times finer", lambda s: TruthConfig(refine=1 + int(s)), (0, 1, 3)),
    "noise": (
        "noise std / (conc_scale max_strength)",
        lambda s: TruthConfig(noise=s),
        (0, 0.05, 0.1, 0.2),
    ),
    "gain": ("gain sigma (log-normal)", lambda s: TruthConfig(gain_noise=s), (0, 0.1, 0.3, 0.5)),
    "lag": ("sensor time constant (move times), not told", lambda s: TruthConfig(lag=s), (0, 0.5, 1, 2)),
    "known_lag": ("sensor time constant (move times), told", lambda s: TruthConfig(lag=s), (0, 0.5, 1, 2)),
    "plume": (
        "1 / dwell (filaments; 0: steady)",
        lambda s: TruthConfig(plume="filaments", dwell=1.0 / s) if s else TruthConfig(),
        (0, 0.25, 1, 4),
    ),
}
DEFAULT_AXES = ("wind_direction", "diffusivity", "noise", "plume")
# axis -> what the robot is told of the world at strength s (EnvConfig fields): a known sensor lag is undone.
TOLD = {"known_lag": lambda s: {"sensor_lag": float(s)}, "known_walls": lambda s: {"walls_known": bool(s)}}


def told_at(axis: str, strength: float) -> dict:
    """The :class:`gsljax.env.EnvConfig` fields the robot is given in the world of ``axis`` at ``strength``."""
    return TOLD[axis](strength) if axis in TOLD else {}


def truth_at(axis: str, strength: float) -> TruthConfig:
    """The world of ``axis`` at ``strength`` (``ValueError`` naming the axis for a strength it cannot take)."""
    if axis not in AXES:
        raise ValueError(f"unknown axis {axis!r}; choose from {sorted(AXES)}")
    if strength < 0:
        raise ValueError(f"{axis}: strengths are >= 0, got {strength!r}")
    try:
        return AXES[axis][1](strength)
    except ValueError as err:
        raise ValueError(f"{axis} at strength {strength:g}: {err}") from None


def parse_strengths(items, axes) -> dict[str, tuple[float, ...]]:
    """``AXIS=v1,v2,...`` overrides of the default strengths (0 is always included)."""
    out = {a: tuple(float(s) for s in AXES[a][2]) for a in axes}
    for item in items:
        name, sep, values = item.partition("=")
        if not sep or name not in AXES:
            raise ValueError(f"--strengths: expected AXIS=v1,v2,... with AXIS one of {sorted(AXES)}, got {item!r}")
        try:
            vals = sorted({0.0, *(float(v) for v in values.split(",") if v.strip())})
        except ValueError:
            raise ValueError(f"--strengths: {item!r} holds a value that is not a number") from None
        for v in vals:
            truth_at(name, v)
        out[name] = tuple(vals)
    return out


def run(
    pols: dict, strengths: dict, episodes: int, seed: int, progress: bool = True, versus: str | None = None
) -> list[dict]:
    """Rows of the study: for each axis and strength, every policy of ``pols`` (``name -> (policy,
    policy_params, env_config)``) on the same ``episodes``, with each episode's scores. Strength 0 is
    evaluated once and shared. With ``versus`` (a name in ``pols``), every other policy's row also holds
    ``vs``: its paired difference and ratio to that policy in the same world (docs/model.md §7)."""
    if versus is not None and versus not in pols:
        raise ValueError(f"versus: {versus!r} is not among the policies {list(pols)}")
    matched = {}
    rows = []
    for axis, values in strengths.items():
        for s in values:
            world, told = truth_at(axis, s), told_at(axis, s)
            key = (world, tuple(sorted(told.items())))
            # Policies scored in the same environment share one rollout program (rollout.rollouts).
            batches: dict = {}
            for name, (_, _, cfg) in pols.items():
                if (name, key) not in matched:
                    env = rollout.scoring_env(dataclasses.replace(cfg, truth=world, **told))
                    batches.setdefault(env, []).append(name)
            for env, names in batches.items():
                t0 = time.perf_counter()
                runs = [pols[n][:2] for n in names]
                rolls = rollout.rollouts(env, runs, episodes, seed, progress=progress)
                wall = time.perf_counter() - t0
                for name, roll in zip(names, rolls, strict=True):
                    res = scores.summarise(name, roll, env.config.t_max, seed, env.config)
                    matched[name, key] = r = {
                        "E_source": res["E_source"],
                        "E_con": res["E_con"],
                        "nonfinite_episodes": res["nonfinite_episodes"],
                        "wall_time_s": wall,
                        "episodes": res["episodes"],
                        "seed": res["seed"],
                        "scores": res["scores"],
                    }
                    if len(names) > 1:
                        r["rollout_shared_with"] = [n for n in names if n != name]
                    print(
                        f"{axis:>15} {s:6g} {name:>14}: E_source {r['E_source']['mean']:7.2f} ± "
                        f"{r['E_source']['se']:.2f}   E_con {r['E_con']['mean']:7.2f} ± {r['E_con']['se']:.2f}"
                        f"   ({wall:.0f} s" + (f" for {len(names)} policies)" if len(names) > 1 else ")"),
                        flush=True,
                    )
                rollout.release_programs()  # a study compiles programs per world: hold none past it
            for name in pols:
                row = {"axis": axis, "strength": s, "policy": name, **matched[name, key], "truth": _changed(world)}
                if told:
                    row["told"] = told
                rows.append(row)
    if versus is not None:
        ref = {(r["axis"], r["strength"]): r for r in rows if r["policy"] == versus}
        for r in rows:
            base = ref[r["axis"], r["strength"]]
            if r is not base:
                r["vs"] = {"policy": versus, **scores.versus(r, base)}
    return rows


def table(payload: dict) -> str:
    """A Markdown table of the rows: ``E_source`` (± standard error) per axis and strength, a column per policy;
    where the rows hold ``vs``, a second one of each policy's paired difference from the reference's."""
    rows = payload["rows"]
    pols = list(dict.fromkeys(r["policy"] for r in rows))
    cells = {(r["axis"], r["strength"], r["policy"]): r["E_source"] for r in rows}
    lines = _grid(rows, pols, cells, "{mean:.2f} ± {se:.2f}")
    diffs = {(r["axis"], r["strength"], r["policy"]): r["vs"]["E_source"]["difference"] for r in rows if "vs" in r}
    if diffs:
        ref = next(r["vs"]["policy"] for r in rows if "vs" in r)
        lines += ["", f"`E_source` minus {ref}'s on the same episodes (± paired standard error):", ""]
        lines += _grid(rows, [p for p in pols if p != ref], diffs, "{mean:+.2f} ± {se:.2f}")
    return "\n".join(lines) + "\n"


def _grid(rows: list[dict], columns: list[str], cells: dict, fmt: str) -> list[str]:
    """Markdown lines: a row per (axis, strength) of ``rows``, a column per name, ``fmt`` of each cell's
    ``{"mean", "se"}`` (empty where a cell is missing)."""
    lines = ["| axis | strength | " + " | ".join(columns) + " |", "|---|---|" + "---|" * len(columns)]
    for axis, s in dict.fromkeys((r["axis"], r["strength"]) for r in rows):
        vals = [cells.get((axis, s, p)) for p in columns]
        lines.append(f"| {axis} | {s:g} | " + " | ".join(fmt.format(**v) if v else "" for v in vals) + " |")
    return lines


def _changed(world: TruthConfig) -> dict:
    """The fields of ``world`` that differ from the matched world's (JSON-safe)."""
    default = config_lib.to_dict(TruthConfig())
    return {k: (v if v != float("inf") else "inf") for k, v in config_lib.to_dict(world).items() if v != default[k]}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m gsljax.robustness", description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", nargs="+", default=[], choices=sorted(policies.POLICIES), help="baseline policies")
    ap.add_argument("--checkpoint", nargs="+", default=[], metavar="DIR", help="trained runs (`gsljax.train --out`)")
    ap.add_argument("--label", nargs="+", default=[], help="names for the checkpoints' agents (default: DIR's name)")
    ap.add_argument("--axes", nargs="+", default=list(DEFAULT_AXES), choices=sorted(AXES))
    ap.add_argument("--strengths", nargs="+", default=[], metavar="AXIS=V1,V2", help="strengths of an axis")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seed", type=int, default=rollout.DEFAULT_SEED)
    ap.add_argument("--horizon", type=int, default=3, help="lookahead's horizon")
    ap.add_argument(
        "--criterion",
        choices=planners.CRITERIA,
        default="var_f",
        help="lookahead: what a planned measurement scores (default var_f; window, Greedy's, leads under a noisy "
        "sensor and in the plume: benchmarks/RESULTS.md)",
    )
    ap.add_argument("--config", help="YAML with an 'env:' section for the baselines (default: a checkpoint's)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an env.* key for every policy: the checkpoints' and the baselines' (e.g. env.inverse.noise_temper=1)",
    )
    ap.add_argument(
        "--versus",
        metavar="NAME",
        help="the policy every other one is compared with, episode by episode (default: greedy when scored)",
    )
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    if not args.policy and not args.checkpoint:
        ap.error("give --policy and/or --checkpoint")
    if args.label and len(args.label) != len(args.checkpoint):
        ap.error("--label: one name per --checkpoint")
    try:
        strengths = parse_strengths(args.strengths, args.axes)
        out = config_lib.check_output_dir(args.out, "--out")
        cache.enable()
        devices.use_cpu_cores()
        runs = [(agent.deployed_config(d, args.set), d) for d in args.checkpoint]
        base = runs[0][0].env if runs and not args.config else evaluate.load_env_config(args.config, None, args.set)
        for tcfg, d in runs:  # the same episodes only where the scenarios and the model are the same
            if (tcfg.env.scenario, tcfg.env.inverse, tcfg.env.t_max) != (base.scenario, base.inverse, base.t_max):
                raise ValueError(f"--checkpoint {d}: its scenarios, model or T_max differ from the others'")
            if not tcfg.env.truth.matched and not tcfg.env.truth.randomize:
                raise ValueError(f"--checkpoint {d}: trained in a fixed mismatched world; this study sets the world")
        inverse.enable_float64_if_needed(base.shape)
        pols = {}
        for i, (tcfg, d) in enumerate(runs):
            params = agent.load_params(d, tcfg)
            label = args.label[i] if args.label else Path(d).name
            for name, (act, p) in agent.Seeds.of(tcfg).runs(tcfg, params).items():
                pols[label if tcfg.seeds == 1 else f"{label}_{name}"] = (act, p, tcfg.env)
        for name in args.policy:
            opts = {"horizon": args.horizon, "criterion": args.criterion} if name == "lookahead" else {}
            pols[name] = (policies.make(name, base, **opts), None, base)
        versus = scores.reference(pols, args.versus)
    except ValueError as err:
        ap.error(str(err))
    t0 = time.perf_counter()
    rows = run(pols, strengths, args.episodes, args.seed, progress=not args.quiet, versus=versus)
    payload = {
        "rows": rows,
        "axes": {a: AXES[a][0] for a in strengths},
        "episodes": args.episodes,
        "seed": args.seed,
        "checkpoints": args.checkpoint,
        "wall_time_s": time.perf_counter() - t0,
    }
    (out / "robustness.json").write_text(json.dumps(payload, indent=1))
    (out / "robustness.md").write_text(table(payload))

    figures.robustness(payload, out / "robustness.png")
    print(table(payload))
    print(f"wrote {out / 'robustness.json'}, robustness.md and robustness.png", file=sys.stderr)
    return payload


if __name__ == "__main__":
    main()
