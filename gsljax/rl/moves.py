"""The agent's moves on a building's floor: those through no wall, and its policy kept to them.

On a floor (``EnvConfig.scenario.layout``) a move through a wall ends the episode as leaving the grid does. The
agent is trained (:mod:`gsljax.rl.actor_critic`: collection and loss) and deployed (:func:`gsljax.rl.agent.policy`,
:class:`gsljax.field.mission.Mission`) among the moves through no wall: invalid-action masking (Huang and
Ontañón, 2022, "A closer look at invalid action masking in policy gradient algorithms"), the masked moves'
probability exactly 0 and their gradient none.
"""

from __future__ import annotations

import jax.numpy as jnp

from gsljax.physics.obstacles import closed_faces

# A move through a wall: its logit, so that its probability is exactly 0 in float32 and the entropy's 0 · log 0
# stays finite (−inf would make it NaN).
WALL_LOGIT = -1e9


def allowed_moves(state):
    """``(4,)`` bool (``(R, 4)`` for a team's state), the moves (in the order of ``grid.MOVES``) from the state's
    cell that cross no wall of its floor (``state.scenario.obstacles``; a batch of states under ``vmap``); ``None``
    in the open area. A move off the grid stays allowed: the paper's eq. 16 ends the episode there, and the agent
    learns not to."""
    floor = state.scenario.obstacles
    if floor is None:
        return None
    return ~jnp.moveaxis(closed_faces(floor)[:, state.pos[..., 0], state.pos[..., 1]], 0, -1)  # a team's: (R, 4)


def mask_walls(logits, allowed):
    """The policy's logits with the moves through a wall (``~allowed``) at :data:`WALL_LOGIT`: on a floor the
    agent is trained, as it is deployed, among the moves through no wall (invalid-action masking); the logits
    themselves where ``allowed`` is ``None``."""
    if allowed is None:
        return logits
    return jnp.where(allowed, logits, jnp.asarray(WALL_LOGIT, logits.dtype))
