"""The observations of the paper (eq. 8, the image I1, Agents A/B, GT) and compact grids, as a registry.

Each observation is a pure function ``fn(state, config) -> array`` of one environment's state. Images are
``(H, W, channels)`` float32 in ``[0, 255]`` with ``H = nx·p + 2``, ``W = ny·p + 2`` for ``p`` pixels per
cell; image axis 0 is ``x`` and axis 1 is ``y``, like the fields. Pixel value 0 is reserved for the
markers: the one-pixel frame around the grid (the boundaries) and the agent, a line of ``p`` zeros along
``x`` through the middle of its cell (horizontal when plotted with ``x`` to the right). Cell values map to
``[16, 255]``: unvisited cells (``O = -0.5``, eq. 8) are 16, a concentration ``v`` is
``32 + 223·clip(v / conc_scale, 0, 1)``; source maps use the largest source strength as their scale.

Compact observations are ``(nx, ny, channels)`` float32: ``O`` over ``conc_scale`` (unvisited -0.5),
visited (0/1), agent (one-hot), and optionally model outputs. The ``egocentric*`` observations carry the
same information in a window centred on the agent (``egocentric``: ``O`` alone, as the paper's ``I1``;
``_sources`` / ``_concentration``: with ``û`` / ``f̂``, Agents A / B; ``_model``: with ``f̂``, ``û`` and ``h``;
``_ground_truth``: with the true ``f``).

Adding an observation is one function plus one :data:`OBSERVATIONS` line.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gsljax.grid import cell_mask, centred_window
from gsljax.physics.obstacles import closed_faces

UNVISITED = -0.5  # eq. (8)
_UNVISITED_PIXEL = 16.0
_LO, _HI = 32.0, 255.0


def measurements(state, config) -> jax.Array:
    """``O`` of eq. (8), ``(nx, ny)``: the measured concentration in visited cells, -0.5 elsewhere."""
    del config
    return jnp.where(state.visited, state.measured, UNVISITED)


def _pixels(values, scale):
    return _LO + (_HI - _LO) * jnp.clip(values / scale, 0.0, 1.0)


def _to_image(cells, pos, p):
    """Upsamples ``(nx, ny)`` pixel values to the image, draws the agent line and the zero frame."""
    nx, ny = cells.shape
    img = jnp.repeat(jnp.repeat(cells, p, axis=0), p, axis=1)
    px = jnp.arange(nx * p)[:, None]
    py = jnp.arange(ny * p)[None, :]
    line = (px // p == pos[0]) & (py == pos[1] * p + p // 2)
    img = jnp.where(line, 0.0, img)
    return jnp.pad(img, 1)


def _image_measurements(state, config):
    o = jnp.where(state.visited, _pixels(state.measured, _conc(config)), _UNVISITED_PIXEL)
    return _to_image(o, state.pos, config.pixels_per_cell)


def _conc(config) -> float:
    """The concentration at the top of the observation range: ``conc_scale`` in units of ``max_strength``."""
    return config.conc_scale * config.scenario.max_strength


def _image_of(field, scale, state, config):
    return _to_image(_pixels(field, scale), state.pos, config.pixels_per_cell)


def image(state, config) -> jax.Array:
    """The paper's ``I1`` (Sec. IV-B), ``(H, W, 1)``: ``O`` as pixels, agent line and frame at 0."""
    return _image_measurements(state, config)[..., None]


def image_sources(state, config) -> jax.Array:
    """Agent A (Sec. V-C), ``(H, W, 2)``: ``I1`` and ``I3``, the estimated sources ``û``."""
    u_img = _image_of(state.sbl.post.u_mean, config.scenario.max_strength, state, config)
    return jnp.stack([_image_measurements(state, config), u_img], -1)


def image_concentration(state, config) -> jax.Array:
    """Agent B (Sec. V-C), ``(H, W, 2)``: ``I1`` and ``I2``, the estimated concentration ``f̂``."""
    f_img = _image_of(state.sbl.post.f_mean, _conc(config), state, config)
    return jnp.stack([_image_measurements(state, config), f_img], -1)


def image_ground_truth(state, config) -> jax.Array:
    """GT agent, ``(H, W, 2)``: ``I1`` (position, what was sampled) and the true concentration ``f``."""
    f_img = _image_of(state.scenario.f, _conc(config), state, config)
    return jnp.stack([_image_measurements(state, config), f_img], -1)


def _compact_base(state, config):
    o = jnp.where(state.visited, state.measured / _conc(config), UNVISITED)
    agent = cell_mask(state.pos, state.visited.shape)
    return [o, state.visited.astype(o.dtype), agent.astype(o.dtype)]


def compact(state, config) -> jax.Array:
    """``(nx, ny, 3)``: ``O / conc_scale`` (-0.5 unvisited), visited, agent position."""
    return jnp.stack(_compact_base(state, config), -1)


def compact_model(state, config) -> jax.Array:
    """``(nx, ny, 6)``: :func:`compact` plus ``f̂ / conc_scale``, ``û / max_strength`` and ``h / max(h)``."""
    return jnp.stack(_compact_base(state, config) + _model_fields(state, config), -1)


def _model_fields(state, config) -> list[jax.Array]:
    """The inverse model's ``f̂ / conc_scale``, ``û / max_strength`` and ``h / max(h)``, ``(nx, ny)`` each."""
    post = state.sbl.post
    h = post.f_var / jnp.maximum(jnp.max(post.f_var), 1e-12)
    return [post.f_mean / _conc(config), post.u_mean / config.scenario.max_strength, h]


def _ego(state, config, *extra) -> jax.Array:
    """:func:`gsljax.grid.centred_window` on the agent of ``O / conc_scale``, visited and ``extra`` ``(nx, ny)``
    fields."""
    return centred_window(jnp.stack(_compact_base(state, config)[:2] + list(extra), -1), state.pos)


def egocentric(state, config) -> jax.Array:
    """``(2r+1, 2r+1, 3)``: the paper's observation ``O`` (eq. 8; what ``I1`` draws) centred on the agent.

    Channels: inside the grid (0/1; ``I1``'s frame), ``O / conc_scale`` (-0.5 unvisited), visited; 0 outside
    the grid. The Concentration, Sources, Uncertainty and Model-free agents of the paper see only this.
    """
    return _ego(state, config)


def egocentric_sources(state, config) -> jax.Array:
    """``(2r+1, 2r+1, 4)``: :func:`egocentric` plus ``û / max_strength`` (Agent A's ``I1`` + ``I3``)."""
    return _ego(state, config, state.sbl.post.u_mean / config.scenario.max_strength)


def egocentric_concentration(state, config) -> jax.Array:
    """``(2r+1, 2r+1, 4)``: :func:`egocentric` plus ``f̂ / conc_scale`` (Agent B's ``I1`` + ``I2``)."""
    return _ego(state, config, state.sbl.post.f_mean / _conc(config))


def egocentric_model(state, config) -> jax.Array:
    """``(2r+1, 2r+1, 6)`` with ``r = max(nx, ny) // 2``: a window centred on the agent.

    Channels: inside the grid (0/1), ``O / conc_scale`` (-0.5 unvisited), visited, ``f̂ / conc_scale``,
    ``û / max_strength``, ``h / max(h)``; every channel is 0 outside the grid. The agent is always the
    centre cell, so a small network need not learn where it is (what :func:`compact_model` one-hot
    encodes), and leaving the grid is visible as the edge of the inside channel.
    """
    return _ego(state, config, *_model_fields(state, config))


def egocentric_ground_truth(state, config) -> jax.Array:
    """``(2r+1, 2r+1, 4)``: inside, ``O / conc_scale``, visited and the true ``f / conc_scale`` in the
    agent-centred window of :func:`egocentric_model` (the GT agent's information)."""
    return _ego(state, config, state.scenario.f / _conc(config))


def compact_ground_truth(state, config) -> jax.Array:
    """``(nx, ny, 4)``: :func:`compact` plus the true ``f / conc_scale`` (GT agent)."""
    return jnp.stack(_compact_base(state, config) + [state.scenario.f / _conc(config)], -1)


def with_floor(obs, state, config) -> jax.Array:
    """``obs`` with the floor's five channels appended where the scenario has one (``scenario.layout`` not
    ``"open"``): blocked, and each move's face closed (0/1, in the order of ``grid.MOVES``); windowed on the agent
    like the rest for the ``egocentric*`` observations. ``obs`` itself in the open area."""
    floor = state.scenario.obstacles
    if floor is None:
        return obs
    fields = jnp.concatenate([floor.blocked[..., None], jnp.moveaxis(closed_faces(floor), 0, -1)], -1)
    fields = fields.astype(obs.dtype)
    if config.observation.startswith("egocentric"):
        fields = centred_window(fields, state.pos)[..., 1:]  # the window's own inside channel dropped
    return jnp.concatenate([obs, fields], -1)


OBSERVATIONS = {
    "measurements": measurements,
    "image": image,
    "image_sources": image_sources,
    "image_concentration": image_concentration,
    "image_ground_truth": image_ground_truth,
    "compact": compact,
    "compact_model": compact_model,
    "egocentric": egocentric,
    "egocentric_sources": egocentric_sources,
    "egocentric_concentration": egocentric_concentration,
    "egocentric_model": egocentric_model,
    "egocentric_ground_truth": egocentric_ground_truth,
    "compact_ground_truth": compact_ground_truth,
}
