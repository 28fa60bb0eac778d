"""The world-frame mission API (gsljax.field.mission) with the baseline policies."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import policies
from gsljax.env import GasSourceEnv
from gsljax.field.mission import Mission
from gsljax.physics.world import Area
from tests.conftest import small_config

H, K = 2.5, 1.5  # metres per cell, m^2/s
CFG = small_config()  # 7 x 6, shares the environment programs of the other tests
AREA = (7 * H, 6 * H)


def _mission(wind_model=(0.0, 0.0), policy="greedy", **kw):
    wind = tuple(np.asarray(wind_model) * K / H)  # m/s for the model's wind
    kw.setdefault("config", CFG.inverse)
    return Mission(area=AREA, grid=CFG.shape, wind=wind, diffusivity=K, policy=policy, **kw)


def _inside(cell):
    return bool((np.asarray(cell) >= 0).all() and (np.asarray(cell) < CFG.shape).all())


def test_same_numbers_as_the_environment_and_greedys_choice():
    """Readings of an environment episode, given to a mission at points inside the same cells (off-centre),
    give the environment's posterior (f in the sensor's unit; the rate q = u K), and the mission's waypoint
    is the centre of the cell Greedy picks in the environment."""
    env = GasSourceEnv(CFG)
    _, state = env.reset(jax.random.PRNGKey(3))
    wind = np.asarray(state.scenario.wind)
    m = _mission(wind, max_rate=K * CFG.scenario.max_strength, start=(0.1, 0.1))
    rng = np.random.default_rng(0)
    greedy = policies.make("greedy", CFG)
    for t, wish in enumerate([0, 2, 2, 1, 3, 0, 0, 2, 2, 2, 1, 1]):
        if t:  # the wished move, or the next one that stays on the grid
            action = next(a for a in np.roll(np.arange(4), -wish) if _inside(state.pos + policies.MOVES[a]))
            _, state, _, term, trunc, _ = env.step(jax.random.PRNGKey(t), state, int(action))
            assert not bool(term | trunc)
        cell = np.asarray(state.pos)
        x, y = (cell + rng.uniform(0.05, 0.95, 2)) * H
        m.observe(x, y, float(state.measured[cell[0], cell[1]]))
        assert m.cell == tuple(cell.tolist())
        est, post = m.estimate(), state.sbl.post
        for ours, theirs, unit in ((est.f_mean, post.f_mean, 1), (est.f_var, post.f_var, 1),
                                   (est.u_mean, post.u_mean, K), (est.u_var, post.u_var, K**2)):  # fmt: skip
            theirs = np.asarray(theirs) * unit  # two float32 programs: agree to a few ulps of the largest entry
            np.testing.assert_allclose(ours, theirs, rtol=2e-5, atol=1e-6 * np.abs(theirs).max())
        want = np.asarray(state.pos) + policies.MOVES[int(greedy(jax.random.PRNGKey(0), None, state))]
        assert m.next_waypoint() == Area(*AREA, CFG.shape).centre(want)


def test_moves_are_masked_to_free_cells_in_the_area():
    # From the corner (0, 0) only +x and +y stay in the area; with +x blocked, Random must go +y.
    m = _mission(policy="random", blocked=[(1.2 * H, 0.5 * H)], seed=1)
    m.observe(0.3, 0.3, 0.0)
    assert {m.next_waypoint() for _ in range(25)} == {(0.5 * H, 1.5 * H)}
    m.mark_unreachable(0.5 * H, 1.5 * H)
    with pytest.raises(RuntimeError, match="every neighbour is off the area, blocked or unreachable"):
        m.next_waypoint()
    # Random never picks a blocked cell from the middle either.
    m = _mission(policy="random", blocked=[(3.5 * H, 2.5 * H), (2.5 * H, 3.5 * H)], seed=2)
    m.observe(2.5 * H, 2.5 * H, 0.1)
    picks = {m.next_waypoint() for _ in range(40)}
    assert picks == {(1.5 * H, 2.5 * H), (2.5 * H, 1.5 * H)}


def test_greedy_takes_its_best_allowed_move():
    """Block Greedy's favourite neighbour: it takes the best of the rest, by an independent computation of
    its windowed uncertainty sum_c h_c exp(-|c - n|^2 / 2)."""
    m = _mission((0.4, -0.3), start=(3.5 * H, 2.5 * H))
    for x, y, v in ((3.5, 2.5, 0.2), (3.2, 2.1, 0.25), (2.5, 2.5, 0.1)):
        m.observe(x * H, y * H, v)
    h = np.asarray(m.state.sbl.post.f_var, np.float64)
    cx, cy = np.meshgrid(np.arange(7), np.arange(6), indexing="ij")
    pos = np.array(m.cell)
    scores = {}
    for d in policies.MOVES:
        n = pos + d
        if (0 <= n).all() and (n < (7, 6)).all():
            scores[tuple(n)] = float((h * np.exp(-((cx - n[0]) ** 2 + (cy - n[1]) ** 2) / 2)).sum())
    order = sorted(scores, key=scores.get, reverse=True)
    area = Area(*AREA, CFG.shape)
    assert m.next_waypoint() == area.centre(order[0])
    m.mark_unreachable(*area.centre(order[0]))
    assert m.next_waypoint() == area.centre(order[1])


def test_bad_input_is_refused_clearly(tmp_path):
    m = _mission()
    with pytest.raises(ValueError, match="the robot's cell is unknown"):
        m.next_waypoint()
    with pytest.raises(ValueError, match=r"point \(18, 1\) m lies outside the area \[0, 17.5\] x \[0, 15\]"):
        m.observe(18.0, 1.0, 0.1)
    with pytest.raises(ValueError, match="must be finite"):
        m.observe(1.0, 1.0, float("nan"))
    with pytest.raises(ValueError, match="expected a number"):
        m.observe(1.0, 1.0, "high")
    assert m.readings == 0
    with pytest.raises(ValueError, match="'oracle' knows the true sources"):
        _mission(policy="oracle")
    with pytest.raises(ValueError, match="neither a policy"):
        _mission(policy=str(tmp_path / "no-such-run"))
    with pytest.raises(ValueError, match="lies in a blocked cell"):
        _mission(blocked=[(1.0, 1.0)], start=(1.2, 1.3))
    with pytest.raises(ValueError, match="cells must be square"):
        Mission(area=(10, 10), grid=(7, 6), wind=(0, 0), diffusivity=1.0)
    with pytest.raises(ValueError, match="above the model's limit"):
        _mission((3.0, 0.0))
    with pytest.raises(ValueError, match="max_rate"):
        _mission(max_rate=-1.0)


def test_sampling_while_driving_and_the_data_unit():
    """Readings between waypoints move the robot with them; without max_rate the model is in the data's own
    unit: scaling every reading by c scales f by c and q by c."""
    a, b = _mission((0.5, 0.2)), _mission((0.5, 0.2))
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 1, (9, 2)) * AREA
    vals = rng.uniform(0.01, 0.3, 9)
    for (x, y), v in zip(pts, vals, strict=True):
        a.observe(x, y, v)
        b.observe(x, y, 1e3 * v)
    assert a.cell == tuple(Area(*AREA, CFG.shape).cell_of(pts[-1]).tolist()) and a.readings == 9
    ea, eb = a.estimate(), b.estimate()
    np.testing.assert_allclose(eb.f_mean, 1e3 * ea.f_mean, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(eb.u_mean, 1e3 * ea.u_mean, rtol=1e-4, atol=1e-6)
    assert [s["cell"] for s in ea.sources] == [s["cell"] for s in eb.sources]
    assert jnp.all(jnp.isfinite(jnp.asarray(ea.f_var))) and (ea.f_var > 0).all()


def test_a_registered_policy_without_scores_is_masked_too(monkeypatch):
    """A user's policy that only acts (always +x): taken where allowed, else a random allowed move."""
    from gsljax import policies as pol

    def always_plus_x(config):
        return lambda key, obs, state: jnp.int32(0)

    monkeypatch.setitem(pol.POLICIES, "plus_x", always_plus_x)
    m = _mission(policy="plus_x", start=(2.5 * H, 2.5 * H))
    m.observe(2.5 * H, 2.5 * H, 0.1)
    assert m.next_waypoint() == (3.5 * H, 2.5 * H)
    m.mark_unreachable(3.5 * H, 2.5 * H)
    assert {m.next_waypoint() for _ in range(30)} == {(1.5 * H, 2.5 * H), (2.5 * H, 3.5 * H), (2.5 * H, 1.5 * H)}


def test_a_planner_drives_a_mission_and_is_masked():
    """lookahead (H = 2) in a mission: its waypoint is its best-scored move; blocked, the best of the rest."""
    m = _mission((0.4, -0.3), policy="lookahead", policy_options={"horizon": 2}, start=(3.5 * H, 2.5 * H))
    for x, y, v in ((3.5, 2.5, 0.2), (3.2, 2.1, 0.25), (2.5, 2.5, 0.1)):
        m.observe(x * H, y * H, v)
    scores = np.asarray(policies.make("lookahead", m._core.env_config, horizon=2).scores(None, None, m.state))
    pos, area = np.array(m.cell), Area(*AREA, CFG.shape)
    order = [pos + policies.MOVES[a] for a in np.argsort(-scores)]
    assert m.next_waypoint() == area.centre(order[0])
    m.mark_unreachable(*area.centre(order[0]))
    assert m.next_waypoint() == area.centre(order[1])
    with pytest.raises(ValueError, match="horizon"):
        _mission(policy="lookahead", policy_options={"horizon": 0})


def _floor():
    """A wall between x = 2 and x = 3 with a door at y = 4, and the blocked cell (4, 1), on the 7 x 6 grid."""
    from gsljax.physics.obstacles import Obstacles

    wx = np.zeros((6, 6), bool)
    wx[2, :] = True
    wx[2, 4] = False
    blocked = np.zeros((7, 6), bool)
    blocked[4, 1] = True
    return Obstacles(jnp.asarray(blocked), jnp.asarray(wx), jnp.zeros((7, 5), bool))


@pytest.mark.slow  # an integration check (a mission / the CLI with a map): the slow tier
def test_obstacles_are_physics_and_navigation():
    """A mission told a floor plan: no waypoint across a wall or into a blocked cell, no reading in one; its
    posterior is the inverse model's with the same obstacles (dense-checked in tests/test_inverse_obstacles.py),
    which the walls change."""
    from gsljax import inverse
    from gsljax.physics import forward

    floor = _floor()
    m = _mission(policy="random", obstacles=floor, seed=3)
    m.observe(2.5 * H, 2.5 * H, 0.2)  # cell (2, 2): +x is behind the wall
    picks = {m.next_waypoint() for _ in range(40)}
    assert picks == {(1.5 * H, 2.5 * H), (2.5 * H, 3.5 * H), (2.5 * H, 1.5 * H)}
    with pytest.raises(ValueError, match=r"lies in blocked cell \(4, 1\)"):
        m.observe(4.5 * H, 1.5 * H, 0.1)
    # Greedy driven by readings of the walled field: every move to a neighbour, open and not through a wall.
    wind = np.array([0.4, 0.3])
    u = jnp.zeros(CFG.shape).at[5, 2].set(1.0)
    f = np.asarray(forward.solve(u, jnp.asarray(wind), obstacles=floor))
    g = _mission(wind, obstacles=floor, start=(0.5 * H, 0.5 * H))
    ref = inverse.init(jnp.asarray(wind), CFG.shape, config=CFG.inverse, obstacles=floor)
    cell = (0, 0)
    for _ in range(14):
        g.observe((cell[0] + 0.5) * H, (cell[1] + 0.5) * H, f[cell])
        ref = inverse.update(ref, jnp.asarray(cell), f[cell])
        nxt = tuple(int(v) for v in np.floor(np.asarray(g.next_waypoint()) / H))
        step = np.subtract(nxt, cell)
        assert np.abs(step).sum() == 1 and not bool(floor.blocked[nxt])
        assert not (step[0] and min(cell[0], nxt[0]) == 2 and nxt[1] != 4)  # across x = 2|3 only at the door
        cell = nxt
    est = g.estimate()
    np.testing.assert_allclose(est.f_mean, np.asarray(ref.post.f_mean), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(est.u_mean, np.asarray(ref.post.u_mean) * K, rtol=1e-4, atol=1e-6)
    assert est.u_mean[4, 1] == 0 and g.source_map()[4, 1] == 0


@pytest.mark.slow  # an integration check (a mission learning the wind): the slow tier
def test_a_mission_with_no_wind_told_learns_it():
    """``wind="auto"``: Greedy's mission driven by readings of a field in the wind (0.6, 0.3) cells per unit time
    reports a learnt wind nearer it than the zero it started from, and the posterior the inverse model's with the
    same prior (docs/model.md §5m)."""
    import dataclasses

    from gsljax import inverse
    from gsljax.field.estimate import AUTO_WIND_SD
    from gsljax.physics import forward

    wind = np.array([0.6, 0.3])
    u = jnp.zeros(CFG.shape).at[4, 3].set(1.0)
    f = np.asarray(forward.solve(u, jnp.asarray(wind)))
    cfg = dataclasses.replace(CFG.inverse, wind_start=9)
    g = Mission(area=AREA, grid=CFG.shape, wind="auto", diffusivity=K, config=cfg, start=(0.5 * H, 0.5 * H))
    learn = dataclasses.replace(cfg, learn_wind=True, wind_sd=AUTO_WIND_SD)
    ref = inverse.init(jnp.zeros(2), CFG.shape, config=learn)
    cell = (0, 0)
    for _ in range(40):
        g.observe((cell[0] + 0.5) * H, (cell[1] + 0.5) * H, f[cell])
        ref = inverse.update(ref, jnp.asarray(cell), f[cell])
        cell = tuple(int(v) for v in np.floor(np.asarray(g.next_waypoint()) / H))
    est = g.estimate()
    model = np.asarray(est.wind) * H / K
    # float32: the wind's probes divide round-off by PROBE² (0.01), so two programs agree to a few 1e-3.
    np.testing.assert_allclose(model, np.asarray(ref.wind), atol=5e-3)
    assert np.linalg.norm(model - wind) < 0.5 * np.linalg.norm(wind)
    np.testing.assert_allclose(est.u_mean, np.asarray(ref.post.u_mean) * K, rtol=0.05, atol=0.02 * est.u_mean.max())


@pytest.mark.slow  # an integration check (a run trained in a building, driving a mission): the slow tier
def test_in_a_building_the_mission_is_the_environment(tmp_path):
    """On a building's floor the mission's Greedy picks the environment's move (its window follows the moves in
    the walls, docs/model.md §3), and a run trained there sees the floor's channels: the mission's waypoint is its
    allowed move of largest logit on the environment's observation of the same state, and the evaluator's agent
    takes its best move through no wall."""
    import dataclasses

    from gsljax.physics.scenario import ScenarioConfig
    from gsljax.rl import agent
    from gsljax.training import run as train
    from tests.conftest import TINY

    cfg = dataclasses.replace(CFG, scenario=ScenarioConfig(shape=CFG.shape, border=1, max_sources=3, layout="rooms",
                                                           max_wind=0.2))  # fmt: skip
    env = GasSourceEnv(cfg)
    _, state = env.reset(jax.random.PRNGKey(2))
    floor = state.scenario.obstacles
    wind = np.asarray(state.scenario.wind)
    m = _mission(wind, obstacles=floor, max_rate=K * cfg.scenario.max_strength, start=(0.5 * H, 0.5 * H))
    greedy = policies.make("greedy", cfg)
    for t in range(8):
        if t:
            action = int(greedy(jax.random.PRNGKey(0), None, state))
            _, state, _, term, trunc, _ = env.step(jax.random.PRNGKey(t), state, action)
            assert not bool(term | trunc)
        cell = np.asarray(state.pos)
        m.observe(*((cell + 0.5) * H), float(state.measured[cell[0], cell[1]]))
        want = np.asarray(state.pos) + policies.MOVES[int(greedy(jax.random.PRNGKey(0), None, state))]
        assert m.next_waypoint() == Area(*AREA, CFG.shape).centre(want)
    # A tiny run trained in a building (5 x 5), in a mission told a floor and in one told none.
    tcfg = train.load_config(None, TINY + ["total_env_steps=512", "eval_episodes=0", "env.scenario.layout=rooms",
                                           "env.scenario.max_wind=0.2"])  # fmt: skip
    out = tmp_path / "rooms"
    train.run(tcfg, out, progress=False)
    params = agent.load_params(out, tcfg)
    # The evaluator's agent moves as the mission does: its best move through no wall (off the grid allowed).
    from gsljax.physics.obstacles import closed_faces

    env5 = GasSourceEnv(tcfg.env)
    keys = jax.random.split(jax.random.PRNGKey(3), 32)
    obs5, st5 = jax.vmap(env5.reset)(keys)
    act, logits = agent.policy(tcfg), agent.policy(tcfg).scores
    got = np.asarray(jax.vmap(act, in_axes=(0, 0, 0, None))(keys, obs5, st5, params))
    raw = np.asarray(jax.vmap(logits, in_axes=(0, 0, 0, None))(keys, obs5, st5, params))
    pos = np.asarray(st5.pos)
    closed = np.asarray(jax.vmap(closed_faces)(st5.scenario.obstacles))[np.arange(32), :, pos[:, 0], pos[:, 1]]
    np.testing.assert_array_equal(got, np.argmax(np.where(closed, -np.inf, raw), -1))
    assert closed.any() and not closed[np.arange(32), got].any()
    _, s5 = GasSourceEnv(tcfg.env).reset(jax.random.PRNGKey(1))
    for told in (s5.scenario.obstacles, None):
        mm = Mission(area=(5, 5), grid=(5, 5), wind=(0.0, 0.0), diffusivity=1.0, policy=str(out), max_rate=1.0,
                     obstacles=told, start=(2.5, 2.5))  # fmt: skip
        mm.observe(2.5, 2.5, 0.05)
        obs = GasSourceEnv(mm._core.env_config).get_obs(mm.state)
        assert obs.shape[-1] == GasSourceEnv(tcfg.env).get_obs(s5).shape[-1]  # the floor's five channels in
        logits = np.asarray(agent.policy(tcfg).scores(None, obs, mm.state, params))
        cells, inside = policies.neighbours(mm.state.pos, (5, 5), mm.obstacles)
        allowed = np.asarray(inside) & (np.asarray(cells) >= 0).all(-1)
        best = int(np.argmax(np.where(allowed, logits, -np.inf)))
        assert mm.next_waypoint() == mm.area.centre(np.asarray(mm.state.pos) + policies.MOVES[best])
