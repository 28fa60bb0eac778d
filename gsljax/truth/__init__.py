"""The world the robot measures in, when it is not the robot's model (docs/model.md §10).

The robot's inverse model is always the steady advection–diffusion model of docs/model.md §2 with the wind
and diffusivity it is told and Dirichlet sides. The truth it measures may differ (``TruthConfig``, the
``env.truth`` config section):

- parameters: the wind the robot is told is the true one turned by ``wind_direction`` degrees and scaled by
  ``1 ± wind_speed``; the true diffusivity is ``2^(±diffusivity)`` times the assumed one; ``walls`` zero-flux
  walls on random sides that the model does not know;
- discretisation: the truth solved on a grid ``refine`` times finer, read at the robot's cell centre;
- a time-varying plume (``plume="filaments"``): gas released as filaments that hop on the grid (or the
  ``refine`` grid) with the wind's drift and diffusion and are absorbed where they leave, under a meandering
  wind (``meander`` degrees); a reading is the instantaneous concentration at the robot's cell, or its mean
  over ``dwell`` time units. Without meander the filaments' mean field *is* the steady model's (a lattice
  random walk whose generator is the model's operator, §10), so intermittency alone is a zero-mean error;
- the sensor: a first-order response (``lag``, a MOX sensor's time constant), a multiplicative gain error
  (``gain_noise``, log-normal, mean 1), additive noise (``noise``) and saturation.

Each mismatch is drawn per episode: with ``randomize=False`` at exactly the configured strength with a random
sign (the robustness study), with ``randomize=True`` uniformly up to it (domain randomisation). Everything is
fixed-shape and branch-free under ``vmap``; a config with no mismatch (``TruthConfig()``) is the matched world,
and the environment then runs exactly as without this module.

The parts: :mod:`.config` (:class:`TruthConfig`), :mod:`.mismatch`, :mod:`.plume`, :mod:`.sensor`; this
module runs an episode's truth (:func:`episode`, :func:`measure`).

Units: times in diffusion times ``h²/K`` of a cell (the model's unit, §9); ``noise`` and ``saturation`` in
units of ``conc_scale · max_strength`` (about the 99.9th percentile of cell concentrations).
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from gsljax.grid import Boundary
from gsljax.truth import sensor
from gsljax.truth.config import PLUMES, TruthConfig
from gsljax.truth.mismatch import Mismatch, at_centres, draw, steady_field, stencil_with_walls, told_wind
from gsljax.truth.plume import Plume, advance, concentration, concentration_at, read_plume, start_plume

__all__ = [
    "PLUMES",
    "Mismatch",
    "Plume",
    "TruthConfig",
    "TruthState",
    "advance",
    "at_centres",
    "changes_field",
    "concentration",
    "draw",
    "episode",
    "measure",
    "measure_team",
    "start_plume",
    "start_team",
    "steady_field",
    "stencil_with_walls",
    "told_wind",
]


@flax.struct.dataclass
class TruthState:
    """The truth's state in an episode: its drawn ``mismatch``, the filament ``plume`` (``None`` for a steady
    truth) and ``lagged``, the sensor's internal response after the last reading (with a lag)."""

    mismatch: Mismatch
    plume: Plume | None
    lagged: jax.Array


def changes_field(cfg: TruthConfig) -> bool:
    """Whether the true mean field differs from the model's own steady solve (a wrong told wind alone does not)."""
    return bool(cfg.diffusivity or cfg.walls or cfg.refine > 1)


def episode(key, scen, cfg: TruthConfig, boundary: Boundary, unit: float):
    """``(scenario, state, value)`` of a new episode in a mismatched world.

    ``scen`` is a scenario drawn by :func:`gsljax.physics.scenario.sample_unchecked` (its wind the true one). The
    returned scenario carries the wind the robot is told and the truth's mean field ``f`` (what the
    concentration error scores against); ``value`` is the sensor's reading at the start cell (the sensor
    has settled there)."""
    k_m, k_plume, k_read = jax.random.split(key, 3)
    m = draw(k_m, cfg)
    shape = scen.f.shape
    f = steady_field(scen.u, scen.wind, m, cfg, boundary) if changes_field(cfg) else scen.f
    plume = None
    if cfg.plume == "filaments":
        plume = start_plume(k_plume, scen.u, scen.source_cells, scen.n_sources, scen.wind, m, cfg, shape, boundary)
        c = concentration(plume, scen.start, cfg.refine)
    else:
        c = f[scen.start[0], scen.start[1]]
    state = TruthState(mismatch=m, plume=plume, lagged=c)
    value = sensor.read(k_read, c, m, cfg, unit)
    return scen.replace(wind=told_wind(scen.wind, m), f=f), state, value


def measure(key, state: TruthState, scen, cell, cfg: TruthConfig, unit: float):
    """``(state, value)``: the sensor's reading after a move to ``cell`` (the plume moved on, the lag): one
    robot's :func:`measure_team`."""
    one = state.replace(lagged=jnp.reshape(state.lagged, (1,)))
    team, values = measure_team(key[None], one, scen, jnp.asarray(cell)[None], cfg, unit)
    return team.replace(lagged=jnp.reshape(team.lagged, jnp.shape(state.lagged))), values[0]


def measure_team(keys, state: TruthState, scen, cells, cfg: TruthConfig, unit: float):
    """``(state, values)``: a team's readings after one team step, robot ``r`` at ``cells[r]`` with its key
    ``keys[r]``: the robots move and dwell together, so the plume moves on once (with robot
    0's key) and each robot reads it at its own cell; each sensor keeps its own lag (``state.lagged`` ``(R,)``)."""
    k = jax.vmap(jax.random.split)(keys)  # (R, 2, 2): each robot's plume and reading keys
    plume = state.plume
    if plume is not None:
        plume, c = read_plume(k[0, 0], plume, state.mismatch, cells, cfg, scen.f.shape)
    else:
        c = scen.f[cells[:, 0], cells[:, 1]]
    lagged = sensor.respond(state.lagged, c, state.mismatch, cfg)
    values = jax.vmap(lambda kk, v: sensor.read(kk, v, state.mismatch, cfg, unit))(k[:, 1], lagged)
    return state.replace(plume=plume, lagged=lagged), values


def start_team(keys, state: TruthState, scen, cells, cfg: TruthConfig, unit: float):
    """``(state, values)``: the start readings of robots ``1 … R-1`` at ``cells`` ``(R-1, 2)`` (keys ``(R-1,)``),
    each sensor settled there, beside robot 0's of :func:`episode` (``state.lagged`` becomes ``(R,)``)."""
    if state.plume is not None:
        c = concentration_at(state.plume, cells, cfg.refine)
    else:
        c = scen.f[cells[:, 0], cells[:, 1]]
    values = jax.vmap(lambda kk, v: sensor.read(kk, v, state.mismatch, cfg, unit))(keys, c)
    lagged = jnp.concatenate([jnp.reshape(state.lagged, (1,)), c])
    return state.replace(lagged=lagged), values
