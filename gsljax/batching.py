"""Run an expensive per-example function only on the batch members that need it.

Under ``jax.vmap`` a data-dependent choice ``where(mask, fn(x), base)`` computes ``fn`` for every
example. :func:`where_apply` has exactly that meaning per example, but its batching rule (a
``jax.custom_batching.custom_vmap``) gathers the examples whose ``mask`` holds, runs ``fn`` on them in
chunks of a fixed size, and scatters the results back: the cost follows the number of examples that
need ``fn``, not the batch size. The environment uses it for the full inverse-model refactorisation
(needed after a γ refresh or a reset, on about one step in five) and for drawing new scenarios
(needed only by environments whose episode ended).

The chunk loop is a ``lax.while_loop`` whose trip count is ``ceil(count / chunk)``, an unbatched
scalar of the whole batch; under a further ``vmap`` (e.g. over seeds) it becomes batched and runs to
the largest count, which is still exact.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def where_apply(mask, fn, args: tuple, base, *, chunk: float = 0.25):
    """``fn(*args)`` where ``mask`` holds, else ``base``; under ``vmap`` ``fn`` runs only where needed.

    Args:
        mask: boolean scalar (per example).
        fn: per-example function of ``*args`` returning a pytree with ``base``'s structure, shapes and
            dtypes. Pure and branch-free, as anything under ``vmap``.
        args: tuple of ``fn``'s arguments (pytrees).
        base: the value where ``mask`` is false.
        chunk: under ``vmap`` over ``B`` examples, ``fn`` is evaluated on ``ceil(chunk · B)`` examples
            at a time (as many chunks as the masked count needs; none when nothing is masked).

    Returns:
        A pytree like ``base``.
    """
    if not 0.0 < chunk <= 1.0:
        raise ValueError(f"chunk: must be in (0, 1], got {chunk!r}")

    @jax.custom_batching.custom_vmap
    def apply(mask, args, base):
        # One example: fn runs only where needed (a branch on a scalar, never batched: vmap takes the rule).
        return jax.lax.cond(mask, lambda: fn(*args), lambda: base)

    @apply.def_vmap
    def rule(axis_size, in_batched, mask, args, base):
        leaves, treedef = jax.tree.flatten((mask, args, base))
        flags = jax.tree.leaves(in_batched)
        leaves = [
            x if bat else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)) for x, bat in zip(leaves, flags, strict=True)
        ]
        mask, args, base = jax.tree.unflatten(treedef, leaves)
        out = _chunked(fn, mask, args, base, chunk)
        return out, jax.tree.map(lambda _: True, out)

    return apply(mask, args, base)


def _chunked(fn, mask, args, base, chunk):
    """``base`` with rows ``i`` where ``mask[i]`` replaced by ``fn(*args[i])``, ``ceil(chunk·B)`` rows at a time."""
    b = mask.shape[0]
    k = max(1, min(b, math.ceil(b * chunk)))
    n_chunks = -(-b // k)
    # Masked rows first (stable), padded with the out-of-range row b: gathered clipped, never written.
    order = jnp.argsort(~mask, stable=True).astype(jnp.int32)
    order = jnp.concatenate([order, jnp.full((n_chunks * k - b,), b, jnp.int32)])
    count = jnp.sum(mask, dtype=jnp.int32)

    def body(carry):
        i, out = carry
        idx = jax.lax.dynamic_slice(order, (i * k,), (k,))
        ok = (i * k + jnp.arange(k, dtype=jnp.int32)) < count
        sub = jax.tree.map(lambda a: a.at[idx].get(mode="clip"), args)
        res = jax.vmap(fn)(*sub)

        def put(o, r):
            keep = ok.reshape((k,) + (1,) * (r.ndim - 1))
            return o.at[idx].set(jnp.where(keep, r, o.at[idx].get(mode="clip")), mode="drop")

        return i + 1, jax.tree.map(put, out, res)

    _, out = jax.lax.while_loop(lambda c: c[0] * k < count, body, (jnp.zeros((), jnp.int32), base))
    return out
