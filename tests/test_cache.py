"""The program store of :mod:`gsljax.cache` and the CLIs' cold and warm starts."""

import dataclasses
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import cache, devices, policies
from gsljax.evaluation import rollout
from tests.conftest import small_config, subprocess_env


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setitem(cache._state, "programs", tmp_path)
    return tmp_path


def test_a_stored_program_is_loaded_without_tracing(store, monkeypatch):
    traced = []

    def fn(x, ys):
        traced.append(1)
        return {"a": x * 2.0 + ys[0]}, [jnp.sum(x)]

    args = (jnp.arange(3.0), (jnp.ones(3),))
    want = ({"a": np.arange(3.0) * 2 + 1}, [3.0])
    first = cache.program("t", fn, static=("a", 1))(*args)
    files = sorted(store.glob("t-*.jaxexport"))
    assert len(files) == 1 and len(traced) == 1
    # A new process's view: a fresh program object finds the file; exporting again would be an error.
    monkeypatch.setattr(jax.export, "export", lambda *a, **k: pytest.fail("traced again"))
    again = cache.program("t", fn, static=("a", 1))
    for out in (first, again(*args), again(*args)):
        np.testing.assert_allclose(out[0]["a"], want[0]["a"])
        np.testing.assert_allclose(out[1][0], want[1][0])
    assert len(traced) == 1


def test_a_different_static_shape_or_corrupt_file_traces_afresh(store):
    def fn(x):
        return x + 1.0

    cache.program("t", fn, static="a")(jnp.zeros(3))
    cache.program("t", fn, static="b")(jnp.zeros(3))
    cache.program("t", fn, static="a")(jnp.zeros(4))
    cache.program("t", fn, static="a")(jnp.zeros(4, jnp.int32))
    files = sorted(store.glob("t-*.jaxexport"))
    assert len(files) == 4
    for f in files:
        f.write_bytes(b"not a program")
    np.testing.assert_array_equal(cache.program("t", fn, static="a")(jnp.zeros(3)), np.ones(3))
    assert sum(f.read_bytes() != b"not a program" for f in files) == 1  # the one asked for, stored again


def test_nothing_is_stored_without_a_static_key_or_with_the_store_off(store):
    cache.program("u", lambda x: x * 3.0)(jnp.ones(2))
    cache.disable_programs()
    np.testing.assert_array_equal(cache.program("v", lambda x: x * 3.0, static="s")(jnp.ones(2)), [3.0, 3.0])
    assert not list(store.iterdir())


def test_user_policies_carry_no_program_key():
    cfg = small_config()
    assert "greedy" in policies.make("greedy", cfg).program_key
    assert getattr(rollout._ignore_params(lambda k, o, s: 0), "program_key", None) is None


def test_devices_vmap_on_one_device_is_jax_vmap_and_refuses_other_axes():
    def row(x, w):
        return jnp.cumsum(x * w)

    x, w = jnp.arange(12.0).reshape(3, 4), jnp.array([1.0, -2.0, 0.5, 3.0])
    np.testing.assert_array_equal(devices.vmap(row, in_axes=(0, None))(x, w), jax.vmap(row, in_axes=(0, None))(x, w))
    for bad in (1, (0,), (0, 1)):
        with pytest.raises(ValueError, match="in_axes must be 0 or a tuple of 0/None per argument"):
            devices.vmap(row, in_axes=bad)(x, w)


def test_shard_batch_on_one_device_is_the_identity():
    tree = {"a": jnp.ones((4, 2)), "b": jnp.zeros(3)}
    assert devices.shard_batch(tree) is tree and devices.replicate(tree, 4) is tree


_TWO_DEVICES = """
import json, sys
import jax
jax.config.update("jax_num_cpu_devices", 2)
import jax.numpy as jnp
import numpy as np
from gsljax import cache, devices, policies
from gsljax.evaluation import evaluate, rollout, scores
from gsljax.env import EnvConfig
from gsljax.physics.scenario import ScenarioConfig
cfg = EnvConfig(ScenarioConfig(shape=(7, 6), border=1, max_sources=3), t_max=9, observation="compact_model")
env = rollout.scoring_env(cfg)
out = {}
store = __import__("pathlib").Path(sys.argv[1])
for name in ("plain", "stored", "loaded", "partial"):
    rollout.make_rollout.cache_clear()
    if name != "plain":
        cache._state["programs"] = store
    if name == "partial":  # start loaded, advance traced (it needs the carry's tree: from start's trace)
        out["files"] = len(list(store.glob("rollout_*.jaxexport")))
        for f in store.glob("rollout_advance-*"):
            f.unlink()
    roll = rollout.rollout(env, policies.make("greedy", cfg), 6, seed=4, progress=False, chunk=4)
    out[name] = {k: np.asarray(roll[k]).tolist() for k in ("e_source", "e_con", "t_end", "pos")}
cache._state["programs"] = None
# several policies in one program over both devices, 5 episodes (odd: each device's share padded)
both = rollout.rollouts(env, [(policies.make("random", cfg), None), (policies.make("greedy", cfg), None)], 5,
                         seed=4, progress=False, chunk=4)  # fmt: skip
out["stacked"] = [{k: np.asarray(r[k]).tolist() for k in ("e_source", "t_end", "pos")} for r in both]
keys = devices.shard_batch(jax.random.split(jax.random.PRNGKey(0), 6))
out["devices"] = len(keys.sharding.device_set)
row = lambda x, w: jnp.cumsum(x * w) + jnp.sort(x)  # per-row work; w shared
x, w = jnp.arange(24.0).reshape(6, 4) % 5, jnp.array([1.0, -2.0, 0.5, 3.0])
got = jax.jit(devices.vmap(row, in_axes=(0, None)))(x, w)
out["vmap_devices"] = len(got.sharding.device_set)
out["vmap_equal"] = bool(np.array_equal(np.asarray(got), np.asarray(jax.vmap(row, in_axes=(0, None))(x, w))))
print(json.dumps(out))
"""


@pytest.mark.slow
def test_rollout_over_two_devices_and_from_the_store_equals_one_device(tmp_path):
    """The evaluator's rollout split over two CPU devices, then stored and loaded, gives the one-device
    rollout of this process (an independent compile of the same steps); so do two policies in one rollout
    over two devices, each on its own rows of each device."""
    env = rollout.scoring_env(dataclasses.replace(small_config(), t_max=9))
    ref = rollout.rollout(env, policies.make("greedy", env.config), 6, seed=4, progress=False, chunk=4)
    res = subprocess.run(
        [sys.executable, "-c", _TWO_DEVICES, str(tmp_path / "store")],
        env=subprocess_env(), capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert got["devices"] == 2
    assert got["vmap_devices"] == 2 and got["vmap_equal"]  # devices.vmap: one shard_map region per device
    assert got["files"] == 2  # start and one advance
    for name in ("plain", "stored", "loaded", "partial"):
        for k in ("t_end", "pos"):
            np.testing.assert_array_equal(got[name][k], ref[k])
        for k in ("e_source", "e_con"):
            np.testing.assert_allclose(got[name][k], ref[k], rtol=2e-5, atol=1e-6)
    np.testing.assert_array_equal(got["stored"]["e_source"], got["loaded"]["e_source"])
    for name, r in zip(("random", "greedy"), got["stacked"], strict=True):  # each as alone, on one device here
        alone = rollout.rollout(env, policies.make(name, env.config), 5, seed=4, progress=False, chunk=4)
        for k in ("t_end", "pos"):
            np.testing.assert_array_equal(r[k], alone[k])
        np.testing.assert_allclose(r["e_source"], alone["e_source"], rtol=1e-4, atol=1e-5)


_WARM = """
import sys
from gsljax import __main__ as demo
demo.main(["--scenarios", "6", "--steps", "12", "--set", "scenario.shape=[7, 6]", "--set", "scenario.border=1"])
print("ott imported:", "ott" in sys.modules)
"""


@pytest.mark.slow
def test_the_demo_warm_run_neither_traces_nor_imports_ott(tmp_path):
    env = {k: v for k, v in subprocess_env().items() if not k.startswith("JAX_")}
    env["GSLJAX_CACHE_DIR"] = str(tmp_path / "cache")
    runs = [subprocess.run([sys.executable, "-c", _WARM], env=env, capture_output=True, text=True, timeout=600)
            for _ in range(2)]  # fmt: skip
    for r in runs:
        assert r.returncode == 0, r.stderr[-3000:]
    cold, warm = (r.stdout.splitlines() for r in runs)
    assert cold[-1] == "ott imported: True" and warm[-1] == "ott imported: False"
    assert [line for line in cold if "EMD" in line or "||" in line] == [
        line for line in warm if "EMD" in line or "||" in line
    ]
    assert len(list((tmp_path / "cache" / cache.PROGRAMS).glob("demo-*.jaxexport"))) == 1


_IMPORT = """
import os, sys, warnings
warnings.simplefilter("error")
import jax
import gsljax  # with XDG_CACHE_HOME set and nothing else: the import turns the cache on
print("import:", jax.config.jax_compilation_cache_dir)
jax.jit(lambda x: x * 2.0 + 1.0)(jax.numpy.ones(3)).block_until_ready()
from gsljax import cache
for case in sys.argv[1:]:
    name, var, value = case.split("|")
    jax.config.update("jax_compilation_cache_dir", value if var == "JAX" else None)
    os.environ.pop("GSLJAX_CACHE_DIR", None)
    if var == "GSLJAX":
        os.environ["GSLJAX_CACHE_DIR"] = value
    try:
        print(f"{name}:", cache.enable_compilation_cache())
    except UserWarning as w:
        print(f"{name}: warned:", w)
"""


def test_import_turns_the_compilation_cache_on_with_an_opt_out(tmp_path):
    """Library use caches its compiles by default in $XDG_CACHE_HOME/gsljax/xla (the compile is stored for the
    next process); GSLJAX_CACHE_DIR moves it, =off turns it off, a directory already set for JAX is kept, and an
    unusable directory is a warning, not an error."""
    env = {k: v for k, v in subprocess_env().items() if not k.startswith(("JAX_", "GSLJAX_"))}
    env["XDG_CACHE_HOME"] = str(tmp_path / "home")
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    cases = {
        "moved": ("GSLJAX", tmp_path / "moved", f"moved: {tmp_path / 'moved'}"),
        "off": ("GSLJAX", "off", "off: None"),
        "jax": ("JAX", tmp_path / "jax", f"jax: {tmp_path / 'jax'}"),
        "unusable": ("GSLJAX", blocker / "sub", "unusable: warned: $GSLJAX_CACHE_DIR: cannot use"),
    }
    argv = [f"{name}|{var}|{value}" for name, (var, value, _) in cases.items()]
    r = subprocess.run([sys.executable, "-c", _IMPORT, *argv], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.splitlines()
    assert lines[0] == f"import: {tmp_path / 'home' / 'gsljax' / 'xla'}"
    for line, (_, _, want) in zip(lines[1:], cases.values(), strict=True):
        assert line.startswith(want), (line, want)
    assert any((tmp_path / "home" / "gsljax" / "xla").iterdir())  # the compile was stored
    assert (tmp_path / "moved").is_dir() and not (tmp_path / "jax").exists()
