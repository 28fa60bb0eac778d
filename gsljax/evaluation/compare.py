"""The comparison of finished training runs: ``python -m gsljax.plots --run LABEL=DIR ... --out FIG.png`` draws
Fig. 2 (:func:`gsljax.figures.compare_runs`), ``--table FILE.md`` writes Table 1's rows (:func:`runs_table`), and
``--convergence`` draws Fig. 5 (:func:`gsljax.figures.convergence`) with Greedy scored on the runs' running-evaluation
episodes (:func:`running_references`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gsljax import figures
from gsljax.evaluation import rollout
from gsljax.rl import agent


def runs_table(runs: dict[str, dict]) -> str:
    """Table 1 as Markdown from finished training runs: each run's ``E_source`` and ``E_con`` (± the standard
    error over seeds for ``--seeds`` runs, over episodes for one seed), its per-seed ``E_source``, and its
    ratio to Greedy on the same episodes (the mean of the per-seed paired ratios, docs/model.md §7), then
    Greedy and Random of the first run.

    Args:
        runs: label -> an ``eval.json`` summary of :func:`gsljax.evaluation.evaluate.score_run`.
    """
    if not runs:
        raise ValueError("runs_table: no runs given")
    first = next(iter(runs.values()))

    def pm(r, digits=2):
        return f"{r['mean']:.{digits}f} ± {r['se']:.{digits}f}"

    lines = [
        "| run | seeds | `E_source` | `E_con` | `E_source` per seed | × Greedy (`E_source`) | × Greedy (`E_con`) |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, s in runs.items():
        row, names = s["agent"], figures.seed_names(s)
        vs = row.get("vs_greedy") or {}
        per_seed = ", ".join(f"{s[n]['E_source']['mean']:.2f}" for n in names)
        ratios = [pm(vs[k]["ratio"], 3) if k in vs else "—" for k in ("E_source", "E_con")]
        cells = [label, str(len(names)), pm(row["E_source"]), pm(row["E_con"]), per_seed, *ratios]
        lines.append("| " + " | ".join(cells) + " |")
    for label, name in (("Greedy", "greedy"), ("Random", "random")):
        r = first[name]
        lines.append(f"| {label} | — | {pm(r['E_source'])} | {pm(r['E_con'])} | — | — | — |")
    lines.append(
        f"\n{first.get('episodes')} evaluation episodes (seed {first.get('seed')}); ± over seeds for runs of "
        "several seeds, over episodes otherwise; × Greedy: the ratio paired on the same episodes, ± over seeds (over "
        "episodes for one seed)."
    )
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    """``python -m gsljax.plots --run LABEL=DIR ... --out FIG.png``: :func:`gsljax.figures.compare_runs` of
    training runs (their final ``eval.json``), with ``--table FILE.md`` also :func:`runs_table` (Table 1); with
    ``--convergence``, :func:`gsljax.figures.convergence` (their ``metrics.csv``; the paper's Fig. 5)."""
    ap = argparse.ArgumentParser(prog="python -m gsljax.plots", description=main.__doc__)
    ap.add_argument("--run", action="append", required=True, metavar="LABEL=DIR", help="a `gsljax.train --out` dir")
    ap.add_argument("--out", required=True, help="output image path")
    ap.add_argument(
        "--convergence",
        action="store_true",
        help="learning curves from each run's metrics.csv, each finished run's final score from its eval.json "
        "(Greedy's beside them from the first run's), and Greedy scored on the running evaluation's episodes",
    )
    ap.add_argument(
        "--table",
        metavar="FILE.md",
        help="also write the runs' final scores as a Markdown table (Table 1: ± over seeds, per-seed scores, the "
        "ratio to Greedy); not with --convergence",
    )
    args = ap.parse_args(argv)
    if args.table and args.convergence:
        ap.error("--table: the table is of the runs' final scores; draw it without --convergence")
    for flag, path in (("--out", args.out), ("--table", args.table)):
        if path and not Path(path).parent.is_dir():
            ap.error(f"{flag} {path}: the directory {Path(path).parent} does not exist")
    dirs = {}
    for item in args.run:
        label, sep, directory = item.partition("=")
        if not sep or not label or not directory:
            ap.error(f"--run: expected LABEL=DIR, got {item!r}")
        dirs[label] = Path(directory)
    name = "metrics.csv" if args.convergence else "eval.json"
    for label, d in dirs.items():
        if not (d / name).exists():
            why = "not a training run" if args.convergence else "the run has not finished its final evaluation"
            ap.error(f"--run {label}={d}: {d / name} does not exist ({why})")
    try:
        if args.convergence:
            evals = {label: d / "eval.json" for label, d in dirs.items()}
            finals = {label: json.loads(p.read_text()) for label, p in evals.items() if p.exists()}
            reference = finals.get(next(iter(dirs)))  # Greedy's line from the first run's final evaluation
            running = running_references(dirs)
            figures.convergence(
                {label: d / "metrics.csv" for label, d in dirs.items()}, args.out, reference, finals, running
            )
        else:
            summaries = {label: json.loads((d / "eval.json").read_text()) for label, d in dirs.items()}
            figures.compare_runs(summaries, args.out)
            if args.table:
                table = runs_table(summaries)
                Path(args.table).write_text(table)
                print(table, end="")
                print(f"wrote {args.table}")
    except ValueError as err:
        ap.error(str(err))
    print(f"wrote {args.out}")


def running_references(dirs: dict[str, Path]) -> dict[str, dict]:
    """Greedy on each distinct set of running-evaluation episodes among the runs (same environment but for
    the observation, same ``eval_episodes``): legend text -> its ``E_source``. Runs without a saved config or
    without a running evaluation get none."""
    groups: dict[tuple, list[str]] = {}  # (Greedy's env config, eval_episodes) -> labels
    for label, d in dirs.items():
        if not (d / "config.yaml").exists():
            continue
        cfg = agent.load_config(d)
        if cfg.eval_episodes:
            groups.setdefault((rollout.greedy_config(cfg.env), cfg.eval_episodes), []).append(label)
    out = {}
    for (env_config, n), labels in groups.items():
        print(f"scoring Greedy on the running evaluation's {n} episodes of {', '.join(labels)}")
        whose = "" if len(groups) == 1 else f" of {', '.join(labels)}"
        out[f"Greedy, running-evaluation episodes{whose} ({n})"] = rollout.running_greedy(env_config, n)["E_source"]
    return out
