"""Start-up cost a user sees: ``import gsljax``, and the CLIs' first (cold) and second (warm) run.

Each command runs in a fresh ``python`` process with its own empty persistent compilation cache
(``GSLJAX_CACHE_DIR`` set to a new temporary directory): the first run compiles and fills the cache, the
second finds its programs there. ``--no-cache`` runs the same with the cache disabled (``GSLJAX_CACHE_DIR=off``),
the baseline of what a second run cost before the CLIs used the cache.
"""

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

from _common import machine

COMMANDS = {
    "python -m gsljax": [sys.executable, "-m", "gsljax"],
    "python -m gsljax.evaluate --policy greedy --episodes 100": [
        sys.executable, "-m", "gsljax.evaluate", "--policy", "greedy", "--episodes", "100", "--quiet", "--no-figures",
    ],
    "python -m gsljax.evaluate --policy greedy --episodes 100 --emd-solver dual": [
        sys.executable, "-m", "gsljax.evaluate", "--policy", "greedy", "--episodes", "100", "--quiet", "--no-figures",
        "--emd-solver", "dual",
    ],
}  # fmt: skip


def wall(cmd, env, cwd) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, cwd=cwd, check=True, capture_output=True)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="runs of `import gsljax`")
    ap.add_argument("--no-cache", action="store_true", help="also time the second runs with the cache disabled")
    args = ap.parse_args()
    print("machine:", machine())
    base = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "GSLJAX_", "XLA_FLAGS"))}
    work = tempfile.mkdtemp(prefix="gsljax-cold-")
    try:
        imports = [wall([sys.executable, "-c", "import gsljax"], base, work) for _ in range(args.repeats)]
        print(f"import gsljax: {statistics.median(imports):.2f} s (median of {args.repeats}; min {min(imports):.2f})")
        for name, cmd in COMMANDS.items():
            env = {**base, "GSLJAX_CACHE_DIR": tempfile.mkdtemp(dir=work)}
            cold, warm = wall(cmd, env, work), wall(cmd, env, work)
            line = f"{name}: cold {cold:.1f} s, warm {warm:.1f} s ({cold / warm:.1f}x faster)"
            if args.no_cache:
                off = {**base, "GSLJAX_CACHE_DIR": "off"}
                line += f"; without the cache a second run takes {wall(cmd, off, work):.1f} s"
            print(line)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
