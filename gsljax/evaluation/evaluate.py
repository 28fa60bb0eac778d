"""Scores policies the way the paper does (eqs. 17-18): one jitted, batched rollout over many episodes.

``python -m gsljax.evaluate --policy greedy random --episodes 1000 --out results.json`` (or
``--checkpoint RUN_DIR`` for an agent trained by ``python -m gsljax.train``; :func:`score_run` is the
trainer's final evaluation) runs every episode at once (:func:`gsljax.evaluation.rollout.rollout`), records
``e_source[t] = EMD(û[t], u)`` and ``e_con[t] = ‖f̂[t] - f‖₂`` for ``t = 0 … T_max`` (the last value
repeated after the episode ends) and writes the scores, their standard errors, each episode's scores, the
per-step curves and two figures. Every policy plays the same episodes, so each is also compared with one of
them (``--versus``, default Greedy; a team's coordinated Greedy) pairwise: the mean per-episode difference and
the ratio of the scores, with standard errors in which the episodes' own difficulty cancels (docs/model.md §7).
The rollout engine is :mod:`gsljax.evaluation.rollout`, the scores :mod:`gsljax.evaluation.scores`.

Evaluation episodes are drawn from ``fold_in(PRNGKey(seed), EVAL_STREAM)``; the trainer draws from other
streams, so evaluation scenarios are never trained on.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from gsljax import cache, devices, figures, inverse, metrics
from gsljax import config as config_lib
from gsljax.env import EnvConfig
from gsljax.evaluation import team as team_eval
from gsljax.evaluation.rollout import DEFAULT_SEED, rollouts, scoring_env
from gsljax.evaluation.scores import over_seeds, reference, summarise, versus
from gsljax.policies import planners, team
from gsljax.rl import agent
from gsljax.rl.actor_critic import TrainConfig

# A trained team's final evaluation also scores it against these team baselines (paired: vs_<name>).
TEAM_REFERENCES = ("coordinated_greedy", "joint_lookahead")


def load_env_config(path: str | None = None, grid: int | None = None, overrides=()) -> EnvConfig:
    """The ``env:`` section of a YAML config (unknown sections and keys rejected) with ``env.KEY=VALUE``
    overrides, then ``--grid`` applied."""
    cfg = config_lib.load_sections({"env": EnvConfig}, path, overrides)["env"]
    if grid is not None:
        if not (isinstance(grid, int) and grid >= 5):
            raise ValueError(f"--grid: must be an integer >= 5, got {grid!r}")
        cfg = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, shape=(grid, grid)))
    return cfg


def score_run(
    config: TrainConfig,
    params,
    out: Path,
    episodes: int,
    progress: bool = True,
    deterministic: bool = True,
    emd: metrics.EMDOptions = metrics.SCORES,
) -> dict:
    """A trained agent (every seed), Greedy and Random (a team's also :data:`TEAM_REFERENCES`) on the same held-out
    evaluation episodes ->
    ``out/eval.json``, ``out/eval_per_step.png`` and ``out/learning_curve.png`` (the trainer's final
    evaluation; ``params`` as :func:`gsljax.rl.agent.load` returns them)."""
    env = scoring_env(config.env)
    seeds = agent.Seeds.of(config)
    runs = seeds.runs(config, params, deterministic)
    references = TEAM_REFERENCES if config.env.robots > 1 else ()
    baselines = ["greedy", "random", *references]
    for name in baselines:  # a team's: per robot, coordinated, planned jointly (docs/teams.md)
        runs[name] = (team.baseline(name, env.config), None)
    results, summary = [], {}
    # One rollout program for the agent's seeds, Greedy and Random: one compile instead of one per policy.
    rolls = rollouts(env, runs.values(), episodes, DEFAULT_SEED, progress=progress, emd=emd)
    for name, roll in zip(runs, rolls, strict=True):
        res = summarise(name, roll, config.env.t_max, DEFAULT_SEED, config.env)
        results.append(res)
        keys = ("E_source", "E_con", "mean_episode_length", "left_grid_fraction", "nonfinite_episodes", "scores")
        summary[name] = {k: res[k] for k in keys}
        summary[name]["per_step"] = res["per_step"]
    by_name = {res["policy"]: res for res in results}
    for name in seeds.names:  # each seed against Greedy on the same episodes (docs/model.md §7)
        summary[name]["vs_greedy"] = versus(by_name[name], by_name["greedy"])
        for ref in references:
            summary[name][f"vs_{ref}"] = versus(by_name[name], by_name[ref])
    if seeds.count > 1:
        summary["agent"] = over_seeds({n: summary[n] for n in seeds.names}, "greedy")
    summary["episodes"] = episodes
    summary["seed"] = DEFAULT_SEED
    summary["agent_actions"] = "argmax" if deterministic else "sampled"
    summary["emd"] = config_lib.to_dict(emd)
    (out / "eval.json").write_text(json.dumps(summary, indent=1))
    figures.per_step_errors(results, out / "eval_per_step.png")
    figures.learning_curve(out / "metrics.csv", out / "learning_curve.png", reference=summary)
    return summary


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m gsljax.evaluate", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--policy",
        nargs="+",
        choices=team.names(),
        help="one or more baseline policies (default: greedy random, or none with --checkpoint; with --robots "
        f"{' '.join(team_eval.DEFAULT_POLICIES)}; coordinated_greedy and sweep are team policies)",
    )
    ap.add_argument(
        "--robots",
        type=int,
        nargs="+",
        metavar="R",
        help="score teams of these sizes on one shared posterior, one robot always included (docs/teams.md): "
        "E_source, E_con and the time to a quarter of the start error for every policy and team size",
    )
    ap.add_argument(
        "--checkpoint",
        nargs="+",
        metavar="DIR",
        help="a `python -m gsljax.train --out` run: score its agent (with --robots: one run per team size, each "
        "scored at its own env.robots beside the baselines; a one-robot run is what the others' time is compared with)",
    )
    ap.add_argument("--sample-actions", action="store_true", help="sample the agent's actions (default: argmax)")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help="evaluation seed (disjoint from training)")
    ap.add_argument("--out", default="results.json", help="JSON path; figures are written beside it")
    ap.add_argument("--config", help="YAML with an 'env:' section (see configs/env.yaml)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, e.g. env.t_max=100 (with --checkpoint: the run's env.* keys, e.g. "
        "env.inverse.noise_temper=4 on a run saved untempered)",
    )
    ap.add_argument("--grid", type=int, help="square grid size, e.g. 20 for the 20 x 20 variant (Fig. 3)")
    ap.add_argument("--greedy-length", type=float, default=1.0, help="Greedy's region length in cells")
    ap.add_argument(
        "--horizon",
        type=int,
        nargs="+",
        help="lookahead: moves per planned sequence (several: one run each, named lookahead_hH; default 3); "
        "joint_lookahead (--robots): team steps per plan (one; default 2)",
    )
    ap.add_argument(
        "--criterion",
        nargs="+",
        choices=planners.CRITERIA,
        default=["var_f"],
        help="lookahead: what a planned measurement scores (several: one run each; default var_f)",
    )
    ap.add_argument("--beam", type=int, help="lookahead: partial sequences kept per level (default 256); "
                    "joint_lookahead: partial plans per robot's move (default 64)")  # fmt: skip
    ap.add_argument(
        "--emd-solver",
        choices=metrics.SOLVERS,
        default=metrics.SCORES.solver,
        help="EMD of e_source: sinkhorn (default, the scores' convention) or dual (exact dual, no entropic blur)",
    )
    ap.add_argument(
        "--versus",
        metavar="NAME",
        help="compare every other policy with this one on the same episodes (paired difference and ratio; "
        "default: coordinated_greedy when it is scored, else greedy when it is)",
    )
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    names = args.policy if args.policy is not None else ([] if args.checkpoint else ["greedy", "random"])
    emd = metrics.EMDOptions(args.emd_solver)
    if args.robots is not None:
        return _teams(ap, args, emd)
    try:
        cache.enable()
        devices.use_cpu_cores()  # before anything touches a device
        _check_out(args.out)  # before the rollouts, not after
        pols, run = {}, None
        if args.checkpoint:
            _no_config(args)
            if len(args.checkpoint) > 1:
                raise ValueError("--checkpoint: one run (several only with --robots, one per team size)")
            run = args.checkpoint[0]
            tcfg = agent.deployed_config(run, args.set)
            cfg = tcfg.env
        else:
            cfg = load_env_config(args.config, args.grid, args.set)
        # The precision comes first: the environment and the agent's network shapes are traced in it.
        inverse.enable_float64_if_needed(cfg.shape, announce=True)
        env = scoring_env(cfg)
        if args.checkpoint:
            net_params = agent.load_params(run, tcfg)
            seeds = agent.Seeds.of(tcfg)
            pols.update(seeds.runs(tcfg, net_params, deterministic=not args.sample_actions))
        options = {"greedy": {"length": args.greedy_length}}
        for name in names:
            if name in team.TEAM_POLICIES and cfg.robots == 1:
                raise ValueError(f"--policy: {name} is a team policy; score it with --robots R ...")
            if name != "lookahead":
                pols[name] = (team.baseline(name, env.config, **options.get(name, {})), None)
                continue
            for h in args.horizon or [3]:
                for crit in args.criterion:
                    label = f"lookahead_h{h}" + (f"_{crit}" if len(args.criterion) > 1 else "")
                    options[label] = {"horizon": h, "criterion": crit, "beam": args.beam or 256}
                    pols[label] = (team.baseline("lookahead", env.config, **options[label]), None)
        ref = reference(pols, args.versus)
    except ValueError as err:
        ap.error(str(err))

    # Every policy in one rollout program on the same episodes: one compile, each policy on its own rows
    # (the rollout it would get alone).
    t0 = time.perf_counter()
    got = rollouts(env, list(pols.values()), args.episodes, args.seed, progress=not args.quiet, emd=emd)
    wall, batch = time.perf_counter() - t0, list(pols)
    results, rolls = [], {}
    for (name, (_, pp)), roll in zip(pols.items(), got, strict=True):
        opts = (
            options.get(name, {})
            if pp is None
            else {"checkpoint": run, "actions": "sampled" if args.sample_actions else "argmax"}
        )
        extra = {"rollout_shared_with": [n for n in batch if n != name]} if len(batch) > 1 else {}
        res = summarise(
            name, roll, cfg.t_max, args.seed, cfg, wall_time_s=wall, policy_options=opts,
            emd=config_lib.to_dict(emd), **extra,
        )  # fmt: skip
        results.append(res)
        rolls[name] = roll
        shared = f" for {len(batch)} policies in one rollout" if len(batch) > 1 else ""
        print(
            f"{name:>8}: E_source {res['E_source']['mean']:8.2f} ± {res['E_source']['se']:.2f}   "
            f"E_con {res['E_con']['mean']:8.2f} ± {res['E_con']['se']:.2f}   "
            f"({args.episodes} episodes, T_max {cfg.t_max}, EMD {emd.solver}, {wall:.1f} s{shared})"
        )
        if res["nonfinite_episodes"]:
            print(
                f"warning: {name}: {res['nonfinite_episodes']} of {args.episodes} episodes had a non-finite model "
                f"state (scores NaN; the finite episodes alone: E_source {res['E_source']['finite_mean']:.2f}, "
                f"E_con {res['E_con']['finite_mean']:.2f})",
                file=sys.stderr,
            )
    if ref is not None:
        base = next(r for r in results if r["policy"] == ref)
        for res in results:
            if res is base:
                continue
            res[f"vs_{ref}"] = vs = versus(res, base)
            d, q = vs["E_source"]["difference"], vs["E_source"]["ratio"]
            print(
                f"{res['policy']:>8} - {ref}: E_source {d['mean']:+.2f} ± {d['se']:.2f} (paired), "
                f"ratio {q['mean']:.3f} ± {q['se']:.3f}"
            )
    payload = results[0] if len(results) == 1 else {"runs": results}
    if args.checkpoint and tcfg.seeds > 1:  # the run's seeds as one row, as its own eval.json has them
        by_seed = {r["policy"]: r for r in results if r["policy"] in seeds.names}
        vs = ref if ref not in by_seed else None  # (None too when a seed is the reference)
        payload["agent"] = row = over_seeds(by_seed, vs)
        e, extra = row["E_source"], ""
        if vs is not None:
            q = row[f"vs_{ref}"]["E_source"]["ratio"]
            extra = f"; / {ref}: {q['mean']:.3f} ± {q['se']:.3f}"
        print(f"   agent: E_source {e['mean']:8.2f} ± {e['se']:.2f} over {tcfg.seeds} seeds{extra}")
    out = _write(args.out, payload)
    if not args.no_figures:
        curves = out.with_name(out.stem + "_per_step.png")
        figures.per_step_errors(results, curves)
        first = next(iter(rolls))
        example = out.with_name(out.stem + f"_episode_{first}.png")
        figures.example_episode(rolls[first]["example"], example, title=f"{first}, evaluation episode 0")
        print(f"wrote {curves} and {example}")
    return payload


def _no_config(args) -> None:
    """``--checkpoint``: the run's own config.yaml sets the environment (``ValueError`` on ``--config``/``--grid``)."""
    if args.config or args.grid:
        raise ValueError(
            "--checkpoint: the run's own config.yaml sets the environment; drop --config/--grid "
            "(--set env.KEY=VALUE changes it)"
        )


def _team_runs(paths, overrides) -> tuple[EnvConfig, dict]:
    """``--robots`` with ``--checkpoint RUN ...``: ``(world, {R: (run, TrainConfig)})``, the world the runs share
    (each run's ``env`` with ``--set`` applied, at one robot; ``ValueError`` where two runs differ in more than
    ``env.robots`` or two have the same team size)."""
    world, first, by_size = None, None, {}
    for path in paths:
        tcfg = agent.deployed_config(path, overrides)
        r = tcfg.env.robots
        if r in by_size:
            raise ValueError(f"--checkpoint: two runs of {r} robot(s): {by_size[r][0]} and {path}")
        by_size[r] = (path, tcfg)
        env = dataclasses.replace(tcfg.env, robots=1, reward="model_free")  # the scores use no reward
        if world is None:
            world, first = env, path
        elif env != world:
            mine, theirs = _flat(config_lib.to_dict(env)), _flat(config_lib.to_dict(world))
            keys = sorted(k for k in mine.keys() | theirs.keys() if mine.get(k) != theirs.get(k))
            raise ValueError(
                f"--checkpoint: {path}'s world differs from {first}'s in {', '.join('env.' + k for k in keys[:4])} "
                "(the runs' env may differ in env.robots only: their episodes must be the same)"
            )
    return world, by_size


def _flat(tree: dict, prefix: str = "") -> dict:
    """A nested dict's leaves keyed ``a.b.c``."""
    out = {}
    for k, v in tree.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def _check_out(path: str) -> None:
    """``--out`` must be a JSON file's path in a directory that can be written (checked before any rollout)."""
    if Path(path).is_dir():
        raise ValueError(f"--out: {path} is a directory; give the JSON file's path")
    config_lib.check_output_dir(Path(path).parent, "--out")


def _write(path: str, payload: dict) -> Path:
    """``payload`` as JSON at ``path`` (its directory made), said."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(payload, indent=1))
    print(f"wrote {out}")
    return out


def _teams(ap, args, emd) -> dict:
    """``--robots``: every policy for every team size (:func:`gsljax.evaluation.team.score_teams`)."""
    try:
        if any(r < 1 for r in args.robots):
            raise ValueError(f"--robots: team sizes must be >= 1, got {args.robots}")
        if {"lookahead", "joint_lookahead"} & set(args.policy or ()) and (
            len(args.horizon or ()) > 1 or len(args.criterion) > 1
        ):
            raise ValueError("--robots: lookahead and joint_lookahead take one --horizon and one --criterion here")
        cache.enable()
        devices.use_cpu_cores()
        _check_out(args.out)
        if args.checkpoint:
            _no_config(args)
            cfg, by_size = _team_runs(args.checkpoint, args.set)
        else:
            cfg, by_size = load_env_config(args.config, args.grid, args.set), {}
        for r in args.robots:
            dataclasses.replace(cfg, robots=r)  # the team's config checks (its fit on the grid, the world)
        # The precision comes first: the environment and the agents' network shapes are traced in it.
        inverse.enable_float64_if_needed(cfg.shape, announce=True)
        trained = {
            r: agent.Seeds.of(tcfg).runs(tcfg, agent.load_params(path, tcfg), deterministic=not args.sample_actions)
            for r, (path, tcfg) in by_size.items()
        }
        names = args.policy or list(team_eval.DEFAULT_POLICIES)
        # The planners' horizon and beam where given, else each planner's own default (lookahead 3 and 256,
        # joint_lookahead 2 and 64).
        plan = {"criterion": args.criterion[0], **({"horizon": args.horizon[0]} if args.horizon else {})}
        plan.update({"beam": args.beam} if args.beam else {})
        options = {
            "greedy": {"length": args.greedy_length},
            "coordinated_greedy": {"length": args.greedy_length},
            "lookahead": plan,
            "joint_lookahead": plan,
        }
        t0 = time.perf_counter()
        result = team_eval.score_teams(
            cfg, args.robots, names, args.episodes, args.seed, options=options, emd=emd, progress=not args.quiet,
            reference=args.versus, trained=trained,
        )  # fmt: skip
    except ValueError as err:
        ap.error(str(err))
    result["wall_time_s"] = time.perf_counter() - t0
    actions = "sampled" if args.sample_actions else "argmax"
    result["checkpoints"] = {str(r): {"run": path, "actions": actions} for r, (path, _) in by_size.items()}
    print(team_eval.table(result))
    out = _write(args.out, result)
    if not args.no_figures:
        curves = out.with_name(out.stem + "_teams.png")
        figures.team_curves(result, curves)
        print(f"wrote {curves}")
    return result


if __name__ == "__main__":
    main()
