"""Shared helpers for the benchmark scripts: timing (compile excluded, block_until_ready, best of N) and
the NumPy baselines' dense posterior."""

import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from gsljax import devices


def machine() -> str:
    import os

    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} cores, jax {jax.__version__}, {jax.devices()[0].platform}"


def time_jax(fn, *args, repeats: int = 5):
    """Returns (compile+first-call seconds, best steady-state seconds per call)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best


def random_steps(env, batch: int, steps: int, inside: bool = False):
    """Jitted ``run(state, key) -> (state, per-step sums)``: ``steps`` steps of ``jax.vmap(env.step)`` over
    ``batch`` environments with random moves, scanned in one program (each row's observation and reward are
    summed so that nothing is dead code); with several CPU devices each steps its share (``devices.vmap``).
    ``inside``: a move that would leave the grid is replaced by its opposite (episodes run to ``T_max``)."""
    from gsljax.policies import neighbours

    shape = env.config.scenario.shape

    @jax.jit
    def run(state, key):
        def body(s, k):
            k_a, k_s = jax.random.split(k)
            actions = jax.random.randint(k_a, (batch,), 0, 4)
            if inside:
                ok = jax.vmap(lambda p: neighbours(p, shape)[1])(s.pos)[jnp.arange(batch), actions]
                actions = jnp.where(ok, actions, actions ^ 1)  # +x <-> -x, +y <-> -y
            obs, s, r, *_ = devices.vmap(env.step)(jax.random.split(k_s, batch), s, actions)
            return s, r + obs.reshape(batch, -1).sum(-1)  # per row: no cross-device reduction per step

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    return run


def time_py(fn, n_items: int, budget_s: float = 3.0):
    """Seconds per item of a plain Python/NumPy loop over ``n_items`` items (stops early after budget)."""
    t0 = time.perf_counter()
    done = 0
    for i in range(n_items):
        fn(i)
        done += 1
        if time.perf_counter() - t0 > budget_s:
            break
    return (time.perf_counter() - t0) / done


def report(name: str, items_per_s: float, baseline_per_s: float, unit: str = "items/s", extra: str = ""):
    print(
        f"{name:<44} {items_per_s:>12.1f} {unit}   baseline {baseline_per_s:>10.1f} {unit}   "
        f"ratio {items_per_s / baseline_per_s:>7.1f}x {extra}"
    )


def dense_posterior(a, gamma, counts, sums, tau_s: float, tau_m: float):
    """The SBL model's Gaussian posterior in plain NumPy (the dense joint form, docs/model.md §5): ``A``
    ``(C, C)``, flat ``gamma``, ``counts``, ``sums`` ``(C,)`` -> ``(Σ_f, μ_f, E[u], Var(u))``. The benchmarks'
    baselines (one environment or mission at a time) share it."""
    d = gamma + 1.0 / tau_s
    sig = np.linalg.inv(a.T @ (a / d[:, None]) + tau_m * np.diag(counts))
    mu = sig @ (tau_m * sums)
    ratio = gamma / d
    u_mean = ratio * (a @ mu)
    u_var = gamma / (1 + tau_s * gamma) + ratio**2 * np.einsum("ij,jk,ik->i", a, sig, a)
    return sig, mu, u_mean, u_var


def gamma_update(gamma, u_mean, u_var, overrelax: float = 1.0):
    """The γ update of docs/model.md §5d in NumPy: ``E[u²]`` (EM), over-relaxed ``γ (E[u²]/γ)^ω`` with the
    extra factor kept within a hundredfold and the result at most ``GAMMA_MAX``
    (``gsljax.inverse.banded.gamma_update``)."""
    em = u_mean**2 + u_var
    if overrelax == 1.0:
        return em
    return np.minimum(em * np.clip((em / gamma) ** (overrelax - 1.0), 1e-2, 1e2), 1e3)


def refresh(a, gamma, counts, sums, tau_s: float, tau_m: float, post, cfg):
    """A γ refresh of the incremental route (docs/model.md §5d) in NumPy: from ``post`` (``dense_posterior``'s
    tuple for ``gamma``), ``cfg.refresh_iterations`` SBL iterations; returns ``(γ, the last posterior)``."""
    for i in range(cfg.refresh_iterations):
        if i:
            post = dense_posterior(a, gamma, counts, sums, tau_s, tau_m)
        gamma = gamma_update(gamma, post[2], post[3], cfg.overrelax)
    return gamma, post


def sparse_operator(wind, shape, **kwargs):
    """The operator ``A`` of ``forward.operator_coo(wind, shape, **kwargs)`` as a ``scipy.sparse`` CSR
    ``(C, C)`` matrix in flat order ``c = x * ny + y`` (the benchmarks' SciPy baselines)."""
    import scipy.sparse

    from gsljax.physics import forward

    rows, cols, vals = forward.operator_coo(wind, shape, **kwargs)
    c = shape[0] * shape[1]
    return scipy.sparse.csr_matrix((np.asarray(vals), (np.asarray(rows), np.asarray(cols))), shape=(c, c))


def banded_posterior(a, gamma, counts, sums, tau_s: float, tau_m: float, ny: int):
    """The same posterior as :func:`dense_posterior` by the banded form (docs/model.md §5b) with LAPACK: the
    careful SciPy yardstick of one SBL iteration. ``a`` is a ``scipy.sparse`` CSR ``(C, C)`` operator. ``Q``
    is factorised in band storage (``dpbtrf``, half-bandwidth ``2·ny``; ``μ_f`` by ``dpbtrs``); ``Σ_f`` is
    the factor's dense inverse (``dpotri``, level-3 BLAS: faster here than ``C`` banded solves, 2–3 ms, or a
    selected inversion in Python), of which only the lower triangle is formed, and ``diag(A Σ_f Aᵀ) =
    2·rowsum(A ∘ (A Σ_low)) − (A∘A) diag(Σ_f)``. Returns ``(Σ_f lower triangle, μ_f, E[u], Var(u))``."""
    from scipy.linalg import lapack

    c = a.shape[0]
    k = 2 * ny
    d = gamma + 1.0 / tau_s
    q = (a.T @ a.multiply((1.0 / d)[:, None])).toarray()
    q[np.diag_indices(c)] += tau_m * counts
    band = np.zeros((k + 1, c))  # LAPACK's lower band storage: band[j, i] = Q[i + j, i]
    for j in range(k + 1):
        band[j, : c - j] = np.diagonal(q, -j)
    chol, info = lapack.dpbtrf(band, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"dpbtrf: info {info}")
    mu = lapack.dpbtrs(chol, tau_m * sums, lower=1)[0]
    low = np.zeros((c, c))
    for j in range(k + 1):
        i = np.arange(c - j)
        low[i + j, i] = chol[j, : c - j]
    sig_low, info = lapack.dpotri(low, lower=1)  # lower triangle of Q⁻¹ (the upper one stays 0)
    if info != 0:
        raise np.linalg.LinAlgError(f"dpotri: info {info}")
    h = np.diagonal(sig_low)
    ad = a.toarray()
    asa = 2 * np.einsum("ij,ij->i", ad, a @ sig_low) - (ad * ad) @ h
    ratio = gamma / d
    u_mean = ratio * (a @ mu)
    u_var = gamma / (1 + tau_s * gamma) + ratio**2 * asa
    return sig_low, mu, u_mean, u_var
