"""Crash-safe runs: real ``python -m gsljax.train`` processes killed (SIGKILL) at each step of a chunk's
bookkeeping, then resumed; the result must equal the uninterrupted tiny run bit for bit, with every
``metrics.csv`` row once. (``gsljax.rl.checkpoints.crash_point`` kills the process where
``$GSLJAX_CRASH_AT`` names the point.)"""

import csv
import shutil
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest

from gsljax.rl import agent
from tests.conftest import TINY, subprocess_env

pytestmark = pytest.mark.slow

SETS = sum((["--set", s] for s in TINY + ["total_env_steps=3072", "eval_episodes=4"]), [])


def _train(args, crash=None):
    env = subprocess_env()
    if crash:
        env["GSLJAX_CRASH_AT"] = crash
    cmd = [sys.executable, "-m", "gsljax.train", "--quiet", "--eval-episodes", "0"] + args
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)


def _killed(proc):
    assert proc.returncode == -signal.SIGKILL, (proc.returncode, proc.stderr[-2000:])


def _check_equals_full(out, tiny_run):
    _, full, _ = tiny_run
    _, params = agent.load(out)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(full.train_state.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert [int(r["chunk"]) for r in rows] == [0, 1, 2]
    ref = list(csv.DictReader(open(tiny_run[2] / "metrics.csv")))
    for r, q in zip(rows, ref, strict=True):  # the same numbers (wall times aside)
        for k in ("update", "env_steps", "episodes", "mean_return", "loss", "eval_E_source"):
            assert float(r[k]) == pytest.approx(float(q[k]), rel=1e-6), k


def test_killed_during_the_first_checkpoint_write_resumes_or_restarts(tiny_run, tmp_path):
    out = tmp_path / "run"
    _killed(_train(SETS + ["--out", str(out)], crash="checkpoint_write:0"))
    assert (out / "config.yaml").exists() and not (out / "metrics.csv").read_text().count("\n1,")
    again = tmp_path / "again"
    shutil.copytree(out, again)
    # Was: --resume said "no checkpoint" and the same --out "already holds a run": stuck either way.
    proc = _train(["--resume", str(out)])
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "starting from chunk 0" in proc.stdout
    _check_equals_full(out, tiny_run)
    proc = _train(SETS + ["--out", str(again)])
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "starting it afresh" in proc.stdout
    _check_equals_full(again, tiny_run)


@pytest.mark.parametrize("point", ["after_csv:1", "after_checkpoint:1"])
def test_no_csv_row_is_lost_or_doubled_by_a_kill(tiny_run, tmp_path, point):
    # Was: a kill between the checkpoint save and the CSV write lost that chunk's row.
    out = tmp_path / "run"
    _killed(_train(SETS + ["--out", str(out)], crash=point))
    proc = _train(["--resume", str(out)])
    assert proc.returncode == 0, proc.stderr[-2000:]
    _check_equals_full(out, tiny_run)


def test_a_corrupted_latest_checkpoint_falls_back_to_the_one_before(tiny_run, tmp_path):
    out = tmp_path / "run"
    _killed(_train(SETS + ["--out", str(out)], crash="after_checkpoint:1"))
    (out / "checkpoints" / "1" / "runner" / "_METADATA").unlink()  # chunk 1's runner state is unreadable
    proc = _train(["--resume", str(out)])
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "checkpoints/1 is unreadable" in proc.stderr and "using chunk 0" in proc.stderr
    _check_equals_full(out, tiny_run)


def test_a_failed_resume_leaves_the_run_as_it_was(tiny_run, tmp_path):
    out = tmp_path / "run"
    _killed(_train(SETS + ["--out", str(out)], crash="after_checkpoint:0"))
    saved = (out / "config.yaml").read_bytes()
    # Was: config.yaml rewritten with num_envs=16 before the restore failed; then nothing could read the run.
    proc = _train(["--resume", str(out), "--set", "num_envs=16"])
    assert proc.returncode == 2 and "does not fit this config" in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert (out / "config.yaml").read_bytes() == saved
    proc = _train(["--resume", str(out)])
    assert proc.returncode == 0, proc.stderr[-2000:]
    _check_equals_full(out, tiny_run)
