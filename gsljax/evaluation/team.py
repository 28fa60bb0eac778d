"""Teams scored against one robot: ``python -m gsljax.evaluate --robots 1 2 3 4 --policy greedy coordinated_greedy``.

For every team size ``R`` every policy plays the same held-out episodes (robot 0 starts where the one robot does,
the others at random cells: docs/model.md §11) in one rollout program per ``R``
(:func:`gsljax.evaluation.rollout.rollouts`). Reported per ``(R, policy)``:

- ``E_source`` / ``E_con`` (eqs. 17–18 over the team's steps, each episode normalised by its own first error), with
  standard errors and paired against a reference policy of the same team size (``vs_<name>``);
- the **time to a quarter**: the first team step at which the source error falls below a quarter of the one-robot
  episode's start error (the error after robot 0's start reading, the same episode's at ``R = 1``: one threshold
  per episode, whatever the team reads at its start; docs/model.md §11), its median over episodes (``None``
  where more than half never reach it), the same in readings (``R·(t + 1)``: the start readings counted), and
  the median's ratio to one robot's with a paired bootstrap standard error (the same episodes resampled for
  both);
- the mean per-step source error over the one-robot start error, against team steps and against readings
  (the figure ``OUT_teams.png``).

One robot is always scored (every ratio is to it).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsljax import config as config_lib
from gsljax import metrics
from gsljax.env import EnvConfig
from gsljax.env.team import TeamEnv
from gsljax.evaluation import scores
from gsljax.evaluation.rollout import rollouts
from gsljax.evaluation.scores import summarise, versus
from gsljax.policies import team

QUARTER = 0.25
BOOTSTRAP = 2000  # resamples of the median's ratio
DEFAULT_POLICIES = ("greedy", "coordinated_greedy", "sweep", "random")


def time_to(e_source: np.ndarray, start: np.ndarray, fraction: float = QUARTER) -> np.ndarray:
    """``(episodes,)`` float: the first step ``t`` with ``e_source[:, t] < fraction · start``; ``inf`` where no step
    of the episode gets there."""
    below = np.asarray(e_source) < fraction * np.asarray(start)[:, None]
    return np.where(below.any(1), below.argmax(1), np.inf).astype(np.float64)


def median_ratio(times: np.ndarray, reference: np.ndarray, seed: int = 0, resamples: int = BOOTSTRAP) -> dict:
    """``median(times) / median(reference)`` of two paired ``(episodes,)`` samples, with the standard deviation of
    the same ratio over ``resamples`` paired bootstrap resamples (``nan`` where a median is not finite)."""
    times, reference = np.asarray(times, np.float64), np.asarray(reference, np.float64)

    def ratio(a, b):
        ma, mb = np.median(a, -1), np.median(b, -1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(np.isfinite(ma) & np.isfinite(mb) & (mb > 0), ma / mb, np.nan)

    rows = np.random.default_rng(seed).integers(0, times.size, (resamples, times.size))
    boot = ratio(times[rows], reference[rows])
    point = float(ratio(times, reference))
    se = float(np.nanstd(boot, ddof=1)) if np.isfinite(boot).sum() > 1 else float("nan")
    return {"mean": point, "se": se}


def _median(x: np.ndarray) -> float | None:
    """The median, ``None`` where more than half the episodes never get there (JSON has no infinity)."""
    m = float(np.median(x))
    return m if math.isfinite(m) else None


def score_teams(
    config: EnvConfig,
    robots,
    names=DEFAULT_POLICIES,
    episodes: int = 300,
    seed: int = 0,
    *,
    options: dict | None = None,
    emd: metrics.EMDOptions = metrics.SCORES,
    progress: bool = True,
    reference: str | None = None,
    trained: dict | None = None,
) -> dict:
    """Every team policy of ``names`` (:func:`gsljax.policies.team.make`, with ``options[name]``) for every team
    size in ``robots`` (1 added) on the same ``episodes`` held-out episodes of ``seed``; ``trained``
    (``{R: {name: (policy, params)}}``, e.g. a trained run's seeds, :meth:`gsljax.rl.agent.Seeds.runs`) adds agents
    at their own team sizes, in the same rollout program as the baselines (their sizes are added to ``robots``).

    Returns ``{"robots", "episodes", "seed", "fraction", "reference", "teams": {R: {name: result}}, "config"}``,
    each result :func:`gsljax.evaluation.scores.summarise`'s plus ``time_to_quarter`` (``median_steps``,
    ``median_readings``, ``reached`` (fraction of episodes), ``per_episode``, ``ratio_to_one`` (steps; at ``R = 1``
    absent; a name scored at ``R = 1`` too: a trained team is compared with the one trained robot of the same
    name)), ``curve_steps`` (mean ``e_source[t]`` over the one-robot start) and, for the other policies,
    ``vs_<reference>`` (paired, the same team size). ``reference``: default coordinated Greedy where scored, else
    Greedy where scored, else none.
    """
    trained = {int(r): dict(runs) for r, runs in (trained or {}).items()}
    robots = sorted({1, *(int(r) for r in robots), *trained})
    names = list(dict.fromkeys(names))
    options = options or {}
    reference = scores.reference(names, reference)  # coordinated Greedy where scored, else Greedy
    if not names and not trained.get(1):
        raise ValueError("nothing to score at R = 1 (every ratio is to one robot): name a policy or a one-robot run")
    for r, runs in trained.items():
        if set(runs) & set(names):
            raise ValueError(f"trained: {sorted(set(runs) & set(names))} at R = {r} are also baseline names")
    base = dataclasses.replace(config, reward="model_free")  # the scores use no reward: the cheapest
    teams, start, one = {}, None, {}
    for r in robots:
        env = TeamEnv(dataclasses.replace(base, robots=r))
        runs = {n: (team.make(n, env.config, **options.get(n, {})), None) for n in names}
        runs.update(trained.get(r, {}))
        got = rollouts(env, list(runs.values()), episodes, seed, progress=progress, emd=emd)
        if start is None:  # robots[0] == 1: the error after the one robot's start reading, per episode
            start = got[0]["e_source"][:, 0]
        teams[r] = {}
        for name, roll in zip(runs, got, strict=True):
            res = summarise(name, roll, env.config.t_max, seed, env.config, robots=r)
            times = time_to(roll["e_source"], start)
            if r == 1:
                one[name] = times
            median = _median(times)
            res["time_to_quarter"] = {
                "median_steps": median,
                "median_readings": None if median is None else r * (median + 1),
                "reached": float(np.isfinite(times).mean()),
                "per_episode": [None if not math.isfinite(t) else int(t) for t in times],
            }
            if r > 1 and name in one:
                res["time_to_quarter"]["ratio_to_one"] = median_ratio(times, one[name], seed)
            res["curve_steps"] = (np.asarray(roll["e_source"]) / start[:, None]).mean(0).tolist()
            del res["config"]
            teams[r][name] = res
        if reference is not None:
            for name in runs:
                if name != reference:
                    teams[r][name][f"vs_{reference}"] = versus(teams[r][name], teams[r][reference])
    return {
        "robots": robots,
        "episodes": episodes,
        "seed": seed,
        "fraction": QUARTER,
        "reference": reference,
        "teams": teams,
        "emd": config_lib.to_dict(emd),
        "config": config_lib.to_dict(base),
    }


def table(result: dict) -> str:
    """The scores as a text table: one row per team size and policy."""
    ref = result["reference"]
    head = f"{'R':>2} {'policy':>20} {'E_source':>15} {'E_con':>15} {'t¼ steps':>9} {'t¼ reads':>9} {'× one robot':>14}"
    if ref:
        head += f"  {'vs ' + ref:>22}"
    lines = [head]
    for r, by_name in result["teams"].items():
        for name, res in by_name.items():
            ttq = res["time_to_quarter"]
            q = ttq.get("ratio_to_one")
            ratio = "" if q is None else f"{q['mean']:.3f} ± {q['se']:.3f}"
            steps, reads = (
                ("never" if v is None else f"{v:.1f}") for v in (ttq["median_steps"], ttq["median_readings"])
            )
            line = (
                f"{r:>2} {name:>20} {res['E_source']['mean']:8.2f} ± {res['E_source']['se']:4.2f} "
                f"{res['E_con']['mean']:8.2f} ± {res['E_con']['se']:4.2f} {steps:>9} {reads:>9} {ratio:>14}"
            )
            vs = res.get(f"vs_{ref}")
            if vs is not None:
                d = vs["E_source"]["difference"]
                line += f"  {d['mean']:+10.2f} ± {d['se']:.2f} (paired)"
            lines.append(line)
    return "\n".join(lines)
