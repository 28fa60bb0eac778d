"""The scores of rolled-out episodes (eqs. 17-18) and their statistics: :func:`summarise` turns a rollout's
per-step errors into each policy's scores with standard errors and per-step curves, :func:`versus` compares two
policies paired on the same episodes, :func:`over_seeds` folds an agent's seeds into one row (docs/model.md §7)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from gsljax import config as config_lib
from gsljax import metrics
from gsljax.env import EnvConfig


def summarise(name: str, roll: dict, t_max: int, seed: int, config: EnvConfig, **extra) -> dict:
    """Episode scores (eqs. 17-18) with standard errors, each episode's scores (``scores``: ``{"E_source":
    [...], "E_con": [...]}``, in episode order, for :func:`versus`) and the mean normalised per-step curves.

    An episode whose start error is already 0 scores 1 (nothing left to find; counted as
    ``<score>_zero_start_episodes``).
    Episodes whose model state went non-finite are counted (``nonfinite_episodes``), never averaged in:
    then each score's ``mean`` is NaN and ``finite_mean``/``finite_se`` summarise the other episodes."""
    t_end = jnp.asarray(roll["t_end"])
    broken = np.asarray(roll["nonfinite"])
    result = {"policy": name, "episodes": int(roll["t_end"].size), "seed": seed}
    result["nonfinite_episodes"] = int(broken.sum())
    per_step, result["scores"] = {}, {}
    for key, err in (("E_source", "e_source"), ("E_con", "e_con")):
        e = np.asarray(roll[err])
        bad = broken | ~np.all(np.isfinite(e), axis=-1)
        # A start that already finds the sources exactly (EMD 0: a robot on a lone source of a tiny grid, or a
        # team's start readings) has nothing to improve on: its errors count as 0 after the start (score 1).
        solved = ~bad & (e[:, 0] == 0)
        if solved.any():
            result[f"{key}_zero_start_episodes"] = int(solved.sum())
        e = np.where(solved[:, None], np.eye(1, e.shape[1]), e)
        scores = np.asarray(metrics.episode_score(jnp.asarray(np.where(bad[:, None], 1.0, e)), t_end, t_max))
        scores = np.where(bad, np.nan, scores).astype(np.float64)  # means and paired comparisons in float64
        ok = scores[~bad]
        result[key] = {"mean": float(scores.mean()), "se": metrics.standard_error(scores)}
        result["scores"][key] = scores.tolist()  # per episode (NaN where broken), for paired comparisons
        if bad.any():
            result[key].update(finite_mean=float(ok.mean()) if ok.size else float("nan"),
                               finite_se=metrics.standard_error(ok))  # fmt: skip
        # Per-step curve: e[t] / e[0] with the last error held after t', so the curve sums to E.
        per_step[err] = (e[~bad] / e[~bad][:, :1]).mean(0).tolist()
    result["per_step"] = per_step
    result["mean_episode_length"] = float(roll["t_end"].mean())
    result["left_grid_fraction"] = float(roll["left_grid"].mean())
    result.update(extra)
    result["config"] = config_lib.to_dict(config)
    return result


def over_seeds(seeds: dict[str, dict], versus: str | None = None) -> dict:
    """An agent's seeds (``name -> result`` with ``E_source``, ``E_con``) as one row: each score's mean over
    the per-seed means with the standard error over seeds (docs/model.md §7), and with ``versus`` the same of
    each seed's paired ``vs_<versus>`` difference and ratio."""
    row = {"seeds": list(seeds)}
    for key in ("E_source", "E_con"):
        v = np.array([r[key]["mean"] for r in seeds.values()])
        row[key] = {"mean": float(v.mean()), "se": metrics.standard_error(v)}
    if versus is not None:
        row[f"vs_{versus}"] = {}
        for key in ("E_source", "E_con"):
            row[f"vs_{versus}"][key] = {}
            for part in ("difference", "ratio"):
                v = np.array([r[f"vs_{versus}"][key][part]["mean"] for r in seeds.values()])
                row[f"vs_{versus}"][key][part] = {"mean": float(v.mean()), "se": metrics.standard_error(v)}
    return row


def reference(names, requested: str | None = None) -> str | None:
    """The policy the others are compared with (:func:`versus`): ``requested``, which must be one of two or
    more ``names`` (``ValueError`` naming ``--versus``), else — among two or more — coordinated Greedy where
    scored (a team's), else Greedy where scored, else None."""
    names = list(names)
    if requested is not None:
        if requested not in names or len(names) < 2:
            raise ValueError(f"--versus: {requested!r} must be one of two or more scored policies, got {names}")
        return requested
    if len(names) < 2:
        return None
    return next((n for n in ("coordinated_greedy", "greedy") if n in names), None)


def versus(result: dict, reference: dict) -> dict:
    """``{"E_source": paired, "E_con": paired}``: :func:`gsljax.metrics.paired` of two :func:`summarise`
    results on the same episodes (``ValueError`` if their episodes or seeds differ)."""
    for k in ("episodes", "seed"):
        if result[k] != reference[k]:
            raise ValueError(
                f"versus: {result['policy']!r} and {reference['policy']!r} were not scored on the same episodes "
                f"({k} {result[k]} vs {reference[k]})"
            )
    return {key: metrics.paired(result["scores"][key], reference["scores"][key]) for key in ("E_source", "E_con")}
