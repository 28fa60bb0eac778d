"""The inverse model's settings and what it returns: :class:`SBLConfig` (the hyperparameters, validated where
they are made) and :class:`Posterior` (the Gaussian posterior's marginals), shared by both routes
(:mod:`gsljax.inverse.oneshot`, :mod:`gsljax.inverse.incremental`) and the banded solve beneath them."""

from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax

from gsljax.config import convert_fields
from gsljax.grid import check_positive
from gsljax.inverse.maps import check_significance

# The largest over-relaxation of the γ update (SBLConfig.overrelax): at 2 a cell EM settles in one iteration
# oscillates without decay; beyond it, grows (measured: 3 ruins the matched world's E_source, docs/model.md §5d).
OVERRELAX_MAX = 2.0
# The largest relative noise (SBLConfig.relative_noise): a reading's noise std ten times its concentration; its
# square bounds a learnt shot noise (normalised: the variance added at the unit's concentration).
RELATIVE_NOISE_MAX = 10.0
# The most the learnt noise may be tempered by (SBLConfig.noise_temper).
NOISE_TEMPER_MAX = 100.0


@dataclasses.dataclass(frozen=True)
class SBLConfig:
    """Hyperparameters of the SBL inverse model (static, never traced).

    Attributes:
        tau_s: precision of the PDE residual ``A f - u`` (eq. 4). Larger trusts the model more. In ``[1e-2, 1e7]``.
        tau_m: precision of a measurement (eq. 5), ``1 / noise variance``. In ``[10, 1e8]``.
        gamma0: initial prior variance of every ``u_c`` (eq. 6). In ``[1e-6, 1e3]``.

    All three are in units of the measurement scale (docs/model.md §5f): the default ``tau_m`` is a noise
    of 1 % of the largest reading.
        iterations: full SBL iterations ``K`` run by :func:`estimate` (each: Gaussian posterior, then γ).
        prior_every: :func:`update` refreshes ``γ`` on every ``prior_every``-th measurement (3; the paper: 5).
        learn_tau_m: also learn the measurement precision from the residuals (EM, docs/model.md §5h): with
            each γ update ``τm ← N / Σ_t E[(o_t − f_{c_t})²]``, kept in ``[10, tau_m]`` — ``tau_m`` is then
            the most the readings are trusted (the sensor's best case). Off by default; not with the noise terms
            learnt from the innovations (``learn_additive_noise`` and the others, on by default: set them off).
        refresh_iterations: SBL iterations at each of :func:`update`'s γ refreshes (docs/model.md §5d): the
            posterior of each refreshed γ and the update from it, ``refresh_iterations`` times (1: the paper's
            one; more converge γ faster at one extra factorisation each per refresh).
        overrelax: the γ update's step ``ω`` in log space, ``γ ← γ (E[u²] / γ)^ω`` (:func:`gamma_update`;
            1: EM, the paper's; up to 2, over-relaxed, same fixed points, faster; default 2), in both routes.
        relative_noise: the noise of a reading as a share of the concentration, ``σr`` (docs/model.md §5k): a
            cell's readings have variance ``1/τm + σr² f̂²`` (a calibration error, a fluctuating plume), with
            ``f̂`` the estimate at the last γ update. In ``[0, 10]``; 0 (default): none, or the prior of the
            learnt one. Not with ``learn_tau_m``.
        learn_relative_noise: learn ``σr`` from the readings' innovations (each against the model's prediction
            before it), refreshed with γ; ``relative_noise`` is then its prior, counted as one reading (default
            on; off: the told ``relative_noise``), docs/model.md §5k.
        shot_noise: a noise variance that grows with the concentration itself, ``q`` (docs/model.md §5k): a
            cell's readings have variance ``1/τm + q |f̂| + σr² f̂²`` (the arrivals an intermittent plume's
            filaments make in an averaging window, a counting detector), in the measurements' unit (a variance
            per unit of concentration); ``>= 0``, 0 (default): none, or the prior of the learnt one. Not with
            ``learn_tau_m``.
        learn_shot_noise: learn ``q`` from the innovations with the other learnt terms (fitted together,
            non-negative), ``shot_noise`` its prior (default on; off: the told ``shot_noise``), §5k.
        learn_additive_noise: learn, with them, an additive noise variance beyond ``1/τm`` (``tau_m`` is then the
            most a reading is trusted; its prior 0; default on), §5k. The three off: the paper's constant noise.
        noise_temper: the learnt noise terms weigh the readings multiplied by this (``>= 1``; 1: as learnt;
            default 4) — a tempered likelihood for errors a variance does not capture (a plume's readings
            correlated over a dwell, a gain error); the terms reported are the learnt ones; no effect with no
            term learnt (the paper's constant noise). 4 takes Greedy's and the trained agent's ``E_source``
            down by 4-28 under every sensor error at +0.14 in the matched world; the trainer learns on the
            untempered estimate (``TrainConfig.train_noise_temper``: trained tempered the agent is worse),
            docs/model.md §5k.
        learn_wind: learn the model's wind from the readings (docs/model.md §5m; :mod:`gsljax.inverse.wind`): the
            told wind becomes the centre of a Gaussian prior, and every ``wind_every``-th reading from the
            ``wind_start``-th on the wind takes one Newton step towards its most probable value under the
            evidence at the current ``γ`` (both routes; the one-shot one steps after every third iteration). The
            diffusivity is learnt with it (the model's wind is the wind over the diffusivity). Default off.
        wind_direction_sd: the told wind's direction uncertainty, degrees (default 20).
        wind_speed_sd: the told wind speed's relative uncertainty (default 0.3: the diffusivity or the speed
            ×/÷ 1.3 at one standard deviation).
        wind_sd: an uncertainty in every direction beside those two, in the model's wind units (cells per unit
            time, ``w·h/K``; default 0.05); a told wind of zero with a large ``wind_sd`` (e.g. 1) learns a wind
            from nothing (no anemometer).
        wind_every: readings between two steps of the learnt wind (default 15).
        wind_tau_s: the PDE residual's precision the wind's evidence takes (default 1e5; the posterior keeps
            ``tau_s``): the residual's variance lets a wrong wind explain the readings with diffuse sources, and
            at ``tau_s`` (1000) the evidence prefers a wind 1.15× faster than the truth's (docs/model.md §5m).
        wind_start: readings before its first step (default 30: the evidence of fewer moves the map nowhere
            better, docs/model.md §5m).
        significance: the source map reported and scored (:func:`gsljax.inverse.maps.source_map`,
            docs/model.md §5j): a cell's rate kept where it is this many posterior standard deviations above 0
            (default 0.15; 0: the mean's non-negative part, the paper's map).

    The defaults were chosen by recovery error on held-out simulated episodes; see docs/inverse.md "Model choices"
    and ``benchmarks/RESULTS.md``. ``configs/paper.yaml`` is the paper's estimate (``prior_every`` 5, EM,
    the mean's map, a constant noise).
    """

    tau_s: float = 1000.0
    tau_m: float = 1.0e4
    gamma0: float = 0.1
    iterations: int = 30
    prior_every: int = 3
    learn_tau_m: bool = False
    refresh_iterations: int = 1
    overrelax: float = 2.0
    significance: float = 0.15
    relative_noise: float = 0.0
    learn_relative_noise: bool = True
    shot_noise: float = 0.0
    learn_shot_noise: bool = True
    learn_additive_noise: bool = True
    noise_temper: float = 4.0
    learn_wind: bool = False
    wind_direction_sd: float = 20.0
    wind_speed_sd: float = 0.3
    wind_sd: float = 0.05
    wind_every: int = 15
    wind_start: int = 30
    wind_tau_s: float = 1.0e5

    # The values of the keys a saved config predates: what the model did before each key existed (the paper's
    # schedule and map). Run directories saved before them keep their behaviour (gsljax.rl.agent.saved_config).
    PREDATED = {
        "refresh_iterations": 1,
        "overrelax": 1.0,
        "significance": 0.0,
        "relative_noise": 0.0,
        "learn_relative_noise": False,
        "shot_noise": 0.0,
        "learn_shot_noise": False,
        "learn_additive_noise": False,
        "noise_temper": 1.0,
        "learn_wind": False,
    }

    # What float32 solves (measured against float64 on 64 random walks of 100 steps, every other setting at
    # its default; benchmarks/history/2026-12-22-results-log.md "Hyperparameter ranges"): no non-finite value
    # anywhere, errors of the order of the defaults'. tau_m below 10 (noise above 30 % of the largest reading) or
    # above 1e8 loses float32 accuracy (incremental f̂ off by 10-60 %; 22 % at 1e9).
    RANGES = {"tau_s": (1e-2, 1e7), "tau_m": (1e1, 1e8), "gamma0": (1e-6, 1e3), "wind_tau_s": (1e-2, 1e7)}

    def __post_init__(self):
        convert_fields(self)
        for name, (lo, hi) in self.RANGES.items():
            v = getattr(self, name)
            check_positive(f"SBLConfig.{name}", v)
            if not lo <= v <= hi:
                raise ValueError(
                    f"SBLConfig.{name}: must be in [{lo:g}, {hi:g}] (in units of the measurement scale, "
                    f"docs/model.md §5f; outside it the float32 model loses accuracy), got {v!r}"
                )
        for name in ("iterations", "prior_every", "refresh_iterations", "wind_every"):
            v = getattr(self, name)
            if v < 1:  # an int: convert_fields refused anything else
                raise ValueError(f"SBLConfig.{name}: must be an integer >= 1, got {v!r}")
        if not 1.0 <= self.overrelax <= OVERRELAX_MAX:
            raise ValueError(
                f"SBLConfig.overrelax: must be in [1, {OVERRELAX_MAX:g}] (1: EM; larger steps oscillate, "
                f"docs/model.md §5d), got {self.overrelax!r}"
            )
        check_significance("SBLConfig.significance", self.significance)
        if not 0.0 <= self.relative_noise <= RELATIVE_NOISE_MAX:
            raise ValueError(
                f"SBLConfig.relative_noise: must be in [0, {RELATIVE_NOISE_MAX:g}] (a reading's noise std as a share "
                f"of the concentration, docs/model.md §5k), got {self.relative_noise!r}"
            )
        if not (math.isfinite(self.shot_noise) and self.shot_noise >= 0.0):
            raise ValueError(
                f"SBLConfig.shot_noise: must be finite and >= 0 (a reading's noise variance per unit of its "
                f"concentration, in the measurements' unit; docs/model.md §5k), got {self.shot_noise!r}"
            )
        if not (math.isfinite(self.noise_temper) and 1.0 <= self.noise_temper <= NOISE_TEMPER_MAX):
            raise ValueError(
                f"SBLConfig.noise_temper: must be in [1, {NOISE_TEMPER_MAX:g}] (the learnt noise's variance multiplied "
                f"by it; docs/model.md §5k), got {self.noise_temper!r}"
            )
        if self.wind_start < 0:
            raise ValueError(f"SBLConfig.wind_start: must be an integer >= 0, got {self.wind_start!r}")
        for name, hi in (("wind_direction_sd", 180.0), ("wind_speed_sd", 10.0), ("wind_sd", 10.0)):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= hi):
                raise ValueError(
                    f"SBLConfig.{name}: must be in [0, {hi:g}] (the told wind's uncertainty, docs/model.md §5m), "
                    f"got {v!r}"
                )
        if self.learn_wind and self.wind_sd == 0 and (self.wind_direction_sd == 0 or self.wind_speed_sd == 0):
            raise ValueError(
                "SBLConfig: learn_wind with a prior that pins the wind (wind_sd 0 and wind_direction_sd or "
                "wind_speed_sd 0): give the told wind an uncertainty (docs/model.md §5m)"
            )
        if self.concentration_noise and self.learn_tau_m:
            raise ValueError(
                "SBLConfig: learn_tau_m learns a constant noise from the residuals and shot_noise / relative_noise / "
                "learn_shot_noise / learn_relative_noise / learn_additive_noise (the first two learnt ones on by "
                "default) the noise from the innovations; set one of them (learn_tau_m with learn_shot_noise=false, "
                "learn_relative_noise=false, shot_noise=0, relative_noise=0; docs/model.md §5h, §5k)"
            )

    @property
    def concentration_noise(self) -> bool:
        """The readings' noise grows with the concentration: a shot or relative noise, told or learnt (§5k)."""
        return bool(self.shot_noise or self.relative_noise or any(self.learnt_terms))

    @property
    def learnt_terms(self) -> tuple:
        """Which noise terms (additive, shot, relative: ``gsljax.inverse.sensor.TERMS``) are learnt (§5k)."""
        return (self.learn_additive_noise, self.learn_shot_noise, self.learn_relative_noise)


@flax.struct.dataclass
class Posterior:
    """Marginals of the Gaussian posterior, each ``(..., nx, ny)``.

    Attributes:
        f_mean: ``E[f]``, the concentration map ``f̂``.
        f_var: ``Var(f)``, the uncertainty map ``h`` (eq. 7 text).
        u_mean: ``E[u]``, the source map ``û``.
        u_var: ``Var(u)``.
        gamma: the prior variances after this posterior's γ update (use them to warm-start).
    tau_m: ``(...)`` the measurement precision after this posterior's update, in the measurements'
        units (``1/τm`` is the noise variance the model assumes; learnt with ``SBLConfig.learn_tau_m``);
        ``None`` inside the models, where it is held elsewhere.
    relative_noise: ``(...)`` the relative noise ``σr`` the posterior used (told, or learnt with
        ``SBLConfig.learn_relative_noise``; docs/model.md §5k); ``None`` inside the models.
    shot_noise: ``(...)`` the shot noise ``q`` it used (told, or learnt with ``SBLConfig.learn_shot_noise``),
        in the measurements' units; ``None`` inside the models.
    wind: ``(..., 2)`` the model's wind it used (told, or learnt with ``SBLConfig.learn_wind``; cells per unit
        time, docs/model.md §5m); ``None`` inside the models and where the model was not given one.
    """

    f_mean: jax.Array
    f_var: jax.Array
    u_mean: jax.Array
    u_var: jax.Array
    gamma: jax.Array
    tau_m: jax.Array | None = None
    relative_noise: jax.Array | None = None
    shot_noise: jax.Array | None = None
    wind: jax.Array | None = None
