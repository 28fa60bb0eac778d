"""Planning on the robot's own model: exact information scores of future measurements (docs/model.md §5g).

For a fixed ``γ`` the Gaussian posterior covariance after measuring cells ``c1 … cH`` does not depend on the
values measured: each measurement is the rank-one downdate ``Σ ← Σ − β w wᵀ`` with ``w = Σ e_c`` and
``β = τm / (1 + τm w_c)`` (the Sherman–Morrison step of :mod:`gsljax.inverse.incremental`). So a planner can score
a move sequence exactly, without sampling hypothetical measurements, from the columns of ``Σ_f`` at the
cells the sequence can reach. This module holds that arithmetic, for one environment (``vmap`` it):

- :func:`columns`: ``Σ_f[:, cells]`` of an :class:`gsljax.inverse.SBLState` from its factors and chain;
- :func:`measure`: one rank-one downdate of those columns; :func:`plan_reading`: it and ``Var(f)``'s, together;
- :func:`tree_scores`: every move sequence of ``H`` steps (a beam beyond ``beam`` nodes per level), each
  scored by a criterion of :data:`CRITERIA`; what :func:`gsljax.policies.lookahead_policy` maximises;
- :func:`source_belief` / :func:`expected_entropy_drop`: the source-map entropy of the infotaxis policy.

Everything is in the model's normalised units (docs/model.md §5f): scores of one state share one positive
factor ``unit²``, which no argmax sees.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr

from gsljax.grid import MOVES
from gsljax.inverse.banded import sigma_column
from gsljax.physics.forward import apply_stencil
from gsljax.physics.obstacles import closed_faces

#: Scores of one planned measurement (docs/model.md §5g): ``var_f`` the drop of ``Σ_c Var(f_c)``;
#: ``window`` Greedy's criterion — the uncertainty of the measured cell's Gaussian window before the
#: measurement; ``var_u`` the drop of ``Σ_c π_c Var(u_c)``, weighted by the source belief ``π``.
CRITERIA = ("var_f", "window", "var_u")


def diamond(horizon: int) -> np.ndarray:
    """``(r, 2)`` offsets ``(dx, dy)`` with ``|dx| + |dy| ≤ horizon``: the cells ``horizon`` moves can reach."""
    h = int(horizon)
    return np.array([(dx, dy) for dx in range(-h, h + 1) for dy in range(-h, h + 1) if abs(dx) + abs(dy) <= h])


def _diamond_index(horizon: int):
    """``(offsets, table)``: :func:`diamond`'s offsets and the ``(2H+1, 2H+1)`` table from an offset
    ``(dx + H, dy + H)`` to its index among them (a planner's columns are the diamond's cells, in this order)."""
    offsets = diamond(horizon)
    table = np.full((2 * horizon + 1, 2 * horizon + 1), 0, np.int32)
    for i, (dx, dy) in enumerate(offsets):
        table[dx + horizon, dy + horizon] = i
    return offsets, jnp.asarray(table)


def columns(sbl, cells: jax.Array) -> jax.Array:
    """``(k, nx, ny)`` columns ``Σ_f e_c`` of the normalised posterior covariance for ``cells`` ``(k, 2)``.

    From the base factors and the Sherman–Morrison chain (docs/model.md §5d): ``Q_base⁻¹ e − Σ_j s_j (s_j·e)``,
    the covariance of the state's latest posterior (computed with the ``γ`` that posterior used).
    """
    nx, ny = sbl.counts.shape[-2:]
    e = jax.nn.one_hot(cells[:, 0] * ny + cells[:, 1], nx * ny, dtype=sbl.gamma.dtype).reshape(-1, nx, ny)
    base = jax.vmap(lambda x: sigma_column(sbl.p_inv, sbl.l, x))(e)
    return base - jnp.einsum("kr,kxy->rxy", sbl.chain[:, cells[:, 0], cells[:, 1]], sbl.chain)


def _at(tau_m, cell: jax.Array):
    """The precision of a reading at ``cell``: ``tau_m`` a number, or a per-cell ``(nx, ny)`` map (a relative
    noise, docs/model.md §5k)."""
    return tau_m[cell[0], cell[1]] if jnp.ndim(tau_m) == 2 else tau_m


def _beta(w: jax.Array, cell: jax.Array, tau_m):
    """``(β, w_c)`` of one more reading at ``cell``, ``w = Σ e_c`` its covariance column: ``β = τm/(1 + τm w_c)``
    (``τm`` the cell's precision, :func:`_at`)."""
    wc = jnp.maximum(w[cell[0], cell[1]], 0.0)
    tau = _at(tau_m, cell)
    return tau / (1.0 + tau * wc), wc


def _ratio(sbl) -> jax.Array:
    """``ρ = γ/d = γ/(γ + 1/τs)`` of the latest posterior: ``E[u] = ρ A μ_f``, ``Var(u) ∋ ρ² diag(AΣAᵀ)`` (§5b)."""
    return sbl.norm.gamma / (sbl.norm.gamma + 1.0 / sbl.tau_s)


def measure(cols: jax.Array, j: jax.Array, cell: jax.Array, tau_m):
    """One more measurement at ``cell``, the ``j``-th of the cells whose columns ``cols`` ``(k, nx, ny)`` hold.

    Returns ``(beta, w, new_cols)``: ``w = Σ e_c`` before it, ``β = τm / (1 + τm w_c)``, and the columns of
    ``Σ − β w wᵀ`` (row ``c`` of the old columns is ``Σ[c, cells]``). ``h`` drops by ``β w²``.
    """
    w = cols[j]
    beta, _ = _beta(w, cell, tau_m)
    row = cols[:, cell[0], cell[1]]
    return beta, w, cols - beta * row[:, None, None] * w[None]


def plan_reading(sbl, cols: jax.Array, f_var: jax.Array, j, cell: jax.Array, on=True):
    """``(cols, f_var)`` after one more planned reading at ``cell`` (the ``j``-th of the cells ``cols`` hold, as
    :func:`measure`) where ``on``: the columns downdated and ``Var(f)`` ``(nx, ny)``, in the measurements' units
    (``sbl.post``'s), lowered by ``β w² · unit²`` (kept ``≥ 0``); both unchanged where ``on`` is false. Exact for the
    current ``γ``: what a team's coordinated Greedy conditions on (:mod:`gsljax.policies.team`, the fleet mission)."""
    beta, w, new = measure(cols, j, cell, sbl.cell_precision)
    lowered = jnp.maximum(f_var - beta * sbl.unit**2 * w**2, 0.0)
    return jnp.where(on, new, cols), jnp.where(on, lowered, f_var)


def source_belief(u_mean: jax.Array, u_var: jax.Array) -> jax.Array:
    """``π_c ∝ E[max(u_c, 0)]`` under the Gaussian marginals of ``u``, normalised to sum 1 (uniform if all 0).

    ``E[u⁺] = σ φ(m/σ) + m Φ(m/σ)``: a cell's share of the positive source mass the posterior expects, its
    uncertainty included (a cell with ``m = 0`` and a large ``σ`` still holds mass).
    """
    sd = jnp.sqrt(jnp.maximum(u_var, jnp.finfo(u_var.dtype).tiny))
    z = u_mean / sd
    mass = sd * jnp.exp(-0.5 * z**2) / jnp.sqrt(2.0 * jnp.pi) + u_mean * ndtr(z)
    mass = jnp.maximum(mass, 0.0)
    total = jnp.sum(mass)
    return jnp.where(total > 0, mass / jnp.where(total > 0, total, 1.0), 1.0 / mass.size)


def entropy(p: jax.Array) -> jax.Array:
    """Shannon entropy (nats) of a distribution ``p`` over the grid."""
    return -jnp.sum(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0))


def expected_entropy_drop(sbl, cells: jax.Array, nodes: np.ndarray, weights: np.ndarray) -> jax.Array:
    """``H(π) − E_y[H(π | y)]`` for one measurement at each of ``cells`` ``(k, 2)``: the infotaxis score.

    ``y ~ N(μ_c, Σ_cc + 1/τm)`` is the predictive of the reading; after it the source marginals are
    ``E[u] + ρ β (y − μ_c) A w`` and ``Var(u) − ρ² β (A w)²`` (``ρ = γ/d``; docs/model.md §5b, §5d), and
    ``π`` is :func:`source_belief`. The expectation is Gauss–Hermite quadrature over ``z = (y − μ_c)/sd``
    with ``nodes``/``weights`` (probabilists', weights summing to 1): deterministic, no sampling.
    """
    post = sbl.norm
    ratio = _ratio(sbl)
    floor = post.gamma / (1.0 + sbl.tau_s * post.gamma)
    now = entropy(source_belief(post.u_mean, post.u_var))
    cols = columns(sbl, cells)

    def one(w, cell):
        beta, wc = _beta(w, cell, sbl.cell_precision)
        aw = apply_stencil(sbl.coef, w)
        u_var = jnp.maximum(post.u_var - ratio**2 * beta * aw**2, floor)
        step = ratio * beta * jnp.sqrt(wc + 1.0 / _at(sbl.cell_precision, cell)) * aw  # the change of E[u] per unit z
        after = jax.vmap(lambda z: entropy(source_belief(post.u_mean + z * step, u_var)))(jnp.asarray(nodes, w.dtype))
        return now - jnp.sum(jnp.asarray(weights, w.dtype) * after)

    return jax.vmap(one)(cols, cells)


def window_matrix(length: float, n: int) -> jax.Array:
    """``(n, n)`` Gaussian window ``exp(-(i - j)² / 2ℓ²)`` along one axis (Greedy's region, separable)."""
    i = jnp.arange(n)
    return jnp.exp(-((i[:, None] - i[None, :]) ** 2) / (2.0 * length**2))


def tree_scores(sbl, pos: jax.Array, shape, horizon: int, criterion: str, *, beam: int, window=None, floor=None):
    """The best score of any ``horizon``-move sequence beginning with each move: ``(4,)``, ``-inf`` for a move
    off the grid. A sequence's score is the sum of its measurements' scores (:data:`CRITERIA`), each taken
    on the posterior after the sequence's earlier measurements (rank-one downdates, :func:`measure`; ``γ``
    fixed). Sequences that leave the grid, or with a ``floor`` (:class:`gsljax.physics.obstacles.Obstacles`)
    cross a wall or enter a blocked cell at any move, are never scored. Every sequence is scored while a level
    has at most ``beam`` nodes (``4^H ≤ beam``: exhaustive); beyond, the ``beam`` best partial sequences are kept.

    ``window`` is reported in the measurements' units, as Greedy's scores (``h`` of ``sbl.post``, the
    downdates times ``unit²``); ``window = (kx, ky)`` are its :func:`window_matrix` along x and y.
    """
    nx, ny = shape
    offsets, table = _diamond_index(horizon)
    r = len(offsets)
    grid_max = jnp.array([nx - 1, ny - 1])
    cells = jnp.clip(pos[None, :] + jnp.asarray(offsets), 0, grid_max)
    cols = columns(sbl, cells)  # (r, nx, ny), normalised units
    moves = jnp.asarray(MOVES)
    tau_m = sbl.cell_precision
    dtype = cols.dtype

    if criterion == "window":
        kx, ky = window
        unit2 = sbl.unit**2
        extra = (kx @ sbl.post.f_var @ ky)[cells[:, 0], cells[:, 1]]  # (r,) region uncertainty of each reachable cell
    elif criterion == "var_u":
        weight = source_belief(sbl.norm.u_mean, sbl.norm.u_var) * _ratio(sbl) ** 2
        extra = jnp.zeros(r, dtype)
    elif criterion == "var_f":
        extra = jnp.zeros(r, dtype)
    else:
        raise ValueError(f"criterion: must be one of {CRITERIA}, got {criterion!r}")

    closed = None if floor is None else closed_faces(floor)  # (4, nx, ny), in the order of MOVES

    def child(node_cols, node_extra, prev, k, last):
        """Score of move ``k`` after a node at offset ``prev``, and (unless ``last``) the child's state."""
        off = prev + moves[k]
        target = pos + off
        inside = jnp.all((target >= 0) & (target <= grid_max))
        if closed is not None:  # through a wall (or into a blocked cell) from the node's cell: never
            here = jnp.clip(pos + prev, 0, grid_max)
            inside = inside & ~closed[k, here[0], here[1]]
        cell = jnp.clip(target, 0, grid_max)
        j = table[off[0] + horizon, off[1] + horizon]
        beta, w, new_cols = measure(node_cols, j, cell, tau_m)
        if criterion == "var_f":
            gain = beta * jnp.sum(w**2)
        elif criterion == "var_u":
            gain = beta * jnp.sum(weight * apply_stencil(sbl.coef, w) ** 2)
        else:
            gain = node_extra[j]
        if last:
            return gain, inside, None, None
        new_extra = node_extra
        if criterion == "window":
            new_extra = node_extra - unit2 * beta * (kx @ w**2 @ ky)[cells[:, 0], cells[:, 1]]
        return gain, inside, new_cols, new_extra

    # Nodes of the current level: first move, offset from pos, score so far, state.
    first = jnp.full((1,), -1, jnp.int32)
    off = jnp.zeros((1, 2), jnp.int32)
    score = jnp.zeros((1,), dtype)
    node_cols, node_extra = cols[None], extra[None]
    for level in range(horizon):
        last = level == horizon - 1
        n = first.shape[0]
        c_off = off[:, None, :] + moves[None, :, :]  # (n, 4, 2)

        def per_node(nc, ne, prev, last=last):
            return jax.vmap(lambda k: child(nc, ne, prev, k, last))(jnp.arange(4))

        gain, inside, c_cols, c_extra = jax.vmap(per_node)(node_cols, node_extra, off)
        c_first = jnp.where(first[:, None] < 0, jnp.arange(4, dtype=jnp.int32)[None, :], first[:, None])
        c_score = jnp.where(inside, score[:, None] + gain, -jnp.inf)
        first, off, score = c_first.reshape(-1), c_off.reshape(-1, 2), c_score.reshape(-1)
        if not last:
            node_cols = c_cols.reshape((4 * n, r, nx, ny))
            node_extra = c_extra.reshape((4 * n, r))
            if 4 * n > beam:
                _, keep = jax.lax.top_k(score, beam)
                first, off, score = first[keep], off[keep], score[keep]
                node_cols, node_extra = node_cols[keep], node_extra[keep]
    mine = first[None, :] == jnp.arange(4, dtype=jnp.int32)[:, None]
    return jnp.max(jnp.where(mine, score[None, :], -jnp.inf), axis=1)


def team_tree(sbl, pos: jax.Array, shape, horizon: int, criterion: str, *, beam: int, window=None, floor=None):
    """The best joint plan of a team (:func:`gsljax.policies.team.joint_lookahead_policy`): ``(first, score)``,
    the first team step's moves ``(R,)`` of the best sequence of ``horizon`` team steps and its score (``-inf``
    when no sequence is feasible).

    A team step moves the robots in order (robot 0 first), each reading where it arrives, as
    :class:`gsljax.env.TeamEnv` does; a plan's score is the sum of its ``horizon·R`` readings' scores
    (:data:`CRITERIA`), each on the posterior after the plan's earlier readings (``γ`` fixed, exact). A move off the
    grid, through a wall of ``floor``, or into a cell another robot stands in (a later robot: where it stands now;
    an earlier one: where it has just moved) is never planned, so every plan can be executed as planned. The
    search goes robot by robot (``horizon·R`` levels of 4 children) and keeps the ``beam`` best partial plans per
    level (exhaustive while ``4^(horizon·R) ≤ beam``).

    Each partial plan carries the covariance columns of its readings only (``w_i = Σ_i e_{c_i}`` after the plan's
    earlier readings, with their ``β_i``): a later reading's column is ``Σ e_c − Σ_i β_i w_i (w_i)_c``, so a node
    costs ``horizon·R`` maps, not one per reachable cell.
    """
    nx, ny = shape
    n_robots = pos.shape[0]
    levels = horizon * n_robots
    offsets, table = _diamond_index(horizon)
    d = len(offsets)
    grid_max = jnp.array([nx - 1, ny - 1])
    cells = jnp.clip(pos[:, None, :] + jnp.asarray(offsets)[None], 0, grid_max).reshape(-1, 2)  # (R·d, 2)
    base = columns(sbl, cells)  # (R·d, nx, ny), normalised units
    moves, tau_m, dtype = jnp.asarray(MOVES), sbl.cell_precision, base.dtype
    if criterion == "window":
        kx, ky = window
        region = kx @ sbl.post.f_var @ ky  # Greedy's region uncertainty of every cell, measurement units
    elif criterion == "var_u":
        weight = source_belief(sbl.norm.u_mean, sbl.norm.u_var) * _ratio(sbl) ** 2
    elif criterion != "var_f":
        raise ValueError(f"criterion: must be one of {CRITERIA}, got {criterion!r}")
    closed = None if floor is None else closed_faces(floor)

    def child(node, r, k, level):
        """Move ``k`` of robot ``r`` from ``node``: its score, feasibility and the child node."""
        at, ws, bs, score, first = node
        here = at[r]
        target = here + moves[k]
        ok = jnp.all((target >= 0) & (target <= grid_max))
        if closed is not None:
            ok = ok & ~closed[k, here[0], here[1]]
        ok = ok & ~jnp.any(jnp.all(at == target, -1) & (jnp.arange(n_robots) != r))
        cell = jnp.clip(target, 0, grid_max)
        off = jnp.clip(cell - pos[r] + horizon, 0, 2 * horizon)
        j = r * d + table[off[0], off[1]]
        w = base[j] - jnp.einsum("l,l,lxy->xy", bs, ws[:, cell[0], cell[1]], ws)  # Σ e_c after the plan so far
        beta, _ = _beta(w, cell, tau_m)
        if criterion == "var_f":
            gain = beta * jnp.sum(w**2)
        elif criterion == "var_u":
            gain = beta * jnp.sum(weight * apply_stencil(sbl.coef, w) ** 2)
        else:  # the region's uncertainty before this reading: minus every earlier planned reading's drop
            drops = jnp.einsum("x,lxy,y->l", kx[cell[0]], ws**2, ky[cell[1]])
            gain = region[cell[0], cell[1]] - sbl.unit**2 * jnp.sum(bs * drops)
        node = (at.at[r].set(cell), ws.at[level].set(w), bs.at[level].set(beta),
                jnp.where(ok, score + gain, -jnp.inf), first if level >= n_robots else first.at[r].set(k))  # fmt: skip
        return node

    node = (pos[None], jnp.zeros((1, levels, nx, ny), dtype), jnp.zeros((1, levels), dtype), jnp.zeros((1,), dtype),
            jnp.zeros((1, n_robots), jnp.int32))  # fmt: skip
    for level in range(levels):
        r = level % n_robots
        kids = jax.vmap(lambda nd, r=r, lv=level: jax.vmap(lambda k: child(nd, r, k, lv))(jnp.arange(4)))(node)
        node = jax.tree.map(lambda x: x.reshape((-1, *x.shape[2:])), kids)
        if node[3].shape[0] > beam:
            keep = jax.lax.top_k(node[3], beam)[1]
            node = jax.tree.map(lambda x, keep=keep: x[keep], node)
    best = jnp.argmax(node[3])
    return node[4][best], node[3][best]
