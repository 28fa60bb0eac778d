"""JAX's persistent compilation cache for the command-line tools (a second run skips XLA's compiles).

The CLIs (``python -m gsljax``, ``gsljax.train``, ``gsljax.evaluate``, ``gsljax.plots``) call
:func:`enable` before they compile anything. The cache lives in ``$XDG_CACHE_HOME/gsljax/xla``
(``~/.cache/gsljax/xla`` by default); ``GSLJAX_CACHE_DIR=/some/dir`` moves it and ``GSLJAX_CACHE_DIR=off``
disables it. A cache directory already set for JAX (``JAX_COMPILATION_CACHE_DIR`` or
``jax.config.update("jax_compilation_cache_dir", ...)``) is left as it is. Library code never turns it on
by itself: call :func:`enable` in your own scripts to get the same speed-up.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV_VAR = "GSLJAX_CACHE_DIR"
_OFF = ("", "0", "off", "none", "false", "no")
# Every program is cached (XLA's default skips those compiling in under 1 s; ours take 0.05-30 s here, and
# a second `gsljax.evaluate` run measured 16.6 s with a 0.3 s threshold, 15.4 s with none).
MIN_COMPILE_SECS = 0.0


def default_dir() -> Path:
    """``$XDG_CACHE_HOME/gsljax/xla``, or ``~/.cache/gsljax/xla``."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "gsljax" / "xla"


def enable() -> Path | None:
    """Turns on the persistent compilation cache; returns its directory (``None`` when disabled).

    Raises:
        ValueError: ``GSLJAX_CACHE_DIR`` names a path that cannot be made a directory.
    """
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        return Path(current)
    value = os.environ.get(ENV_VAR)
    if value is not None and value.strip().lower() in _OFF:
        return None
    path = Path(value).expanduser() if value else default_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"${ENV_VAR}: cannot use {path} as the compilation cache ({err.strerror})") from None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECS)
    return path
