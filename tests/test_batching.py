"""where_apply: per example it is where(mask, fn(x), base); under vmap only masked rows run fn."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax.batching import where_apply


def _fn(x, y):
    return {"a": jnp.sin(x) * y, "b": jnp.cumsum(x)}


def _ref(mask, x, y, base):
    out = jax.vmap(_fn)(x, y)
    pick = lambda o, b: np.where(np.asarray(mask).reshape((-1,) + (1,) * (o.ndim - 1)), o, b)  # noqa: E731
    return jax.tree.map(pick, out, base)


@pytest.mark.parametrize("pattern", ["none", "all", "some", "first", "last"])
@pytest.mark.parametrize("chunk", [1 / 16, 0.25, 1.0])
def test_vmapped_matches_where(pattern, chunk):
    rng = np.random.default_rng(0)
    b = 37  # not a multiple of any chunk size: the last chunk is padded
    x = jnp.asarray(rng.normal(size=(b, 3)), jnp.float32)
    y = jnp.asarray(rng.normal(size=(b,)), jnp.float32)
    base = {"a": jnp.full((b, 3), -7.0), "b": jnp.full((b, 3), 5.0)}
    mask = {
        "none": np.zeros(b, bool),
        "all": np.ones(b, bool),
        "some": rng.uniform(size=b) < 0.3,
        "first": np.arange(b) == 0,
        "last": np.arange(b) == b - 1,
    }[pattern]
    got = jax.jit(jax.vmap(lambda m, x, y, bs: where_apply(m, _fn, (x, y), bs, chunk=chunk)))(
        jnp.asarray(mask), x, y, base
    )
    want = _ref(mask, x, y, base)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-6, atol=1e-6)


def test_unbatched_and_partially_batched_arguments():
    x = jnp.arange(12.0).reshape(4, 3)
    y = jnp.float32(2.0)  # unbatched argument, broadcast by the rule
    base = {"a": jnp.zeros(3), "b": jnp.ones(3)}  # unbatched base
    mask = jnp.array([True, False, True, False])
    got = jax.vmap(lambda m, x: where_apply(m, _fn, (x, y), base))(mask, x)
    want = _ref(mask, x, jnp.full(4, 2.0), jax.tree.map(lambda a: jnp.broadcast_to(a, (4, 3)), base))
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-6)
    # The batching rule (not a plain where over all rows) is what vmap traced: a chunk loop.
    jaxpr = jax.make_jaxpr(jax.vmap(lambda m, x: where_apply(m, _fn, (x, y), base)))(mask, x)
    assert "while" in str(jaxpr)
    # Per example (no vmap) it is a plain where.
    one = where_apply(jnp.bool_(False), _fn, (x[0], y), base)
    np.testing.assert_array_equal(one["a"], base["a"])


def test_nested_vmap_and_disable_jit():
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(3, 9, 2)), jnp.float32)
    y = jnp.asarray(rng.normal(size=(3, 9)), jnp.float32)
    mask = jnp.asarray(rng.uniform(size=(3, 9)) < 0.5)
    base = {"a": jnp.zeros((3, 9, 2)), "b": jnp.zeros((3, 9, 2))}
    f = jax.vmap(jax.vmap(lambda m, x, y, b: where_apply(m, _fn, (x, y), b, chunk=0.2)))
    got = jax.jit(f)(mask, x, y, base)
    # The outer vmap is folded into the rows: one unbatched chunk loop over all 27 (not a batched loop).
    jaxpr = str(jax.make_jaxpr(f)(mask, x, y, base))
    assert jaxpr.count("while") == 1 and "f32[27,2]" in jaxpr
    with jax.disable_jit():
        eager = f(mask, x, y, base)
    for i in range(3):
        want = _ref(mask[i], x[i], y[i], jax.tree.map(lambda a, i=i: a[i], base))
        for k in want:
            np.testing.assert_allclose(got[k][i], want[k], rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(eager[k][i], want[k], rtol=1e-6, atol=1e-7)


def test_nested_vmap_with_closed_over_values():
    """``fn`` closing over values: a constant shared by every row (folded: one loop over all rows) and a
    value the outer vmap batches (each outer batch its own, as a --seeds run's network in the critic: the
    loop is then batched over the outer axis), each against the plain per-example ``where``."""
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(3, 9, 2)), jnp.float32)
    y = jnp.asarray(rng.normal(size=(3, 9)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(3, 2)), jnp.float32)  # one per outer batch
    const = jnp.asarray(rng.normal(size=2), jnp.float32)
    mask = jnp.asarray(rng.uniform(size=(3, 9)) < 0.5)
    base = {"a": jnp.zeros((3, 9, 2)), "b": jnp.zeros((3, 9, 2))}

    def shared(m, x, y, b):
        return where_apply(m, lambda x, y: _fn(x * const, y), (x, y), b, chunk=0.2)

    def per_outer(w, m, x, y, b):
        return jax.vmap(lambda m, x, y, b: where_apply(m, lambda x, y: _fn(x * w, y), (x, y), b, chunk=0.2))(m, x, y, b)

    got_shared = jax.jit(jax.vmap(jax.vmap(shared)))(mask, x, y, base)
    got_outer = jax.jit(jax.vmap(per_outer))(w, mask, x, y, base)
    assert "f32[27,2]" in str(jax.make_jaxpr(jax.vmap(jax.vmap(shared)))(mask, x, y, base))  # folded
    for i in range(3):
        b_i = jax.tree.map(lambda a, i=i: a[i], base)
        for got, scale in ((got_shared, const), (got_outer, w[i])):
            want = _ref(mask[i], x[i] * scale, y[i], b_i)
            for k in want:
                np.testing.assert_allclose(got[k][i], want[k], rtol=1e-6, atol=1e-7)


def test_bad_chunk():
    with pytest.raises(ValueError, match="chunk"):
        where_apply(jnp.bool_(True), _fn, (jnp.zeros(2), 1.0), {"a": jnp.zeros(2), "b": jnp.zeros(2)}, chunk=0.0)
