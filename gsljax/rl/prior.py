"""A planner's preference as the agent's prior: the policy's logits are the network's plus ``weight · z``.

``TrainConfig.prior`` names a non-learned policy of :mod:`gsljax.policies` with move scores (``"greedy"``, or
``"lookahead"`` with ``prior_horizon`` and ``prior_criterion``); each step its scores of the four moves, on the
robot's own posterior, are rescaled to ``z ∈ [−1, 0]`` (:func:`rescale`: the best move 0, the worst −1, a move
off the grid or through a wall −2) and added, times ``prior_weight``, to the network's logits, in training
(collection and loss: the prior is part of the policy PPO's ratio is taken of) and deployed alike. The network's
policy head starts near zero (orthogonal 0.01), so the agent starts as a softened planner and learns what to
change in it: a residual policy (Silver et al., 2018, "Residual policy learning"; Johannink et al., 2019), here
to keep the lookahead's lead under a real sensor, where the agents trained from scratch had none (docs/training.md
"A planner as the prior").
"""

from __future__ import annotations

import functools

import jax.numpy as jnp

from gsljax import policies
from gsljax.env import EnvConfig

#: The policies a prior may name (those with scores on the robot's own model).
PRIORS = ("greedy", "lookahead")
#: ``z`` of a move off the grid or through a wall: below every move that stays (the best is 0, the worst −1).
OUTSIDE = -2.0


def rescale(scores, inside):
    """``(4,)`` ``z``: ``scores`` of the moves that stay (``inside`` and finite) mapped linearly onto ``[−1, 0]``
    (the best 0, the worst −1; all 0 when they are equal), :data:`OUTSIDE` for the others. Branch-free; a planner's
    scores are in the measurements' units squared, which the rescaling takes out."""
    ok = inside & jnp.isfinite(scores)
    s = jnp.where(ok, scores, 0.0)
    hi = jnp.max(jnp.where(ok, s, -jnp.inf))
    lo = jnp.min(jnp.where(ok, s, jnp.inf))
    span = hi - lo
    z = jnp.where(span > 0, (s - hi) / jnp.where(span > 0, span, 1.0), 0.0)
    return jnp.where(ok, z, OUTSIDE).astype(jnp.float32)


def check(name, horizon, criterion) -> None:
    """``ValueError`` naming the ``TrainConfig`` field of a prior's setting that is not valid (``prior_weight``'s
    range is ``TrainConfig``'s own field check)."""
    if name is None:
        return
    if name not in PRIORS:
        raise ValueError(f"TrainConfig.prior: must be null or one of {PRIORS}, got {name!r}")
    if name == "lookahead":
        try:
            policies.plan_options(EnvConfig(), horizon, criterion, 256, 1.0, most=4)
        except ValueError as err:
            raise ValueError(f"TrainConfig.prior_{err}") from None


@functools.cache
def make(env: EnvConfig, name: str | None, horizon: int = 2, criterion: str = "window", weight: float = 3.0):
    """``fn(state) -> (4,)`` float32, the prior logits ``weight · z`` of one environment's state, or ``None`` when
    ``name`` is ``None`` (no prior). One function per setting, so the programs built on it compile once."""
    if name is None:
        return None
    check(name, horizon, criterion)
    options = {"horizon": horizon, "criterion": criterion} if name == "lookahead" else {}
    planner = policies.make(name, env, **options)

    def prior(state):
        _, inside = policies.neighbours(state.pos, env.shape, state.scenario.obstacles)
        return weight * rescale(planner.scores(None, None, state), inside)

    return prior
