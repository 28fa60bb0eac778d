"""Test-session setup: a per-session persistent XLA compilation cache, and the tiny trained run tests share.

Many tests build the same jitted programs (the same tiny environment, trainer or rollout). In one process
equal configs share compiled code (``GasSourceEnv`` hashes by config; ``make_chunks``, ``make_rollout``,
agent and baseline policies are memoised); the persistent cache lets a rebuilt program, and every subprocess
a test starts (``subprocess_env``), skip XLA's compile when the program is identical. The cache lives in a
temporary directory of this session only (shared by its worker processes), so no test sees a stale
executable, and is removed at exit.
"""

import atexit
import os
import shutil
import tempfile

# Tests run tiny programs, so XLA's backend optimisations cost far more compile time than they save (a
# trainer test: 45 s -> 31 s at level 0), and XLA:CPU's fusion emitters compile about twice as slowly as its
# elemental emitters (the 7 x 6 environment's vmapped step: 5.4 s -> 2.7 s); results are the same programs'
# (the oracles' tolerances hold).
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + TEST_XLA_FLAGS).strip()

# The test process runs on one CPU device whichever test starts JAX: a CLI's main() called in-process
# (train.main, evaluate.main) sets one device per core (gsljax.devices.use_cpu_cores) when it is the first to
# start JAX, and every later in-process run would then shard over two devices — PPO drawing its minibatches
# per device, so a reference run of a later test would be another training (test_two_processes_match_one
# failed so after test_clis_switch_to_float64_where_float32_cannot_solve, only when that came first).
os.environ.setdefault("GSLJAX_CPU_DEVICES", "1")

import jax  # noqa: E402
import pytest  # noqa: E402

# One cache for the session's processes: the first to load this file (pytest itself, or the controller of
# `-n` workers, which inherit the variable) makes the directory and removes it at exit.
_CACHE = os.environ.get("GSLJAX_TEST_XLA_CACHE")
if not _CACHE:
    _CACHE = tempfile.mkdtemp(prefix="gsljax-xla-cache-")
    os.environ["GSLJAX_TEST_XLA_CACHE"] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# The tiny training run of the trainer, evaluator and figure tests: 5 x 5, one source, 8-step episodes,
# 32 environments x 8 steps x 4 updates = one 1024-step chunk. Every tiny run uses these settings (only
# total_env_steps, seed and seeds vary), so they all share one compiled update chunk.
TINY = [
    "env.scenario.shape=[5, 5]",
    "env.scenario.border=1",
    "env.scenario.max_sources=1",
    "env.t_max=8",
    "env.reward=model_free",
    "env.observation=compact",
    "algorithm=ppo",
    "ppo_minibatches=2",
    "lr=3e-3",
    "num_envs=32",
    "num_steps=8",
    "updates_per_chunk=4",
    "eval_episodes=0",
    "eval_every=1",  # where a test turns the running evaluation on, after every chunk
]


def small_config():
    """The 7 x 6 environment the environment, network and policy tests share (three sources at most, 50-step
    episodes, the concentration reward, the compact grid with the model's maps)."""
    from gsljax.env import EnvConfig
    from gsljax.physics.scenario import ScenarioConfig

    return EnvConfig(
        scenario=ScenarioConfig(shape=(7, 6), border=1, max_sources=3),
        t_max=50,
        reward="concentration",
        observation="compact_model",
    )


@pytest.fixture(scope="session")
def small_env():
    from gsljax.env import GasSourceEnv

    return GasSourceEnv(small_config())


def subprocess_env() -> dict:
    """The environment for a ``python`` subprocess of a test: this session's compilation cache, one CPU
    device (the CLIs take one per core, and PPO draws its minibatches per device: the runs the tests compare
    with are this process's, on one device), no other JAX settings of the parent."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_FLAGS", "GSLJAX_"))}
    env["GSLJAX_CPU_DEVICES"] = "1"
    env["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    env["XLA_FLAGS"] = TEST_XLA_FLAGS
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
    env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    return env


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """``(config, runner, out)``: a tiny run of three chunks trained once (``train.run``, a running
    evaluation of 4 episodes), with its checkpoints and CSV in ``out``."""
    from gsljax.training import run as train

    cfg = train.load_config(None, TINY + ["total_env_steps=3072", "eval_episodes=4"])
    out = tmp_path_factory.mktemp("tiny") / "run"
    runner = train.run(cfg, out, progress=False)
    return cfg, runner, out


@pytest.fixture(autouse=True)
def _no_program_store_across_tests():
    """A CLI's ``main()`` run in this process turns on gsljax.cache's program store; it stays within that test."""
    yield
    from gsljax import cache

    cache.disable_programs()


# `GSLJAX_TEST_COMPILES=FILE`: each worker appends, per test, the seconds JAX spent tracing, lowering and
# compiling (XLA backend) and the number of backend compiles to FILE (tab-separated), to see which tests pay
# for programs no other test shares.
_COMPILES = os.environ.get("GSLJAX_TEST_COMPILES")
if _COMPILES:
    from jax._src import monitoring as _monitoring

    _spent = {"trace": 0.0, "lower": 0.0, "compile": 0.0, "n": 0}
    _EVENTS = {
        "/jax/core/compile/jaxpr_trace_duration": "trace",
        "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
        "/jax/core/compile/backend_compile_duration": "compile",
    }

    def _on_duration(event, secs, **_):
        key = _EVENTS.get(event)
        if key:
            _spent[key] += secs
            _spent["n"] += key == "compile"

    _monitoring.register_event_duration_secs_listener(_on_duration)

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        before = dict(_spent)
        yield
        with open(_COMPILES, "a") as f:
            d = {k: _spent[k] - before[k] for k in _spent}
            f.write(f"{item.nodeid}\t{d['trace']:.2f}\t{d['lower']:.2f}\t{d['compile']:.2f}\t{d['n']}\n")


# The files whose tests take longest (summed over their tests on 2026-12-22, ~30-70 s each): run first. The
# workers take whole files (`--dist loadfile`) in collection order, so a long file taken last would leave the
# other worker idle at the end; taking these first leaves the short files to fill the tail.
_LONG_FIRST = (
    "test_training.py",
    "test_truth.py",
    "test_inverse.py",
    "test_eager.py",
    "test_evaluation.py",
    "test_env.py",
    "test_hostile.py",
    "test_env_gym.py",
    "test_inverse_noise.py",
    "test_planners.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order within a file kept
