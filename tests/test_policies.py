"""The baseline policies by construction: valid actions under vmap, Random's and Greedy's preferences, the
oracle's bound, bad options."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import policies
from gsljax.env import GasSourceEnv
from tests.conftest import small_config

SMALL = small_config()  # 7 x 6, shared with the environment tests (tests/conftest.py)


def _state_at(env, pos, key=0):
    _, state = env.reset(jax.random.PRNGKey(key))
    pos = jnp.asarray(pos, jnp.int32)
    visited = jnp.zeros(env.config.shape, bool).at[pos[0], pos[1]].set(True)
    return state.replace(pos=pos, visited=visited)


def _actions(policy, state, n=200):
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    return np.asarray(jax.jit(jax.vmap(policy, in_axes=(0, None, None)))(keys, None, state))


@functools.cache
def _batch16():
    env = GasSourceEnv(SMALL)
    return env, *jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 16))


@pytest.mark.parametrize("name", sorted(policies.POLICIES))
def test_every_policy_gives_valid_actions_under_vmap(name):
    env, obs, state = _batch16()  # one reset for every policy
    pol = policies.make(name, env.config)
    a = jax.jit(jax.vmap(pol))(jax.random.split(jax.random.PRNGKey(1), 16), obs, state)
    assert a.shape == (16,) and a.dtype == jnp.int32
    assert ((np.asarray(a) >= 0) & (np.asarray(a) < 4)).all()


def test_random_prefers_unvisited_neighbours():
    env = GasSourceEnv(SMALL)
    state = _state_at(env, (3, 3))
    state = state.replace(visited=state.visited.at[4, 3].set(True).at[3, 4].set(True))  # +x and +y visited
    acts = _actions(policies.make("random", env.config), state)
    assert set(acts.tolist()) == {1, 3}  # only -x, -y; both used
    # Corner (0, 0) with both in-grid neighbours visited: "any" may leave the grid, "inside" never does.
    corner = _state_at(env, (0, 0))
    corner = corner.replace(visited=corner.visited.at[1, 0].set(True).at[0, 1].set(True))
    assert set(_actions(policies.make("random", env.config), corner).tolist()) == {0, 1, 2, 3}
    assert set(_actions(policies.make("random", env.config, fallback="inside"), corner).tolist()) == {0, 2}


def test_greedy_moves_towards_the_uncertain_region_and_stays_inside():
    env = GasSourceEnv(SMALL)
    state = _state_at(env, (0, 3))
    post = state.sbl.post
    for bump, expect in (((0, 5), 2), ((0, 0), 3), ((6, 3), 0)):
        h = jnp.full(env.config.shape, 1e-4).at[bump].set(1.0)
        s = state.replace(sbl=state.sbl.replace(norm=post.replace(f_var=h)))  # unit scale: norm == post
        assert set(_actions(policies.make("greedy", env.config), s, 20).tolist()) == {expect}
    flat = state.replace(sbl=state.sbl.replace(norm=post.replace(f_var=jnp.ones(env.config.shape))))
    acts = set(_actions(policies.make("greedy", env.config, length=0.3), flat).tolist())
    assert 1 not in acts  # -x would leave the grid


def test_oracle_samples_every_source_in_the_manhattan_bound():
    env = GasSourceEnv(SMALL)
    pol = jax.jit(policies.make("oracle", env.config))
    step = jax.jit(env.step)
    obs, state = env.reset(jax.random.PRNGKey(3))
    src = np.asarray(state.scenario.source_cells)[: int(state.scenario.n_sources)]
    # Nearest-first tour length bounds the steps needed.
    pos, left, bound = np.asarray(state.pos), [tuple(c) for c in src], 0
    while left:
        d = [abs(c[0] - pos[0]) + abs(c[1] - pos[1]) for c in left]
        bound += min(d)
        pos = np.array(left.pop(int(np.argmin(d))))
    for i in range(bound):
        obs, state, r, term, trunc, _ = step(jax.random.PRNGKey(i), state, pol(jax.random.PRNGKey(i), obs, state))
        assert not bool(term | trunc)
    assert all(bool(state.visited[c[0], c[1]]) for c in src)


def test_bad_policy_options():
    with pytest.raises(ValueError, match="unknown policy"):
        policies.make("smart", SMALL)
    with pytest.raises(ValueError, match="length: must be > 0"):
        policies.make("greedy", SMALL, length=0.0)
    with pytest.raises(ValueError, match="fallback"):
        policies.make("random", SMALL, fallback="stay")
    with pytest.raises(ValueError, match="config: expected an EnvConfig"):
        policies.make("random", {"t_max": 3})


def test_pick_never_takes_a_move_scored_minus_infinity_while_another_is_finite():
    # A planner's move whose every plan was pruned scores -inf; before, an infinite score made the scale infinite
    # and the ratios NaN, and argmax took the NaN.
    allowed = jnp.array([True, True, True, False])
    for seed in range(20):
        key = jax.random.PRNGKey(seed)
        assert int(policies.pick(key, allowed, jnp.array([-jnp.inf, 0.2, 0.5, 9.0]))) == 2
        assert int(policies.pick(key, allowed, jnp.array([-jnp.inf, -3.0, -jnp.inf, 9.0]))) == 1
        assert int(policies.pick(key, allowed, jnp.full(4, -jnp.inf))) in (0, 1, 2)  # all infinite: still allowed
