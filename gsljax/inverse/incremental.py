"""The incremental SBL model: one measurement at a time, fixed shapes, branch-free (docs/model.md §5d).

``init`` -> ``update`` (or, inside jitted code, ``record_unchecked`` then ``recompute_unchecked``) ->
``posterior``. Between two γ refreshes each measurement is a Sherman-Morrison update of the last
factorisation; after a refresh the next posterior is a full factorisation (:mod:`gsljax.inverse.banded`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from gsljax.batching import where_apply
from gsljax.grid import check_cells, check_finite, flat_index, is_concrete
from gsljax.inverse.banded import (
    factor_posterior,
    gamma_update,
    learnt_tau_m,
    precision_diag,
    scale_range,
    sigma_column,
    source_marginals,
)
from gsljax.inverse.checks import check_measurement_scale, check_model, check_prior
from gsljax.inverse.config import RELATIVE_NOISE_MAX, Posterior, SBLConfig
from gsljax.inverse.sensor import (
    concentration_variance,
    innovation_moments,
    learnt_noise,
    rescale_moments,
    rescale_terms,
    tempered,
)
from gsljax.inverse.state import SBLState, blank
from gsljax.inverse.wind import basis_of
from gsljax.inverse.wind import step as wind_step
from gsljax.physics.forward import apply_stencil, stencil
from gsljax.physics.obstacles import Obstacles, check_obstacles


def _refactor(state: SBLState) -> SBLState:
    """The posterior by a full factorisation of the current ``Q``, which becomes the new base."""
    sums = state.sums / state.unit[..., None, None]
    if state.relative:
        tau = state.cell_precision
    else:
        tau = state.tau[..., None, None] if state.learn_tau_m else state.tau_m
    f_mean, f_var, u_mean, u_var, asa, p_inv, l = factor_posterior(
        state.coef, state.counts, sums, state.gamma, state.tau_s, tau
    )
    return state.replace(
        norm=Posterior(f_mean, f_var, u_mean, u_var, state.gamma),
        asa=asa,
        p_inv=p_inv,
        l=l,
        chain=jnp.zeros_like(state.chain),
        chain_len=jnp.zeros_like(state.chain_len),
    )


def _sherman_morrison(state: SBLState) -> SBLState:
    """Folds the pending measurement into the posterior as a rank-one update of ``Q`` (one scenario).

    With ``w = Σ_f e_c`` (from the base factors and the chain), ``β = τm / (1 + τm w_c)``:
    ``μ += β (o - μ_c) w``, ``Var(f) -= β w²``, ``diag(A Σ_f Aᵀ) -= β (A w)²``; ``s = √β w`` joins the chain.
    All in the normalised units; ``Var(f)`` and ``w_c`` are kept above their exact floor ``1/Q_cc``.
    """
    nx, ny = state.counts.shape[-2:]
    cx, cy = state.pending_cell[0], state.pending_cell[1]
    e = jax.nn.one_hot(cx * ny + cy, nx * ny, dtype=state.gamma.dtype).reshape(nx, ny)
    w = sigma_column(state.p_inv, state.l, e)
    w = w - jnp.einsum("k,kxy->xy", state.chain[:, cx, cy], state.chain)
    taus = state.cell_precision  # one scenario: a number, or per cell (§5k)
    q_diag = precision_diag(state.coef, state.counts, state.gamma, state.tau_s, taus)  # with this measurement
    tau = taus[cx, cy] if state.relative else taus
    # Before this measurement Q_cc was smaller by τm; w_c = Var(f_c) is at least its inverse (round-off
    # must not drive 1 + τm w_c to zero or below).
    w_c = jnp.maximum(w[cx, cy], 1.0 / (q_diag[cx, cy] - tau))
    beta = tau / (1.0 + tau * w_c)
    post = state.norm
    value = state.pending_value / state.unit
    f_mean = post.f_mean + beta * (value - post.f_mean[cx, cy]) * w
    aw = apply_stencil(state.coef, w)
    asa = state.asa - beta * aw**2
    u_mean, u_var = source_marginals(state.coef, f_mean, asa, state.gamma, state.tau_s)
    f_var = jnp.maximum(post.f_var - beta * w**2, 1.0 / q_diag)
    slot = jnp.minimum(state.chain_len, state.chain.shape[0] - 1)
    # Nothing pending: the same state (the factors are passed through untouched either way).
    on = state.pending
    keep = lambda new, old: jnp.where(on, new, old)  # noqa: E731
    return state.replace(
        norm=Posterior(
            keep(f_mean, post.f_mean),
            keep(f_var, post.f_var),
            keep(u_mean, post.u_mean),
            keep(u_var, post.u_var),
            state.gamma,
        ),
        asa=keep(asa, state.asa),
        chain=state.chain.at[slot].set(keep(jnp.sqrt(beta) * w, state.chain[slot])),
        chain_len=state.chain_len + on.astype(jnp.int32),
    )


def _fold(state: SBLState) -> SBLState:
    """The posterior after the pending measurement, by refactorisation or rank-one update (one scenario)."""
    full = state.pending & (state.stale | (state.chain_len >= state.chain.shape[0]))
    inc = _sherman_morrison(state)
    return where_apply(full, _refactor, (state,), inc, chunk=1 / 16)


def empty_for(wind, gamma, config: SBLConfig, shape, boundary, obstacles=None, scale=None) -> SBLState:
    """:func:`empty_unchecked` for the model's ``wind`` ``(..., 2)`` on grid ``shape`` with ``boundary`` and the
    ``obstacles`` (or ``None``): the stencil, the blocked cells and, with ``config.learn_wind``, the wind's basis
    (docs/model.md §5m). Traceable (the environment's reset, the mission's start)."""
    blocked = None if obstacles is None else obstacles.blocked
    operator = functools.partial(stencil, shape=shape, boundary=boundary, obstacles=obstacles)
    return empty_of(operator, wind, gamma, config, scale=scale, blocked=blocked)


def empty_of(operator, wind, gamma, config: SBLConfig, scale=None, blocked=None) -> SBLState:
    """:func:`empty_unchecked` for the stencil ``operator(wind)`` of any operator affine in the wind (the
    environment's with the truth's walls; :func:`empty_for`'s), with the wind's basis from it when
    ``config.learn_wind`` (:func:`gsljax.inverse.wind.basis_of`). Traceable."""
    coef = operator(wind)
    w_basis = basis_of(operator, coef.dtype) if config.learn_wind else None
    return empty_unchecked(coef, gamma, config, scale=scale, blocked=blocked, wind=wind, wind_basis=w_basis)


@functools.partial(jax.jit, static_argnames=("shape", "boundary", "config"))
def _init(wind, gamma, scale, shape, boundary, config, obstacles=None):
    # The prior's Q = Aᵀ D⁻¹ A is the worst-conditioned base (no measurement pins any cell); the first
    # update refactorises with its measurement in, as after a γ refresh.
    return _refactor(empty_for(wind, gamma, config, shape, boundary, obstacles, scale))


def init(
    wind,
    shape,
    *,
    config: SBLConfig = SBLConfig(),
    gamma=None,
    scale=None,
    boundary="dirichlet",
    obstacles: Obstacles | None = None,
) -> SBLState:
    """Starts the incremental inverse model with no measurements (the prior, ``γ = gamma0``).

    Args:
        wind: ``(..., 2)`` wind known to the model (with ``config.learn_wind`` the centre of its prior, then
            learnt: docs/model.md §5m; the posterior reports the wind it used).
        shape: grid ``(nx, ny)``.
        config: :class:`SBLConfig` (its τs, τm and ``prior_every`` travel in the state); its
            hyperparameters are in units of ``scale`` (docs/model.md §5f).
        gamma: optional ``(..., nx, ny)`` initial prior variances in the measurements' units (needs a
            fixed ``scale``).
        scale: the measurement unit: ``None`` (default) follows the data — the largest ``|o|`` so far,
            which makes the model free of the measurements' unit —, or a fixed ``> 0`` value (scalar or
            ``(...)``); the environment uses its scenarios' strongest source.
        boundary: as in :func:`gsljax.physics.forward.solve`.
        obstacles: walls and blocked cells inside the area (:class:`gsljax.physics.obstacles.Obstacles`,
            unbatched or with the wind's batch; docs/model.md §2): the model's operator has them, a blocked
            cell holds no source, and :func:`update` refuses a reading there.

    Returns:
        :class:`SBLState` with batch shape ``wind.shape[:-1]``.

    Example:
        >>> import jax.numpy as jnp
        >>> from gsljax import inverse
        >>> state = inverse.init(jnp.array([0.3, 0.0]), (5, 5))
        >>> state = inverse.update(state, jnp.array([2, 2]), 0.4)
        >>> inverse.posterior(state).f_mean.shape
        (5, 5)
    """
    w, shape, b = check_model(wind, shape, config, boundary)
    batch = w.shape[:-1]
    g, s = check_prior(gamma, scale, shape, w.dtype, batch)
    if g is None:
        g = jnp.full(batch + shape, config.gamma0, w.dtype)
    elif s is None:
        raise ValueError(
            "gamma: prior variances in the measurements' units need a fixed scale= (the data's own "
            "scale is not known before the first measurement)"
        )
    else:
        g = g / s[..., None, None] ** 2
    obs = None if obstacles is None else check_obstacles(obstacles, shape, b)
    return _init(w, g, s, shape, b, config, obs)


def record_unchecked(state: SBLState, cell: jax.Array, value: jax.Array, valid=True) -> SBLState:
    """Adds one measurement to ``N`` and ``b`` without recomputing the posterior (``post`` goes stale).

    Pair each call with one :func:`recompute_unchecked` (a second record before it makes the next
    posterior a full refactorisation); the environment uses the split to choose, per scenario, between
    a continuing and a freshly reset state before paying for one posterior. With ``auto_scale`` a value
    larger than any before raises ``scale`` to ``|o|``: the normalised means are divided by the growth
    (the variances, ``γ`` and the factors are unit-free and stay; docs/model.md §5f).
    """
    shape = state.counts.shape[-2:]
    valid = jnp.asarray(valid)
    onehot = jax.nn.one_hot(flat_index(cell, shape), shape[0] * shape[1], dtype=bool)
    hit = onehot.reshape(onehot.shape[:-1] + shape) & valid[..., None, None]
    value = jnp.asarray(value, state.sums.dtype)
    counts = state.counts + hit
    sums = state.sums + jnp.where(hit, value[..., None, None], 0.0)
    sumsq = state.sumsq + jnp.where(hit, value[..., None, None] ** 2, 0.0)
    n = state.n_updates + valid.astype(jnp.int32)
    cell = jnp.broadcast_to(jnp.asarray(cell, jnp.int32), state.pending_cell.shape)
    if state.auto_scale:
        # A value too small to be a unit (below scale_range's, ~7e-16 in float32) does not set one.
        big = valid & (jnp.abs(value) >= scale_range(state.gamma.dtype)[0])
        scale = jnp.where(big, jnp.maximum(state.scale, jnp.abs(value)), state.scale)
        old = state.unit
        state = state.replace(scale=scale)
        shrink = (old / state.unit)[..., None, None]
        state = state.replace(
            norm=state.norm.replace(f_mean=state.norm.f_mean * shrink, u_mean=state.norm.u_mean * shrink)
        )
        if state.relative:
            # θ · x in the new unit, a variance (each θ_k and its moments by their powers of the unit); the
            # cells' precisions 1/(1/τ + rel_var) are not unit-free then, so the factors are stale when the unit
            # grows (§5k).
            grew = state.unit != old
            shrink0 = shrink[..., 0, 0]
            state = state.replace(
                rel_var=state.rel_var * shrink**2,
                noise=rescale_terms(state.noise, shrink0),
                innovations=rescale_moments(state.innovations, shrink0),
                stale=state.stale | grew,
            )
    if state.learns_noise:
        # The reading against the prediction of the posterior before it (its mean in the unit it now has, its
        # variance as the posterior held it; §5k). Not the first reading: only the prior predicts it, which knows
        # nothing of the data's unit.
        pick = lambda m: jnp.sum(jnp.where(hit, m, 0.0), (-2, -1))  # noqa: E731
        o = value / state.unit
        f_c, h_c = pick(state.norm.f_mean), pick(state.norm.f_var)
        mom = innovation_moments(f_c, h_c, o, state.tau_m, state.noise)
        seen = valid & (state.n_updates > 0)
        state = state.replace(innovations=state.innovations + jnp.where(seen[..., None], mom, 0.0))
    return state.replace(
        counts=counts,
        sums=sums,
        sumsq=sumsq,
        n_updates=n,
        stale=state.stale | (state.pending & valid),
        pending_cell=jnp.where(valid[..., None], cell, state.pending_cell),
        pending_value=jnp.where(valid, value, state.pending_value),
        pending=state.pending | valid,
    )


def recompute_unchecked(state: SBLState, *, full: bool = False) -> SBLState:
    """Folds the recorded measurement into the Gaussian posterior; then the γ update where due.

    A scenario with nothing recorded is returned unchanged. ``γ`` is refreshed on every
    ``prior_every``-th measurement (3 by default; paper Sec. V-B: once every 5 steps; ``refresh_iterations``
    SBL iterations, the update over-relaxed by ``overrelax``, docs/model.md §5d), after its posterior, which
    makes the next posterior a full refactorisation. Per scenario exactly one of the two posterior
    routes runs under ``vmap`` (see :mod:`gsljax.batching`). ``full=True`` (static) says every scenario
    needs the factorisation (a new episode's first measurement): it runs directly, without the choice.
    """
    if state.n_updates.ndim:
        return jax.vmap(functools.partial(recompute_unchecked, full=full))(state)
    # Without a pending measurement _fold returns the state as it was (no tree-wide select over the
    # factors, which would copy them on every step).
    new = _refactor(state) if full else _fold(state)
    due = state.pending & (state.n_updates % state.prior_every == 0)
    if state.refresh_iterations > 1:
        # §5d: a refresh runs refresh_iterations SBL iterations — the posterior of each refreshed γ (and τ) and
        # the update from it; the step's posterior is the last of them. Under vmap only the scenarios due pay.
        def more(st):
            for _ in range(st.refresh_iterations - 1):
                gamma, tau, rel_var, noise = _em(st)
                st = _refactor(st.replace(gamma=gamma, tau=tau, rel_var=rel_var, noise=noise))
            return st

        new = where_apply(due, more, (new,), new, chunk=1 / 16)
    gamma, tau, rel_var, noise = _em(new)
    gamma, tau = jnp.where(due, gamma, state.gamma), jnp.where(due, tau, state.tau)
    if state.relative:
        rel_var, noise = jnp.where(due, rel_var, new.rel_var), jnp.where(due[..., None], noise, new.noise)
    new = new.replace(
        gamma=gamma,
        tau=tau,
        rel_var=rel_var,
        noise=noise,
        norm=new.norm.replace(gamma=gamma),
        stale=jnp.where(state.pending, due, state.stale),
        pending=jnp.zeros_like(state.pending),
    )
    if not state.learn_wind:
        return new
    # §5m: the wind's step at the refreshed γ, on the readings so far; its new stencil makes the next
    # posterior a full factorisation. Under vmap only the scenarios due pay.
    n = state.n_updates
    due_wind = state.pending & (n >= state.wind_start) & (n % state.wind_every == 0)
    tau = new.cell_precision
    args = (new.coef, new.wind_basis, new.wind, new.told_wind, new.wind_precision, new.counts)
    args = args + (new.sums / new.unit, new.sumsq / new.unit**2, new.gamma, tau)
    fn = functools.partial(wind_step, tau_s=new.wind_tau_s)
    wind, coef = where_apply(due_wind, fn, args, (new.wind, new.coef), chunk=1 / 16)
    return new.replace(wind=wind, coef=coef, stale=new.stale | due_wind)


def _em(state: SBLState):
    """``(γ, τ, rel_var, noise)`` of the SBL iteration's update from the state's latest posterior: ``γ <- E[u²]``
    (over-relaxed by ``overrelax``, :func:`gsljax.inverse.banded.gamma_update`); with ``learn_tau_m`` the
    precision's EM update beside it (§5h), else the state's own ``τ``; with a shot or relative noise the variance
    it adds where the posterior's ``f̂`` is (§5k), else the state's own (zeros); with learnt noise terms ``θ``
    fitted to the innovations first."""
    post = state.norm
    gamma = gamma_update(state.gamma, post.u_mean, post.u_var, state.overrelax)
    gamma = jnp.where(state.blocked, 0.0, gamma)  # a blocked cell's γ stays 0 exactly (its update: the floor)
    noise, rel_var = state.noise, state.rel_var
    if state.learns_noise:
        noise = learnt_noise(state.innovations, state.told_noise, state.learnt_terms, RELATIVE_NOISE_MAX)
    if state.relative:
        rel_var = concentration_variance(
            post.f_mean, tempered(noise, state.learnt_terms, state.noise_temper)[..., None, None, :]
        )
    if not state.learn_tau_m:
        return gamma, state.tau, rel_var, noise
    u = state.unit
    tau = learnt_tau_m(state.counts, state.sums / u, state.sumsq / u**2, post.f_mean, post.f_var, state.tau_m)
    return gamma, tau, rel_var, noise


def update_unchecked(state: SBLState, cell: jax.Array, value: jax.Array, valid=True) -> SBLState:
    """:func:`update` without input validation, for use inside jitted code (the environment)."""
    return recompute_unchecked(record_unchecked(state, cell, value, valid))


def empty_unchecked(
    coef: jax.Array, gamma: jax.Array, config: SBLConfig, scale=None, blocked=None, wind=None, wind_basis=None
) -> SBLState:
    """An :class:`SBLState` with no measurements for stencil ``coef`` ``(..., 5, nx, ny)``.

    ``gamma`` is in units of ``scale²`` (a fixed unit, or ``None`` to follow the data; see :func:`init`);
    ``blocked``: the cells the obstacles of ``coef`` block (``None``: none); ``wind``: ``coef``'s wind (reported;
    with ``config.learn_wind`` the told one, needed with ``wind_basis``, :func:`gsljax.inverse.wind.basis`).
    Its ``post`` is all zeros (not yet computed): record measurements, then :func:`recompute_unchecked`
    (a full factorisation).
    """
    return blank(coef, gamma, config, stale=True, scale=scale, blocked=blocked, wind=wind, wind_basis=wind_basis)


_update_jit = jax.jit(update_unchecked)


def update(state: SBLState, cell, value, valid=True) -> SBLState:
    """Adds one measurement and recomputes the Gaussian posterior with the current ``γ``.

    On every ``prior_every``-th measurement the prior variances are refreshed, ``γ <- E[u²]``, after the
    posterior is computed (so the returned posterior used the old ``γ`` and the next one uses the new).
    Fixed shapes and branch-free: vmappable and usable inside ``jax.jit``/``lax.scan``. Between γ
    refreshes the posterior is a Sherman-Morrison update of the last factorisation (exact, about a tenth
    of a refactorisation's cost); under ``vmap`` only the scenarios due for a refactorisation pay for one.

    Args:
        state: an :class:`SBLState` from :func:`init` or :func:`update`.
        cell: ``(..., 2)`` integer cell ``(x, y)`` of the measurement.
        value: ``(...)`` measured concentration.
        valid: ``(...)`` booleans; ``False`` leaves that scenario's state unchanged.

    Returns:
        The new :class:`SBLState`.
    """
    shape = state.counts.shape[-2:]
    cell = check_cells("cell", cell, shape)
    value = jnp.asarray(value)
    check_finite("value", value)
    if is_concrete(state.blocked):
        hit = jax.nn.one_hot(flat_index(cell, shape), shape[0] * shape[1], dtype=bool).reshape(cell.shape[:-1] + shape)
        if bool(jnp.any(state.blocked & hit & jnp.asarray(valid)[..., None, None])):
            raise ValueError(
                f"cell: a reading in a blocked cell {cell.tolist()} (an obstacle: no gas and no sensor there, "
                "docs/model.md §2)"
            )
    # Too large a value is refused; a tiny one is not (it sets no unit; a reading of ~0 is legitimate).
    check_measurement_scale("value", jnp.abs(value) * jnp.asarray(valid), state.gamma.dtype, lower=False)
    return _update_jit(state, cell, value, valid)


def posterior(state: SBLState) -> Posterior:
    """The latest Gaussian posterior of an :class:`SBLState` (``f̂``, ``h``, ``û``, ``Var(u)``, ``γ``)."""
    return state.post
