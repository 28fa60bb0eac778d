"""The gas source localization task as a pure, vmappable, gymnax-style environment (paper Sec. IV-V).

One episode: a scenario is drawn (Sec. V-A), the robot measures its start cell (``t = 0``), then each
step moves one cell, measures ``o_t = f[c_a[t]]`` and updates the SBL inverse model (γ every
``prior_every`` measurements). The episode ends when the robot leaves the grid (reward -1, eq. 16),
when every cell is visited, or after ``T_max`` moves.

Step API (gymnax 1.x): ``step`` returns ``(obs, state, reward, terminated, truncated, info)``.
``terminated``: the robot left the grid (reward -1, eq. 16; no measurement) or has visited every cell;
``truncated``: that was move ``T_max``. The auto-reset happens on the same step: where an episode ended,
``obs``/``state`` are the next episode's first, and ``info["final_observation"]`` / ``info["final_state"]``
are the ended episode's last (what a learner bootstraps a truncation from; docs/model.md §5, the step protocol).

Implementation notes. Every step computes one Gaussian posterior per environment — a Sherman-Morrison
update between γ refreshes, a refactorisation after one (gsljax.inverse) — and, for the environments
whose episode just ended, the next episode's ``t = 0`` posterior too. Under ``vmap`` each environment
pays only for the route it takes, and only ended episodes draw a scenario and factor its model
(gsljax.batching.where_apply), about one step in ``T_max``.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from gsljax import inverse, metrics, truth
from gsljax.batching import where_apply
from gsljax.config import convert_fields
from gsljax.env import spaces
from gsljax.env.observations import OBSERVATIONS, with_floor
from gsljax.env.rewards import REWARDS, StepInfo
from gsljax.grid import MOVES, cell_mask, check_positive, is_concrete
from gsljax.inverse import sensor
from gsljax.physics import obstacles, scenario

# Actions (the paper's four moves): 0 = +x, 1 = -x, 2 = +y, 3 = -y (gsljax.grid.MOVES).
NUM_ACTIONS = 4


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static environment configuration (never traced; ``configs/*.yaml`` ``env:`` sections).

    Attributes:
        scenario: the scenario distribution (paper Sec. V-A).
        inverse: the SBL inverse model the robot runs.
        t_max: ``T_max``, moves per episode (eqs. 17-18). 200, see docs/inverse.md "Model choices".
        reward: a name in :data:`gsljax.env.rewards.REWARDS`.
        observation: a name in :data:`gsljax.env.observations.OBSERVATIONS`.
        pixels_per_cell: image resolution ``p`` (image observations).
        conc_scale: concentration mapped to the top of the observation range, in units of the scenarios'
            ``max_strength`` (about the 99.9th percentile of cell concentrations under the default
            scenarios, 0.57), so that scaling the strengths scales nothing the agent sees.
        emd: the EMD of the sources reward (eq. 12), a :class:`gsljax.metrics.EMDOptions`; default the
            exact dual (~25-30 µs a step; Sinkhorn, the scores' convention, ~170 µs with ~0.1 cell of blur).
        truth: the world the robot measures in, a :class:`gsljax.truth.TruthConfig` (docs/model.md §10);
            the default is the matched world (the truth is the model's own steady field).
        sensor_lag: the time constant of the robot's sensor as the robot knows it (a MOX sensor's, from its
            datasheet), in the truth's time unit (a move takes ``truth.move_time`` plus ``truth.dwell``);
            each reading's first-order response is undone before the inverse model sees it
            (:func:`gsljax.inverse.sensor.undo_lag`, docs/model.md §5i). 0 (default): readings used as read.
        map_known: with a floor of obstacles (``scenario.layout`` not ``"open"``), the robot's inverse model is
            told its walls (default; docs/model.md §2) or is map-blind (``False``: the open area's model). The
            robot moves in the walls either way: a move through a wall ends the episode as leaving the grid
            does, and the observation carries the floor (five channels: blocked, and each move's face closed).
        walls_known: the robot's model is told the truth's zero-flux sides (``truth.walls``: a map that has them;
            docs/model.md §10): its operator has them, the truth's own. Default ``False``: the walls are unknown,
            the robustness study's ``walls`` axis (its ``known_walls`` axis sets this).
        robots: robots in the team, all updating one shared posterior (docs/model.md §11): 1 (default) is the
            paper's task, :class:`GasSourceEnv`; more need :class:`gsljax.env.team.TeamEnv` (a compact* or
            egocentric* observation; in a mismatched ``truth`` the robots read one plume, each its own sensor).

    The defaults are the main job's environment (``python -m gsljax.train``): the concentration reward
    and the agent-centred window of the model's maps. (Runs saved with the retired keys ``emd_solver``,
    ``emd_epsilon``, ``emd_iterations`` still load: they become ``emd.solver`` and so on.)
    """

    RENAMED = {"emd_solver": "emd.solver", "emd_epsilon": "emd.epsilon", "emd_iterations": "emd.iterations"}

    scenario: scenario.ScenarioConfig = scenario.ScenarioConfig()
    inverse: inverse.SBLConfig = inverse.SBLConfig()
    t_max: int = 200
    reward: str = "concentration"
    observation: str = "egocentric_model"
    pixels_per_cell: int = 4
    conc_scale: float = 0.6
    emd: metrics.EMDOptions = metrics.EMDOptions("dual")
    truth: truth.TruthConfig = truth.TruthConfig()
    sensor_lag: float = 0.0
    map_known: bool = True
    walls_known: bool = False
    robots: int = 1

    def __post_init__(self):
        convert_fields(self, at_least={"t_max": 1, "pixels_per_cell": 1, "robots": 1})
        sensor.check_lag("EnvConfig.sensor_lag", self.sensor_lag)
        if not isinstance(self.scenario, scenario.ScenarioConfig):
            raise ValueError(f"EnvConfig.scenario: expected a ScenarioConfig, got {type(self.scenario).__name__}")
        if not isinstance(self.inverse, inverse.SBLConfig):
            raise ValueError(f"EnvConfig.inverse: expected an SBLConfig, got {type(self.inverse).__name__}")
        if self.reward not in REWARDS:
            raise ValueError(f"EnvConfig.reward: unknown reward {self.reward!r}; choose one of {sorted(REWARDS)}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(
                f"EnvConfig.observation: unknown observation {self.observation!r}; choose one of {sorted(OBSERVATIONS)}"
            )
        check_positive("EnvConfig.conc_scale", self.conc_scale)
        if not isinstance(self.emd, metrics.EMDOptions):
            raise ValueError(f"EnvConfig.emd: expected an EMDOptions, got {type(self.emd).__name__}")
        if not isinstance(self.truth, truth.TruthConfig):
            raise ValueError(f"EnvConfig.truth: expected a TruthConfig, got {type(self.truth).__name__}")
        if self.scenario.layout != "open":
            if not self.truth.matched:
                raise ValueError(
                    f"EnvConfig: the truth's worlds do not model a floor's walls yet; scenario.layout "
                    f"{self.scenario.layout!r} runs in the matched world only (truth: defaults)"
                )
            if not self.observation.startswith(("compact", "egocentric")):
                raise ValueError(
                    f"EnvConfig.observation: {self.observation!r} cannot show a floor's walls; with scenario.layout "
                    f"{self.scenario.layout!r} use a compact* or egocentric* observation"
                )

        if self.robots > 1:
            nx, ny = self.shape
            if self.robots > nx * ny:
                raise ValueError(f"EnvConfig.robots: {self.robots} robots do not fit on a {nx} x {ny} grid")
            if not self.observation.startswith(("compact", "egocentric")):
                raise ValueError(
                    f"EnvConfig.observation: {self.observation!r} has no channel for the other robots; with "
                    "robots > 1 use a compact* or egocentric* observation"
                )

    @property
    def shape(self) -> tuple[int, int]:
        return self.scenario.shape


@flax.struct.dataclass
class EnvParams:
    """Numeric parameters that may be traced or vmapped (gymnax ``EnvParams``).

    Attributes:
        mf_baseline: ``b < 0`` of the model-free reward (eq. 9).
        lower_bound: the lower bound 0.1 of eqs. (11), (13), (15).
        leave_penalty: reward for leaving the grid (eq. 16: -1).
        noise_std: standard deviation of Gaussian measurement noise (docs/model.md §4; off by default).
        fresh_bonus: ``b ≥ 0`` of the ``concentration_decrease`` reward: the pay for a first reading of a cell on
            top of the error's decrease (docs/training.md "Reading again").
    """

    mf_baseline: float = -0.1
    lower_bound: float = 0.1
    leave_penalty: float = -1.0
    noise_std: float = 0.0
    fresh_bonus: float = 0.02

    def check(self) -> EnvParams:
        """Raises ``ValueError`` naming the field for a concrete value the task cannot use (NaN/inf,
        ``noise_std < 0``, ``lower_bound <= 0``, ``fresh_bonus < 0``); traced values (inside ``jit``/``vmap``) pass
        unchecked."""
        for name in ("mf_baseline", "lower_bound", "leave_penalty", "noise_std", "fresh_bonus"):
            v = getattr(self, name)
            if not is_concrete(v):
                continue
            a = np.asarray(v)
            if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)) or a.dtype == bool:
                raise ValueError(f"EnvParams.{name}: expected a number, got {v!r}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"EnvParams.{name}: must be finite, got {v!r}")
            if name in ("noise_std", "fresh_bonus") and np.any(a < 0):
                raise ValueError(f"EnvParams.{name}: must be >= 0, got {v!r}")
            if name == "lower_bound" and np.any(a <= 0):
                raise ValueError(f"EnvParams.lower_bound: must be > 0 (it divides the error reduction), got {v!r}")
        return self


def check_action(action, name: str = "action") -> jax.Array:
    """A concrete action must be an integer in ``{0, 1, 2, 3}`` (``ValueError`` naming ``name``, and the first
    bad entry of an array, otherwise); a traced one is passed on (the step clamps it into range and flags it
    in ``info["invalid_action"]``)."""
    if not is_concrete(action):
        return action.astype(jnp.int32) if jnp.issubdtype(action.dtype, jnp.integer) else action
    try:
        n = np.asarray(action)
    except (TypeError, ValueError):
        n = np.asarray(None)
    if n.dtype == object or n.dtype.kind in "USV":
        raise ValueError(f"{name}: expected an integer move in {{0, 1, 2, 3}}, got {action!r}")
    a = jnp.asarray(n)
    if n.dtype == bool or not np.issubdtype(n.dtype, np.integer):
        if not (np.issubdtype(n.dtype, np.floating) and np.all(n == np.round(n))):
            raise ValueError(f"{name}: expected an integer move in {{0, 1, 2, 3}}, got {action!r}")
    if n.size and (n.min() < 0 or n.max() >= NUM_ACTIONS):
        moves = "a move in {0: +x, 1: -x, 2: +y, 3: -y}"
        if n.ndim == 0:
            raise ValueError(f"{name}: expected {moves}, got {action!r}")
        bad = tuple(int(i) for i in np.argwhere((n < 0) | (n >= NUM_ACTIONS))[0])
        where = ", ".join(map(str, bad))
        raise ValueError(f"{name}[{where}]: expected {moves}, got {n[bad]!r}")
    return a.astype(jnp.int32)


@flax.struct.dataclass
class EnvState:
    """One environment's state (a batch along leading dims under ``vmap``).

    Attributes:
        scenario: the episode's :class:`gsljax.physics.scenario.Scenario` (sources, wind, ``f``).
        pos: ``(2,)`` int32 robot cell ``(x, y)``; ``(R, 2)``, one row per robot, in a team (:mod:`gsljax.env.team`).
        visited: ``(nx, ny)`` bool, cells measured at least once.
        measured: ``(nx, ny)`` last value measured in each cell (0 where unvisited), as the inverse model
            took it (a known sensor lag undone, ``EnvConfig.sensor_lag``).
        reading: the sensor's latest reading as read (before a known lag is undone); ``(R,)`` in a team.
        sbl: the robot's :class:`gsljax.inverse.SBLState` after the latest measurement.
        error: the reward's tracked error after the latest measurement (0 if it tracks none).
        t: int32 moves taken in this episode (index of the latest measurement).
        ep_return: float, reward summed over this episode so far.
        truth: the truth's state (:class:`gsljax.truth.TruthState`: a filament plume, the sensor's lag) where
            the world is not the model (``EnvConfig.truth``); ``None`` in the matched world.
    """

    scenario: scenario.Scenario
    pos: jax.Array
    visited: jax.Array
    measured: jax.Array
    reading: jax.Array
    sbl: inverse.SBLState
    error: jax.Array
    t: jax.Array
    ep_return: jax.Array
    truth: truth.TruthState | None = None


def _noisy(key, value, params: EnvParams):
    """``value`` plus the params' Gaussian measurement noise (docs/model.md §4)."""
    return value + params.noise_std * jax.random.normal(key, value.shape, value.dtype)


def _check_params(params) -> EnvParams:
    if not isinstance(params, EnvParams):
        raise ValueError(f"params: expected an EnvParams, got {type(params).__name__}")
    return params.check()


@functools.cache
def _observation_shape(env: GasSourceEnv) -> tuple[int, ...]:
    _, state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    return jax.eval_shape(env.get_obs, state).shape


class GasSourceEnv:
    """Gas source localization on an ``nx × ny`` grid, gymnax-style: stateless, pure, jittable, vmappable.

    Example:
        >>> import jax
        >>> from gsljax.env import GasSourceEnv, EnvConfig
        >>> from gsljax.physics.scenario import ScenarioConfig
        >>> env = GasSourceEnv(EnvConfig(ScenarioConfig(shape=(6, 5), border=1), observation="compact"))
        >>> obs, state = env.reset(jax.random.PRNGKey(0))
        >>> obs, state, reward, terminated, truncated, info = env.step(jax.random.PRNGKey(1), state, 0)
        >>> obs.shape
        (6, 5, 3)
    """

    num_actions = NUM_ACTIONS

    def __init__(self, config: EnvConfig = EnvConfig()):
        if not isinstance(config, EnvConfig):
            raise ValueError(f"config: expected an EnvConfig, got {type(config).__name__}")
        if config.robots != 1 and type(self) is GasSourceEnv:
            raise ValueError(
                f"GasSourceEnv: one robot; for a team of {config.robots} use gsljax.env.TeamEnv (or gsljax.env.make)"
            )
        # The robot's inverse model runs in the default float dtype (float64 under JAX_ENABLE_X64=1).
        inverse.check_precision(config.shape, jnp.result_type(float))
        self.config = config
        self._reward = REWARDS[config.reward]
        self._obs = OBSERVATIONS[config.observation]

    # Environments with equal configs are equal: their jitted methods (static ``self``) share one compiled
    # program instead of compiling again for every instance.
    def __eq__(self, other):
        return type(other) is type(self) and other.config == self.config

    def __hash__(self):
        return hash((type(self), self.config))

    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    def observation_shape(self) -> tuple[int, ...]:
        """Shape of one observation (traced once per config: environments with equal configs share it)."""
        return _observation_shape(self)

    def get_obs(self, state: EnvState, params: EnvParams | None = None, key: jax.Array | None = None) -> jax.Array:
        """The observation, float32 also when the model runs in float64 (grids above 15 cells a side):
        it is a network's input, and float64 would only slow the network down. (``params`` and ``key``:
        gymnax's signature; the observation depends on neither.)"""
        del params, key
        return with_floor(self._obs(state, self.config), state, self.config).astype(jnp.float32)

    def _error(self, scen, post):
        if self._reward.error is None:
            return jnp.zeros((), post.f_mean.dtype)
        return self._reward.error(scen, post, self.config).astype(post.f_mean.dtype)

    @property
    def _unit(self) -> float:
        """The truth's noise and saturation unit: ``conc_scale · max_strength``."""
        return self.config.conc_scale * self.config.scenario.max_strength

    def _measure(self, key, state, pos, params):
        """``(truth state, value)``: the reading at ``pos`` after a move (the truth's, with the params' noise)."""
        # (the noise keeps the key it had before the truth existed: matched episodes are unchanged)
        k_noise, k_truth = key, jax.random.fold_in(key, 1)
        scen, ts = state.scenario, state.truth
        if ts is None:
            value = scen.f[pos[0], pos[1]]
        else:
            ts, value = truth.measure(k_truth, ts, scen, pos, self.config.truth, self._unit)
        return ts, _noisy(k_noise, value, params)

    def _model_value(self, reading, previous):
        """The value the inverse model takes for ``reading`` after ``previous``: with a known sensor lag the
        concentration behind it (docs/model.md §5i), else the reading itself."""
        lag = self.config.sensor_lag
        if not lag:
            return reading
        t = self.config.truth
        keep = sensor.lag_keep(t.move_time + t.dwell, lag)
        return sensor.undo_lag(reading, previous, keep).astype(reading.dtype)

    def _new_episode(self, key, params):
        """A new scenario, the truth's state and the SBL state holding the start measurement (posterior not
        yet computed). The scenario holds the wind the robot is told and the truth's mean field."""
        k_scen, k_noise = jax.random.split(key)
        k_truth = jax.random.fold_in(key, 1)
        cfg = self.config
        scen = scenario.sample_unchecked(k_scen, cfg.scenario)
        ts = None
        if cfg.truth.matched:
            value = scen.f[scen.start[0], scen.start[1]]
        else:
            scen, ts, value = truth.episode(k_truth, scen, cfg.truth, cfg.scenario.boundary, self._unit)
        value = _noisy(k_noise, value, params)
        floor = scen.obstacles if cfg.map_known else None  # what the robot's model is told of the walls
        gamma = jnp.full(cfg.shape, cfg.inverse.gamma0, scen.f.dtype)
        # The model measures in units of the strongest possible source (docs/model.md §5f): the paper's
        # setting at the default strengths (max 1), and the same episodes, scaled, at any other. With a learnt
        # wind the told one is its prior (§5m).
        scale, boundary = cfg.scenario.max_strength, cfg.scenario.boundary
        if cfg.walls_known and ts is not None:  # the truth's zero-flux sides on the robot's map: its operator's

            def operator(w):
                return truth.stencil_with_walls(w, cfg.shape, boundary, ts.mismatch.walls)

            empty = inverse.empty_of(operator, scen.wind, gamma, cfg.inverse, scale=scale)
        else:
            empty = inverse.empty_for(scen.wind, gamma, cfg.inverse, cfg.shape, boundary, floor, scale=scale)
        sbl = inverse.record_unchecked(empty, scen.start, value)
        return scen, value, sbl, ts

    def reset(self, key: jax.Array, params: EnvParams | None = None):
        """Draws a scenario and measures the start cell (``t = 0``).

        Args:
            key: a ``jax.random`` key.
            params: :class:`EnvParams` (``default_params`` if ``None``).

        Returns:
            ``(obs, state)``.
        """
        params = self.default_params if params is None else _check_params(params)
        return self._reset(key, params)

    @functools.partial(jax.jit, static_argnums=0)
    def _reset(self, key, params):
        return self._first(key, params)

    def _first(self, key, params):
        """``(obs, state)`` of a new episode (unjitted: also the auto-reset inside :meth:`step`)."""
        cfg = self.config
        scen, value, sbl, ts = self._new_episode(key, params)
        sbl = inverse.recompute_unchecked(sbl, full=True)  # a new model: always a factorisation
        hit = cell_mask(scen.start, cfg.shape)
        state = EnvState(
            scenario=scen,
            pos=scen.start,
            visited=hit,
            measured=jnp.where(hit, value, 0.0),
            reading=value,  # the sensor has settled at the start: the reading is the concentration
            sbl=sbl,
            error=self._error(scen, sbl.post),
            t=jnp.zeros((), jnp.int32),
            ep_return=jnp.zeros((), scen.f.dtype),
            truth=ts,
        )
        return self.get_obs(state), state

    def step(self, key: jax.Array, state: EnvState, action, params: EnvParams | None = None):
        """Moves, measures, updates the inverse model and rewards; resets automatically when the episode ends.

        Args:
            key: a ``jax.random`` key.
            state: the :class:`EnvState` (one environment; ``jax.vmap`` for a batch).
            action: int in ``{0: +x, 1: -x, 2: +y, 3: -y}``. A concrete action outside it, or not an
                integer, is a ``ValueError``; a traced one (under ``jit``/``vmap``) is clamped into range
                and flagged in ``info["invalid_action"]``.
            params: :class:`EnvParams` (``default_params`` if ``None``), checked when concrete.

        Returns:
            ``(obs, state, reward, terminated, truncated, info)`` as gymnax 1.x's ``Environment.step``:
            ``terminated`` where the robot left the grid (reward -1, no measurement) or has now visited
            every cell, ``truncated`` where this was move ``T_max`` (both may hold). Where either holds,
            ``obs`` and ``state`` are already the next episode's first (same-step auto-reset) and the
            ended episode's last observation and state are ``info["final_observation"]`` and
            ``info["final_state"]`` (equal to ``obs`` and ``state`` elsewhere). ``info`` also holds
            ``terminated``, ``truncated``, ``episode_return`` and ``episode_length`` (of the episode that
            ended; meaningful where it ended), ``left_grid``, ``t`` (moves before this one) and
            ``invalid_action``.
        """
        params = self.default_params if params is None else _check_params(params)
        return self._step(key, state, check_action(action), params)

    @functools.partial(jax.jit, static_argnums=0)
    def _step(self, key, state, action, params):
        cfg = self.config
        shape = jnp.array(cfg.shape)
        k_meas, k_reset = jax.random.split(key)
        invalid = (action < 0) | (action >= NUM_ACTIONS) | (action != jnp.round(action))
        action = jnp.clip(jnp.round(action), 0, NUM_ACTIONS - 1).astype(jnp.int32)
        target = state.pos + jnp.asarray(MOVES)[action]
        left = jnp.any((target < 0) | (target >= shape))
        if state.scenario.obstacles is not None:  # through a wall or into a blocked cell: out, as off the grid
            closed = obstacles.closed_faces(state.scenario.obstacles)
            left = left | closed[action, state.pos[0], state.pos[1]]
        pos = jnp.where(left, state.pos, target)

        # The move and its measurement (none where the robot left): the one posterior of every step.
        ts, reading = self._measure(k_meas, state, pos, params)
        value = self._model_value(reading, state.reading)
        hit = cell_mask(pos, cfg.shape) & ~left
        fresh = ~jnp.any(state.visited & hit)
        sbl = inverse.recompute_unchecked(inverse.record_unchecked(state.sbl, pos, value, valid=~left))
        error = jnp.where(left, state.error, self._error(state.scenario, sbl.post))
        info = StepInfo(value, fresh, state.scenario.u[pos[0], pos[1]], state.error, error)
        reward = jnp.where(left, params.leave_penalty, self._reward.fn(info, params)).astype(state.ep_return.dtype)
        visited = state.visited | hit
        t = state.t + 1
        terminated = left | jnp.all(visited)
        truncated = t >= cfg.t_max
        final = EnvState(
            scenario=state.scenario,
            pos=pos,
            visited=visited,
            measured=jnp.where(hit, value, state.measured),
            reading=jnp.where(left, state.reading, reading),
            sbl=sbl,
            error=error,
            t=t.astype(jnp.int32),
            ep_return=state.ep_return + reward,
            truth=ts,
        )
        return self._end_step(k_reset, params, state, final, reward, terminated, truncated, left, invalid)

    def _end_step(self, k_reset, params, state, final, reward, terminated, truncated, left, invalid):
        """A step's return from its ``final`` state: ``(obs, state, reward, terminated, truncated, info)``."""
        final_obs = self.get_obs(final)
        # Same-step auto-reset: where the episode ended, the next episode's first observation and state.
        # Under vmap only the environments that ended pay for it (gsljax.batching.where_apply).
        done = terminated | truncated
        obs, new_state = where_apply(done, self._first, (k_reset, params), (final_obs, final), chunk=1 / 16)
        out = {
            "terminated": terminated,
            "truncated": truncated,
            "final_observation": final_obs,
            "final_state": final,
            "episode_return": final.ep_return,
            "episode_length": final.t,
            "left_grid": left,
            "t": state.t,
            "invalid_action": invalid,
        }
        return obs, new_state, reward, terminated, truncated, out

    # gymnax's Environment interface: spaces, name.
    @property
    def name(self) -> str:
        return "GasSource-v0"

    def action_space(self, params: EnvParams | None = None):
        """The four moves, ``Discrete(4)`` (gymnax's class where gymnax is installed; gsljax.env.spaces)."""
        del params
        return spaces.discrete(NUM_ACTIONS)

    def observation_space(self, params: EnvParams | None = None):
        """A ``Box``: images in ``[0, 255]``, the other observations unbounded (measurements carry noise)."""
        del params
        shape = self.observation_shape()
        if self.config.observation.startswith("image"):
            return spaces.box(0.0, 255.0, shape)
        return spaces.box(-np.inf, np.inf, shape)
