"""The trainer: GAE and the loss by hand, learning on a tiny grid, no recompiles, resume equality, configs, CLI."""

import csv
import dataclasses
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import evaluate, train

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "env.scenario.shape=[5, 5]",
    "env.scenario.border=1",
    "env.scenario.max_sources=1",
    "env.t_max=8",
    "env.reward=model_free",
    "num_envs=32",
    "num_steps=8",
    "updates_per_chunk=4",
    "eval_episodes=0",
]


def test_gae_against_direct_sums():
    rng = np.random.default_rng(0)
    t_len, n, gamma, lam = 7, 3, 0.9, 0.8
    r = rng.normal(size=(t_len, n))
    v = rng.normal(size=(t_len, n))
    d = rng.uniform(size=(t_len, n)) < 0.25
    last = rng.normal(size=n)
    adv, targets = train.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(d), jnp.asarray(last), gamma, lam)
    v_next = np.concatenate([v[1:], last[None]], 0)
    delta = r + gamma * v_next * (1 - d) - v
    expect = np.zeros_like(r)
    for t in range(t_len):  # A_t = Σ_k (γλ)^k δ_{t+k}, cut after the first done
        acc, w = 0.0, 1.0
        for k in range(t, t_len):
            acc = acc + w * delta[k]
            w = w * gamma * lam * (1 - d[k])
        expect[t] = acc
    np.testing.assert_allclose(np.asarray(adv), expect, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(targets), expect + v, rtol=1e-5, atol=1e-6)
    # λ = 1 (the paper's τ = 1): targets are the bootstrapped discounted returns.
    _, g = train.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(d), jnp.asarray(last), gamma, 1.0)
    ret = last.copy()
    for t in reversed(range(t_len)):
        ret = r[t] + gamma * (1 - d[t]) * ret
        np.testing.assert_allclose(np.asarray(g[t]), ret, rtol=1e-5, atol=1e-6)


def test_categorical_logp_and_entropy():
    logits = jnp.array([[0.0, 1.0, -2.0, 0.5], [3.0, 3.0, 3.0, 3.0]])
    logp, ent = train.categorical(logits)
    p = np.exp(np.asarray(logits)) / np.exp(np.asarray(logits)).sum(-1, keepdims=True)
    np.testing.assert_allclose(np.asarray(logp), np.log(p), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(ent), -(p * np.log(p)).sum(-1), rtol=1e-5)
    np.testing.assert_allclose(float(ent[1]), np.log(4), rtol=1e-6)


@pytest.mark.parametrize("algorithm", ["a2c", "ppo"])
def test_loss_by_hand(algorithm):
    cfg = train.load_config(None, [f"algorithm={algorithm}", "ent_coef=0.02", "vf_coef=0.7", "ppo_clip=0.2"])
    logits = jnp.array([[0.0, 1.0, 0.0, 0.0], [2.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0]])
    values = jnp.array([0.5, -0.2, 1.0])
    apply_fn = lambda params, obs: (logits * params, values * params)  # noqa: E731
    action = jnp.array([1, 0, 3], jnp.int32)
    old_logp = jnp.array([-1.0, -0.1, -3.0])  # ratios e^{0.26}, e^{-0.21}, e^{1.61}: clipping matters
    batch = train.Transition(jnp.zeros((3, 1)), action, None, None, None, old_logp, None, None)
    adv = jnp.array([1.0, -2.0, 0.5])
    targets = jnp.array([1.0, 0.0, 0.0])
    total, parts = train.actor_critic_loss(1.0, apply_fn, batch, adv, targets, cfg)
    lp = np.asarray(jax.nn.log_softmax(logits))
    logp = lp[np.arange(3), np.asarray(action)]
    ent = -(np.exp(lp) * lp).sum(-1).mean()
    if algorithm == "a2c":
        pg = -(logp * np.asarray(adv)).mean()
    else:
        ratio = np.exp(logp - np.asarray(old_logp))
        pg = -np.minimum(ratio * adv, np.clip(ratio, 0.8, 1.2) * adv).mean()
    vl = 0.5 * ((np.asarray(values) - np.asarray(targets)) ** 2).mean()
    np.testing.assert_allclose(float(parts["pg_loss"]), pg, rtol=1e-5)
    np.testing.assert_allclose(float(parts["value_loss"]), vl, rtol=1e-6)
    np.testing.assert_allclose(float(parts["entropy"]), ent, rtol=1e-6)
    np.testing.assert_allclose(float(total), pg + 0.7 * vl - 0.02 * ent, rtol=1e-5)


def test_short_run_improves_the_return_without_recompiling():
    cfg = train.load_config(None, TINY + ["lr=3e-3", "total_env_steps=30000"])
    _, init, update_chunk = train.make_train(cfg)
    runner = init(jax.random.PRNGKey(0))
    returns, lengths = [], []
    for _ in range(cfg.num_chunks):
        runner, m = update_chunk(runner)
        returns.append(float(m["mean_return"]))
        lengths.append(float(m["mean_length"]))
    assert update_chunk._cache_size() == 1  # one compile for every chunk
    # A uniform policy leaves the 5 x 5 grid within a few steps (reward -1); learning stays on it.
    assert np.mean(returns[-3:]) > np.mean(returns[:2]) + 0.2, returns
    assert np.mean(lengths[-3:]) > np.mean(lengths[:2]), lengths


def test_clis_switch_to_float64_where_float32_cannot_solve(tmp_path, monkeypatch, capsys):
    """Grids above ``FLOAT32_MAX_SIDE`` cells a side (20 x 20: the paper's Fig. 3) run in float64, which both
    CLIs switch on themselves; here a 5 x 5 grid stands in. In float64 the rollout's rewards once broke the
    GAE scan's float32 carry, the egocentric window failed to trace, and ``evaluate --checkpoint`` refused."""
    from gsljax import inverse

    monkeypatch.setattr(inverse, "FLOAT32_MAX_SIDE", 4)
    out = tmp_path / "run"
    sets = TINY + ["env.reward=concentration", "env.observation=egocentric", "total_env_steps=1024"]
    try:
        train.main(sum((["--set", s] for s in sets), []) + ["--out", str(out), "--quiet", "--eval-episodes", "0"])
        assert "running in float64" in capsys.readouterr().out
        rows = list(csv.DictReader(open(out / "metrics.csv")))
        assert len(rows) == 1 and np.isfinite(float(rows[0]["loss"]))
        jax.config.update("jax_enable_x64", False)  # a fresh process: the evaluator must switch it on itself
        argv = ["--checkpoint", str(out), "--episodes", "4", "--out", str(tmp_path / "a.json"), "--no-figures"]
        res = evaluate.main(argv + ["--quiet"])
        assert "running in float64" in capsys.readouterr().out
        assert np.isfinite(res["E_source"]["mean"]) and res["config"]["scenario"]["shape"] == [5, 5]
        _, params = train.load_agent(out)
        assert all(x.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(params))
    finally:
        jax.config.update("jax_enable_x64", False)


def _params(runner):
    return [np.asarray(x) for x in jax.tree.leaves(runner.train_state.params)]


def test_resume_equals_an_uninterrupted_run(tmp_path):
    cfg = train.load_config(None, TINY + ["total_env_steps=3000", "algorithm=ppo", "ppo_minibatches=2"])
    assert cfg.num_chunks == 3
    full = train.run(cfg, tmp_path / "full", progress=False)
    train.run(cfg, tmp_path / "cut", progress=False, stop_after=1)  # "killed" after one chunk
    resumed = train.run(cfg, tmp_path / "cut", resume=True, progress=False)
    for a, b in zip(_params(full), _params(resumed), strict=True):
        np.testing.assert_array_equal(a, b)
    rows = list(csv.DictReader(open(tmp_path / "cut" / "metrics.csv")))
    assert [int(r["chunk"]) for r in rows] == [0, 1, 2]


@pytest.mark.parametrize(
    "sets, match",
    [
        (["algorithm=dqn"], "TrainConfig.algorithm"),
        (["lrate=1e-3"], r"unknown key\(s\) \['lrate'\]"),
        (["env.rewardd=sources"], r"env: unknown key"),
        (["env.reward=speed"], "EnvConfig.reward"),
        (["gamma=1.5"], "TrainConfig.gamma"),
        (["num_envs=0"], "TrainConfig.num_envs"),
        (["lr=-1"], "TrainConfig.lr"),
        (["algorithm=ppo", "num_envs=3", "num_steps=5", "ppo_minibatches=4"], "ppo_minibatches"),
        (["network=transformer"], "TrainConfig.network"),
        (["network=image_centred"], "'image_centred' does not take observation"),
        (["network=grid", "env.observation=image"], "does not take observation 'image'"),
        (["novalue"], "key=value"),
    ],
)
def test_bad_config_rejected(sets, match):
    with pytest.raises(ValueError, match=match):
        train.load_config(None, sets)


def test_shipped_agent_configs_load():
    paths = sorted((ROOT / "configs" / "agents").glob("*.yaml"))
    assert len(paths) >= 8
    for p in paths:
        cfg = train.load_config(str(p))
        assert cfg.total_env_steps > 0
    # The Table 1 agents of the README: the default run with another reward (and, for GT, observation).
    default = train.load_config(None, base=train.DEFAULT_RUN)
    ego = sorted((ROOT / "configs" / "egocentric").glob("*.yaml"))
    # The paper's agents (Sec. IV-C, V-C): reward and observation, on the agent-centred window.
    paper = {
        "concentration": ("concentration", "egocentric"),
        "sources": ("sources", "egocentric"),
        "uncertainty": ("uncertainty", "egocentric"),
        "model_free": ("model_free", "egocentric"),
        "agent_a": ("concentration", "egocentric_sources"),
        "agent_b": ("concentration", "egocentric_concentration"),
        "ground_truth": ("ground_truth", "egocentric_ground_truth"),
        "concentration_model": ("concentration", "egocentric_model"),
        "concentration_20x20": ("concentration", "egocentric"),  # the paper's Fig. 3
    }
    assert {p.stem for p in ego} == set(paper)
    for p in ego:
        cfg = train.load_config(str(p))
        assert (cfg.env.reward, cfg.env.observation) == paper[p.stem] and cfg.total_env_steps == 1_536_000
        assert cfg.env.shape == ((20, 20) if p.stem.endswith("20x20") else (14, 14))
        assert dataclasses.replace(cfg, env=default.env, total_env_steps=default.total_env_steps) == default


def test_cli_end_to_end(tmp_path, capsys):
    out = tmp_path / "run"
    sets = sum((["--set", s] for s in TINY + ["total_env_steps=1000", "eval_episodes=4"]), [])
    train.main(sets + ["--out", str(out), "--quiet", "--eval-episodes", "6"])
    assert (out / "config.yaml").exists() and (out / "checkpoints").is_dir()
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert len(rows) == 1 and np.isfinite(float(rows[0]["eval_E_source"]))
    summary = json.loads((out / "eval.json").read_text())
    for name in ("agent", "greedy", "random"):
        assert set(summary[name]["E_source"]) == {"mean", "se"} and np.isfinite(summary[name]["E_con"]["mean"])
    assert (out / "learning_curve.png").exists() and (out / "eval_per_step.png").exists()
    # The evaluator scores the saved agent on the same episodes: the same number as the run's own eval.
    res = evaluate.main(
        ["--checkpoint", str(out), "--episodes", "6", "--out", str(tmp_path / "a.json"), "--no-figures", "--quiet"]
    )
    assert res["policy"] == "agent"
    np.testing.assert_allclose(res["E_source"]["mean"], summary["agent"]["E_source"]["mean"], rtol=1e-5)
    # The saved config round-trips: resuming a finished run does nothing more and succeeds.
    train.main(["--resume", str(out), "--quiet", "--eval-episodes", "0"])
    with pytest.raises(SystemExit):
        train.main(["--resume", str(tmp_path / "nowhere"), "--quiet"])
    assert "no config.yaml" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a second run into the same directory would clobber the first
        train.main(sets + ["--out", str(out), "--quiet"])
    assert "already holds a run" in capsys.readouterr().err
    # Multi-process flags are checked before anything starts (jax.distributed.initialize is never reached).
    for args, msg in (
        (["--num-processes", "2"], "--num-processes: only with --distributed"),
        (["--distributed", "--num-processes", "2", "--process-id", "2"], "--process-id must be in [0, 2)"),
    ):
        with pytest.raises(SystemExit):
            train.main(args + ["--out", str(tmp_path / "x"), "--quiet"])
        assert msg in capsys.readouterr().err


_SHARD_SCRIPT = """
import sys, jax
jax.config.update("jax_num_cpu_devices", int(sys.argv[1]))
import numpy as np
from pathlib import Path
from gsljax import train
from tests.test_train import TINY
assert len(jax.devices()) == int(sys.argv[1])
cfg = train.load_config(None, TINY + ["total_env_steps=2000", "algorithm=ppo", "ppo_minibatches=2"])
runner = train.run(cfg, Path(sys.argv[2]), progress=False)
if int(sys.argv[1]) > 1:
    assert len(runner.obs.sharding.device_set) == int(sys.argv[1])
np.save(sys.argv[3], np.concatenate([np.ravel(x) for x in jax.tree.leaves(runner.train_state.params)]))
"""


@pytest.mark.slow
def test_two_simulated_devices_match_one(tmp_path):
    """Sharding over two simulated CPU devices (``jax_num_cpu_devices``) gives the one-device parameters.

    Slow (~50 s) and outside the default run: ``test_two_processes_match_one`` checks the same sharded update
    over two global devices against one device, in the default run."""
    import subprocess
    import sys

    out = {}
    for n in (1, 2):
        path = tmp_path / f"p{n}.npy"
        subprocess.run(
            [sys.executable, "-c", _SHARD_SCRIPT, str(n), str(tmp_path / f"run{n}"), str(path)],
            check=True,
            cwd=ROOT,
            capture_output=True,
            timeout=600,
        )
        out[n] = np.load(path)
    np.testing.assert_allclose(out[2], out[1], rtol=2e-4, atol=2e-5)
    assert not np.allclose(out[1], 0)


def test_two_processes_match_one(tmp_path):
    """``--distributed`` for real: two processes on this machine (one CPU device each, gloo collectives)
    train one run into one directory and end with the parameters of a single-process run."""
    import socket
    import subprocess
    import sys

    sets = TINY + ["total_env_steps=1024", "eval_episodes=2"]
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    out = tmp_path / "two"
    cmd = [sys.executable, "-m", "gsljax.train", "--quiet", "--eval-episodes", "0", "--out", str(out)]
    cmd += sum((["--set", s] for s in sets), []) + ["--distributed", "--coordinator", f"localhost:{port}"]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_FLAGS"))}
    procs = [
        subprocess.Popen(
            cmd + ["--num-processes", "2", "--process-id", str(i)],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    try:
        logs = [p.communicate(timeout=600)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert all(p.returncode == 0 for p in procs), "\n".join(log[-3000:] for log in logs)
    for i, log in enumerate(logs):  # one program over both processes' devices, not two separate runs
        assert f"process {i} of 2: 2 devices in all, 1 here" in log, log[-3000:]
    # Process 0 alone wrote the CSV; both saved the checkpoint.
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert len(rows) == train.load_config(None, sets, base=train.DEFAULT_RUN).num_chunks
    _, two = train.load_agent(out)

    one = train.run(train.load_config(None, sets, base=train.DEFAULT_RUN), tmp_path / "one", progress=False)
    flat = [np.concatenate([np.ravel(x) for x in jax.tree.leaves(p)]) for p in (one.train_state.params, two)]
    np.testing.assert_allclose(flat[1], flat[0], rtol=2e-4, atol=2e-5)
    assert not np.allclose(flat[0], 0)


def test_vmapped_seeds_equal_separate_runs(tmp_path):
    sets = TINY + ["total_env_steps=1000", "seed=3"]
    both = train.run(train.load_config(None, sets + ["seeds=2"]), tmp_path / "both", progress=False)
    for i in range(2):
        one = train.run(
            train.load_config(None, TINY + ["total_env_steps=1000", f"seed={3 + i}"]),
            tmp_path / f"s{i}",
            progress=False,
        )
        mine = train.seed_params(both.train_state.params, 2)[i]
        for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves(one.train_state.params), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    a0, a1 = (jax.tree.leaves(p)[0] for p in train.seed_params(both.train_state.params, 2))
    assert not np.allclose(a0, a1)


def _read_events(path: Path):
    """Scalars of a TensorBoard event file, parsed from its TFRecord framing (length, crc, data, crc)."""
    import struct

    from tensorboardX.proto import event_pb2

    out = {}
    data = path.read_bytes()
    i = 0
    while i < len(data):
        (n,) = struct.unpack("<Q", data[i : i + 8])
        ev = event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
        i += 12 + n + 4
        for v in ev.summary.value:
            out.setdefault(v.tag, []).append((ev.step, v.simple_value))
    return out


def test_tensorboard_logs_the_csv_metrics(tmp_path):
    pytest.importorskip("tensorboardX")
    out = tmp_path / "run"
    cfg = train.load_config(None, TINY + ["total_env_steps=1000", "updates_per_chunk=2", "eval_episodes=0"])
    train.run(cfg, out, progress=False, tensorboard=True)
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    files = list((out / "tensorboard").glob("events.out.tfevents.*"))
    assert len(files) == 1
    scalars = _read_events(files[0])
    assert len(rows) >= 2
    for key in ("mean_return", "loss", "entropy", "steps_per_s"):
        got = scalars[f"train/{key}"]
        assert [s for s, _ in got] == [int(r["env_steps"]) for r in rows]
        np.testing.assert_allclose([v for _, v in got], [float(r[key]) for r in rows], rtol=1e-6)
    assert "train/eval_E_source" not in scalars  # NaN (no running evaluation) is not logged
