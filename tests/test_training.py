"""The trainer: GAE and the loss by hand, learning on a tiny grid, no recompiles, resume equality, configs, CLI."""

import csv
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax.evaluation import evaluate, robustness, rollout, scores
from gsljax.inverse import SBLConfig
from gsljax.rl import actor_critic, agent
from gsljax.rl.actor_critic import TrainConfig
from gsljax.training import run as train
from tests.conftest import TINY, subprocess_env
from tests.helpers import assert_same_training

ROOT = Path(__file__).resolve().parents[1]
LEGACY_RUN = ROOT / "tests" / "data" / "run_2026_12_15"  # written by the trainer of 2026-12-15


def test_gae_against_direct_sums():
    rng = np.random.default_rng(0)
    t_len, n, gamma, lam = 7, 3, 0.9, 0.8
    r = rng.normal(size=(t_len, n))
    v = rng.normal(size=(t_len, n))
    d = rng.uniform(size=(t_len, n)) < 0.25
    last = rng.normal(size=n)
    adv, targets = actor_critic.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(d), jnp.asarray(last), gamma, lam)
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
    _, g = actor_critic.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(d), jnp.asarray(last), gamma, 1.0)
    ret = last.copy()
    for t in reversed(range(t_len)):
        ret = r[t] + gamma * (1 - d[t]) * ret
        np.testing.assert_allclose(np.asarray(g[t]), ret, rtol=1e-5, atol=1e-6)


def _lambda_returns(r, v, term, trunc, boot, last, gamma, lam):
    """G^λ_t as the (1 - λ)-weighted mixture of n-step returns (not the recursion): each n-step return runs to
    at most the episode's end, bootstrapped there from V(final observation) after a truncation, from 0 after a
    termination, and from ``last`` at the end of the rollout."""
    t_len = r.shape[0]
    out = np.zeros_like(r)
    for i in range(r.shape[1]):
        for t in range(t_len):
            e = next((k for k in range(t, t_len) if term[k, i] or trunc[k, i]), t_len - 1)
            n_max = e - t + 1
            if term[e, i]:
                tail = 0.0
            elif trunc[e, i]:
                tail = boot[e, i]
            else:
                tail = last[i]
            g_n = []
            for n in range(1, n_max + 1):
                g = sum(gamma**k * r[t + k, i] for k in range(n))
                g_n.append(g + gamma**n * (v[t + n, i] if n < n_max else tail))
            out[t, i] = (1 - lam) * sum(lam ** (n - 1) * g_n[n - 1] for n in range(1, n_max)) + lam ** (
                n_max - 1
            ) * g_n[-1]
    return out


@pytest.mark.parametrize("lam", [0.8, 1.0])
def test_gae_bootstraps_truncations_and_not_terminations(lam):
    """Targets equal the λ-returns computed from their definition: a truncation bootstraps from
    V(final observation), a termination from 0, and nothing crosses an episode's end."""
    rng = np.random.default_rng(1)
    t_len, n, gamma = 9, 4, 0.9
    r, v, boot = (rng.normal(size=(t_len, n)) for _ in range(3))
    term = rng.uniform(size=(t_len, n)) < 0.15
    trunc = rng.uniform(size=(t_len, n)) < 0.2
    term[2, 0], trunc[2, 0] = True, True  # both at once: a termination (nothing to bootstrap)
    trunc[4, 1], term[4, 1] = True, False
    last = rng.normal(size=n)
    final_values = np.where(trunc & ~term, boot, 0.0)  # what the trainer stores
    adv, targets = actor_critic.gae(
        *(jnp.asarray(a) for a in (r, v, term | trunc, last)), gamma, lam, jnp.asarray(final_values)
    )
    expect = _lambda_returns(r, v, term, trunc, boot, last, gamma, lam)
    np.testing.assert_allclose(np.asarray(targets), expect, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(adv), expect - v, rtol=1e-5, atol=1e-5)
    # Without bootstrapping a truncation is terminal: the old, biased targets differ exactly there.
    _, biased = actor_critic.gae(*(jnp.asarray(a) for a in (r, v, term | trunc, last)), gamma, lam)
    np.testing.assert_allclose(np.asarray(biased), _lambda_returns(r, v, term | trunc, trunc & False, boot, last,
                                                                   gamma, lam), rtol=1e-5, atol=1e-5)  # fmt: skip
    assert abs(float(targets[4, 1] - biased[4, 1])) > 1e-3


def test_categorical_logp_and_entropy():
    logits = jnp.array([[0.0, 1.0, -2.0, 0.5], [3.0, 3.0, 3.0, 3.0]])
    logp, ent = actor_critic.categorical(logits)
    p = np.exp(np.asarray(logits)) / np.exp(np.asarray(logits)).sum(-1, keepdims=True)
    np.testing.assert_allclose(np.asarray(logp), np.log(p), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(ent), -(p * np.log(p)).sum(-1), rtol=1e-5)
    np.testing.assert_allclose(float(ent[1]), np.log(4), rtol=1e-6)


@pytest.mark.parametrize("algorithm", ["a2c", "ppo"])
def test_loss_by_hand(algorithm):
    cfg = train.load_config(
        None, [f"algorithm={algorithm}", "ent_coef=0.02", "vf_coef=0.7", "ppo_clip=0.2", "normalize_advantages=false"]
    )
    logits = jnp.array([[0.0, 1.0, 0.0, 0.0], [2.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0]])
    values = jnp.array([0.5, -0.2, 1.0])
    apply_fn = lambda params, obs: (logits * params, values * params)  # noqa: E731
    action = jnp.array([1, 0, 3], jnp.int32)
    old_logp = jnp.array([-1.0, -0.1, -3.0])  # ratios e^{0.26}, e^{-0.21}, e^{1.61}: clipping matters
    batch = actor_critic.Transition(
        jnp.zeros((3, 1)), action, None, None, None, None, value=None, log_prob=old_logp, ep_return=None, ep_length=None
    )
    adv = jnp.array([1.0, -2.0, 0.5])
    targets = jnp.array([1.0, 0.0, 0.0])
    total, parts = actor_critic.actor_critic_loss(1.0, apply_fn, batch, adv, targets, cfg)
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


def test_a_short_run_learns_without_recompiling(tiny_run):
    """The shared tiny run (3 chunks of PPO): a uniform policy leaves the 5 x 5 grid within a few steps
    (reward -1, short episodes); after two chunks the agent stays on it (measured -0.21 -> 0.91 mean return,
    5.0 -> 8.5 steps). Every chunk of every run of this config in the session used one compiled program."""
    cfg, _, out = tiny_run
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    returns = [float(r["mean_return"]) for r in rows]
    lengths = [float(r["mean_length"]) for r in rows]
    assert len(rows) == cfg.num_chunks == 3
    assert returns[-1] > returns[0] + 0.5, returns
    assert lengths[-1] > lengths[0] + 1.0, lengths
    _, update_chunk = actor_critic.make_chunks(cfg)
    assert update_chunk._cache_size() == 1  # one compile for every chunk


@pytest.mark.slow
def test_clis_switch_to_float64_where_float32_cannot_solve(tmp_path, monkeypatch, capsys):
    """Grids above ``FLOAT32_MAX_SIDE`` cells a side (20 x 20: the paper's Fig. 3) run in float64, which both
    CLIs switch on themselves; here a 5 x 5 grid stands in. In float64 the rollout's rewards once broke the
    GAE scan's float32 carry, the egocentric window failed to trace, and ``evaluate --checkpoint`` refused."""
    from gsljax.inverse import checks

    monkeypatch.setattr(checks, "FLOAT32_MAX_SIDE", 4)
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
        _, params = agent.load(out)
        assert all(x.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(params))
    finally:
        jax.config.update("jax_enable_x64", False)


def _params(runner):
    return [np.asarray(x) for x in jax.tree.leaves(runner.train_state.params)]


def test_the_running_evaluation_runs_every_eval_every_chunks_and_at_the_end(tmp_path):
    cfg = train.load_config(None, TINY + ["total_env_steps=3072", "eval_episodes=4", "eval_every=2"])
    train.run(cfg, tmp_path / "run", progress=False)
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert [np.isfinite(float(r["eval_E_source"])) for r in rows] == [False, True, True]  # chunk 1, and the last
    from gsljax import figures

    figures.learning_curve(tmp_path / "run" / "metrics.csv", tmp_path / "curve.png")  # NaN rows skipped
    assert (tmp_path / "curve.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="eval_every"):
        train.load_config(None, ["eval_every=0"])


def test_resume_equals_an_uninterrupted_run(tiny_run, tmp_path):
    cfg, full, _ = tiny_run
    assert cfg.num_chunks == 3
    train.run(cfg, tmp_path / "cut", progress=False, stop_after=1)  # "killed" after one chunk
    resumed = train.run(cfg, tmp_path / "cut", resume=True, progress=False)
    for a, b in zip(_params(full), _params(resumed), strict=True):
        np.testing.assert_array_equal(a, b)
    rows = list(csv.DictReader(open(tmp_path / "cut" / "metrics.csv")))
    assert [int(r["chunk"]) for r in rows] == [0, 1, 2]
    assert all(np.isfinite(float(r["eval_E_source"])) for r in rows)  # the running evaluation


def _rest(runner):  # all a runner holds beside the weights
    return runner.train_state.opt_state, runner.env_state, runner.obs, runner.key, runner.update


def test_a_fine_tune_starts_from_the_runs_weights(tiny_run, tmp_path, capsys):
    """``init_from``: every seed starts from the finished run's latest weights, bit for bit, with the fresh
    runner's optimiser state, environments and keys; a source with another network, or none, is a ValueError
    naming init_from. (The run that trains from there: test_a_fine_tuned_run_trains_on_from_its_source.)"""
    _, full, out = tiny_run
    ft = train.load_config(None, TINY + ["total_env_steps=1024", f"init_from={out}", "seed=5"])
    init, _ = train.make_seed_chunks(ft)
    fresh = init(jax.random.PRNGKey(5)[None])
    two = jax.tree.map(lambda x: jax.device_put(np.stack([np.asarray(x)] * 2)), fresh)  # a 2-seed runner's layout
    for runner, cfg in ((fresh, ft), (two, dataclasses.replace(ft, seeds=2))):
        started = train.initial_weights(runner, cfg)
        for a, b in zip(_params(full), _params(started), strict=True):
            np.testing.assert_array_equal(b, a if cfg.seeds == 1 else np.stack([a, a]))
        for a, b in zip(jax.tree.leaves(_rest(runner)), jax.tree.leaves(_rest(started)), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not all(np.array_equal(a, b) for a, b in zip(_params(full), _params(fresh), strict=True))
    other = train.load_config(None, TINY + ["env.observation=compact_model", f"init_from={out}"])
    with pytest.raises(ValueError, match="init_from: .*network .*compact.*compact_model"):
        train.initial_weights(fresh, other)
    with pytest.raises(ValueError, match="init_from: .*no config.yaml"):
        train.initial_weights(fresh, dataclasses.replace(ft, init_from=str(tmp_path / "nothing")))
    with pytest.raises(SystemExit):
        train.main(["--resume", str(out), "--init-from", str(out), "--quiet"])
    assert "--init-from: not with --resume" in capsys.readouterr().err


@pytest.mark.slow  # a run end to end (its checkpoints written): the slow tier's kind
def test_a_fine_tuned_run_trains_on_from_its_source(tiny_run, tmp_path):
    """``train.run`` with ``init_from`` trains one chunk on from the source's weights (close to them, not to a
    random initialisation) and records its source in config.yaml; resumed, it needs only its own checkpoint."""
    import shutil

    _, full, src = tiny_run
    out = tmp_path / "source"
    shutil.copytree(src, out)
    ft = train.load_config(None, TINY + ["total_env_steps=1024", f"init_from={out}", "seed=5"])
    tuned = train.run(ft, tmp_path / "ft", progress=False)
    assert agent.load_config(tmp_path / "ft").init_from == str(out)
    moved = [np.abs(a - b).max() for a, b in zip(_params(full), _params(tuned), strict=True)]
    assert 0 < max(moved) < 0.5  # trained on from the source's weights (lr 3e-3, 4 updates), not from scratch
    shutil.rmtree(out)  # the source gone: the fine-tune's checkpoint is all a resume reads
    again = train.run(ft, tmp_path / "ft", resume=True, progress=False)
    for a, b in zip(_params(tuned), _params(again), strict=True):
        np.testing.assert_array_equal(a, b)
    scratch = train.run(dataclasses.replace(ft, init_from=None), tmp_path / "scratch", progress=False)
    far = [np.abs(a - b).max() for a, b in zip(_params(full), _params(scratch), strict=True)]
    assert max(far) > 2 * max(moved)  # the same chunk from a random start ends far from the source


@pytest.mark.slow
def test_an_annealed_run_gets_its_length_and_a_longer_resume_says_so(tmp_path, capsys):
    """The CLI hands the chunks the run's length: the learning rate logged per chunk is ``lr`` times the mean of
    ``1 - u/U`` over the chunk's updates, for the total the run was started with and, continued to twice
    that, for the new total (with a note that this is not the longer run done in one go)."""
    base = TINY + ["lr_anneal=true", "eval_episodes=0"]
    cfg = train.load_config(None, base + ["total_env_steps=1024"])
    assert cfg.num_chunks == 1 and cfg.num_updates == 4
    train.run(cfg, tmp_path / "run", progress=False)
    longer = train.load_config(None, base + ["total_env_steps=2048"])
    train.run(longer, tmp_path / "run", resume=True, progress=False)
    assert "note: lr_anneal" in capsys.readouterr().out
    lrs = [float(r["lr"]) for r in csv.DictReader(open(tmp_path / "run" / "metrics.csv"))]
    np.testing.assert_allclose(lrs, [cfg.lr * (1 - 1.5 / 4), cfg.lr * (1 - 5.5 / 8)], rtol=1e-6)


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
        (["novalue"], "expected KEY=VALUE"),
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
    # The Table 1 agents (docs/reproduction.md): the default run with another reward (and, for GT, observation).
    default = TrainConfig()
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
        assert (cfg.ppo_epochs, cfg.ppo_minibatches) == (4, 4)  # as Table 1 was trained (pinned)
        assert not cfg.lr_anneal  # Table 1 was trained with a constant learning rate (pinned)
        same = {"env": default.env, "total_env_steps": default.total_env_steps, "lr_anneal": default.lr_anneal}
        assert dataclasses.replace(cfg, **same) == default


@pytest.mark.slow
def test_cli_end_to_end(tmp_path):
    """``python -m gsljax.train`` end to end: training, then the final evaluation (``evaluate.score_run``:
    agent, Greedy, Random, ``eval.json`` and figures), which ``gsljax.evaluate --checkpoint`` reproduces;
    and a run saved before the checkpoint split is scored the same way."""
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
    # (Resuming a finished run, refused runs and flags: test_the_evaluator_scores_a_saved_run_as_the_run_did.)
    # A run saved before the checkpoint split is scored the same way.
    res = evaluate.main(
        ["--checkpoint", str(LEGACY_RUN), "--episodes", "3", "--out", str(tmp_path / "l.json"), "--no-figures"]
        + ["--quiet"]
    )
    assert res["policy"] == "agent" and np.isfinite(res["E_source"]["mean"])


def _run_script(script: str, *args: str) -> None:
    """``python -c script args...`` from the repository root with this session's compilation cache."""
    import subprocess
    import sys

    subprocess.run(
        [sys.executable, "-c", script, *args],
        check=True,
        cwd=ROOT,
        env=subprocess_env(),
        capture_output=True,
        timeout=600,
    )


_SHARD_SCRIPT = """
import sys, jax
jax.config.update("jax_num_cpu_devices", int(sys.argv[1]))
import numpy as np
from pathlib import Path
from gsljax.training import run as train
from tests.conftest import TINY
assert len(jax.devices()) == int(sys.argv[1])
cfg = train.load_config(None, TINY + ["total_env_steps=2000"] + sys.argv[4:])
runner = train.run(cfg, Path(sys.argv[2]), progress=False)
if int(sys.argv[1]) > 1:
    assert len(runner.obs.sharding.device_set) == int(sys.argv[1])
np.save(sys.argv[3], np.concatenate([np.ravel(x) for x in jax.tree.leaves(runner.train_state.params)]))
"""


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides",
    [
        ["algorithm=a2c"],
        ["algorithm=ppo", "ppo_minibatches=1", "ppo_epochs=2"],
        ["env.robots=2", "algorithm=mappo", "ppo_minibatches=1", "ppo_epochs=1"],
    ],
    ids=["a2c", "ppo-full-batch", "team-mappo-full-batch"],
)
def test_two_simulated_devices_match_one(tmp_path, overrides):
    """Two simulated CPU devices (``jax_num_cpu_devices``; each steps its own environments and gradient rows
    under ``shard_map``, gradients and advantage statistics averaged over devices) give the one-device
    parameters. PPO with several minibatches draws them per device (so its parameters differ from one
    device's, as any reshuffle would); with the whole batch as the minibatch the two must agree. A team's MAPPO
    takes one epoch: PPO's clipped loss has a kink, and over several epochs a float32 round-off difference can
    carry a sample across it (measured: the same trajectories, the runs split at one update by 3e-4 of the
    training's move); one gradient step per update is taken at ratio 1, where the loss is smooth.

    Slow (~50 s each): ``test_two_processes_match_one`` checks the multi-process update."""

    out = {}
    for n in (1, 2):
        path = tmp_path / f"p{n}.npy"
        _run_script(_SHARD_SCRIPT, str(n), str(tmp_path / f"run{n}"), str(path), *overrides)
        out[n] = np.load(path)
    np.testing.assert_allclose(out[2], out[1], rtol=2e-4, atol=2e-5)
    assert not np.allclose(out[1], 0)


_SEEDS_SCRIPT = """
import sys, jax
jax.config.update("jax_num_cpu_devices", 2)
import numpy as np
from pathlib import Path
from gsljax.rl import agent
from gsljax.training import run as train
from tests.conftest import TINY
cfg = train.load_config(None, TINY + ["total_env_steps=2000"] + sys.argv[3:])
runner = train.run(cfg, Path(sys.argv[1]), progress=False)
params = agent.Seeds.of(cfg).split(runner.train_state.params)[-1]  # the last seed
np.save(sys.argv[2], np.concatenate([np.ravel(x) for x in jax.tree.leaves(params)]))
"""


@pytest.mark.slow
def test_seeds_in_turn_on_two_devices_are_their_one_seed_runs(tmp_path):
    """The CLI's layout on 2 cores: each seed of a ``--seeds`` run steps on both devices, and seed 4 of
    ``seed=3 seeds=2`` is bit for bit the two-device run of seed 4 alone (PPO minibatches drawn per device)."""

    out = {}
    for name, sets in (("two", ["seed=3", "seeds=2"]), ("one", ["seed=4"])):
        path = tmp_path / f"{name}.npy"
        _run_script(_SEEDS_SCRIPT, str(tmp_path / name), str(path), *sets)
        out[name] = np.load(path)
    np.testing.assert_array_equal(out["two"], out["one"])
    assert not np.allclose(out["one"], 0)


@pytest.mark.slow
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
    env = subprocess_env()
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
    assert len(rows) == train.load_config(None, sets).num_chunks
    _, two = agent.load(out)

    cfg = train.load_config(None, sets)
    one = train.run(cfg, tmp_path / "one", progress=False)
    start = actor_critic.make_chunks(cfg)[0](jax.random.PRNGKey(cfg.seed)).train_state.params
    assert_same_training(two, one.train_state.params, start)


def test_seeds_in_turn_are_their_one_seed_runs_bit_for_bit(tmp_path):
    """On CPU a ``--seeds`` run trains seed after seed through the one-seed program: seed ``i`` is exactly
    the run of ``seed + i`` alone, also across a resume (the vmapped program of the seeds, ``vmap_seeds``,
    is the same training to round-off: the slow test below)."""
    sets = TINY + ["total_env_steps=2048"]
    two = train.load_config(None, sets + ["seed=3", "seeds=2"])
    train.run(two, tmp_path / "two", progress=False, stop_after=1)
    both = train.run(two, tmp_path / "two", resume=True, progress=False)
    rows = list(csv.DictReader(open(tmp_path / "two" / "metrics.csv")))
    assert [int(r["chunk"]) for r in rows] == [0, 1]
    returns = []
    for i in range(2):
        one = train.run(train.load_config(None, sets + [f"seed={3 + i}"]), tmp_path / f"s{i}", progress=False)
        returns.append(float(list(csv.DictReader(open(tmp_path / f"s{i}" / "metrics.csv")))[-1]["mean_return"]))
        mine = agent.Seeds(0, 2).split(both.train_state.params)[i]
        for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves(one.train_state.params), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(jax.tree.leaves(both.env_state)[0][i], jax.tree.leaves(one.env_state)[0])
    assert int(np.max(both.update)) == two.num_updates and both.update.shape == (2,)
    np.testing.assert_allclose(float(rows[-1]["mean_return"]), np.mean(returns), rtol=1e-6)
    a0, a1 = (jax.tree.leaves(p)[0] for p in agent.Seeds(0, 2).split(both.train_state.params))
    assert not np.allclose(a0, a1)


@pytest.mark.slow
def test_a_teams_vmapped_seeds_equal_separate_runs(tmp_path):
    """A team's seeds (IPPO, two robots) in one vmapped program train as their separate runs do. A2C: its loss is
    smooth, so round-off cannot split the runs (PPO's clip can: ``test_two_simulated_devices_match_one``)."""
    team = TINY + ["env.robots=2", "algorithm=a2c", "total_env_steps=1000"]
    both = train.run(train.load_config(None, team + ["seed=3", "seeds=2"]), tmp_path / "both", progress=False,
                     vmap_seeds=True)  # fmt: skip
    mine = agent.Seeds(0, 2).split(both.train_state.params)
    for i in range(2):
        one_cfg = train.load_config(None, team + [f"seed={3 + i}"])
        one = train.run(one_cfg, tmp_path / f"s{i}", progress=False)
        start = actor_critic.make_chunks(one_cfg)[0](jax.random.PRNGKey(3 + i)).train_state.params
        assert_same_training(mine[i], one.train_state.params, start)


@pytest.mark.slow
def test_vmapped_seeds_equal_separate_runs(tmp_path):
    """The seeds of one vmapped program (``vmap_seeds``, the default on an accelerator) train as their
    separate runs do, to round-off; the CSV, the running and the final evaluation of a two-seed run."""
    sets = TINY + ["total_env_steps=1000", "seed=3"]
    cfg = train.load_config(None, sets + ["seeds=2", "eval_episodes=4"])
    both = train.run(cfg, tmp_path / "both", progress=False, vmap_seeds=True)
    returns, ones, starts = [], [], []
    mine = agent.Seeds(0, 2).split(both.train_state.params)
    for i in range(2):
        one_cfg = train.load_config(None, TINY + ["total_env_steps=1000", f"seed={3 + i}"])
        one = train.run(one_cfg, tmp_path / f"s{i}", progress=False)
        returns.append(float(list(csv.DictReader(open(tmp_path / f"s{i}" / "metrics.csv")))[-1]["mean_return"]))
        ones.append(one.train_state.params)
        starts.append(actor_critic.make_chunks(one_cfg)[0](jax.random.PRNGKey(3 + i)).train_state.params)
        assert_same_training(mine[i], ones[i], starts[i])
    with pytest.raises(AssertionError):  # the other seed is another training: the check tells them apart
        assert_same_training(mine[1], ones[0], starts[0])
    # The CSV's spread over seeds: the return's from the two separate runs, the running evaluation's from
    # the evaluator scoring each seed of the saved run on the running evaluation's episodes.
    (row,) = list(csv.DictReader(open(tmp_path / "both" / "metrics.csv")))
    np.testing.assert_allclose(float(row["mean_return"]), np.mean(returns), rtol=1e-4)
    np.testing.assert_allclose(float(row["mean_return_se"]), abs(returns[0] - returns[1]) / 2, rtol=1e-3, atol=1e-6)
    argv = ["--checkpoint", str(tmp_path / "both"), "--episodes", "4", "--seed", str(rollout.DEFAULT_SEED + 1)]
    res = evaluate.main(argv + ["--no-figures", "--out", str(tmp_path / "r.json"), "--quiet"])
    seeds = [r["E_source"]["mean"] for r in res["runs"]]
    assert [r["policy"] for r in res["runs"]] == ["agent_seed3", "agent_seed4"]
    np.testing.assert_allclose(float(row["eval_E_source"]), np.mean(seeds), rtol=1e-5)
    np.testing.assert_allclose(float(row["eval_E_source_se"]), abs(seeds[0] - seeds[1]) / 2, rtol=1e-4, atol=1e-6)
    # The final evaluation of the two seeds: each seed against Greedy on the same episodes, then over seeds.
    cfg = train.load_config(None, sets + ["seeds=2"])
    s = evaluate.score_run(cfg, agent.host_params(both.train_state.params), tmp_path / "both", 6, progress=False)
    ratios = []
    for name in ("agent_seed3", "agent_seed4"):
        vs = s[name]["vs_greedy"]["E_source"]
        assert len(s[name]["scores"]["E_source"]) == 6 and vs["episodes"] == 6
        g, m = s["greedy"]["E_source"]["mean"], s[name]["E_source"]["mean"]
        np.testing.assert_allclose([vs["difference"]["mean"], vs["ratio"]["mean"]], [m - g, m / g], rtol=1e-9)
        ratios.append(m / g)
    over = s["agent"]["vs_greedy"]["E_source"]["ratio"]
    np.testing.assert_allclose([over["mean"], over["se"]], [np.mean(ratios), abs(ratios[0] - ratios[1]) / 2], rtol=1e-9)
    # The evaluator scores the saved two-seed run the same way: its seeds as one row, against Greedy.
    argv = ["--checkpoint", str(tmp_path / "both"), "--policy", "greedy", "--episodes", "6", "--no-figures"]
    res = evaluate.main(argv + ["--out", str(tmp_path / "e.json"), "--quiet"])
    assert res["agent"]["seeds"] == ["agent_seed3", "agent_seed4"]
    for key in ("E_source", "E_con"):
        np.testing.assert_allclose(res["agent"][key]["mean"], s["agent"][key]["mean"], rtol=1e-5)
        np.testing.assert_allclose(
            res["agent"]["vs_greedy"][key]["ratio"]["mean"], s["agent"]["vs_greedy"][key]["ratio"]["mean"], rtol=1e-5
        )
    # A vmapped run continues in turn (the checkpoint's layout is the same): one more chunk for each seed.
    more = train.run(dataclasses.replace(cfg, total_env_steps=2000), tmp_path / "both", resume=True, progress=False)
    assert more.update.shape == (2,) and list(np.asarray(more.update)) == [2 * cfg.updates_per_chunk] * 2
    assert [int(r["chunk"]) for r in csv.DictReader(open(tmp_path / "both" / "metrics.csv"))] == [0, 1]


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
    cfg = train.load_config(None, TINY + ["total_env_steps=2048"])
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


def test_a_run_saved_before_the_split_restores():
    """``tests/data/run_2026_12_15`` was written by the trainer as it stood on 2026-12-15 (one orbax item, the
    runner state; ``emd_solver`` keys in its config.yaml). Its parameters restore through ``agent.load``
    without building the trainer, equal to the checkpoint's own arrays read back by orbax with no target."""
    import orbax.checkpoint as ocp

    cfg, params = agent.load(LEGACY_RUN)
    assert cfg.env.reward == "sources" and cfg.env.emd.solver == "dual" and cfg.algorithm == "ppo"
    # It predates the γ schedule's and the source map's keys: it keeps the model it was trained with (the
    # paper's estimate), not today's defaults; a key it does hold (prior_every 5) and an override stay.
    inv = cfg.env.inverse
    assert (inv.prior_every, inv.refresh_iterations, inv.overrelax, inv.significance) == (5, 1, 1.0, 0.0)
    assert inv != SBLConfig(prior_every=5)  # the defaults differ (the check could fail)
    assert inv.noise_temper == 1.0 and cfg.train_noise_temper is None  # it learnt on its own (untempered) estimate
    over = agent.saved_config(LEGACY_RUN / "config.yaml", ["env.inverse.significance=0.5"]).env.inverse
    assert (over.overrelax, over.significance) == (1.0, 0.5)
    raw = ocp.StandardCheckpointer().restore((LEGACY_RUN / "checkpoints" / "0" / "default").resolve())
    ref = raw["train_state"]["params"]
    got, want = jax.tree.leaves(params), jax.tree.leaves(ref)
    assert len(got) == len(want) == 8  # two hidden layers, the policy and value heads
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # The evaluator scores it from the command line: test_cli_end_to_end (slow).


def test_the_agent_learns_untempered_and_is_scored_tempered(tiny_run):
    """``train_noise_temper``: the training environments' estimate is untempered (1) by default, the run's
    ``env`` (scored, deployed) tempered (``SBLConfig``'s 4); the rest of the environment the same. ``None``
    learns on ``env``'s; a temper below 1 is refused naming the key; the saved run records it."""
    cfg, _, out = tiny_run
    assert (cfg.train_noise_temper, cfg.env.inverse.noise_temper) == (1.0, 4.0)
    assert cfg.train_env.inverse.noise_temper == 1.0
    assert dataclasses.replace(cfg.train_env.inverse, noise_temper=4.0) == cfg.env.inverse
    assert dataclasses.replace(cfg.train_env, inverse=cfg.env.inverse) == cfg.env
    init, _ = actor_critic.make_update(cfg)
    runner = jax.eval_shape(init, jax.random.PRNGKey(0))  # the training environments' state, traced only
    assert runner.env_state.sbl.noise_temper == 1.0  # static: what the learner's estimate weighs by
    assert rollout.scoring_env(cfg.env).config.inverse.noise_temper == 4.0  # the running and final evaluations
    same = dataclasses.replace(cfg, train_noise_temper=None)
    assert same.train_env == same.env
    paper_yaml = str(ROOT / "configs" / "agents" / "concentration.yaml")
    paper = train.load_config(paper_yaml)  # no noise term learnt: the temper is inert, one environment
    assert paper.train_env == paper.env and paper.env.inverse.noise_temper == 4.0
    assert jax.eval_shape(actor_critic.make_update(same)[0], jax.random.PRNGKey(0)).env_state.sbl.noise_temper == 4.0
    for path, sets in ((None, TINY), (paper_yaml, [])):  # refused where it would be inert too
        with pytest.raises(ValueError, match="TrainConfig.train_noise_temper: .*must be in"):
            train.load_config(path, sets + ["train_noise_temper=0.5"])
    assert agent.load_config(out).train_noise_temper == 1.0


def test_new_checkpoints_hold_the_params_as_their_own_item(tiny_run):
    cfg, runner, out = tiny_run
    step = out / "checkpoints" / str(cfg.num_chunks - 1)
    assert {p.name for p in step.iterdir() if p.is_dir()} == {"runner", "params"}
    _, params = agent.load(out)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(runner.train_state.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # The restore needs only the network's shapes: the same tree as the trainer's, from eval_shape of init.
    abstract = agent.abstract_params(cfg)
    assert jax.tree.structure(abstract) == jax.tree.structure(runner.train_state.params)


def test_a_trained_run_is_scored_with_env_overrides_only(tiny_run, tmp_path, capsys):
    """``agent.deployed_config`` (``evaluate``/``robustness --checkpoint RUN --set``): env.* keys change, nothing
    else; a training key, or one that changes the network's inputs, is refused naming it."""
    cfg, _, out = tiny_run
    assert agent.deployed_config(out) == cfg
    got = agent.deployed_config(out, ["env.inverse.noise_temper=2", "env.t_max=5"])
    assert (got.env.inverse.noise_temper, got.env.t_max) == (2.0, 5)
    assert dataclasses.replace(got, env=cfg.env) == cfg
    assert dataclasses.replace(got.env, t_max=cfg.env.t_max, inverse=cfg.env.inverse) == cfg.env
    with pytest.raises(ValueError, match=r"--set lr=1: a trained run takes env\.\* keys only"):
        agent.deployed_config(out, ["lr=1"])
    with pytest.raises(ValueError, match="env.observation=compact_model on .*network differs"):
        agent.deployed_config(out, ["env.observation=compact_model"])
    with pytest.raises(SystemExit):  # the study's --set goes the same way, before anything compiles
        robustness.main(["--checkpoint", str(out), "--set", "ppo_clip=0.1", "--out", str(tmp_path / "r"), "--quiet"])
    assert "--set ppo_clip=0.1: a trained run takes env.* keys only" in capsys.readouterr().err


def test_lr_anneal_steps_with_the_scheduled_learning_rate():
    """``lr_anneal``: update ``u`` of ``T`` steps Adam with ``lr · (1 - u/T)``. Adam's step is linear in its
    learning rate, and its moments do not depend on it, so from the same state the annealed update ``u`` moves
    every parameter by ``1 - u/T`` times the move of update 0 (the full ``lr``, ``1 - 0/T = 1`` exactly), and
    leaves the same moments; the schedule's length is traced (one compile for every ``u`` and ``T``)."""
    base = TINY + ["algorithm=a2c", "total_env_steps=256"]
    anneal = train.load_config(None, base + ["lr_anneal=true"])
    init, update = actor_critic.make_update(anneal)
    step = jax.jit(lambda r, t: update(r, None, total_updates=t))
    runner = jax.jit(init)(jax.random.PRNGKey(3))
    at = lambda u: runner.replace(update=jnp.asarray(u, jnp.int32))  # noqa: E731
    full, m_full = step(at(0), 10)
    np.testing.assert_allclose(float(m_full["lr"]), anneal.lr, rtol=1e-6)
    for u, total in ((3, 10), (9, 10), (7, 40)):
        after, m = step(at(u), total)
        scale = 1.0 - u / total
        np.testing.assert_allclose(float(m["lr"]), anneal.lr * scale, rtol=1e-6)
        moved = 0.0
        for p0, pf, pa in zip(*(jax.tree.leaves(x.train_state.params) for x in (runner, full, after)), strict=True):
            df, da = np.asarray(pf, np.float64) - np.asarray(p0), np.asarray(pa, np.float64) - np.asarray(p0)
            np.testing.assert_allclose(da, scale * df, rtol=2e-3, atol=1e-9)
            moved = max(moved, float(np.abs(df).max()))
        assert moved > 0.1 * anneal.lr  # the full-lr update did move the parameters
        moments = (jax.tree.leaves(x.train_state.opt_state) for x in (after, full))
        for a, c in zip(*moments, strict=True):  # the same program: equal
            np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    assert step._cache_size() == 1
    with pytest.raises(ValueError, match="lr_anneal"):
        update(runner, None)
    with pytest.raises(ValueError, match="lr_anneal"):
        train.load_config(None, base + ["lr_anneal=sometimes"])


@pytest.mark.slow
@pytest.mark.parametrize("anneal", [False, True])
def test_make_train_in_one_jit_equals_the_chunked_path(anneal):
    """``jax.jit(make_train(cfg))(key)`` (the PureJaxRL entry point) and the CLI's chunks scan the same update
    (with ``lr_anneal`` too: the chunks get the run's length as an argument, ``make_train`` as a constant)."""
    cfg = train.load_config(
        None, TINY + ["total_env_steps=768", "algorithm=ppo", "ppo_minibatches=2", f"lr_anneal={anneal}"]
    )
    assert cfg.num_chunks == 1 and cfg.num_updates == 4
    whole, m = jax.jit(actor_critic.make_train(cfg))(jax.random.PRNGKey(5))
    init, update_chunk = actor_critic.make_chunks(cfg)
    runner = init(jax.random.PRNGKey(5))
    start = runner.train_state.params
    for _ in range(cfg.num_chunks):
        runner, summary = update_chunk(runner, cfg.num_updates)
    np.testing.assert_allclose(
        np.asarray(m["lr"]), cfg.lr * (1 - np.arange(4) / 4 if anneal else np.ones(4)), rtol=1e-6
    )
    assert int(whole.update) == int(runner.update) == cfg.num_updates
    # Two programs, float32: their round-off differs, and Adam grows it (tests/helpers.py).
    assert_same_training(whole.train_state.params, runner.train_state.params, start)
    assert m["loss"].shape == (cfg.num_updates,)
    np.testing.assert_allclose(float(actor_critic.reduce_metrics(m)["loss"]), float(summary["loss"]), rtol=1e-5)
    assert not np.allclose(np.asarray(jax.tree.leaves(whole.train_state.params)[1]), 0)


@pytest.mark.slow  # the evaluator's CLI end to end on a saved run: the slow tier's kind
def test_the_evaluator_scores_a_saved_run_as_the_run_did(tiny_run, tmp_path, capsys):
    """``python -m gsljax.evaluate --checkpoint`` on the saved run scores its agent exactly as the run's own
    running evaluation scored the same parameters (same episodes: seed ``DEFAULT_SEED + 1``); the finished
    run resumes to nothing; bad runs and flags are refused before anything compiles."""
    import shutil

    cfg, runner, src = tiny_run
    out = tmp_path / "run"
    shutil.copytree(src, out)
    res = evaluate.main(
        ["--checkpoint", str(out), "--episodes", str(cfg.eval_episodes), "--seed", str(rollout.DEFAULT_SEED + 1)]
        + ["--out", str(tmp_path / "a.json"), "--quiet"]
    )
    assert res["policy"] == "agent"
    last = list(csv.DictReader(open(out / "metrics.csv")))[-1]
    np.testing.assert_allclose(res["E_source"]["mean"], float(last["eval_E_source"]), rtol=1e-5)
    assert (tmp_path / "a_episode_agent.png").stat().st_size > 1000
    # --set env.*: the same agent scored with another estimate, as a rollout built by hand with that config.
    argv = ["--checkpoint", str(out), "--set", "env.inverse.gamma0=0.02", "--episodes", str(cfg.eval_episodes)]
    argv += ["--seed", str(rollout.DEFAULT_SEED + 1), "--out", str(tmp_path / "b.json"), "--quiet", "--no-figures"]
    other = evaluate.main(argv)
    inv = dataclasses.replace(cfg.env.inverse, gamma0=0.02)
    tcfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, inverse=inv))
    roll = rollout.rollout(
        rollout.scoring_env(tcfg.env), agent.policy(tcfg), cfg.eval_episodes, rollout.DEFAULT_SEED + 1,
        policy_params=runner.train_state.params, progress=False,
    )  # fmt: skip
    want = scores.summarise("agent", roll, tcfg.env.t_max, rollout.DEFAULT_SEED + 1, tcfg.env)
    np.testing.assert_allclose(other["E_source"]["mean"], want["E_source"]["mean"], rtol=1e-6)
    assert other["E_source"]["mean"] != res["E_source"]["mean"]  # the override took effect
    # Resuming a finished run does nothing more and succeeds (its saved config round-trips).
    train.main(["--resume", str(out), "--quiet", "--eval-episodes", "0"])
    assert len(list(csv.DictReader(open(out / "metrics.csv")))) == cfg.num_chunks
    with pytest.raises(SystemExit):
        train.main(["--resume", str(tmp_path / "nowhere"), "--quiet"])
    assert "no config.yaml" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a second run into the same directory would clobber the first
        train.main(sum((["--set", s] for s in TINY), []) + ["--out", str(out), "--quiet"])
    assert "already holds a run" in capsys.readouterr().err
    for args, msg in (
        (["--num-processes", "2"], "--num-processes: only with --distributed"),
        (["--distributed", "--num-processes", "2", "--process-id", "2"], "--process-id must be in [0, 2)"),
    ):
        with pytest.raises(SystemExit):
            train.main(args + ["--out", str(tmp_path / "x"), "--quiet"])
        assert msg in capsys.readouterr().err


def test_a_trained_run_drives_a_mission_with_its_logits_masked(tiny_run):
    """gsljax.field.mission with a run directory: the waypoint is the allowed move of largest logit (the network
    applied to the mission's observation); blocking it gives the next best; bad pairings are refused."""
    from gsljax.env import GasSourceEnv
    from gsljax.field.mission import Mission
    from gsljax.grid import MOVES

    cfg, _, out = tiny_run
    m = Mission(area=(5, 5), grid=(5, 5), wind=(0.2, 0.0), diffusivity=1.0, policy=str(out), max_rate=1.0)
    for x, y, v in ((2.5, 2.5, 0.05), (2.2, 2.9, 0.07)):
        m.observe(x, y, v)
    params = agent.load_params(out, cfg)
    env = GasSourceEnv(m._core.env_config)
    logits = np.asarray(agent.policy(cfg).scores(None, env.get_obs(m.state), m.state, params))
    order = [int(a) for a in np.argsort(-logits)]  # from (2, 2) every move stays on the 5 x 5 grid
    pos = np.array(m.cell)
    for a in order[:3]:
        target = pos + MOVES[a]
        assert m.next_waypoint() == m.area.centre(target)
        m.mark_unreachable(*m.area.centre(target))
    with pytest.raises(ValueError, match="max_rate"):
        Mission(area=(5, 5), grid=(5, 5), wind=(0.0, 0.0), diffusivity=1.0, policy=str(out))
    with pytest.raises(ValueError, match="policy_options: only a named policy"):
        Mission(area=(5, 5), grid=(5, 5), wind=(0.0, 0.0), diffusivity=1.0, policy=str(out), policy_options={"a": 1})
    with pytest.raises(ValueError, match="trained on a 5 x 5 grid"):
        Mission(area=(6, 6), grid=(6, 6), wind=(0.0, 0.0), diffusivity=1.0, policy=str(out), max_rate=1.0)
