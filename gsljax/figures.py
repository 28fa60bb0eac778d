"""Every figure gsljax draws, by one rule: a function takes results already computed (a summary dict, a
``metrics.csv``, an estimate) and an output path, draws with Matplotlib's Agg backend and computes nothing of
the model. The per-step error curves (Fig. 2c/2d), an example episode, learning and convergence curves (Fig. 5),
the comparison of training runs (Fig. 2), the robustness study, a replayed log's maps, a robot's mission
(Fig. 6) and an environment state as an RGB array (Gymnasium's render). The CLIs that produce the results call
these; ``python -m gsljax.plots`` is :mod:`gsljax.evaluation.compare`."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def per_step_errors(results: list[dict], path: str | Path) -> None:
    """Mean normalised ``e_source[t]`` and ``e_con[t]`` per time step for each evaluated policy.

    Args:
        results: dicts from :func:`gsljax.evaluation.scores.summarise`.
        path: output image path.
    """
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    for res in results:
        for ax, key, score in ((axes[0], "e_source", "E_source"), (axes[1], "e_con", "E_con")):
            curve = np.asarray(res["per_step"][key])
            ax.plot(curve, label=f"{res['policy']} ({score} {res[score]['mean']:.1f})")
    axes[0].set_title("sources: mean EMD(û[t], u) / EMD(û[0], u)")
    axes[1].set_title("concentration: mean ‖f̂[t] − f‖₂ / ‖f̂[0] − f‖₂")
    for ax in axes:
        ax.set_xlabel("time step t")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def team_curves(result: dict, path: str | Path) -> None:
    """The mean source error over the one-robot start error of every team size and policy, against team steps
    and against readings (:func:`gsljax.evaluation.team.score_teams`'s result): colour the team size, line style
    the policy, the quarter line dotted."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    styles = ["-", "--", "-.", ":", (0, (5, 1)), (0, (3, 1, 1, 1))]
    teams = result["teams"]
    colours = plt.cm.viridis(np.linspace(0, 0.85, len(teams)))
    names = list(dict.fromkeys(n for by_name in teams.values() for n in by_name))  # a trained run: at its R only
    for colour, (r, by_name) in zip(colours, teams.items(), strict=True):
        for k, name in enumerate(names):
            if name not in by_name:
                continue
            curve = np.asarray(by_name[name]["curve_steps"])
            t = np.arange(curve.size)
            label = f"R={r} {name}"
            axes[0].plot(t, curve, ls=styles[k % len(styles)], color=colour, label=label, lw=1.2)
            axes[1].plot(int(r) * (t + 1), curve, ls=styles[k % len(styles)], color=colour, lw=1.2)
    for ax, xlabel in zip(axes, ("team step t", "readings R·(t + 1)"), strict=True):
        ax.axhline(result["fraction"], color="k", lw=0.8, ls=":")
        ax.set_xlabel(xlabel)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[1].set_xlim(0, len(curve))
    axes[0].set_ylabel("mean EMD(û[t], u) / one robot's start error")
    axes[0].legend(fontsize=7, ncol=2)
    fig.suptitle(f"teams on one posterior ({result['episodes']} episodes, seed {result['seed']})")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def example_episode(example: dict, path: str | Path, title: str = "") -> None:
    """True sources, estimated sources and uncertainty at the end of one episode, with its trajectory."""
    plt = _plt()
    u, u_hat, h = example["u_true"], example["u_mean"], example["f_var"]
    pos = np.asarray(example["pos"])[: example["t_end"] + 1]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8), constrained_layout=True)
    panels = (
        ("true sources u", u, "viridis"),
        ("estimated sources û", u_hat, "viridis"),
        ("uncertainty h", h, "magma"),
    )
    for ax, (name, field, cmap) in zip(axes, panels, strict=True):
        im = ax.imshow(np.asarray(field).T, origin="lower", cmap=cmap)
        fig.colorbar(im, ax=ax, shrink=0.8)
        ax.plot(pos[:, 0], pos[:, 1], "-", color="w", lw=1.0, alpha=0.8)
        ax.plot(pos[0, 0], pos[0, 1], "o", color="lime", ms=5, label="start")
        ax.plot(pos[-1, 0], pos[-1, 1], "s", color="red", ms=5, label="end")
        src = np.argwhere(np.asarray(u) > 0)
        ax.plot(src[:, 0], src[:, 1], "x", color="cyan", ms=7, mew=2, label="true source")
        ax.set_title(name)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
    axes[0].legend(loc="upper right", fontsize=7)
    fig.suptitle(f"{title} — {len(pos) - 1} moves")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def replay_map(est, log, area, path: str | Path, obstacles=None) -> None:
    """A replayed log in metres: ``E[f]`` with the measured points, ``sd(f)``, and the source map ``E[q]``
    with the candidate sources (``est`` from :func:`gsljax.field.replay.estimate`); with ``obstacles`` their
    walls (white lines) and blocked cells (hatched) on every panel."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), constrained_layout=True)
    extent = (0.0, area.width, 0.0, area.height)
    panels = (
        (est.f_mean, "concentration E[f] (sensor unit) and readings", "viridis"),
        (np.sqrt(np.maximum(est.f_var, 0.0)), "its standard deviation", "magma"),
        (est.u_mean, "emission rate E[q] per cell (unit·m²/s)", "inferno"),
    )
    for ax, (field, title, cmap) in zip(axes, panels, strict=True):
        im = ax.imshow(np.asarray(field).T, origin="lower", extent=extent, cmap=cmap)
        fig.colorbar(im, ax=ax, shrink=0.85)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    axes[0].plot(log.x, log.y, ".", color="w", ms=2, alpha=0.6)
    for s in est.sources:
        axes[2].plot(s["x"], s["y"], "c+", ms=12, mew=2)
    if obstacles is not None:
        for ax in axes:
            _draw_obstacles(ax, obstacles, area.cell_size)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _draw_obstacles(ax, obstacles, h: float) -> None:
    """Walls as white segments on the cell faces, blocked cells hatched (cells of side ``h`` metres)."""
    segments = [((x + 1) * h, y * h, (x + 1) * h, (y + 1) * h) for x, y in np.argwhere(np.asarray(obstacles.wall_x))]
    segments += [(x * h, (y + 1) * h, (x + 1) * h, (y + 1) * h) for x, y in np.argwhere(np.asarray(obstacles.wall_y))]
    for x0, y0, x1, y1 in segments:
        ax.plot([x0, x1], [y0, y1], color="w", lw=2.5, solid_capstyle="butt")
    for x, y in np.argwhere(np.asarray(obstacles.blocked)):
        ax.add_patch(_plt().Rectangle((x * h, y * h), h, h, facecolor="0.5", edgecolor="w", hatch="//", lw=0.5))


def learning_curve(metrics_csv: str | Path, path: str | Path, reference: dict | None = None) -> None:
    """Training curves from ``metrics.csv``: mean episode return and the running ``E_source`` per env step.

    ``reference`` (an ``eval.json`` summary) adds Greedy's and Random's final ``E_source`` as lines.
    """
    cols = _read_metrics(metrics_csv)
    plt = _plt()
    steps, ev = cols["env_steps"], cols["eval_E_source"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    axes[0].plot(steps, cols["mean_return"])
    axes[0].set_title("mean episode return (training episodes)")
    # The running evaluation runs every ``eval_every`` chunks: the other rows hold NaN.
    ok = np.isfinite(ev)
    axes[1].plot(steps[ok], ev[ok], "o-", ms=3, label="agent (running eval)")
    for name, style in (("greedy", "--"), ("random", ":")):
        if reference and name in reference:
            axes[1].axhline(reference[name]["E_source"]["mean"], ls=style, color="k", label=name)
    axes[1].set_title("E_source")
    axes[1].legend()
    for ax in axes:
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _read_metrics(metrics_csv: str | Path) -> dict[str, np.ndarray]:
    """The columns of a run's ``metrics.csv`` as float arrays; ``ValueError`` naming what is missing. The
    standard errors over seeds (``mean_return_se``, ``eval_E_source_se``) are NaN where a row has none (one
    seed, rows logged before the columns existed, or a file without them)."""
    import csv

    with open(metrics_csv) as fh:
        rows = list(csv.DictReader(fh))
    need = ("env_steps", "mean_return", "eval_E_source")
    if not rows or any(k not in rows[0] for k in need):
        raise ValueError(f"{metrics_csv}: expected rows with columns {list(need)}")
    cols = {k: np.array([float(r[k]) for r in rows]) for k in need}
    for k in ("mean_return_se", "eval_E_source_se"):
        cols[k] = np.array([float(r.get(k) or "nan") for r in rows])
    return cols


def convergence(
    runs: dict[str, str | Path],
    path: str | Path,
    reference: dict | None = None,
    finals: dict | None = None,
    running: dict[str, dict] | None = None,
) -> dict:
    """The paper's Fig. 5 for several runs: mean training-episode return and the running ``E_source`` (the
    trainer's held-out evaluation every ``eval_every`` chunks; the mean over seeds for ``--seeds`` runs)
    against env steps per seed, one line per run, from each run's ``metrics.csv`` (a run still training
    plots as far as it got). Where the CSV has the standard errors over seeds, a band of ± one SE.

    Args:
        runs: label -> path of a run's ``metrics.csv``.
        path: output image path.
        reference: an ``eval.json`` summary whose Greedy ``E_source`` is drawn beside the final scores (the
            final evaluation's episodes; the running curves' are others, not comparable in level).
        finals: label -> that run's ``eval.json`` summary: its final score (the trainer's final evaluation,
            1000 episodes of evaluation seed 0 by default) drawn at the run's last step with ± its standard
            error (over seeds for a ``--seeds`` run, over episodes for one seed).
        running: legend text -> Greedy's ``E_source`` ``{"mean", "se"}`` on the running evaluation's episodes
            (:func:`gsljax.evaluation.rollout.running_greedy`), each drawn as a dashed line across the running curves:
            the level they compare with.

    Returns:
        label -> what was drawn: ``steps``/``return``/``return_se`` and ``eval_steps``/``E_source``/
        ``E_source_se`` (the rows with a running evaluation), and ``final`` ``(steps, mean, se)`` or None.
    """
    if not runs:
        raise ValueError("convergence: no runs given")
    finals = finals or {}
    curves = {label: _read_metrics(csv_path) for label, csv_path in runs.items()}
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), constrained_layout=True)
    drawn = {}
    for label, c in curves.items():
        ok = np.isfinite(c["eval_E_source"])
        d = drawn[label] = {
            "steps": c["env_steps"],
            "return": c["mean_return"],
            "return_se": c["mean_return_se"],
            "eval_steps": c["env_steps"][ok],
            "E_source": c["eval_E_source"][ok],
            "E_source_se": c["eval_E_source_se"][ok],
            "final": None,
        }
        (line,) = axes[0].plot(d["steps"], d["return"], label=label)
        _band(axes[0], d["steps"], d["return"], d["return_se"], line.get_color())
        (line,) = axes[1].plot(d["eval_steps"], d["E_source"], "o-", ms=3, label=label)
        _band(axes[1], d["eval_steps"], d["E_source"], d["E_source_se"], line.get_color())
        agent = _final_agent(finals.get(label))
        if agent is not None:
            d["final"] = (float(d["steps"][-1]), agent["mean"], agent["se"])
            se = agent["se"] if np.isfinite(agent["se"]) else 0.0
            axes[1].errorbar(d["final"][0], agent["mean"], yerr=se, fmt="s", ms=6, capsize=4, color=line.get_color())
    for (text, g), style in zip((running or {}).items(), ("--", "-.", ":"), strict=False):
        # No band: the agents' running curves are on the same episodes, so their gap to this line is known far
        # better than this line's own standard error over episodes (given in the legend) says.
        axes[1].axhline(g["mean"], ls=style, color="0.3", lw=1, label=f"{text}: {g['mean']:.2f} ± {g['se']:.2f}")
    # Greedy's final score sits beside the final squares, not as a line across the running curves: those are
    # the running evaluation's few episodes (another seed), whose level differs from the final evaluation's
    # by more than the agents do (e.g. ~28 against ~25 for Agent B at 20 M steps).
    if reference and "greedy" in reference:  # (Random's, ~2.5x higher, would flatten the curves)
        g = reference["greedy"]["E_source"]
        x = 1.02 * max(float(d["steps"][-1]) for d in drawn.values())
        axes[1].errorbar(
            x, g["mean"], yerr=g.get("se", 0.0), fmt="D", ms=5, capsize=4, color="k", label="Greedy, final evaluation"
        )
    axes[0].set_title("mean episode return (training episodes)")
    title = "running E_source (the running evaluation's episodes; lower is better)"
    if reference or any(d["final"] is not None for d in drawn.values()):
        title += "\nat the end: the final evaluation (1000 other episodes) ± SE (over seeds)"
    axes[1].set_title(title, fontsize=9)
    for ax in axes:
        ax.set_xlabel("env steps (per seed)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return drawn


def _band(ax, x, mean, se, color) -> None:
    """± one standard error around ``mean`` where ``se`` is finite (nothing for a one-seed run)."""
    ok = np.isfinite(se)
    if ok.any():
        ax.fill_between(x[ok], (mean - se)[ok], (mean + se)[ok], color=color, alpha=0.2, lw=0)


def _final_agent(summary: dict | None) -> dict | None:
    """The agent's final ``E_source`` ``{"mean", "se"}`` of an ``eval.json`` (over seeds for a --seeds run)."""
    if not summary or "agent" not in summary:
        return None
    e = summary["agent"]["E_source"]
    return {"mean": float(e["mean"]), "se": float(e.get("se", float("nan")))}


def robustness(payload: dict, path: str | Path) -> None:
    """``E_source`` against mismatch strength, one panel per axis, a line per policy (± standard error),
    from ``python -m gsljax.robustness``'s ``robustness.json`` payload."""
    rows = payload["rows"]
    axes_names = list(dict.fromkeys(r["axis"] for r in rows))
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    if not axes_names:
        raise ValueError("robustness: no rows")
    plt = _plt()
    cols = min(len(axes_names), 5)  # at most 5 panels a row
    nrows = -(-len(axes_names) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.3 * cols, 3.0 * nrows), squeeze=False, constrained_layout=True)
    flat = axes.ravel()
    for ax, axis in zip(flat, axes_names, strict=False):
        for pol in policies:
            rs = sorted((r for r in rows if r["axis"] == axis and r["policy"] == pol), key=lambda r: r["strength"])
            x = [r["strength"] for r in rs]
            ax.errorbar(x, [r["E_source"]["mean"] for r in rs], yerr=[r["E_source"]["se"] for r in rs],
                        marker="o", ms=3, capsize=2, label=pol)  # fmt: skip
        ax.set_title(axis)
        ax.set_xlabel(payload.get("axes", {}).get(axis, "strength"), fontsize=7)
        ax.grid(alpha=0.3)
    for ax in flat[len(axes_names) :]:
        ax.axis("off")
    for row in axes:
        row[0].set_ylabel("E_source (lower is better)")
    flat[len(axes_names) - 1].legend(fontsize=7)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def seed_names(summary: dict) -> list[str]:
    """The entries of an ``eval.json`` summary that hold the agent's seeds (``["agent"]`` for one seed)."""
    return summary["agent"].get("seeds", ["agent"])


def _agent_curves(summary: dict, key: str) -> np.ndarray:
    """``(seeds, T + 1)`` per-step curves of a run's agent (one row per seed of a ``--seeds`` run)."""
    names = seed_names(summary)
    return np.array([summary[n]["per_step"][key] for n in names], dtype=float)


def compare_runs(runs: dict[str, dict], path: str | Path) -> None:
    """Paper Fig. 2 for several training runs: ``E_source`` / ``E_con`` bars (± standard error; over seeds
    for ``--seeds`` runs) and the mean per-step ``e_source[t]``, with Greedy and Random of the first run.

    Args:
        runs: label -> an ``eval.json`` summary of :func:`gsljax.evaluation.evaluate.score_run` (the runs must
            share the evaluation episodes for the comparison to mean anything: same ``episodes``, ``seed``).
        path: output image path.
    """
    if not runs:
        raise ValueError("compare_runs: no runs given")
    first = next(iter(runs.values()))
    for label, s in runs.items():
        if (s.get("episodes"), s.get("seed")) != (first.get("episodes"), first.get("seed")):
            raise ValueError(
                f"compare_runs: {label!r} was evaluated on {s.get('episodes')} episodes of seed {s.get('seed')}, "
                f"the first run on {first.get('episodes')} of seed {first.get('seed')}; scores would not compare"
            )
    rows = [(label, s["agent"]) for label, s in runs.items()]
    rows += [("Greedy", first["greedy"]), ("Random", first["random"])]
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), constrained_layout=True)
    y = np.arange(len(rows))[::-1]
    several = any(len(seed_names(s)) > 1 for s in runs.values())  # then each seed's score is marked
    for ax, score in ((axes[0], "E_source"), (axes[1], "E_con")):
        means = [r[score]["mean"] for _, r in rows]
        ses = [r[score]["se"] for _, r in rows]
        colors = ["tab:blue"] * len(runs) + ["tab:gray", "tab:red"]
        ax.barh(y, means, xerr=ses, color=colors, alpha=0.85, capsize=3)
        right = [m + se for m, se in zip(means, ses, strict=True)]  # where each row's label may start
        for i, s in enumerate(runs.values()):  # each seed of a --seeds run, on the run's row y[i]
            names = seed_names(s)
            if len(names) > 1:
                seeds = [s[n][score]["mean"] for n in names]
                ax.plot(seeds, [y[i]] * len(names), "o", ms=3.5, mfc="white", mec="k", mew=0.8)
                right[i] = max(right[i], *seeds)
        ax.set_yticks(y, [label for label, _ in rows])
        for yi, m, x in zip(y, means, right, strict=True):
            ax.text(x, yi, f"  {m:.1f}", va="center", fontsize=8)
        ax.set_title(f"{score} (lower is better{'; ○ each seed' if several else ''})")
        ax.grid(axis="x", alpha=0.3)
    for label, s in runs.items():
        axes[2].plot(_agent_curves(s, "e_source").mean(0), label=label)
    axes[2].plot(first["greedy"]["per_step"]["e_source"], "k--", label="Greedy")
    axes[2].plot(first["random"]["per_step"]["e_source"], "r:", label="Random")
    axes[2].set_xlabel("time step t")
    axes[2].set_title("mean EMD(û[t], u) / EMD(û[0], u)")
    axes[2].set_yscale("log")
    axes[2].grid(alpha=0.3)
    axes[2].legend(fontsize=7)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def robot_mission(res: dict, path: str | Path) -> None:
    """A simulated robot's mission (:func:`gsljax.field.robot.run_mission`'s result) laid out like the paper's
    Fig. 6: truth, EMD over time, estimate with trajectory."""
    plt = _plt()
    size = res["area"][0]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.4), constrained_layout=True)
    ext = (0, size, 0, size)
    for ax, field, title in ((axes[0], res["_u_true"], "(a) true sources u"),
                             (axes[2], res["_u_est"], f"(c) estimate û after {res['duration_s']:.0f} s")):  # fmt: skip
        ax.imshow(np.asarray(field).T, origin="lower", extent=ext, cmap="inferno")
        for x, y, r in res["trees"]:
            ax.add_patch(plt.Circle((x, y), r, color="forestgreen", alpha=0.8))
        for x0, y0, x1, y1 in res.get("walls", ()):
            ax.plot([x0, x1], [y0, y1], "-", color="white", lw=2.5, solid_capstyle="butt")
        ax.set_title(title)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_xlim(0, size)
        ax.set_ylim(0, size)
    fleet = "trajectories" in res  # a fleet's (gsljax.field.fleet.run_fleet): one colour per robot
    colours = ("cyan", "lime", "magenta", "yellow", "deepskyblue", "orange")
    trajectories, starts = res.get("trajectories", [res.get("trajectory")]), res.get("starts", [res["start"]])
    for i, (tr, start) in enumerate(zip(trajectories, starts, strict=True)):
        tr, label = np.asarray(tr), f"robot {i}" if fleet else None
        axes[2].plot(tr[:, 1], tr[:, 2], "-", color=colours[i % len(colours)], lw=1, label=label)
        axes[2].plot(*start, "o", color="white", ms=6)
    if fleet:
        axes[2].legend(fontsize=7, loc="upper right")
    axes[1].step(res["time_s"], res["emd"], where="post")
    axes[1].set_xlabel("time (s)")
    axes[1].set_ylabel("EMD(û, u) (cells)")
    team = f", {res['robots']} robots" if fleet else ""
    axes[1].set_title(f"(b) EMD over time ({res['policy']}{team})")
    axes[1].grid(alpha=0.3)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def state_rgb(u_hat, f, sources, path, t: int) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 picture of one environment state (Gymnasium's ``render_mode="rgb_array"``): the
    model's source estimate ``u_hat`` ``(nx, ny)`` with the true ``sources`` ``(n, 2)`` (×) and the robot's
    ``path`` ``(k, 2)`` (the robot a dot), beside the true concentration ``f``, at step ``t``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    src = np.asarray(sources).reshape(-1, 2)
    p = np.asarray(path, float).reshape(-1, 2)
    fig = Figure(figsize=(6.4, 3.2), dpi=80)
    FigureCanvasAgg(fig)
    titles = ("source estimate û", "true concentration f")
    for ax, field, title in zip(fig.subplots(1, 2), (np.asarray(u_hat), np.asarray(f)), titles, strict=True):
        ax.imshow(field.T, origin="lower", cmap="viridis")  # x to the right, y up
        ax.plot(src[:, 0], src[:, 1], "x", color="red", ms=8, mew=2)
        ax.plot(p[:, 0], p[:, 1], "-", color="white", lw=1.2)
        ax.plot(p[-1:, 0], p[-1:, 1], "o", color="white", ms=6)
        ax.set_title(f"{title}, t = {t}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
