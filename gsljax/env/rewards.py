"""The rewards of the paper (eqs. 9-16) as a registry: one small pure function each.

Every reward sees a :class:`StepInfo` for a step that took a measurement and returns a scalar; the
environment applies the out-of-grid penalty of eq. (16) on top. Shaped rewards (eqs. 10-15) reward the
decrease of a tracked error ``e`` between consecutive steps, ``r̃[t] = e[t-1] - e[t]`` (the discrete
``-d/dt``), which the environment keeps in its state; ``error`` says how to compute it.

Adding a reward is one function plus one :data:`REWARDS` line.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from gsljax import inverse, metrics


class StepInfo(NamedTuple):
    """What a reward may look at, for one environment and one step (all scalars unless shown).

    Attributes:
        value: the measured concentration ``o_t``.
        fresh: the cell was unvisited before this step.
        u_at_cell: the true source strength in the cell.
        error_prev: the tracked error after the previous step, ``e[t-1]``.
        error: the tracked error after this step, ``e[t]``.
    """

    value: jax.Array
    fresh: jax.Array
    u_at_cell: jax.Array
    error_prev: jax.Array
    error: jax.Array


@dataclasses.dataclass(frozen=True)
class Reward:
    """A reward: ``fn(info, params)``, and the error it tracks (``error(scenario, posterior, config)``)."""

    fn: Callable
    error: Callable | None = None
    doc: str = ""


def _shaped(info: StepInfo, params) -> jax.Array:
    # eqs. (11), (13), (15): max{r̃ + 0.1, 0.1} on unvisited cells, 0 on revisits.
    r_tilde = info.error_prev - info.error
    bound = params.lower_bound
    return jnp.where(info.fresh, jnp.maximum(r_tilde + bound, bound), 0.0)


def decrease(info: StepInfo, params) -> jax.Array:
    """``r̃ + b·[fresh]``: the decrease ``r̃ = e[t-1] - e[t]`` on every step, a revisit's as a fresh cell's (no
    floor), and ``b = params.fresh_bonus`` for a first reading of a cell. Without ``b`` the return is
    ``e[t-1] - (1 - γ) Σ_k γ^k e[t+k]``, minus the discounted errors to come up to a constant, and a second
    reading pays as much as a first wherever it lowers the error as much; ``b`` tips that balance to new cells
    unless the sensor's noise makes a second reading worth more (0.02: of 0.01, 0.02 and 0.03 the one whose agent
    led Greedy on every sensor axis; after an episode's first 60 moves a fresh reading lowers the error by 0.004–0.03
    on average; docs/training.md "Reading again")."""
    return info.error_prev - info.error + params.fresh_bonus * info.fresh


def model_free(info: StepInfo, params) -> jax.Array:
    """Eq. (9): ``f[c_a] - b`` on an unvisited cell (baseline ``b < 0``), 0 on a revisit."""
    return jnp.where(info.fresh, info.value - params.mf_baseline, 0.0)


def ground_truth(info: StepInfo, params) -> jax.Array:
    """The GT agent's reward: 1 for sampling a true source cell the first time, else 0."""
    del params
    return jnp.where(info.fresh & (info.u_at_cell > 0), 1.0, 0.0)


def concentration_error(scen, post, config) -> jax.Array:
    """``‖f - f̂[t]‖₁`` (eq. 10)."""
    del config
    return metrics.l1_error(post.f_mean, scen.f)


def sources_error(scen, post, config) -> jax.Array:
    """``EMD(û[t], u)`` (eq. 12) of the reported source map (``config.inverse.significance``, docs/model.md
    §5j), with the environment's EMD solver settings."""
    u_map = inverse.source_map(post.u_mean, post.u_var, config.inverse.significance)
    return metrics.emd_unchecked(u_map, scen.u, config.scenario.max_sources, config.emd)


def uncertainty_error(scen, post, config) -> jax.Array:
    """``‖h[t]‖₁ = Σ_c Var(f_c)`` (eq. 14; variances are non-negative)."""
    del scen, config
    return jnp.sum(post.f_var, axis=(-2, -1))


REWARDS: dict[str, Reward] = {
    "model_free": Reward(model_free, None, "eq. (9): measured value minus baseline b on unvisited cells"),
    "concentration": Reward(_shaped, concentration_error, "eq. (11): decrease of ‖f - f̂‖₁, bounded below"),
    "concentration_decrease": Reward(
        decrease, concentration_error, "decrease of ‖f - f̂‖₁ every step, revisits alike, plus b on unvisited cells"
    ),
    "sources": Reward(_shaped, sources_error, "eq. (13): decrease of EMD(û, u), bounded below"),
    "uncertainty": Reward(_shaped, uncertainty_error, "eq. (15): decrease of ‖h‖₁, bounded below"),
    "ground_truth": Reward(ground_truth, None, "GT agent: 1 for a true source cell sampled the first time"),
}
