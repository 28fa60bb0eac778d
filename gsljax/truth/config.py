"""The truth's configuration: :class:`TruthConfig` (the ``env.truth`` section), every way the world the robot
measures in may differ from its model, at a strength or up to it (docs/model.md §10)."""

from __future__ import annotations

import dataclasses
import math

from gsljax.config import convert_fields
from gsljax.grid import MAX_WIND

PLUMES = ("steady", "filaments")
# Along an axis the central scheme stays monotone (and the filaments' hop probabilities non-negative) for
# |v| <= 2: true winds are clipped to this (the told wind and the scenario's never reach it).
_V_LIMIT = 0.98 * MAX_WIND


@dataclasses.dataclass(frozen=True)
class TruthConfig:
    """How the world the robot measures differs from its model (``env.truth``; docs/model.md §10).

    Attributes:
        wind_direction: degrees between the true wind and the wind the robot is told.
        wind_speed: relative error of the told wind speed (told = true × (1 ± this)), ``< 0.4``.
        diffusivity: ``log2`` of true / assumed diffusivity (``1``: the truth diffuses 2× faster or slower).
        walls: zero-flux walls on this many random sides (0–2) that the model does not know.
        refine: the truth is solved on a grid this many times finer (1–4) and read at the cell centres.
        plume: ``"steady"`` (the model's steady state) or ``"filaments"`` (a time-varying plume).
        meander: standard deviation in degrees of the filament plume's wind direction (an Ornstein–Uhlenbeck
            process of correlation time ``meander_time``).
        meander_time: its correlation time.
        dwell: time the robot averages the reading over (0: instantaneous); filament plume only.
        move_time: time a move takes.
        filament_dt: the filaments' time step (``<= 1/4``; the mean field is exact at any step).
        filament_age: filaments older than this are dropped (their mass left is below ~0.5 %, §10).
        release_every: a source releases one filament every this many steps (fewer filaments, more intermittency).
        noise: additive Gaussian noise, standard deviation in units of ``conc_scale · max_strength``.
        gain_noise: ``σ`` of a log-normal gain (mean 1) on each reading.
        lag: time constant of the sensor's first-order response (0: none).
        saturation: readings are clipped at this (units of ``conc_scale · max_strength``; ``inf``: none).
        randomize: draw every mismatch per episode uniformly up to its strength (domain randomisation)
            instead of at it.
    """

    wind_direction: float = 0.0
    wind_speed: float = 0.0
    diffusivity: float = 0.0
    walls: int = 0
    refine: int = 1
    plume: str = "steady"
    meander: float = 0.0
    meander_time: float = 4.0
    dwell: float = 0.0
    move_time: float = 1.0
    filament_dt: float = 0.25
    filament_age: float = 64.0
    release_every: int = 2
    noise: float = 0.0
    gain_noise: float = 0.0
    lag: float = 0.0
    saturation: float = math.inf
    randomize: bool = False

    def __post_init__(self):
        convert_fields(
            self, non_negative=("wind_direction", "diffusivity", "meander", "dwell", "noise", "gain_noise", "lag")
        )
        if not 0 <= self.wind_speed < 0.4:
            raise ValueError(f"TruthConfig.wind_speed: must be in [0, 0.4) (a relative error), got {self.wind_speed!r}")
        if self.diffusivity > 0.9:
            raise ValueError(
                f"TruthConfig.diffusivity: at most 0.9 (a ratio of 1.87 either way: a truth diffusing more slowly "
                f"carries a faster model wind, which the grid holds up to 2 cells per unit), got {self.diffusivity!r}"
            )
        if not 0 <= self.walls <= 2:
            raise ValueError(f"TruthConfig.walls: 0, 1 or 2 unknown walls, got {self.walls!r}")
        if not 1 <= self.refine <= 4:
            raise ValueError(f"TruthConfig.refine: an integer in 1..4, got {self.refine!r}")
        if self.plume not in PLUMES:
            raise ValueError(f"TruthConfig.plume: one of {PLUMES}, got {self.plume!r}")
        for name in ("move_time", "meander_time", "filament_age"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"TruthConfig.{name}: must be a finite number > 0, got {v!r}")
        if not 0 < self.filament_dt <= 0.25:
            raise ValueError(f"TruthConfig.filament_dt: must be in (0, 0.25] (a hop's odds), got {self.filament_dt!r}")
        if self.release_every < 1:
            raise ValueError(f"TruthConfig.release_every: an integer >= 1, got {self.release_every!r}")
        if not self.saturation > 0:
            raise ValueError(f"TruthConfig.saturation: must be > 0 (inf: none), got {self.saturation!r}")
        if self.plume == "steady" and (self.meander or self.dwell):
            raise ValueError("TruthConfig: meander and dwell belong to the filament plume (plume: filaments)")

    @property
    def matched(self) -> bool:
        """No mismatch at all: the environment measures its model's own field."""
        return self == TruthConfig(
            meander_time=self.meander_time,
            move_time=self.move_time,
            filament_dt=self.filament_dt,
            filament_age=self.filament_age,
            release_every=self.release_every,
            randomize=self.randomize,
        )

    @property
    def sensor_state(self) -> bool:
        """Whether the sensor carries a state between readings (a lag)."""
        return self.lag > 0

    def time_step(self) -> float:
        """The filaments' step in the robot's time unit: ``filament_dt`` of the truth grid's own unit
        (``(h/refine)²`` over the largest true diffusivity), so that no hop probability exceeds 1."""
        return self.filament_dt / (self.refine**2 * 2.0**self.diffusivity)

    def steps(self, duration: float) -> int:
        """Filament steps in ``duration`` time units (at least 1 for a positive duration)."""
        return max(1, round(duration / self.time_step())) if duration > 0 else 0

    def slots(self) -> int:
        """Filament slots per source: the releases within one ``filament_age``."""
        return max(1, math.ceil(self.steps(self.filament_age) / self.release_every))
