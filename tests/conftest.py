"""Test-session setup: a per-session persistent XLA compilation cache.

Many tests build the same jitted programs (the same tiny environment, trainer or rollout) through fresh
closures; each rebuild retraces but, with the cache, skips XLA's compile when the program is identical.
The cache lives in a temporary directory of this session only, so no test sees a stale executable, and
is removed when the session ends.
"""

import atexit
import shutil
import tempfile

import jax

_CACHE = tempfile.mkdtemp(prefix="gsljax-xla-cache-")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
