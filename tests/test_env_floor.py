"""The environment in a building (ScenarioConfig.layout = "rooms"): the sampled floor, the field in its walls
(against the dense float64 solve), moves through walls ending the episode, the floor in the observation, the
robot's model told the walls or map-blind, the baselines never crossing a wall, vmap against a loop."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import policies, truth
from gsljax.env import GasSourceEnv
from gsljax.grid import MOVES, Boundary
from gsljax.physics import forward, scenario
from gsljax.physics.obstacles import check_obstacles, closed_faces, outlet_regions
from tests.conftest import small_config

CFG = dataclasses.replace(
    small_config(), scenario=dataclasses.replace(small_config().scenario, layout="rooms", max_wind=0.2)
)


def test_the_rooms_floor_and_its_field():
    keys = jax.random.split(jax.random.PRNGKey(0), 24)
    batch = jax.vmap(lambda k: scenario.sample_unchecked(k, CFG.scenario))(keys)
    for i in range(0, 24, 3):
        s = jax.tree.map(lambda a, i=i: np.asarray(a[i]), batch)
        wx, wy = s.obstacles.wall_x, s.obstacles.wall_y
        # One wall across each axis, two doors in each (one in each segment the crossing makes).
        assert wx.any(1).sum() == 1 and wy.any(0).sum() == 1
        assert (~wx[wx.any(1)]).sum() == 2 and (~wy[:, wy.any(0)]).sum() == 2
        assert not s.obstacles.blocked.any()
        _, drained = outlet_regions(s.obstacles, Boundary())
        assert drained.all() and len(drained) == 1  # the doors join the four rooms
        check_obstacles(s.obstacles, CFG.shape)
        a = forward.operator_dense(s.wind.astype(np.float64), CFG.shape, obstacles=s.obstacles)
        ref = np.linalg.solve(a, s.u.astype(np.float64).ravel()).reshape(CFG.shape)
        np.testing.assert_allclose(s.f, ref, rtol=1e-4, atol=1e-6)
        one = scenario.sample(keys[i], CFG.scenario)
        np.testing.assert_array_equal(np.asarray(one.obstacles.wall_x), wx)
    # The open layout has none.
    assert scenario.sample(keys[0], small_config().scenario).obstacles is None


def _walled_state(env):
    """A reset state and a move from its start cell through a wall (one exists beside some cell: walk to it)."""
    for seed in range(50):
        _, state = env.reset(jax.random.PRNGKey(seed))
        closed = np.asarray(closed_faces(state.scenario.obstacles))
        pos = tuple(np.asarray(state.pos))
        moves = np.flatnonzero(closed[:, pos[0], pos[1]])
        if len(moves):
            return state, int(moves[0])
    raise AssertionError("no start cell beside a wall in 50 episodes")


def test_a_move_through_a_wall_ends_the_episode_and_the_observation_shows_the_floor():
    env = GasSourceEnv(CFG)
    state, move = _walled_state(env)
    _, _, reward, term, _, info = env.step(jax.random.PRNGKey(1), state, move)
    assert bool(term) and bool(info["left_grid"]) and float(reward) == -1.0
    assert int(info["final_state"].sbl.n_updates) == int(state.sbl.n_updates)  # no measurement
    assert tuple(np.asarray(info["final_state"].pos)) == tuple(np.asarray(state.pos))
    # The compact observation: the compact_model channels, then blocked and the four moves' faces closed.
    obs = np.asarray(env.get_obs(state))
    plain = GasSourceEnv(small_config())
    assert obs.shape == plain.observation_shape()[:2] + (plain.observation_shape()[2] + 5,)
    closed = np.asarray(closed_faces(state.scenario.obstacles))
    np.testing.assert_array_equal(obs[..., -4:], np.moveaxis(closed, 0, -1).astype(np.float32))
    np.testing.assert_array_equal(obs[..., -5], np.asarray(state.scenario.obstacles.blocked, np.float32))
    # The robot's model is told the walls; map-blind, the open area's operator on the same floor.
    sc = state.scenario
    want = forward.stencil(sc.wind, CFG.shape, obstacles=sc.obstacles)
    np.testing.assert_array_equal(np.asarray(state.sbl.coef), np.asarray(want))
    blind = GasSourceEnv(dataclasses.replace(CFG, map_known=False))
    _, bstate = blind.reset(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(
        np.asarray(bstate.sbl.coef), np.asarray(forward.stencil(bstate.scenario.wind, CFG.shape))
    )


def test_baselines_never_cross_a_wall_and_vmap_equals_a_loop():
    env = GasSourceEnv(CFG)
    n, steps = 4, 12
    keys = jax.random.split(jax.random.PRNGKey(5), n)
    obs, states = jax.vmap(env.reset)(keys)
    singles = [env.reset(k)[1] for k in keys]
    greedy = policies.make("greedy", CFG)
    act = jax.jit(jax.vmap(greedy))
    step = jax.jit(jax.vmap(env.step))
    for t in range(steps):
        ks = jax.random.split(jax.random.PRNGKey(100 + t), n)
        a = act(ks, obs, states)
        closed = jax.vmap(lambda s: closed_faces(s.scenario.obstacles))(states)
        pos = np.asarray(states.pos)
        assert not np.asarray(closed)[np.arange(n), np.asarray(a), pos[:, 0], pos[:, 1]].any()
        obs, states, r, term, trunc, info = step(ks, states, a)
        assert not np.asarray(info["left_grid"]).any()
        for i in range(n):
            o, singles[i], ri, *_ = env.step(ks[i], singles[i], int(a[i]))
            # two programs' float32 round-off (2.3e-4 of one cell's Var on an AMD EPYC)
            np.testing.assert_allclose(np.asarray(obs[i]), np.asarray(o), rtol=5e-4, atol=1e-6)
            np.testing.assert_allclose(float(r[i]), float(ri), rtol=1e-3, atol=1e-6)
    # The oracle's walk stays behind the walls; Random's unvisited neighbours (its first choice) never lie
    # behind one (its fallback, every neighbour visited, may take any move, off the grid as through a wall:
    # the paper's Random, which may leave).
    oracle, rand = policies.make("oracle", CFG), policies.make("random", CFG)
    s = singles[0]
    for t in range(20):
        p = np.asarray(s.pos)
        closed = np.asarray(closed_faces(s.scenario.obstacles))[:, p[0], p[1]]
        assert not (np.asarray(rand.scores(None, None, s)) * closed).any()
        a = int(oracle(jax.random.PRNGKey(t), None, s))
        target = p + MOVES[a]
        assert not closed[a] and (target >= 0).all() and (target < CFG.shape).all()
        _, s, *_ = env.step(jax.random.PRNGKey(200 + t), s, a)


@pytest.mark.slow  # an oracle check of a planner in a building (its own programs): the slow tier
def test_lookahead_sequences_stay_behind_the_walls():
    """H = 2 on a floor: each first move's score is the best over the sequences that cross no wall, each scored
    by dense float64 posteriors in the walls (the drop of total Var(f)); a first move through a wall is -inf."""
    from tests.helpers import dense_posterior

    env = GasSourceEnv(CFG)
    n = 6
    obs, states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(8), n))
    greedy, step = jax.jit(jax.vmap(policies.make("greedy", CFG))), jax.jit(jax.vmap(env.step))
    for t in range(7):  # 8 readings: the last not a γ refresh, so the factors hold the state's γ
        keys = jax.random.split(jax.random.PRNGKey(30 + t), n)
        obs, states, *_ = step(keys, states, greedy(keys, obs, states))
    pol = policies.make("lookahead", CFG, horizon=2, criterion="var_f")
    got = np.asarray(jax.jit(jax.vmap(pol.scores))(jax.random.split(jax.random.PRNGKey(0), n), obs, states))
    walled = 0
    for i in range(n):
        s = jax.tree.map(lambda a, i=i: a[i], states)
        sbl, floor = s.sbl, s.scenario.obstacles
        closed = np.asarray(closed_faces(floor))
        counts = np.asarray(sbl.counts)
        cells = [(x, y) for x, y in zip(*np.nonzero(counts), strict=True) for _ in range(int(counts[x, y]))]
        tau = np.broadcast_to(np.asarray(sbl.cell_precision, np.float64), CFG.shape)

        def total_var(extra, s=s, sbl=sbl, floor=floor, cells=cells, tau=tau):
            c = np.array(cells + extra)
            post = dense_posterior(c, np.zeros(len(c)), np.asarray(s.scenario.wind, np.float64), CFG.shape,
                                   np.asarray(sbl.gamma, np.float64), sbl.tau_s, tau, obstacles=floor)  # fmt: skip
            return post["f_var"].sum()

        base, want = total_var([]), np.full(4, -np.inf)
        pos = np.asarray(s.pos)
        for m1 in range(4):
            for m2 in range(4):
                a, b = pos + MOVES[m1], pos + MOVES[m1] + MOVES[m2]
                if not all((0 <= p).all() and (p < CFG.shape).all() for p in (a, b)):
                    continue
                if closed[m1, pos[0], pos[1]] or closed[m2, a[0], a[1]]:
                    walled += 1
                    continue
                want[m1] = max(want[m1], base - total_var([tuple(a), tuple(b)]))
        finite = np.isfinite(want)
        np.testing.assert_array_equal(np.isfinite(got[i]), finite)
        np.testing.assert_allclose(got[i][finite], want[finite], rtol=5e-3, atol=1e-5 * np.abs(want[finite]).max())
    assert walled > 0  # some sequence met a wall


@pytest.mark.parametrize(
    "change, match",
    [
        ({"max_wind": 0.5}, r"at most 0.2 with layout 'rooms'"),
        ({"layout": "castle"}, "unknown layout 'castle'"),
        ({"shape": (3, 8), "border": 0}, "at least 4 cells a side"),
        ({"boundary": {"x_lo": "wall", "x_hi": "wall", "y_lo": "wall"}}, "three zero-flux sides"),
    ],
)
def test_bad_floors_are_refused(change, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(CFG.scenario, **change)


def test_floors_need_the_matched_world_and_a_grid_observation():
    with pytest.raises(ValueError, match="matched world only"):
        dataclasses.replace(CFG, truth=truth.TruthConfig(noise=0.1))
    with pytest.raises(ValueError, match="cannot show a floor's walls"):
        dataclasses.replace(CFG, observation="image")


def _bfs(floor, start):
    """Moves from ``start`` to every cell by breadth-first search over open faces (NumPy, independent)."""
    from collections import deque

    nx, ny = floor.blocked.shape
    closed = np.asarray(closed_faces(floor, np))
    dist = np.full((nx, ny), np.inf)
    dist[start] = 0
    queue = deque([start])
    while queue:
        x, y = queue.popleft()
        for k, (dx, dy) in enumerate(MOVES):
            nx_, ny_ = x + dx, y + dy
            if 0 <= nx_ < nx and 0 <= ny_ < ny and not closed[k, x, y] and dist[nx_, ny_] == np.inf:
                dist[nx_, ny_] = dist[x, y] + 1
                queue.append((nx_, ny_))
    return dist


def test_moves_between_is_breadth_first_search_and_greedys_floor_window_uses_it():
    from gsljax.physics.obstacles import moves_between

    env = GasSourceEnv(CFG)
    _, state = env.reset(jax.random.PRNGKey(2))
    floor = jax.tree.map(np.asarray, state.scenario.obstacles)
    cells = np.array([[0, 0], [3, 2], [6, 5], [2, 4]])
    got = np.asarray(moves_between(state.scenario.obstacles, jnp.asarray(cells), 6))
    for i, c in enumerate(cells):
        ref = _bfs(floor, tuple(c))
        np.testing.assert_array_equal(got[i], np.where(ref <= 6, ref, 7))
    # Greedy's score of each move: Σ_c h_c exp(-d²/2) over the cells within 4 moves of the neighbour.
    greedy = policies.make("greedy", CFG)
    h = np.asarray(state.sbl.post.f_var, np.float64)
    pos = np.asarray(state.pos)
    want = []
    for m in MOVES:
        n = tuple(np.clip(pos + m, 0, np.array(CFG.shape) - 1))
        d = _bfs(floor, n)
        want.append(np.sum(np.where(d <= 4, np.exp(-(d**2) / 2), 0.0) * h))
    np.testing.assert_allclose(np.asarray(greedy.scores(None, None, state)), want, rtol=1e-5)
