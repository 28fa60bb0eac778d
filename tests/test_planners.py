"""The planners (lookahead, infotaxis) against the dense posterior of docs/model.md §5a, and as policies."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import policies
from gsljax.grid import MOVES
from gsljax.policies import planners
from tests.helpers import dense_covariance, dense_posterior

TOL = dict(rtol=2e-3, atol=1e-6)


@pytest.fixture(scope="module")
def states(small_env):
    """Eight environments of the shared 7 x 6 environment after 7 random moves (staying inside), and the
    same after 6: the 7th measurement is not a γ refresh, so the posterior used the state's γ."""
    env = small_env
    obs, state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(5), 8))
    walk = jax.jit(jax.vmap(policies.make("random", env.config, fallback="inside")))
    step = jax.jit(jax.vmap(env.step))
    for t in range(7):
        keys = jax.random.split(jax.random.PRNGKey(100 + t), 8)
        obs, state, *_ = step(keys, state, walk(keys, obs, state))
    assert (np.asarray(state.sbl.n_updates) % env.config.inverse.prior_every != 0).all()
    return env, obs, state


def _one(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def _dense(env, state, extra_cells=(), extra_values=None):
    """The dense posterior (normalised units) of one environment's measurements plus ``extra_cells`` (with
    ``extra_values``; zeros by default: variances do not depend on the values)."""
    sbl = state.sbl
    counts, sums = np.asarray(sbl.counts), np.asarray(sbl.sums) / float(sbl.unit)
    cells, values = [], []
    for x, y in zip(*np.nonzero(counts), strict=True):
        n = int(counts[x, y])
        cells += [(x, y)] * n
        values += [sums[x, y] / n] * n
    cells += [tuple(c) for c in extra_cells]
    values += [0.0] * len(extra_cells) if extra_values is None else list(extra_values)
    cfg = env.config.inverse
    return dense_posterior(
        np.array(cells),
        np.array(values),
        np.asarray(state.scenario.wind, np.float64),
        env.config.shape,
        np.asarray(sbl.gamma, np.float64),
        cfg.tau_s,
        cfg.tau_m,
        boundary=env.config.scenario.boundary,
    )


def test_columns_and_downdates_equal_the_dense_posterior(states):
    env, _, batch = states
    for i in range(3):
        state = _one(batch, i)
        nx, ny = env.config.shape
        cells = jnp.array([[0, 0], [3, 2], [6, 5], [int(state.pos[0]), int(state.pos[1])]])
        cols = np.asarray(planners.columns(state.sbl, cells))
        cov = dense_covariance(env.config, state)
        for k, (x, y) in enumerate(np.asarray(cells)):
            np.testing.assert_allclose(cols[k].ravel(), cov[:, x * ny + y], rtol=2e-3, atol=1e-6 * cov.max())
        # Three more measurements (one of them a repeat): h after H rank-one downdates == dense h.
        plan = np.array([[3, 2], [3, 2], [0, 0]])
        idx = [1, 1, 0]
        h = np.asarray(state.sbl.norm.f_var, np.float64)
        c = jnp.asarray(cols)
        for j, cell in zip(idx, plan, strict=True):
            beta, w, c = planners.measure(c, j, jnp.asarray(cell), state.sbl.tau_m)
            h = h - float(beta) * np.asarray(w, np.float64) ** 2
        want = _dense(env, state, plan)["f_var"]
        np.testing.assert_allclose(h, want, rtol=5e-3, atol=1e-6 * want.max())


def _sequences(pos, shape, horizon):
    for moves in itertools.product(range(4), repeat=horizon):
        path = [np.asarray(pos) + MOVES[list(moves[: k + 1])].sum(0) for k in range(horizon)]
        if all((0 <= p[0] < shape[0]) and (0 <= p[1] < shape[1]) for p in path):
            yield moves, path


@pytest.mark.parametrize("criterion", planners.CRITERIA)
def test_lookahead_scores_are_the_best_dense_sequence_per_first_move(states, criterion):
    """H = 2: every in-grid sequence scored from dense posteriors; the planner's score of each first move is
    the best of its sequences (−inf off the grid)."""
    env, obs, batch = states
    shape = env.config.shape
    pol = policies.make("lookahead", env.config, horizon=2, criterion=criterion)
    got = np.asarray(jax.jit(jax.vmap(pol.scores))(jax.random.split(jax.random.PRNGKey(0), 8), obs, batch))
    kx = np.asarray(planners.window_matrix(1.0, shape[0]), np.float64)
    ky = np.asarray(planners.window_matrix(1.0, shape[1]), np.float64)
    for i in range(4):
        state = _one(batch, i)
        unit2 = float(state.sbl.unit) ** 2
        base = _dense(env, state)
        belief = np.asarray(planners.source_belief(state.sbl.norm.u_mean, state.sbl.norm.u_var), np.float64)
        want = np.full(4, -np.inf)
        for moves, path in _sequences(np.asarray(state.pos), shape, 2):
            posts = [base] + [_dense(env, state, path[: k + 1]) for k in range(2)]
            if criterion == "var_f":
                s = posts[0]["f_var"].sum() - posts[2]["f_var"].sum()
            elif criterion == "var_u":
                # Var(u) = γ/(1+τsγ) + ρ² diag(AΣAᵀ): the dense drop, belief-weighted.
                s = (belief * (posts[0]["u_var"] - posts[2]["u_var"])).sum()
            else:
                s = sum((kx @ (unit2 * posts[k]["f_var"]) @ ky)[tuple(path[k])] for k in range(2))
            want[moves[0]] = max(want[moves[0]], s)
        finite = np.isfinite(want)
        np.testing.assert_array_equal(np.isfinite(got[i]), finite)
        np.testing.assert_allclose(got[i][finite], want[finite], rtol=5e-3, atol=1e-5 * np.abs(want[finite]).max())


def test_lookahead_horizon_one_with_greedys_criterion_is_greedy(states):
    env, obs, state = states
    greedy = policies.make("greedy", env.config)
    look = policies.make("lookahead", env.config, horizon=1, criterion="window")
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    g_scores, l_scores = (
        jax.jit(jax.vmap(greedy.scores))(keys, obs, state),
        jax.jit(jax.vmap(look.scores))(keys, obs, state),
    )
    inside = np.isfinite(np.asarray(l_scores))
    np.testing.assert_array_equal(np.asarray(l_scores)[inside], np.asarray(g_scores)[inside])
    for k in range(5):
        keys = jax.random.split(jax.random.PRNGKey(10 + k), 8)
        np.testing.assert_array_equal(
            jax.jit(jax.vmap(greedy))(keys, obs, state), jax.jit(jax.vmap(look))(keys, obs, state)
        )


def test_infotaxis_entropy_drop_equals_dense_posteriors_at_the_quadrature_nodes(states):
    env, _, batch = states
    state = _one(batch, 0)
    sbl = state.sbl
    nodes, weights = np.polynomial.hermite_e.hermegauss(5)
    weights = weights / weights.sum()
    cells, _ = policies.neighbours(state.pos, env.config.shape)
    got = np.asarray(planners.expected_entropy_drop(sbl, cells, nodes, weights))
    base = _dense(env, state)

    def belief_entropy(m, v):
        return float(planners.entropy(planners.source_belief(jnp.asarray(m), jnp.asarray(v))))

    now = belief_entropy(base["u_mean"], base["u_var"])
    for k, (x, y) in enumerate(np.asarray(cells)):
        sd = np.sqrt(base["f_var"][x, y] + 1.0 / env.config.inverse.tau_m)
        after = 0.0
        for z, wq in zip(nodes, weights, strict=True):
            post = _dense(env, state, [(x, y)], [base["f_mean"][x, y] + z * sd])
            after += wq * belief_entropy(post["u_mean"], post["u_var"])
        np.testing.assert_allclose(got[k], now - after, rtol=0.05, atol=2e-4)


@pytest.mark.parametrize("name,options", [("lookahead", {"horizon": 3}), ("infotaxis", {})])
def test_planners_never_leave_the_grid_and_vmap_equals_a_loop(states, name, options):
    env, obs, state = states
    pol = policies.make(name, env.config, **options)
    nx, ny = env.config.shape
    keys = jax.random.split(jax.random.PRNGKey(7), 8)
    one = jax.jit(pol)
    batched = np.asarray(jax.jit(jax.vmap(pol))(keys, obs, state))
    looped = np.array([int(one(keys[i], _one(obs, i), _one(state, i))) for i in range(8)])
    np.testing.assert_array_equal(batched, looped)
    # Every corner and an edge: the move stays inside.
    for pos in ((0, 0), (nx - 1, 0), (0, ny - 1), (nx - 1, ny - 1), (3, 0)):
        s = state.replace(pos=jnp.broadcast_to(jnp.array(pos, jnp.int32), state.pos.shape))
        acts = np.asarray(jax.jit(jax.vmap(pol))(keys, obs, s))
        target = np.array(pos)[None, :] + MOVES[acts]
        assert ((target >= 0) & (target < np.array([nx, ny]))).all(), (pos, acts)


def test_a_beam_scores_no_more_than_the_exhaustive_search(states):
    env, obs, state = states
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    full = np.asarray(jax.jit(jax.vmap(policies.make("lookahead", env.config, horizon=3).scores))(keys, obs, state))
    beam = np.asarray(
        jax.jit(jax.vmap(policies.make("lookahead", env.config, horizon=3, beam=8).scores))(keys, obs, state)
    )
    # A pruned first move may lose every sequence (-inf); no first move scores more than its best sequence.
    assert (beam <= full * (1 + 1e-5) + 1e-12).all()
    assert np.isfinite(beam).any(1).all()
    assert np.isclose(beam.max(1), full.max(1), rtol=1e-5).mean() > 0.5  # the beam mostly keeps the best


@pytest.mark.parametrize(
    "name,options,match",
    [
        ("lookahead", {"horizon": 0}, "horizon"),
        ("lookahead", {"horizon": 2.5}, "horizon"),
        ("lookahead", {"criterion": "entropy"}, "criterion"),
        ("lookahead", {"beam": 2}, "beam"),
        ("lookahead", {"length": 0.0}, "length"),
        ("infotaxis", {"quadrature": 0}, "quadrature"),
    ],
)
def test_planner_options_are_checked(small_env, name, options, match):
    with pytest.raises(ValueError, match=match):
        policies.make(name, small_env.config, **options)


@pytest.mark.parametrize("flag,value", [("--horizon", "0"), ("--beam", "2")])
def test_evaluate_cli_refuses_bad_planner_options(tmp_path, capsys, flag, value):
    from gsljax.evaluation import evaluate

    with pytest.raises(SystemExit) as err:
        evaluate.main(["--policy", "lookahead", flag, value, "--episodes", "2", "--out", str(tmp_path / "x.json")])
    assert err.value.code == 2 and flag.lstrip("-") in capsys.readouterr().err
