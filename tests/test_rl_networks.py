"""Networks: the patch convolution equals flax's convolution; the agent-centred image network reads the
agent's cell and cuts the window exactly as the environment does; the actor-critics give finite outputs."""

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import grid
from gsljax.env import OBSERVATIONS, GasSourceEnv
from gsljax.rl import networks


@pytest.mark.parametrize("shape", [(58, 58, 1), (57, 62, 2), (3, 5, 1)])  # the paper's, ragged edges, tiny
@pytest.mark.parametrize("patch", [4, 3])
def test_patch_conv_equals_flax_conv_and_its_gradient(shape, patch):
    x = jax.random.uniform(jax.random.PRNGKey(0), (2, 3) + shape)
    conv = nn.Conv(8, (patch, patch), strides=(patch, patch))
    ours = networks.PatchConv(8, patch)
    params = conv.init(jax.random.PRNGKey(1), x)
    np.testing.assert_allclose(ours.apply(params, x), conv.apply(params, x), rtol=1e-5, atol=1e-5)
    g_ref = jax.grad(lambda p: jnp.sum(jnp.sin(conv.apply(p, x))))(params)
    g_ours = jax.grad(lambda p: jnp.sum(jnp.sin(ours.apply(p, x))))(params)
    for a, b in zip(jax.tree.leaves(g_ours), jax.tree.leaves(g_ref), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("name, shape", [("image", (58, 58, 2)), ("image_centred", (58, 58, 2)), ("grid", (15, 15, 7))])
def test_actor_critics_shapes_and_finiteness(name, shape):
    net = networks.NETWORKS[name]()
    obs = jax.random.uniform(jax.random.PRNGKey(0), (5,) + shape) * (255 if name == "image" else 1)
    params = net.init(jax.random.PRNGKey(1), obs)
    logits, value = net.apply(params, obs)
    assert logits.shape == (5, 4) and value.shape == (5,)
    assert bool(jnp.all(jnp.isfinite(logits))) and bool(jnp.all(jnp.isfinite(value)))
    # the policy head starts near uniform (orthogonal init, gain 0.01)
    assert float(jnp.abs(logits).max()) < 0.5


@pytest.fixture(scope="module")
def walk(small_env):
    """States (batched) along a short walk of the shared 7 x 6 environment (tests/conftest.py)."""
    obs, state = small_env.reset(jax.random.PRNGKey(4))
    states = [state]
    for t in range(5):
        obs, state, *_ = small_env.step(jax.random.PRNGKey(t), state, [0, 2, 2, 1, 3][t % 5])
        states.append(state)
    return jax.tree.map(lambda *x: jnp.stack(x), *states)


def _walk_states(walk, small_env, observation):
    """The walk's states with their ``observation`` (the registry's pure function, as the env returns it)."""
    cfg = dataclasses.replace(small_env.config, observation=observation)
    obs = jax.vmap(lambda s: OBSERVATIONS[observation](s, cfg))(walk)
    return GasSourceEnv(cfg), obs, walk


@pytest.mark.parametrize("observation", ["image", "image_sources"])
def test_agent_cell_read_from_the_image(observation, walk, small_env):
    env, obs, states = _walk_states(walk, small_env, observation)
    np.testing.assert_array_equal(networks.agent_cell(obs, env.config.pixels_per_cell), states.pos)
    # image_cells: cell (x, y) is the p x p block after the 1-pixel frame.
    p = env.config.pixels_per_cell
    cells = np.asarray(networks.image_cells(obs, p))
    o = np.asarray(obs)
    for x, y in [(0, 0), (6, 5), (3, 2)]:
        block = o[:, 1 + x * p : 1 + (x + 1) * p, 1 + y * p : 1 + (y + 1) * p, :]
        np.testing.assert_array_equal(cells[:, x, y], block.reshape(len(o), -1))
    with pytest.raises(ValueError, match="1-pixel frame"):
        networks.image_cells(obs[:, :-1], p)


def test_centred_window_is_the_egocentric_observation(walk, small_env):
    env, obs, states = _walk_states(walk, small_env, "egocentric")
    compact = jax.vmap(lambda s: OBSERVATIONS["compact"](s, env.config))(states)  # O, visited, agent
    np.testing.assert_array_equal(jax.vmap(grid.centred_window)(compact[..., :2], states.pos), obs)


def test_centred_image_network_sees_only_the_window():
    """Images that agree in the (2r+1)-cell window around the agent give the same output; a change inside
    the window, or a move of the agent's line, changes it."""
    net = networks.CentredImageActorCritic(patch=2, hidden=(32,))
    nx = ny = 9  # r = 4: a 9 x 9 window; an agent in the corner sees 5 x 5 cells of the grid
    img = jax.random.uniform(jax.random.PRNGKey(0), (nx * 2 + 2, ny * 2 + 2, 1), minval=16, maxval=255)
    img = img.at[0].set(0).at[-1].set(0).at[:, 0].set(0).at[:, -1].set(0)

    def with_agent(im, x, y):
        return im.at[1 + 2 * x : 3 + 2 * x, 1 + 2 * y, 0].set(0.0)

    params = net.init(jax.random.PRNGKey(1), img[None])
    a = with_agent(img, 0, 0)
    # far from the corner agent's window (cells x or y > 4): changing them changes nothing
    b = a.at[1 + 2 * 5 :, 1 + 2 * 5 : -1, 0].set(200.0)
    la, va = net.apply(params, a[None])
    lb, vb = net.apply(params, b[None])
    np.testing.assert_allclose(lb, la, rtol=1e-6)
    np.testing.assert_allclose(vb, va, rtol=1e-6)
    # inside it, it does
    c = a.at[1 + 2 * 1 : 3 + 2 * 1, 1 + 2 * 1 : 3 + 2 * 1, 0].set(250.0)
    assert not np.allclose(net.apply(params, c[None])[0], la)
    # and the agent's cell is read from the image: moving its line moves the window
    assert not np.allclose(net.apply(params, with_agent(img, 4, 4)[None])[0], la)
