"""A mission in world units: a robot's readings in, the next waypoint and the source map out.

>>> from gsljax.field.mission import Mission
>>> m = Mission(area=(50, 50), grid=(14, 14), wind=(0.4, 0.2), diffusivity=2.0, policy="greedy", start=(3, 3))
>>> m.observe(3.0, 3.0, 0.01)          # a reading at (3 m, 3 m), in the sensor's unit
>>> x, y = m.next_waypoint()           # the centre of the neighbour cell the policy picks, in metres
>>> m.estimate().f_mean.shape          # concentration, its variance, emission rates, their variance
(14, 14)

The robot's model is the environment's: each :meth:`Mission.observe` is one incremental SBL update
(:func:`gsljax.inverse.update`, the same numbers as :class:`gsljax.env.GasSourceEnv` for the same
measurements), any number of times and anywhere in the area (a robot sampling while it drives). The robot's
cell is that of its latest reading (or of ``start`` before the first). :meth:`Mission.next_waypoint` asks
the policy for one of the four moves and returns the centre of that neighbour cell; moves off the area,
into a ``blocked`` cell or into a cell marked by :meth:`Mission.mark_unreachable` are masked: a baseline's
preference (``policy.scores``) and a trained agent's logits are maximised over the allowed moves only (a
sampling agent samples its softmax restricted to them).

Units (docs/model.md §9): points in metres from the area's lower-left corner, wind in m/s, diffusivity in
m²/s, readings in the sensor's unit; :meth:`Mission.estimate` gives ``f`` in that unit and the emission
rate ``q = u·K`` of each cell in unit·m²/s. A trained agent sees its maps divided by the strength it was
trained on, so it needs ``max_rate``, the strongest emission rate the mission expects (unit·m²/s); the
baselines do not (without it the model runs in the data's own unit, §5f).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gsljax import inverse, policies
from gsljax.env import EnvConfig
from gsljax.env.core import EnvState
from gsljax.field.estimate import in_world, told_wind
from gsljax.field.waypoints import FleetCore, RobotCore, Scored
from gsljax.grid import MOVES, Boundary
from gsljax.inverse import sensor
from gsljax.physics.obstacles import Obstacles
from gsljax.physics.occupancy import obstacles_for
from gsljax.physics.scenario import Scenario, ScenarioConfig
from gsljax.physics.world import Area, Estimate


class Mission:
    """Source localisation by a robot in metres (see the module docs).

    Args:
        area: ``(W, H)`` metres.
        grid: ``(NX, NY)`` cells (square: ``W/NX = H/NY``).
        wind: ``(WX, WY)`` m/s, known to the model (with ``config.learn_wind`` the centre of its prior, then learnt:
            docs/model.md §5m), or ``"auto"``: none told, learnt from the readings (:meth:`estimate` reports it).
        diffusivity: ``K``, m²/s.
        policy: ``"greedy"``, ``"random"``, another policy of :data:`gsljax.policies.POLICIES` (one without
            ``scores`` moves as it chooses when that move is allowed, else uniformly at random among the
            allowed), or a trained run's directory (``python -m gsljax.train --out``).
        policy_options: options of a named policy, e.g. ``{"horizon": 3}`` for ``"lookahead"``.
        blocked: points ``[(x, y), ...]`` (m) whose cells the robot must never be sent to (for navigation only:
            the gas is not told; ``obstacles`` are physics too).
        obstacles: walls and blocked cells the gas and the robot both respect (docs/model.md §2): the path of a
            ROS ``map_server`` YAML, an image covering the area, a boolean ``(NX, NY)`` array of blocked cells,
            a :class:`gsljax.physics.occupancy.OccupancyMap` or :class:`gsljax.physics.obstacles.Obstacles`
            (:func:`gsljax.physics.occupancy.obstacles_for`). The model's operator has them, a blocked cell holds
            no source and no reading, and no waypoint lies in a blocked cell or across a wall.
        start: optional ``(x, y)``: the robot's position before its first reading.
        max_rate: the strongest emission rate expected (unit·m²/s); needed by a trained agent.
        config: the :class:`gsljax.inverse.SBLConfig` of the model (a trained run's own by default).
        boundary: the model's boundary (``"dirichlet"`` or a mapping of sides to ``"neumann"``).
        seed: seeds the policy's tie-breaking (and sampling).
        sample_actions: a trained agent samples its (masked) softmax instead of taking the argmax.
        agent_seed: which seed of a run trained with several.
        sensor_lag: the sensor's first-order time constant in seconds (a MOX sensor's), known: each reading's
            lagged response is undone before the model takes it (docs/model.md §5i), which needs every
            reading's time (``observe(..., t=)``). 0 (default): readings used as read.
        robots: a fleet of ``R`` robots on one shared posterior (docs/teams.md, "A fleet"): every call then names
            its robot (``observe(x, y, value, robot=r)``, ``next_waypoint(robot=r)``, ``next_waypoints()``,
            ``mark_unreachable(x, y, robot=r)``), ``start`` gives one point per robot, and ``policy`` may be
            ``"coordinated_greedy"`` (Greedy conditioned on the readings the others are heading for), a one-robot
            policy run per robot, or a run trained with one robot or with ``R``. No robot is sent to a cell
            another stands in or heads for. 1 (default): one robot, the calls without ``robot=``.

    Raises:
        ValueError: anything the mission cannot use, naming it (a point outside the area, a wind the grid
            cannot carry, a run trained on another grid or observing the truth, an unknown policy).
    """

    def __init__(
        self,
        area,
        grid,
        wind,
        diffusivity: float,
        policy="greedy",
        *,
        policy_options=None,
        blocked=(),
        obstacles=None,
        start=None,
        max_rate: float | None = None,
        config: inverse.SBLConfig | None = None,
        boundary="dirichlet",
        seed: int = 0,
        sample_actions: bool = False,
        agent_seed: int = 0,
        sensor_lag: float = 0.0,
        robots: int = 1,
    ):
        self.sensor_lag = sensor.check_lag("sensor_lag", sensor_lag)
        if isinstance(robots, bool) or not isinstance(robots, int | np.integer) or robots < 1:
            raise ValueError(f"robots: must be an integer >= 1, got {robots!r}")
        self.robots = int(robots)
        self._last = {}  # robot -> (t, reading) of its latest reading, for a known lag
        try:
            w, h = (float(a) for a in area)
        except (TypeError, ValueError):
            raise ValueError(f"area: expected (W, H) in metres, got {area!r}") from None
        self.area = Area(w, h, tuple(grid))
        self.diffusivity = float(diffusivity)
        auto = isinstance(wind, str)
        if auto:  # validates the word; the config (a run's own, or the given one) learns it below
            wind, _ = told_wind(wind, inverse.SBLConfig())
        self.wind_model = self.area.model_wind(wind, self.diffusivity)
        self.wind = tuple(float(a) for a in wind)
        boundary = Boundary.parse(boundary)
        self.obstacles = None if obstacles is None else obstacles_for(obstacles, self.area, boundary=boundary)
        if max_rate is not None and not (np.isfinite(max_rate) and max_rate > 0):
            raise ValueError(f"max_rate: must be a finite number > 0 (unit·m²/s), got {max_rate!r}")
        self.max_rate = max_rate
        strength = 1.0 if max_rate is None else self.area.model_strength(max_rate, self.diffusivity).item()
        sc = ScenarioConfig(
            shape=self.area.shape,
            max_sources=1,
            border=0,
            min_strength=strength / 10,
            max_strength=strength,
            boundary=boundary,
        )
        self._params = None
        fleet = self.robots > 1
        named = set(policies.POLICIES) | {"coordinated_greedy"}
        if isinstance(policy, str | Path) and str(policy) not in named:
            if policy_options:
                raise ValueError("policy_options: only a named policy takes options, not a trained run")
            env_cfg, pol, self._params, sample, on_floor = self._agent(
                Path(policy), sc, config, sample_actions, agent_seed
            )
            kind = "agent"
            # What the agent sees of the floor is what it was trained with: a floor's five channels (the mission's
            # walls, or none) for an agent trained in a building, none for one trained in the open area.
            shown = None
            if on_floor:
                shown = self.obstacles if self.obstacles is not None else Obstacles.open(self.area.shape)
            if auto:
                env_cfg = dataclasses.replace(env_cfg, inverse=told_wind("auto", env_cfg.inverse)[1])
        else:
            model = config or inverse.SBLConfig()
            model = told_wind("auto", model)[1] if auto else model
            env_cfg = EnvConfig(scenario=sc, inverse=model, observation="compact")
            if policy == "coordinated_greedy":
                pol, kind, sample = None, "coordinated", False
            else:
                pol, kind, sample = self._baseline(policy, env_cfg, policy_options or {}), "baseline", False
            shown = self.obstacles  # a baseline's window follows the moves in the walls (docs/model.md §3)
        self.policy_name = str(policy)
        inverse.enable_float64_if_needed(self.area.shape)
        if fleet:
            trained = env_cfg.robots  # the team size an agent learnt in (_agent: 1 or this fleet's); a baseline's 1
            length = float((policy_options or {}).get("length", 1.0)) if kind == "coordinated" else 1.0
            env_cfg = dataclasses.replace(env_cfg, robots=self.robots)
            self._core = FleetCore(env_cfg, pol, kind, sample, length, trained)
        else:
            if kind == "coordinated":
                raise ValueError("policy: 'coordinated_greedy' coordinates a fleet; give robots= > 1 (or 'greedy')")
            self._core = RobotCore(env_cfg, pol, kind, sample)
        self._key = jax.random.PRNGKey(seed)
        self._free = np.ones(self.area.shape, bool)
        if self.obstacles is not None:
            self._free &= ~np.asarray(self.obstacles.blocked)
        for p in np.asarray(blocked, np.float64).reshape(-1, 2):
            self._free[tuple(self.area.cell_of(p))] = False
        start_cells = self._starts(start)
        self._state = self._empty(env_cfg, start_cells, shown)
        self._positioned = np.full(self.robots, start is not None)
        self._free = np.repeat(
            self._free[None], self.robots, 0
        )  # per robot: what mark_unreachable(robot=) keeps from it
        self._heading = np.zeros(self.robots, bool)  # a fleet's robots that were sent somewhere and read nothing since
        self._targets = np.zeros((self.robots, 2), np.int32)
        self.readings = 0

    @staticmethod
    def _baseline(policy, env_cfg, options):
        if callable(policy):
            raise ValueError("policy: give a name in gsljax.policies.POLICIES or a trained run's directory")
        if policy == "oracle":
            raise ValueError("policy: 'oracle' knows the true sources; a mission does not")
        pol = policies.make(policy, env_cfg, **options)
        if not hasattr(pol, "scores"):  # a registered policy that only acts: its move if allowed, else random
            act = pol

            def scores(key, obs, state):
                return jax.nn.one_hot(act(key, obs, state), 4)

            pol = Scored(act, scores)
        return pol

    def _starts(self, start):
        """The start cell(s): ``None``, or one cell ``(2,)`` (one robot) / ``(R, 2)`` (a fleet), each free and a
        fleet's distinct."""
        if start is None:
            return None
        points = np.asarray(start, np.float64)
        want = (2,) if self.robots == 1 else (self.robots, 2)
        if points.shape != want:
            raise ValueError(
                f"start: expected {'(x, y)' if self.robots == 1 else f'{self.robots} points (x, y)'}, got {start!r}"
            )
        cells = np.array([self.area.cell_of(p) for p in points.reshape(-1, 2)])
        for p, c in zip(points.reshape(-1, 2), cells, strict=True):
            if not self._free[tuple(c)]:
                raise ValueError(f"start: {tuple(p)} m lies in a blocked cell {tuple(c.tolist())}")
        if len({tuple(c) for c in cells}) < len(cells):
            raise ValueError(f"start: two robots start in one cell ({cells.tolist()}); give each its own")
        return cells[0] if self.robots == 1 else cells

    def _robot(self, robot, what: str) -> int:
        """``robot`` checked: ``None`` or 0 for one robot; an index below ``robots`` for a fleet, which must name it."""
        if robot is None:
            if self.robots > 1:
                raise ValueError(f"{what}: a fleet of {self.robots} robots: say which, robot=0 … {self.robots - 1}")
            return 0
        if isinstance(robot, bool) or not isinstance(robot, int | np.integer) or not 0 <= robot < self.robots:
            raise ValueError(f"{what}: robot must be an integer in 0 … {self.robots - 1}, got {robot!r}")
        return int(robot)

    def _agent(self, run: Path, sc, config, sample_actions, agent_seed):
        from gsljax.rl import agent

        if not run.is_dir():
            raise ValueError(
                f"policy: {run} is neither a policy ({', '.join(sorted(policies.POLICIES))}) nor a run directory"
            )
        tcfg = agent.load_config(run)
        if tuple(tcfg.env.shape) != self.area.shape:
            raise ValueError(
                f"policy: {run} was trained on a {tcfg.env.shape[0]} x {tcfg.env.shape[1]} grid; this mission's "
                f"grid is {self.area.shape[0]} x {self.area.shape[1]}"
            )
        if "ground_truth" in tcfg.env.observation:
            raise ValueError(f"policy: {run} observes the true field ({tcfg.env.observation}); a mission cannot")
        if self.max_rate is None:
            raise ValueError(
                "max_rate: a trained agent sees its maps in units of the strongest source it was trained on; "
                "give the strongest emission rate you expect (sensor unit·m²/s)"
            )
        if tcfg.env.robots not in (1, self.robots):
            raise ValueError(f"policy: {run} was trained as a team of {tcfg.env.robots}; this fleet has {self.robots}")
        if not 0 <= agent_seed < tcfg.seeds:
            raise ValueError(f"agent_seed: {run} trained {tcfg.seeds} seed(s), got {agent_seed}")
        env_cfg = dataclasses.replace(tcfg.env, scenario=sc, inverse=config or tcfg.env.inverse)
        params = agent.Seeds.of(tcfg).split(agent.load_params(run, tcfg))[agent_seed]
        pol = agent.policy(tcfg, deterministic=not sample_actions)
        return env_cfg, pol, params, bool(sample_actions), tcfg.env.scenario.layout != "open"

    def _empty(self, env_cfg: EnvConfig, start, shown):
        """The environment's state of a mission with no reading; ``shown``: the floor the policy sees (the
        scenario's ``obstacles``: the observation's floor channels, Greedy's window), or ``None``."""
        shape = env_cfg.shape
        dtype = jnp.result_type(float)
        v = jnp.asarray(self.wind_model, dtype)
        gamma = jnp.full(shape, env_cfg.inverse.gamma0, dtype)
        scale = None if self.max_rate is None else env_cfg.scenario.max_strength
        boundary = env_cfg.scenario.boundary
        sbl = inverse.empty_for(v, gamma, env_cfg.inverse, shape, boundary, self.obstacles, scale=scale)
        zeros = jnp.zeros(shape, dtype)
        pos_shape = (2,) if self.robots == 1 else (self.robots, 2)
        pos = jnp.zeros(pos_shape, jnp.int32) if start is None else jnp.asarray(start, jnp.int32)
        shown = None if shown is None else jax.tree.map(jnp.asarray, shown)
        first = pos if self.robots == 1 else pos[0]
        unknown = Scenario(zeros, zeros, v, first, jnp.zeros((1, 2), jnp.int32), jnp.zeros((), jnp.int32), shown)
        return EnvState(
            scenario=unknown,  # the truth is unknown: only the ground-truth observations read it (refused)
            pos=pos,
            visited=jnp.zeros(shape, bool),
            measured=zeros,
            reading=jnp.zeros(pos_shape[:-1], dtype),
            sbl=sbl,
            error=jnp.zeros((), dtype),
            t=jnp.zeros((), jnp.int32),
            ep_return=jnp.zeros((), dtype),
        )

    def observe(self, x: float, y: float, value: float, t: float | None = None, *, robot: int | None = None) -> None:
        """Adds the reading ``value`` (sensor unit) taken at ``(x, y)`` metres; the robot is now in that cell.

        ``t``: the reading's time in seconds, needed with a ``sensor_lag`` (the first reading is taken as
        settled; each later one's lag is undone over the time since the one before). ``robot``: which robot of a
        fleet took it (required there; its lag, its cell).

        Raises:
            ValueError: a point outside the area or not finite, a NaN/inf value, or one float32 cannot carry
                squared (above ~2.6e15); with a ``sensor_lag``, a missing or non-finite ``t``, or one not
                after the previous reading's.
        """
        r = self._robot(robot, "observe")
        cell = self.area.cell_of([x, y])
        if self.obstacles is not None and bool(np.asarray(self.obstacles.blocked)[tuple(cell)]):
            raise ValueError(f"observe: ({x:g}, {y:g}) m lies in blocked cell {tuple(cell.tolist())} of the obstacles")
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"value: expected a number, got {value!r}") from None
        if not np.isfinite(v):
            raise ValueError(f"value at ({x:g}, {y:g}) m: must be finite, got {value!r}")
        if self.robots > 1:
            held = [tuple(c) for i, c in enumerate(np.asarray(self._state.pos)) if i != r and self._positioned[i]]
            if tuple(cell) in held:
                raise ValueError(f"observe: robot {r} at ({x:g}, {y:g}) m is in cell {tuple(cell.tolist())}, where "
                                 "another robot of the fleet stands")  # fmt: skip
        if self.sensor_lag:
            v = self._undo_lag(v, t, r)
        dtype = jnp.result_type(float)
        inverse.check_measurement_scale("value", abs(v), dtype, lower=False)
        args = (np.asarray(cell, np.int32), np.asarray(v, dtype))
        if self.robots == 1:
            self._state = self._core.observe(self._state, *args)
        else:
            self._state = self._core.observe(self._state, np.int32(r), *args)
        self._positioned[r] = True
        self._heading[r] = False
        self.readings += 1

    def _undo_lag(self, reading: float, t, robot: int = 0) -> float:
        """The concentration behind ``reading`` at time ``t`` (s) for the known ``sensor_lag``; remembers it."""
        if t is None:
            raise ValueError(f"t: a mission with sensor_lag={self.sensor_lag:g} s needs each reading's time (s)")
        try:
            now = float(t)
        except (TypeError, ValueError):
            raise ValueError(f"t: expected a time in seconds, got {t!r}") from None
        if not np.isfinite(now):
            raise ValueError(f"t: must be finite, got {t!r}")
        if robot not in self._last:
            self._last[robot] = (now, reading)
            return reading  # the sensor settled before the first reading
        before, previous = self._last[robot]
        if not now > before:
            raise ValueError(f"t: {now:g} s is not after the previous reading's {before:g} s")
        self._last[robot] = (now, reading)
        return float(sensor.undo_lag(reading, previous, sensor.lag_keep(now - before, self.sensor_lag)))

    def next_waypoint(self, *, robot: int | None = None) -> tuple[float, float]:
        """The centre (m) of the neighbour cell of the robot's cell that the policy picks among the allowed ones.
        In a fleet (``robot=`` required) not a cell another robot stands in or was sent to; the robot is sent
        there (the others avoid it, coordinated Greedy conditions on its reading there) until it next observes.
        A fleet's robot boxed in by the others waits: its own cell's centre.

        Raises:
            ValueError: no reading and no ``start`` yet (the robot's cell is unknown).
            RuntimeError: every neighbour is off the area, blocked, behind a wall or unreachable.
        """
        r = self._robot(robot, "next_waypoint")
        if not self._positioned[r]:
            raise ValueError("next_waypoint: the robot's cell is unknown; observe() a reading or give start=")
        self._key, key = jax.random.split(self._key)
        if self.robots == 1:
            action, allowed = self._core.choose(key, self._state, self._free[0], self.obstacles, self._params)
            action, allowed = jax.device_get((action, allowed))
            open_ = allowed
        else:
            pos = np.asarray(self._state.pos)
            # Another robot holds its cell (once placed) and, while it heads somewhere, its target too.
            held = np.concatenate(
                [np.where(self._positioned[:, None], pos, -1), np.where(self._heading[:, None], self._targets, -1)]
            )
            args = (np.int32(r), self._free[r], self.obstacles, held.astype(np.int32), self._targets, self._heading)
            action, allowed, open_ = jax.device_get(self._core.choose(key, self._state, *args, self._params))
        if not open_.any():
            where = f"robot {r}'s" if self.robots > 1 else "the robot's"
            raise RuntimeError(
                f"next_waypoint: from {where} cell {self.cells[r]} every neighbour is off the area, blocked or "
                "unreachable"
            )
        here = np.asarray(self._state.pos).reshape(-1, 2)[r]
        target = here + MOVES[int(action)] if allowed.any() else here
        if self.robots > 1:
            self._targets[r], self._heading[r] = target, True
        return self.area.centre(target)

    def next_waypoints(self) -> list[tuple[float, float]]:
        """Every robot's next waypoint (m), robot 0 first, each chosen after the ones before it (a fleet)."""
        if self.robots == 1:
            return [self.next_waypoint()]
        return [self.next_waypoint(robot=r) for r in range(self.robots)]

    def mark_unreachable(self, x: float, y: float, *, robot: int | None = None) -> None:
        """The cell of ``(x, y)`` (a waypoint the planner could not reach) is never chosen again; in a fleet for
        ``robot`` only (``None``: for every robot), and that robot is no longer heading there."""
        cell = tuple(self.area.cell_of([x, y]))
        if self.robots == 1 or robot is None:
            self._free[:, cell[0], cell[1]] = False
            self._heading &= ~np.all(self._targets == cell, -1)
            return
        r = self._robot(robot, "mark_unreachable")
        self._free[r, cell[0], cell[1]] = False
        self._heading[r] &= tuple(self._targets[r]) != cell

    @property
    def cell(self) -> tuple[int, int]:
        """The robot's current cell ``(i, j)`` (a fleet's: robot 0's; :attr:`cells` has every robot's)."""
        return self.cells[0]

    @property
    def cells(self) -> list[tuple[int, int]]:
        """Every robot's current cell ``(i, j)``, in robot order."""
        return [tuple(int(v) for v in c) for c in np.asarray(self._state.pos).reshape(-1, 2)]

    @property
    def state(self) -> EnvState:
        """The model's state as the environment holds it (the truth fields are zeros)."""
        return self._state

    @property
    def config(self) -> inverse.SBLConfig:
        """The model's settings (the given ``config``, or the policy's own: the default, a trained run's)."""
        return self._core.env_config.inverse

    def rates(self) -> np.ndarray:
        """``E[q]``, the latest emission-rate map (unit·m²/s) ``(NX, NY)``, without the rest of :meth:`estimate`."""
        return np.asarray(self._state.sbl.post.u_mean, np.float64) * self.diffusivity

    def source_map(self) -> np.ndarray:
        """The source map the estimate reports (unit·m²/s) ``(NX, NY)``: :meth:`rates` where they are
        ``SBLConfig.significance`` posterior sds above 0, else 0 (docs/model.md §5j)."""
        post = self._state.sbl.post
        u_map = inverse.source_map(post.u_mean, post.u_var, self._core.env_config.inverse.significance)
        return np.asarray(u_map, np.float64) * self.diffusivity

    def estimate(self, min_relative: float = 0.1) -> Estimate:
        """The latest posterior in world units: ``f_mean``, ``f_var`` (sensor unit), ``u_mean``, ``u_var``
        (emission rate per cell, unit·m²/s), all ``(NX, NY)``, cell centres ``x``, ``y`` and the candidate
        sources in metres (:meth:`gsljax.physics.world.Area.candidates`). All zeros before the first reading."""
        significance = self._core.env_config.inverse.significance
        return in_world(self._state.sbl.post, self.area, self.diffusivity, significance, min_relative)
