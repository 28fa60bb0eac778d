"""Start-up speed: JAX's persistent compilation cache and a store of exported programs.

**On by default.** ``import gsljax`` turns on JAX's persistent compilation cache
(:func:`enable_compilation_cache`), so a second process that builds the same programs — the README's examples, a
script run again, a test — skips XLA's compiles. The cache lives in ``$XDG_CACHE_HOME/gsljax/xla``
(``~/.cache/gsljax/xla`` by default); ``GSLJAX_CACHE_DIR=/some/dir`` moves it and ``GSLJAX_CACHE_DIR=off``
turns it off (set it before importing gsljax). A cache directory already set for JAX (``JAX_COMPILATION_CACHE_DIR``
or ``jax.config.update("jax_compilation_cache_dir", ...)`` before the import) is left as it is, and so is JAX's
threshold then. gsljax caches every program it compiles (``MIN_COMPILE_SECS``); a directory that cannot be made
is a warning at import, never an error. Delete the directory to drop everything cached.

XLA's cache skips the compile, not the tracing and lowering before it (and not the imports that tracing
needs, OTT's ~1.2 s among them). So the CLIs (``python -m gsljax``, ``gsljax.train``, ``gsljax.evaluate``,
``gsljax.plots``) also call :func:`enable`, which adds the program store: their big programs go through
:func:`program`, and the first run stores each exported by :mod:`jax.export` (StableHLO, in
``<cache>/gsljax-programs``) so that later runs load it instead of tracing. A stored program is keyed by its
name, its static settings, its arguments' shapes, dtypes and placement, the installed versions of JAX,
jaxlib, OTT, Flax, optax and chex, JAX's precision flags and a digest of gsljax's own source, so a change
to any of them traces afresh.
"""

from __future__ import annotations

import functools
import hashlib
import os
import sys
import warnings
from collections.abc import Callable
from pathlib import Path

ENV_VAR = "GSLJAX_CACHE_DIR"
_OFF = ("", "0", "off", "none", "false", "no")
# Every program is cached (XLA's default skips those compiling in under 1 s; ours take 0.05-30 s here, and
# a second `gsljax.evaluation.evaluate` run measured 16.6 s with a 0.3 s threshold, 15.4 s with none).
MIN_COMPILE_SECS = 0.0
PROGRAMS = "gsljax-programs"  # beside XLA's entries (JAX's cache only reads its own `*-cache` files)
_state = {"programs": None}


def default_dir() -> Path:
    """``$XDG_CACHE_HOME/gsljax/xla``, or ``~/.cache/gsljax/xla``."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "gsljax" / "xla"


def enable_compilation_cache(strict: bool = False) -> Path | None:
    """Turns on JAX's persistent compilation cache in the gsljax cache directory; returns it (``None`` when
    ``GSLJAX_CACHE_DIR`` turns it off). A directory already set for JAX is used as it is.

    Args:
        strict: raise on a directory that cannot be made (the CLIs), rather than warn and run without (import).

    Raises:
        ValueError: with ``strict``, ``GSLJAX_CACHE_DIR`` names a path that cannot be made a directory.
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
        msg = f"${ENV_VAR}: cannot use {path} as the compilation cache ({err.strerror})"
        if strict:
            raise ValueError(msg) from None
        warnings.warn(f"{msg}; running without it ({ENV_VAR}=off silences this)", stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECS)
    return path


def enable() -> Path | None:
    """Turns on the persistent compilation cache and the program store (the CLIs); returns the cache's
    directory (``None`` when disabled).

    Raises:
        ValueError: ``GSLJAX_CACHE_DIR`` names a path that cannot be made a directory.
    """
    path = enable_compilation_cache(strict=True)
    if path is None:
        return None
    _state["programs"] = path / PROGRAMS
    return path


def disable_programs() -> None:
    """Stops :func:`program` storing or loading exported programs (XLA's cache is left as it is)."""
    _state["programs"] = None


def program(name: str, fn: Callable, static=None) -> Callable:
    """``jax.jit(fn)``, or — once :func:`enable` has run and ``static`` is given — the same program stored
    exported, so that a later process runs it without tracing ``fn``.

    Args:
        name: a name for the stored file.
        fn: a function of arrays, or of tuples/lists/dicts of arrays (no custom pytree nodes, as arguments
            or results), traceable by ``jax.jit``.
        static: everything else ``fn``'s program depends on, as a value whose ``repr`` says it all (configs,
            sizes); ``None``: never store (a function this module cannot describe, e.g. a user's policy).

    Returns:
        a callable with ``fn``'s signature; it compiles (or loads) once per shape of its arguments.
    """
    import jax

    jitted = jax.jit(fn)
    if static is None:
        return jitted
    return _Stored(name, jitted, repr(static))


class _Stored:
    def __init__(self, name, jitted, static):
        self.name, self.jitted, self.static = name, jitted, static
        self.calls = {}

    def __call__(self, *args):
        root = _state["programs"]
        if root is None:
            return self.jitted(*args)
        sig = _signature(args)
        call = self.calls.get(sig)
        if call is None:
            call = self.calls[sig] = self._load(root, sig, args)
        return call(*args)

    def _load(self, root: Path, sig: str, args):
        import jax

        key = hashlib.sha256("\n".join((self.name, self.static, sig, _environment())).encode()).hexdigest()
        path = root / f"{self.name}-{key[:32]}.jaxexport"
        if path.exists():
            try:
                return jax.jit(jax.export.deserialize(bytearray(path.read_bytes())).call)
            except Exception:  # noqa: BLE001 - a truncated or foreign file: export afresh below
                pass
        try:
            exported = jax.export.export(self.jitted)(*args)
            blob = exported.serialize()
        except Exception as err:  # noqa: BLE001 - not exportable here (e.g. a custom call): plain jit
            print(f"note: gsljax.cache: {self.name} is not stored ({type(err).__name__}: {err})", file=sys.stderr)
            return self.jitted
        try:
            root.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".tmp{os.getpid()}")
            tmp.write_bytes(blob)
            os.replace(tmp, path)  # atomic: a concurrent run sees the whole file or none
        except OSError:
            pass  # a read-only cache: run it anyway
        return jax.jit(exported.call)


def _signature(args) -> str:
    """Shapes, dtypes and placement of every argument leaf, and the tree they form."""
    import jax

    leaves, tree = jax.tree.flatten(args)
    parts = [str(tree)]
    for x in leaves:
        parts.append(f"{jax.numpy.shape(x)}:{jax.numpy.result_type(x)}:{getattr(x, 'sharding', '')!r}")
    return "|".join(parts)


def _environment() -> str:
    """Versions, precision flags, the platform and a digest of gsljax's source: what else a program depends on."""
    import jax

    flags = (
        f"x64={jax.config.jax_enable_x64}",
        f"matmul={jax.config.jax_default_matmul_precision}",
        f"platform={jax.default_backend()}:{jax.device_count()}",
    )
    return "\n".join((_installed(), *flags))


@functools.cache
def _installed() -> str:
    from importlib import metadata

    parts = []
    for dist in ("jax", "jaxlib", "ott-jax", "flax", "optax", "chex"):
        try:
            parts.append(f"{dist}={metadata.version(dist)}")
        except metadata.PackageNotFoundError:
            parts.append(f"{dist}=-")
    digest = hashlib.sha256()
    package = Path(__file__).resolve().parent
    for f in sorted(package.rglob("*.py")):
        digest.update(str(f.relative_to(package)).encode())
        digest.update(f.read_bytes())
    parts.append(f"source={digest.hexdigest()}")
    return "\n".join(parts)
