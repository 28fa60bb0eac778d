"""The team's lookahead planner (``joint_lookahead``, :func:`gsljax.policies.planners.team_tree`) against a brute
force over every joint plan on the dense float64 posterior, with the environment's collision rule; one robot is
the one-robot lookahead."""

import functools
import itertools

import jax
import numpy as np
import pytest

from gsljax import grid, policies
from gsljax.env import EnvConfig, TeamEnv
from gsljax.env.team import robot_state
from gsljax.inverse import SBLConfig
from gsljax.physics.scenario import ScenarioConfig
from gsljax.policies import planners, team
from tests.helpers import benchmark, dense_covariance

MOVES = np.asarray(grid.MOVES)
SMALL = ScenarioConfig(shape=(6, 5), border=1, max_sources=2)


def _config(robots):
    return EnvConfig(SMALL, robots=robots, observation="compact", t_max=9, inverse=SBLConfig(prior_every=1000))


@functools.cache
def _states(robots, n=6):
    """``n`` teams after two team steps of random moves (no γ refresh: every posterior used γ0)."""
    env = TeamEnv(_config(robots))
    walk = team.make("random", env.config, fallback="inside")

    @jax.jit
    @jax.vmap
    def run(key):
        obs, state = env.reset(key)
        for t in range(2):
            k = jax.random.fold_in(key, t)
            obs, state, *_ = env.step(k, state, walk(k, obs, state))
        return obs, state

    return (env, *run(jax.random.split(jax.random.PRNGKey(3), n)))


def _brute(config, state, horizon, criterion):
    """``(best score, its first moves, every feasible plan's score)`` by enumeration on the dense covariance."""
    nx, ny = config.shape
    pos0 = np.asarray(state.pos)
    cov0 = dense_covariance(config, state)
    tau, unit2 = float(config.inverse.tau_m), float(state.sbl.unit) ** 2
    kx, ky = (np.exp(-((np.arange(n)[:, None] - np.arange(n)[None]) ** 2) / 2.0) for n in (nx, ny))
    h0 = np.asarray(state.sbl.post.f_var, np.float64)
    robots = len(pos0)
    scores = {}
    for plan in itertools.product(range(4), repeat=horizon * robots):
        pos, cov, h, total = pos0.copy(), cov0.copy(), h0.copy(), 0.0
        for level, k in enumerate(plan):
            r = level % robots
            target = pos[r] + MOVES[k]
            if not (0 <= target[0] < nx and 0 <= target[1] < ny) or any(
                (pos[s] == target).all() for s in range(robots) if s != r
            ):
                total = -np.inf
                break
            c = target[0] * ny + target[1]
            w = cov[:, c]
            beta = tau / (1 + tau * w[c])
            total += beta * (w**2).sum() if criterion == "var_f" else (kx @ h @ ky)[target[0], target[1]]
            h = h - unit2 * beta * (w**2).reshape(nx, ny)
            cov = cov - beta * np.outer(w, w)
            pos[r] = target
        scores[plan] = total
    best = max(scores, key=scores.get)
    return scores[best], best[:robots], scores


@pytest.mark.parametrize("criterion", ["var_f", "window"])
def test_the_exhaustive_plan_is_the_brute_force_optimum(criterion):
    env, _, batch = _states(2)
    cfg = env.config
    window = (planners.window_matrix(1.0, 6), planners.window_matrix(1.0, 5))
    search = jax.jit(jax.vmap(lambda s, beam: planners.team_tree(s.sbl, s.pos, cfg.shape, 2, criterion, beam=beam,
                                                                 window=window), in_axes=(0, None)),
                     static_argnums=1)  # fmt: skip
    first, score = search(batch, 256)  # 4^(2·2) = 256 plans: exhaustive
    narrow_score = search(batch, 8)[1] if criterion == "var_f" else score  # (one criterion's narrow beam suffices)
    for i in range(len(first)):
        state = jax.tree.map(lambda x, i=i: x[i], batch)
        want, _, every = _brute(cfg, state, 2, criterion)
        assert float(score[i]) == pytest.approx(want, rel=1e-4)
        begun = tuple(int(a) for a in first[i])
        assert max(v for p, v in every.items() if p[:2] == begun) == pytest.approx(want, rel=1e-4)  # an optimum's
        assert float(narrow_score[i]) <= float(score[i]) * (1 + 1e-6)  # a beam never beats the optimum
        assert np.isfinite(float(narrow_score[i]))


def test_the_plan_runs_as_planned_and_one_robot_is_lookahead():
    env, obs, batch = _states(2)
    act = jax.jit(jax.vmap(team.make("joint_lookahead", env.config, horizon=2, beam=32)))
    step = jax.jit(jax.vmap(env.step))
    obs, state = obs, batch
    for t in range(4):
        keys = jax.random.split(jax.random.PRNGKey(40 + t), len(obs))
        obs, state, _, _, _, info = step(keys, state, act(keys, obs, state))
        assert not np.asarray(info["robots_left"]).any() and not np.asarray(info["blocked"]).any()
    # One robot: the best plan's score is the one-robot lookahead's best (the same beam), its first move one of
    # the best, and the policy's move as good as lookahead's.
    one_env, one_obs, one = _states(1)
    shape = one_env.config.shape
    look = policies.make("lookahead", one_env.config, horizon=3, beam=8)
    joint = team.make("joint_lookahead", one_env.config, horizon=3, beam=8)

    @jax.jit
    @jax.vmap
    def both(key, obs, state):
        view = robot_state(state, 0)
        tree = planners.tree_scores(view.sbl, view.pos, shape, 3, "var_f", beam=8)  # a beam beyond level 1
        first, score = planners.team_tree(state.sbl, state.pos, shape, 3, "var_f", beam=8)
        return tree, first[0], score, joint(key, obs, state)[0], look(key, obs[0], view)

    keys = jax.random.split(jax.random.PRNGKey(9), len(one_obs))
    tree, first, score, a, b = (np.asarray(x) for x in both(keys, one_obs, one))
    best = tree.max(1)
    np.testing.assert_allclose(score, best, rtol=1e-5)
    np.testing.assert_allclose(tree[np.arange(len(a)), first], best, rtol=1e-5)
    np.testing.assert_allclose(tree[np.arange(len(a)), a], tree[np.arange(len(a)), b], rtol=1e-5)


def test_bad_options_are_refused():
    cfg = _config(2)
    for kw, match in (({"horizon": 5}, "horizon"), ({"criterion": "x"}, "criterion"), ({"beam": 2}, "beam"),
                      ({"length": 0}, "length")):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            team.make("joint_lookahead", cfg, **kw)


def test_the_benchmarks_numpy_joint_lookahead_is_the_planners_plan():
    # benchmarks/team.py's NumPy baseline (dense Σ, its own beam) computes the plan it is timed against.
    bench = benchmark("team")
    env, obs, state = _states(2)
    plan = jax.jit(jax.vmap(team.make("joint_lookahead", env.config, horizon=1, beam=64)))
    got = np.asarray(plan(jax.random.split(jax.random.PRNGKey(0), len(obs)), obs, state))
    for i in range(len(obs)):  # 4² plans: exhaustive in both; no ties on a continuous score
        assert tuple(got[i]) == bench.numpy_joint_lookahead(env.config, state, i, horizon=1, beam=64), i
