"""The wind learnt from the readings by the evidence (docs/model.md §5m).

The model's wind ``v`` (cells per unit time: the wind over the diffusivity, ``v = w·h/K``, so a wrong diffusivity is
a wrong wind speed to the model and the source rates absorb the rest) has a Gaussian prior around the told wind
``v₀``: along the told direction a standard deviation ``wind_speed_sd · |v₀|``, across it ``|v₀| ·
wind_direction_sd`` (in radians), both with an isotropic ``wind_sd`` added in quadrature (the whole prior when
nothing is told: ``v₀ = 0``). The SBL model's evidence ``log p(o | γ, v)`` (:mod:`gsljax.inverse.evidence`) and the
prior make ``v``'s log posterior; :func:`step` moves ``v`` towards its maximum at fixed ``γ`` by one Newton step of
a quadratic fitted to six evidences around ``v`` (probes ``PROBE`` apart; the stencil is affine in ``v``, so each
is ``coef + Δv · basis``), within a trust region of ``RADIUS`` and along the gradient where the fit is not concave.
Alternating with the γ updates this is coordinate ascent on the joint log posterior of ``(γ, v)``.

Measured (docs/model.md §5m, benchmarks/RESULTS.md "Learnt wind"): on Greedy's 300 held-out episodes the told wind
30° off costs 1.17× the matched world's ``E_source`` learnt, 1.66× told; 15° off 1.07× (1.16×); the diffusivity
×/÷ 1.52 1.19× (1.39×); the matched world +0.32 ± 0.12. The evidence takes its own PDE-residual precision
(``SBLConfig.wind_tau_s``): at the posterior's it leans to a faster wind.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from gsljax.grid import MAX_WIND
from gsljax.inverse.evidence import normalised_unchecked
from gsljax.physics.forward import stencil

# The probes' spacing of the local fit (cells per unit time) and the largest step (the trust region's radius).
PROBE = 0.1
RADIUS = 0.3
# The learnt wind's components stay within this, so every probe stays within MAX_WIND (the central scheme's
# monotone range).
LEARNT_MAX = 0.98 * MAX_WIND - PROBE
# The probes around v in units of PROBE: the centre, ±x, ±y and the diagonal, which fix a quadratic in 2-D.
_PROBES = ((0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0), (1.0, 1.0))


def basis(shape, boundary, obstacles=None, dtype=jnp.float32) -> jax.Array:
    """``(..., 2, 5, nx, ny)`` the stencil's derivatives along ``vx`` and ``vy``
    (:func:`gsljax.physics.forward.stencil`; exact: the stencil is affine in the wind, walls included), so the
    stencil of ``v + Δv`` is ``coef + Δv · basis``. Batched like ``obstacles``."""
    return basis_of(lambda w: stencil(w, shape, boundary, obstacles=obstacles), dtype)


def basis_of(operator, dtype=jnp.float32) -> jax.Array:
    """:func:`basis` of any stencil ``operator(wind)`` affine in the wind ``(2,)`` (e.g. one with traced walls):
    its differences at the unit winds from the zero wind's."""
    c0 = operator(jnp.zeros(2, dtype))
    dx = operator(jnp.array([1.0, 0.0], dtype)) - c0
    dy = operator(jnp.array([0.0, 1.0], dtype)) - c0
    return jnp.stack([dx, dy], -4)


def moved(coef, wind_basis, delta) -> jax.Array:
    """The stencil ``coef`` ``(..., 5, nx, ny)`` of a wind moved by ``delta`` ``(..., 2)``."""
    return coef + jnp.einsum("...j,...jkxy->...kxy", delta, wind_basis)


def prior_precision(told, direction_sd: float, speed_sd: float, sd: float) -> jax.Array:
    """``(..., 2, 2)`` the precision of the told wind ``told`` ``(..., 2)``'s prior (the module's covariance):
    ``direction_sd`` degrees across the told direction, ``speed_sd`` of the told speed along it, ``sd`` cells per
    unit time in every direction."""
    told = jnp.asarray(told)
    speed = jnp.linalg.norm(told, axis=-1)
    x_axis = jnp.broadcast_to(jnp.array([1.0, 0.0], told.dtype), told.shape)
    along = jnp.where(speed[..., None] > 0, told / jnp.where(speed > 0, speed, 1.0)[..., None], x_axis)
    across = jnp.stack([-along[..., 1], along[..., 0]], -1)
    var_along = (speed * speed_sd) ** 2 + sd**2
    var_across = (speed * math.radians(direction_sd)) ** 2 + sd**2
    outer = lambda a: a[..., :, None] * a[..., None, :]  # noqa: E731
    return outer(along) / var_along[..., None, None] + outer(across) / var_across[..., None, None]


def step(coef, wind_basis, wind, told, precision, counts, sums, sumsq, gamma, tau, *, tau_s: float):
    """``(wind, coef)`` after one step of the wind towards its most probable value at ``γ`` (the module's
    Newton step), the evidence with the PDE residual's precision ``tau_s`` (the models pass
    ``SBLConfig.wind_tau_s``). All normalised as the incremental model holds them: ``coef`` ``(..., 5, nx, ny)``,
    ``wind_basis`` :func:`basis`'s, ``wind`` / ``told`` ``(..., 2)``, ``precision`` ``(..., 2, 2)``
    (:func:`prior_precision`), ``counts`` / ``sums`` / ``sumsq`` / ``gamma`` ``(..., nx, ny)``, ``tau`` a number or
    ``(..., nx, ny)``. The cost: six evidences, each the forward elimination of ``Q`` and of ``A``."""
    probes = jnp.asarray(_PROBES, coef.dtype) * PROBE  # (6, 2)
    cand = coef[..., None, :, :, :] + jnp.einsum("pj,...jkxy->...pkxy", probes, wind_basis)
    per_cell = lambda a: a[..., None, :, :]  # noqa: E731
    tau = jnp.asarray(tau, coef.dtype)
    tau = per_cell(tau) if tau.ndim >= 2 else tau
    e = normalised_unchecked(cand, per_cell(counts), per_cell(sums), per_cell(sumsq), per_cell(gamma), tau_s, tau)
    e0, ex, e_x, ey, e_y, exy = (e[..., k] for k in range(6))
    h = PROBE
    grad = jnp.stack([(ex - e_x) / (2 * h), (ey - e_y) / (2 * h)], -1)
    hxx, hyy = (ex - 2 * e0 + e_x) / h**2, (ey - 2 * e0 + e_y) / h**2
    hxy = (exy - ex - ey + e0) / h**2
    hess = jnp.stack([jnp.stack([hxx, hxy], -1), jnp.stack([hxy, hyy], -1)], -2)
    # The prior's: a Gaussian's gradient and (constant) curvature.
    grad = grad - jnp.einsum("...ij,...j->...i", precision, wind - told)
    hess = hess - precision
    det = hess[..., 0, 0] * hess[..., 1, 1] - hess[..., 0, 1] ** 2
    concave = (hess[..., 0, 0] < 0) & (det > 0)
    # −H⁻¹ g by the 2 × 2 inverse's formula (no LAPACK call inside the environment's loops, gsljax.linalg).
    det_safe = jnp.where(concave, det, 1.0)
    newton = -jnp.stack(
        [hess[..., 1, 1] * grad[..., 0] - hess[..., 0, 1] * grad[..., 1],
         hess[..., 0, 0] * grad[..., 1] - hess[..., 0, 1] * grad[..., 0]], -1
    ) / det_safe[..., None]  # fmt: skip
    g_norm = jnp.linalg.norm(grad, axis=-1, keepdims=True)
    uphill = grad / jnp.maximum(g_norm, jnp.finfo(coef.dtype).tiny) * RADIUS
    delta = jnp.where(concave[..., None], newton, uphill)
    d_norm = jnp.linalg.norm(delta, axis=-1, keepdims=True)
    delta = delta * jnp.minimum(1.0, RADIUS / jnp.maximum(d_norm, jnp.finfo(coef.dtype).tiny))
    # Not finite (a degenerate fit): no step.
    delta = jnp.where(jnp.all(jnp.isfinite(delta), -1, keepdims=True), delta, 0.0)
    new = jnp.clip(wind + delta, -LEARNT_MAX, LEARNT_MAX)
    return new, moved(coef, wind_basis, new - wind)
