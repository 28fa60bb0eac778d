"""A fleet mission (``Mission(robots=R)``): one shared posterior (the inverse model's own on the readings in the
order they come), no robot sent where another stands or heads, coordinated Greedy conditioning on the others'
planned readings exactly, every call naming its robot."""

import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import inverse, policies
from gsljax.env import EnvConfig
from gsljax.field.mission import Mission
from gsljax.grid import MOVES
from gsljax.physics.scenario import ScenarioConfig

AREA, GRID, WIND, K = (14.0, 12.0), (7, 6), (0.4, -0.2), 1.0  # 2 m cells


def _fleet(policy="coordinated_greedy", robots=3, **kw):
    return Mission(area=AREA, grid=GRID, wind=WIND, diffusivity=K, policy=policy, robots=robots, **kw)


def _centre(cell):
    return (2.0 * cell[0] + 1.0, 2.0 * cell[1] + 1.0)


def test_the_fleet_shares_one_posterior_in_reading_order():
    m = _fleet(start=[(1, 1), (7, 7), (13, 11)])
    rng = np.random.default_rng(0)
    log = []
    for _ in range(5):
        for r in (2, 0, 1):  # robots report in any order
            x, y = m.next_waypoint(robot=r)
            v = float(rng.uniform(0.0, 0.3))
            m.observe(x, y, v, robot=r)
            log.append((m.area.cell_of([x, y]), v))
    ref = inverse.init(jnp.asarray(m.wind_model), GRID, config=m.config)
    for cell, v in log:
        ref = inverse.update(ref, cell, v)
    got, want = m.state.sbl.post, inverse.posterior(ref)
    for name in ("f_mean", "f_var", "u_mean", "u_var"):
        scale = float(np.abs(np.asarray(getattr(want, name))).max())  # float32 round-off, relative to the map's
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=2e-4, atol=1e-5 * scale, err_msg=name)
    assert m.readings == 15 and len(set(m.cells)) == 3


@pytest.mark.parametrize("policy", ["coordinated_greedy", "greedy"])
def test_no_robot_is_sent_where_another_stands_or_heads(policy):
    m = _fleet(policy, robots=4, start=[(1, 1), (3, 1), (1, 3), (3, 3)])  # a 2 x 2 block of cells
    rng = np.random.default_rng(1)
    heading = {}
    for step in range(12):
        r = int(rng.integers(0, 4))
        target = m.area.cell_of(m.next_waypoint(robot=r))
        others = [tuple(c) for i, c in enumerate(m.cells) if i != r] + [t for i, t in heading.items() if i != r]
        assert tuple(target) not in others, (step, r, tuple(target), others)
        heading[r] = tuple(target)
        if rng.uniform() < 0.7:  # it arrives and reads; the others may still be on their way
            m.observe(*_centre(target), float(rng.uniform(0, 0.2)), robot=r)
            del heading[r]


def test_coordinated_greedy_conditions_on_the_others_planned_readings():
    # Robot 1's waypoint with robot 0 heading for c is Greedy's move on the posterior after a reading at c
    # (any value: the covariance does not depend on it), among the moves not into c or robot 0's cell.
    cfg = inverse.SBLConfig(prior_every=1000)  # no γ refresh between
    m = _fleet(robots=2, config=cfg, start=[(5, 5), (9, 5)])
    m.observe(5, 5, 0.12, robot=0)
    m.observe(9, 5, 0.05, robot=1)
    c0 = m.area.cell_of(m.next_waypoint(robot=0))
    c1 = m.area.cell_of(m.next_waypoint(robot=1))
    after = inverse.update(m.state.sbl, c0, 0.3)
    env_cfg = EnvConfig(ScenarioConfig(shape=GRID, max_sources=1, border=0), observation="compact")
    scores = np.asarray(policies.window_scores(env_cfg)(after.post.f_var, jnp.asarray(m.cells[1]), None))
    targets = np.asarray(m.cells[1]) + MOVES
    ok = np.all((targets >= 0) & (targets < GRID), -1)
    ok &= ~np.all(targets == c0, -1) & ~np.all(targets == np.asarray(m.cells[0]), -1)
    chosen = int(np.argmax(np.all(targets == c1, -1)))
    assert scores[chosen] >= np.where(ok, scores, -np.inf).max() * (1 - 1e-5)


def test_a_boxed_in_robot_waits_and_a_stuck_one_is_an_error():
    m = _fleet("greedy", robots=3, start=[(1, 1), (3, 1), (1, 3)])  # robot 0 in the corner, boxed in
    for r, p in enumerate([(1, 1), (3, 1), (1, 3)]):
        m.observe(*p, 0.1, robot=r)
    assert m.next_waypoint(robot=0) == _centre((0, 0))  # waits where it is
    m.mark_unreachable(*_centre((0, 1)), robot=0)
    m.mark_unreachable(*_centre((1, 0)), robot=0)
    with pytest.raises(RuntimeError, match="robot 0's cell"):
        m.next_waypoint(robot=0)
    # Robot 1 at (1, 0): (2, 0) unreachable for it, (0, 0) robot 0's: (1, 1).
    m.mark_unreachable(*_centre((2, 0)), robot=1)
    assert tuple(m.area.cell_of(m.next_waypoint(robot=1))) == (1, 1)
    # Robot 2 at (0, 1): (1, 1) robot 1 heads for, (0, 0) robot 0's: (0, 2); robot 0's marks are not its.
    assert tuple(m.area.cell_of(m.next_waypoint(robot=2))) == (0, 2)


def test_fleet_calls_name_their_robot_and_bad_fleets_are_refused():
    m = _fleet(robots=2)
    with pytest.raises(ValueError, match="say which"):
        m.observe(1.0, 1.0, 0.1)
    with pytest.raises(ValueError, match="robot must be"):
        m.observe(1.0, 1.0, 0.1, robot=2)
    with pytest.raises(ValueError, match="cell is unknown"):
        m.next_waypoint(robot=1)
    m.observe(1.0, 1.0, 0.1, robot=0)
    with pytest.raises(ValueError, match="another robot"):
        m.observe(1.5, 1.5, 0.1, robot=1)
    with pytest.raises(ValueError, match="one cell"):
        _fleet(robots=2, start=[(1, 1), (1.5, 1.5)])
    with pytest.raises(ValueError, match="2 points"):
        _fleet(robots=2, start=(1, 1))
    with pytest.raises(ValueError, match="robots"):
        _fleet(robots=0)
    with pytest.raises(ValueError, match="coordinates a fleet"):
        Mission(area=AREA, grid=GRID, wind=WIND, diffusivity=K, policy="coordinated_greedy")


def test_each_robot_has_its_own_sensor_lag():
    lag = _fleet("greedy", robots=2, sensor_lag=2.0, start=[(1, 1), (9, 9)])
    lag.observe(1, 1, 0.2, t=0.0, robot=0)
    lag.observe(9, 9, 0.05, t=0.5, robot=1)  # robot 1's first reading: settled, whatever robot 0 read
    lag.observe(3, 1, 0.3, t=1.0, robot=0)  # robot 0's second: its lag undone from its own 0.2 a second before
    want = inverse.sensor.undo_lag(0.3, 0.2, inverse.sensor.lag_keep(1.0, 2.0))
    np.testing.assert_allclose(lag.state.measured[1, 0], want, rtol=1e-6)
    np.testing.assert_allclose(lag.state.measured[4, 4], 0.05, rtol=1e-6)
