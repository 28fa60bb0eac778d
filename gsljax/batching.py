"""Run an expensive per-example function only on the batch members that need it.

Under ``jax.vmap`` a data-dependent choice ``where(mask, fn(x), base)`` computes ``fn`` for every
example. :func:`where_apply` has exactly that meaning per example, but its batching rule (a
``jax.custom_batching.custom_vmap``) gathers the examples whose ``mask`` holds, runs ``fn`` on them in
chunks of a fixed size, and scatters the results back: the cost follows the number of examples that
need ``fn``, not the batch size. The environment uses it for the full inverse-model refactorisation
(needed after a γ refresh or a reset, on about one step in five) and for drawing new scenarios
(needed only by environments whose episode ended).

The chunk loop is a ``lax.while_loop`` whose trip count is ``ceil(count / chunk)``, an unbatched
scalar of the whole batch; a further ``vmap`` (e.g. over a ``--seeds`` run's seeds) is folded into the
rows (``S`` batches of ``B`` become one of ``S·B``), so the loop stays unbatched there too — unless ``fn``
closes over a value that vmap batches (the trainer's critic reading each seed's network): that loop is
batched over the outer axis, and runs to the largest count, which is still exact.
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
        mask, args, base = _broadcast(axis_size, in_batched, (mask, args, base))
        if any(_outer_batched(x) for x in jax.tree.leaves((mask, args, base))):  # under a further vmap
            pure, consts = _hoist(fn, args)
            out = _flat_chunked(pure, chunk)(mask, args, consts, base)
        else:  # the common case: no further vmap to fold, nothing to hoist (no extra trace, the same program)
            out = _chunked(fn, mask, args, base, chunk)
        return out, jax.tree.map(lambda _: True, out)

    return apply(mask, args, base)


def _outer_batched(x) -> bool:
    """``x`` is batched by an enclosing ``vmap`` (a batching tracer: it carries a ``batch_dim``)."""
    return isinstance(x, jax.core.Tracer) and getattr(x, "batch_dim", None) is not None


def _broadcast(axis_size, in_batched, tree):
    """``tree``'s leaves with the batch axis in front: the unbatched ones broadcast to ``axis_size``."""
    leaves, treedef = jax.tree.flatten(tree)
    flags = jax.tree.leaves(in_batched)
    leaves = [
        x if bat else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)) for x, bat in zip(leaves, flags, strict=True)
    ]
    return jax.tree.unflatten(treedef, leaves)


def _hoist(fn, rows):
    """``fn`` as ``pure(consts, *args)`` with every value it closes over (arrays, and tracers of an enclosing
    ``vmap`` such as a ``--seeds`` run's) passed in ``consts``, traced once for one row of ``rows``."""
    example = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), rows)
    closed, shape = jax.make_jaxpr(fn, return_shape=True)(*example)
    out_tree = jax.tree.structure(shape)

    def pure(consts, *args):
        return jax.tree.unflatten(out_tree, jax.core.eval_jaxpr(closed.jaxpr, consts, *jax.tree.leaves(args)))

    return pure, list(closed.consts)


def _flat_chunked(pure, chunk):
    """:func:`_chunked` of ``pure(consts, *args)`` (``consts`` shared by every row) whose own batching rule
    folds a further ``vmap`` (e.g. over a ``--seeds`` run's seeds) into the rows: ``S`` batches of ``B`` rows
    become one of ``S·B``, so the chunk loop runs once for all of them, not as a batched ``while_loop``
    (whose every trip selects between the old and new value of the whole carry, every row of every seed,
    until the largest count is done: for the environment's states, most of a ``--seeds`` step).

    Where the further ``vmap`` batches one of ``consts`` (the trainer's critic reads each seed's network),
    folding would copy it to every row; there the loop is batched as before (its carry is small there)."""

    def body(mask, args, consts, base):
        return _chunked(lambda *row: pure(consts, *row), mask, args, base, chunk)

    run = jax.custom_batching.custom_vmap(body)

    @run.def_vmap
    def rule(axis_size, in_batched, mask, args, consts, base):
        m_b, a_b, c_b, b_b = in_batched
        mask, args, base = _broadcast(axis_size, (m_b, a_b, b_b), (mask, args, base))
        if any(c_b):
            out = jax.vmap(body, in_axes=(0, 0, [0 if bat else None for bat in c_b], 0))(mask, args, consts, base)
        else:
            b = mask.shape[1]
            flat = jax.tree.map(lambda x: x.reshape((axis_size * b,) + x.shape[2:]), (mask, args, base))
            out = run(flat[0], flat[1], consts, flat[2])  # a third vmap folds in the same way
            out = jax.tree.map(lambda x: x.reshape((axis_size, b) + x.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    return run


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
