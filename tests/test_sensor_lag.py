"""A known first-order sensor lag undone before the inverse model (gsljax.inverse.sensor, docs/model.md §5i):
against the simulator's own sensor (gsljax.truth.sensor) and the continuous-time response, in the environment,
the mission and the replay."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax.env import EnvConfig, GasSourceEnv
from gsljax.field import replay
from gsljax.field.mission import Mission
from gsljax.grid import MOVES
from gsljax.inverse import sensor
from gsljax.physics.world import Area
from gsljax.truth import TruthConfig
from gsljax.truth import sensor as truth_sensor
from gsljax.truth.mismatch import draw
from tests.conftest import small_config


def _respond(c, dt, lag):
    """A first-order sensor held at ``c[i]`` for ``dt[i]`` (i >= 1), settled at ``c[0]``, by its ODE solution."""
    y = [c[0]]
    for ci, d in zip(c[1:], dt, strict=True):
        y.append(ci + (y[-1] - ci) * math.exp(-d / lag))
    return np.array(y)


def test_undo_lag_inverts_the_simulators_sensor():
    cfg = TruthConfig(lag=1.3)
    m = draw(jax.random.PRNGKey(0), cfg)
    c = np.random.default_rng(0).uniform(0, 1, 12)
    y = [c[0]]
    for ci in c[1:]:
        y.append(float(truth_sensor.respond(jnp.asarray(y[-1]), jnp.asarray(ci), m, cfg)))
    keep = sensor.lag_keep(cfg.move_time + cfg.dwell, 1.3)
    np.testing.assert_allclose(sensor.undo_lag(np.array(y[1:]), np.array(y[:-1]), keep), c[1:], rtol=1e-5, atol=1e-6)
    assert not np.allclose(y, c, rtol=0.05)  # the lag was there to undo
    # Noise: the std it multiplies independent reading noise by, by sampling.
    noise = np.random.default_rng(1).normal(size=(2, 200_000))
    gain = np.std(sensor.undo_lag(noise[1], noise[0], keep))
    np.testing.assert_allclose(gain, sensor.lag_noise_gain(keep), rtol=0.01)
    assert sensor.lag_keep(np.ones(3), 0.0).tolist() == [0.0, 0.0, 0.0]
    for bad in (-1.0, float("inf"), float("nan"), "fast"):
        with pytest.raises(ValueError, match="sensor_lag"):
            sensor.check_lag("sensor_lag", bad)


def _inside_move(pos, shape, t):
    """The first of the moves, in an order turning with ``t``, that keeps the robot on the grid."""
    for a in np.roll([0, 2, 1, 3], -t):
        target = np.asarray(pos) + np.asarray(MOVES)[a]
        if (target >= 0).all() and (target < shape).all():
            return int(a)
    raise AssertionError("no move stays on the grid")


def test_the_environment_told_its_lag_sees_the_matched_world():
    # The same episode and moves in the matched world and in a world whose sensor lags (noise-free): told the
    # time constant, the robot's model takes the matched world's values, so its posterior is the matched one.
    base = small_config()
    matched = GasSourceEnv(base)
    told = GasSourceEnv(dataclasses.replace(base, truth=TruthConfig(lag=1.0), sensor_lag=1.0))
    key = jax.random.PRNGKey(4)
    (_, m), (_, k) = matched.reset(key), told.reset(key)
    lagged = []
    for t in range(7):
        a = _inside_move(m.pos, base.shape, t)
        step = jax.random.PRNGKey(100 + t)
        m, k = matched.step(step, m, a)[1], told.step(step, k, a)[1]
        x, y = np.asarray(k.pos)
        lagged.append(abs(float(k.reading) - float(k.measured[x, y])))
    assert int(m.t) == int(k.t) == 7  # no episode ended
    np.testing.assert_allclose(k.measured, m.measured, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(k.sbl.post.u_mean, m.sbl.post.u_mean, rtol=1e-3, atol=1e-5)
    assert max(lagged) > 1e-3  # the raw readings lagged: there was something to undo
    with pytest.raises(ValueError, match="EnvConfig.sensor_lag"):
        EnvConfig(sensor_lag=-1.0)


def _area():
    return Area(15.0, 15.0, (6, 6))


def test_mission_and_replay_undo_a_known_lag_over_uneven_times(tmp_path):
    # A robot samples while it drives at uneven intervals; its sensor lags by 4 s. Told the lag, the mission
    # and the replay give the estimate of the concentrations themselves.
    rng = np.random.default_rng(3)
    area = _area()
    pts = rng.uniform(0.5, 14.5, (15, 2))
    c = rng.uniform(0.0, 2.0, 15)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.5, 6.0, 14))])
    y = _respond(c, np.diff(t), 4.0)
    kw = dict(area=(15.0, 15.0), grid=(6, 6), wind=(0.3, 0.1), diffusivity=1.0)
    lagged, truth = Mission(**kw, sensor_lag=4.0), Mission(**kw)
    for i in range(15):
        lagged.observe(*pts[i], y[i], t=t[i])
        truth.observe(*pts[i], c[i])
    np.testing.assert_allclose(lagged.estimate().f_mean, truth.estimate().f_mean, rtol=1e-3, atol=1e-5)
    rows = "\n".join(f"{t[i]},{pts[i, 0]},{pts[i, 1]},{y[i]}" for i in range(15))
    (tmp_path / "log.csv").write_text("t,x,y,value\n" + rows + "\n")
    log = replay.read_log(tmp_path / "log.csv", area)
    np.testing.assert_allclose(replay.undo_lag(log, 4.0), c, rtol=1e-6, atol=1e-9)
    est = replay.estimate(log, area, (0.3, 0.1), 1.0, sensor_lag=4.0)
    ref = replay.estimate(dataclasses.replace(log, value=c), area, (0.3, 0.1), 1.0)
    np.testing.assert_allclose(est.u_mean, ref.u_mean, rtol=1e-4, atol=1e-6)


def test_a_known_lag_needs_times_in_order(tmp_path):
    m = Mission(area=(15.0, 15.0), grid=(6, 6), wind=(0.3, 0.1), diffusivity=1.0, sensor_lag=2.0)
    with pytest.raises(ValueError, match="needs each reading's time"):
        m.observe(1.0, 1.0, 0.5)
    m.observe(1.0, 1.0, 0.5, t=3.0)
    with pytest.raises(ValueError, match="not after"):
        m.observe(2.0, 1.0, 0.5, t=3.0)
    with pytest.raises(ValueError, match="sensor_lag"):
        Mission(area=(15.0, 15.0), grid=(6, 6), wind=(0.3, 0.1), diffusivity=1.0, sensor_lag=-2.0)
    (tmp_path / "log.csv").write_text("t,x,y,value\n1,1,1,0.5\n3,2,2,0.4\n2,3,3,0.3\n")
    log = replay.read_log(tmp_path / "log.csv", _area())
    with pytest.raises(ValueError, match="line 4: t = 2 s is not after"):
        replay.undo_lag(log, 2.0, "log.csv")
    np.testing.assert_array_equal(replay.undo_lag(log, 0.0), log.value)  # no lag: any order
