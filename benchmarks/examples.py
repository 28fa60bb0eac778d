"""The examples a user runs first: each Python block of README.md and docs/*.md in a fresh process, cold (an empty
cache directory, as on a new machine) then warm (the same directory again), wall and CPU seconds.

    python benchmarks/examples.py                # README.md's blocks
    python benchmarks/examples.py --docs         # and every guide's in docs/
    python benchmarks/examples.py --no-cache     # the same with GSLJAX_CACHE_DIR=off (what the cache saves)

The baseline of the same run is the cache turned off: the warm run's saving is the cache's. Each block runs as
``python -c CODE`` in a new temporary ``XDG_CACHE_HOME`` shared by its cold and warm runs, so nothing from an
earlier run (or another block) is reused.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def blocks(path: Path) -> list[str]:
    """The ```python blocks of a Markdown file, in order."""
    return re.findall(r"```python\n(.*?)```", path.read_text(), re.S)


def run(code: str, cache_home: str, cache: bool) -> tuple[float, float]:
    """``(wall, cpu)`` seconds of ``code`` in a fresh Python process whose caches live in ``cache_home``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "GSLJAX_"))}
    env["XDG_CACHE_HOME"] = cache_home
    if not cache:
        env["GSLJAX_CACHE_DIR"] = "off"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gsljax-example-cwd-") as cwd:  # not the cache home: it holds gsljax/
        out = subprocess.run([sys.executable, "-c", code], env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if out.returncode:
        raise SystemExit(f"an example failed:\n{code}\n{out.stderr[-2000:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--docs", action="store_true", help="also the guides' blocks (docs/*.md)")
    ap.add_argument("--no-cache", action="store_true", help="GSLJAX_CACHE_DIR=off for both runs")
    args = ap.parse_args(argv)
    files = [ROOT / "README.md"] + (sorted((ROOT / "docs").glob("*.md")) if args.docs else [])
    print(f"cache {'off' if args.no_cache else 'on (default)'}; seconds, wall / CPU")
    print(f"{'example':<28} {'cold wall':>9} {'cold cpu':>9} {'warm wall':>9} {'warm cpu':>9}")
    for path in files:
        for i, code in enumerate(blocks(path)):
            with tempfile.TemporaryDirectory(prefix="gsljax-example-") as home:
                cold = run(code, home, not args.no_cache)
                warm = run(code, home, not args.no_cache)
            name = f"{path.relative_to(ROOT)} #{i + 1}"
            print(f"{name:<28} {cold[0]:9.1f} {cold[1]:9.1f} {warm[0]:9.1f} {warm[1]:9.1f}", flush=True)


if __name__ == "__main__":
    main()
