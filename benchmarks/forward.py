"""Forward-model throughput: batched banded solve vs scipy.sparse.linalg.spsolve per scenario."""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse.linalg as spla

from _common import machine, report, sparse_operator, time_jax, time_py
from gsljax.physics import forward, obstacles


def _building(shape) -> obstacles.Obstacles:
    """Rooms: a wall across the middle of each axis with two doors each, and a 2 x 2 blocked block."""
    nx, ny = shape
    wx = np.zeros((nx - 1, ny), bool)
    wy = np.zeros((nx, ny - 1), bool)
    wx[nx // 2 - 1, :] = True
    wx[nx // 2 - 1, [ny // 4, 3 * ny // 4]] = False
    wy[:, ny // 2 - 1] = True
    wy[[nx // 4, 3 * nx // 4], ny // 2 - 1] = False
    blocked = np.zeros(shape, bool)
    blocked[2:4, 2:4] = True
    return obstacles.check_obstacles(obstacles.Obstacles(jnp.asarray(blocked), jnp.asarray(wx), jnp.asarray(wy)), shape)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--grids", type=int, nargs="+", default=[14, 20])
    args = ap.parse_args()
    print("machine:", machine())
    rng = np.random.default_rng(0)
    for n in args.grids:
        u = jnp.asarray(rng.uniform(0, 1, (args.batch, n, n)) * (rng.uniform(size=(args.batch, n, n)) < 0.03))
        w = jnp.asarray(rng.uniform(-1, 1, (args.batch, 2)))
        solve = jax.jit(forward.solve)
        comp, t = time_jax(solve, u, w)
        mats = [sparse_operator(np.asarray(w[i]), (n, n)) for i in range(64)]
        un = np.asarray(u)
        base = time_py(lambda i, mats=mats, un=un: spla.spsolve(mats[i % 64], un[i % 64].ravel()), 200)
        report(
            f"forward.solve {n}x{n} batch {args.batch}", args.batch / t, 1 / base, "solves/s", f"(compile {comp:.2f}s)"
        )
        # The same batch in a building (walls with doors, a blocked block), its cost against the open area's.
        obs = _building((n, n))
        u_obs = jnp.where(obs.blocked, 0.0, u)
        comp_o, t_o = time_jax(jax.jit(lambda u, w, obs=obs: forward.solve(u, w, obstacles=obs)), u_obs, w)
        mats_o = [sparse_operator(np.asarray(w[i]), (n, n), obstacles=obs) for i in range(64)]
        uo = np.asarray(u_obs)
        base_o = time_py(lambda i, mats=mats_o, un=uo: spla.spsolve(mats[i % 64], un[i % 64].ravel()), 200)
        report(
            f"forward.solve {n}x{n} batch {args.batch}, walls and blocked cells", args.batch / t_o, 1 / base_o,
            "solves/s", f"({t_o / t:.2f}x the open area's time; compile {comp_o:.2f}s)",
        )  # fmt: skip
    # One big grid, after compilation.
    n = 200
    u = jnp.zeros((n, n)).at[100, 80].set(1.0)
    comp, t = time_jax(jax.jit(forward.solve), u, jnp.array([0.5, -0.5]), repeats=3)
    from time import perf_counter

    a = sparse_operator(np.array([0.5, -0.5]), (n, n))
    t0 = perf_counter()
    spla.spsolve(a, np.asarray(u).ravel())
    base = perf_counter() - t0
    report("forward.solve 200x200 single", 1 / t, 1 / base, "solves/s", f"({t * 1e3:.0f} ms; compile {comp:.1f}s)")


if __name__ == "__main__":
    main()
