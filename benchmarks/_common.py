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
