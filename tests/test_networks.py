"""Networks: the patch convolution equals flax's convolution; both actor-critics give finite outputs."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import networks


@pytest.mark.parametrize("shape", [(58, 58, 1), (60, 60, 2), (57, 62, 2), (3, 5, 1)])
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


@pytest.mark.parametrize("name, shape", [("image", (58, 58, 2)), ("grid", (15, 15, 7))])
def test_actor_critics_shapes_and_finiteness(name, shape):
    net = networks.NETWORKS[name]()
    obs = jax.random.uniform(jax.random.PRNGKey(0), (5,) + shape) * (255 if name == "image" else 1)
    params = net.init(jax.random.PRNGKey(1), obs)
    logits, value = net.apply(params, obs)
    assert logits.shape == (5, 4) and value.shape == (5,)
    assert bool(jnp.all(jnp.isfinite(logits))) and bool(jnp.all(jnp.isfinite(value)))
    # the policy head starts near uniform (orthogonal init, gain 0.01)
    assert float(jnp.abs(logits).max()) < 0.5
