"""The evaluator (gsljax.evaluation): the rollout engine's bookkeeping and scores against hand computations,
several policies in one program, and the CLI."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import metrics, policies
from gsljax.env import EnvConfig, GasSourceEnv
from gsljax.evaluation import evaluate, rollout, scores
from tests.conftest import small_config, subprocess_env

SMALL = small_config()  # 7 x 6, shared with the environment tests (tests/conftest.py)


def _plus_x(key, obs, state):  # walks off the +x border: every episode ends early
    return jnp.int32(0)


def _reported(state):
    """The source map the scores compare (docs/model.md §5j), by hand from the state's posterior."""
    u, var, k = np.asarray(state.sbl.post.u_mean), np.asarray(state.sbl.post.u_var), SMALL.inverse.significance
    kept = np.where(u > k * np.sqrt(np.maximum(var, 0.0)), u, 0.0)
    return jnp.asarray(kept if np.any(kept > 0) else np.maximum(u, 0.0))


def test_rollout_bookkeeping_and_scores_by_hand():
    env = rollout.scoring_env(SMALL)  # the reward the evaluator runs with (scores do not depend on it)

    n = 5
    roll = rollout.rollout(env, _plus_x, n, seed=5, progress=False, chunk=3)
    t_max = SMALL.t_max
    assert roll["e_source"].shape == (n, t_max + 1) and roll["pos"].shape == (n, t_max + 1, 2)
    keys = jax.random.split(rollout.episode_keys(5), n)
    root = jax.random.fold_in(keys[0], 1)  # the rollout's per-step keys (rollout.rollouts)
    step = jax.jit(env.step)
    assert roll["t_end"].min() < roll["t_end"].max()  # rows end at different steps
    for i in range(n):
        _, s0 = env.reset(keys[i])
        t_end = SMALL.shape[0] - 1 - int(s0.pos[0])
        assert roll["t_end"][i] == min(t_end, t_max) and roll["left_grid"][i] == (t_end < t_max)
        e0 = float(metrics.emd(_reported(s0), s0.scenario.u, truth_support=3))
        np.testing.assert_allclose(roll["e_source"][i, 0], e0, rtol=1e-4)
        np.testing.assert_allclose(
            roll["e_con"][i, 0], float(metrics.l2_error(s0.sbl.post.f_mean, s0.scenario.f)), rtol=1e-5
        )
        te = roll["t_end"][i]
        assert (roll["e_source"][i, te:] == roll["e_source"][i, te]).all()  # held after t'
        assert (roll["pos"][i, : te + 1, 0] == s0.pos[0] + np.arange(te + 1)).all()
        # Every counted step's EMD, by hand from the episode stepped alone with the rollout's keys (the
        # rollout computes it only on the rows whose episode is still alive: rows are gathered, not mixed).
        state = s0
        for t in range(1, te + 1):
            k_env = jax.random.split(jax.random.fold_in(root, t))[1]
            _, _, _, _, _, info = step(jax.random.split(k_env, n)[i], state, jnp.int32(0))
            state = info["final_state"]
            e = float(metrics.emd(_reported(state), state.scenario.u, truth_support=3))
            np.testing.assert_allclose(roll["e_source"][i, t], e, rtol=1e-4, err_msg=f"episode {i} step {t}")
    res = scores.summarise("plus_x", roll, t_max, 5, SMALL)
    for key, err in (("E_source", "e_source"), ("E_con", "e_con")):
        e = roll[err].astype(np.float64)
        hand = [
            (e[i, : roll["t_end"][i] + 1].sum() + e[i, roll["t_end"][i]] * (t_max - roll["t_end"][i])) / e[i, 0]
            for i in range(n)
        ]  # eqs. (17)-(18)
        np.testing.assert_allclose(res[key]["mean"], np.mean(hand), rtol=1e-5)
        np.testing.assert_allclose(res[key]["se"], np.std(hand, ddof=1) / np.sqrt(n), rtol=1e-4)
        np.testing.assert_allclose(np.sum(res["per_step"][err]), np.mean(hand), rtol=1e-5)


def test_rollouts_of_several_policies_equal_each_alone(monkeypatch):
    """Several policies in one batched rollout program (``rollout.rollouts``) give each the rollout it gets
    alone (in one batch): the same episodes, the same per-step keys (Random's moves), each row its own
    policy's action — a user's policy without a program key, and one with traced parameters (twice, with
    other values: its paths follow from its rule) — with the episodes cut into pieces (8 rows: pieces of 2
    of the 5 episodes, the last one short)."""
    from gsljax.evaluation import rollout
    from gsljax.grid import MOVES

    def turn(key, obs, state, pp):  # a "trained" policy: its action depends on its parameters
        return (state.pos[0] + state.pos[1] + pp) % 4

    monkeypatch.setattr(rollout, "PIECE_ROWS", 8)
    env = rollout.scoring_env(SMALL)
    runs = [(policies.make("random", SMALL), None), (turn, jnp.int32(1)), (_plus_x, None), (turn, jnp.int32(2))]
    n = 5
    together = rollout.rollouts(env, runs, n, seed=7, progress=False, chunk=3)
    assert len(together) == len(runs)
    monkeypatch.setattr(rollout, "PIECE_ROWS", 256)
    for (pol, pp), got in zip(runs, together, strict=True):
        if pol is turn:  # each step the move its rule gives, from the same start as every other policy's
            pos, t_end = got["pos"], got["t_end"]
            assert (pos[:, 0] == together[0]["pos"][:, 0]).all()
            for i in range(n):
                for t in range(t_end[i]):
                    step = MOVES[(pos[i, t, 0] + pos[i, t, 1] + int(pp)) % 4]
                    np.testing.assert_array_equal(pos[i, t + 1], pos[i, t] + step)
            continue
        alone = rollout.rollout(env, pol, n, seed=7, progress=False, chunk=3, policy_params=pp)
        for k in ("pos", "t_end", "left_grid", "nonfinite"):
            np.testing.assert_array_equal(got[k], alone[k], err_msg=k)
        for k in ("e_source", "e_con"):
            np.testing.assert_allclose(got[k], alone[k], rtol=1e-4, atol=1e-5, err_msg=k)  # float32 round-off
        for k in ("u_true", "u_mean", "f_var", "pos"):
            np.testing.assert_allclose(got["example"][k], alone["example"][k], rtol=1e-4, atol=1e-5, err_msg=k)
        assert got["example"]["t_end"] == alone["example"]["t_end"]
    # the policies really differ (else the test could not fail on a mix-up of rows)
    assert len({tuple(r["pos"][:, 1:3].ravel()) for r in together}) == len(runs)
    with pytest.raises(ValueError, match="at least one"):
        rollout.rollouts(env, [], n)


@pytest.mark.slow
def test_greedy_beats_random():
    cfg = dataclasses.replace(EnvConfig(), t_max=60, reward="model_free")
    env = GasSourceEnv(cfg)
    e_source = {}
    for name in ("greedy", "random"):
        roll = rollout.rollout(env, policies.make(name, cfg), 48, seed=3, progress=False)
        e_source[name] = scores.summarise(name, roll, cfg.t_max, 3, cfg)["E_source"]["mean"]
    assert e_source["greedy"] < 0.8 * e_source["random"]


@pytest.mark.slow
def test_cli_end_to_end(tmp_path, capsys):
    cfg = tmp_path / "small.yaml"
    cfg.write_text("env:\n  t_max: 8\n  scenario:\n    shape: [8, 8]\n    border: 1\n")
    out = tmp_path / "r.json"
    evaluate.main(
        [
            "--policy",
            "greedy",
            "random",
            "--episodes",
            "5",
            "--seed",
            "2",
            "--out",
            str(out),
            "--config",
            str(cfg),
            "--quiet",
        ]
    )
    runs = json.loads(out.read_text())["runs"]
    assert [r["policy"] for r in runs] == ["greedy", "random"]
    for r in runs:
        assert r["episodes"] == 5 and r["seed"] == 2 and r["config"]["t_max"] == 8
        assert set(r["E_source"]) == {"mean", "se"} and set(r["E_con"]) == {"mean", "se"}
        assert len(r["per_step"]["e_source"]) == len(r["per_step"]["e_con"]) == 9
        assert np.isfinite(r["E_source"]["mean"]) and r["E_source"]["mean"] > 0
    greedy, rand = runs
    assert "vs_greedy" not in greedy and rand["vs_greedy"]["E_source"]["episodes"] == 5
    assert len(rand["scores"]["E_source"]) == len(rand["scores"]["E_con"]) == 5
    np.testing.assert_allclose(np.mean(rand["scores"]["E_source"]), rand["E_source"]["mean"], rtol=1e-9)
    d = np.subtract(rand["scores"]["E_con"], greedy["scores"]["E_con"])
    np.testing.assert_allclose(
        [rand["vs_greedy"]["E_con"]["difference"]["mean"], rand["vs_greedy"]["E_con"]["difference"]["se"]],
        [d.mean(), d.std(ddof=1) / np.sqrt(5)],
        rtol=1e-9,
    )
    assert "random - greedy: E_source" in capsys.readouterr().out
    assert (tmp_path / "r_per_step.png").stat().st_size > 1000
    assert (tmp_path / "r_episode_greedy.png").stat().st_size > 1000
    out1 = tmp_path / "one.json"
    evaluate.main(
        [
            "--policy",
            "oracle",
            "lookahead",
            "--horizon",
            "1",
            "--criterion",
            "window",
            "--episodes",
            "3",
            "--out",
            str(out1),
            "--config",
            str(cfg),
            "--grid",
            "9",
            "--no-figures",
            "--quiet",
        ]
    )
    oracle, look = json.loads(out1.read_text())["runs"]
    assert oracle["policy"] == "oracle" and oracle["config"]["scenario"]["shape"] == [9, 9]
    assert look["policy"] == "lookahead_h1"
    assert look["policy_options"] == {"horizon": 1, "criterion": "window", "beam": 256}
    assert "oracle" in capsys.readouterr().out


@pytest.mark.parametrize(
    "text, match",
    [("train:\n  lr: 1\n", "unknown section"), ("env:\n  tmax: 3\n", "unknown key"), ("env:\n  t_max: 0\n", "t_max")],
)
def test_cli_rejects_bad_configs(tmp_path, capsys, text, match):
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(SystemExit):
        evaluate.main(["--config", str(bad), "--episodes", "2", "--out", str(tmp_path / "x.json")])
    assert match in capsys.readouterr().err


def test_cli_refuses_a_comparison_with_a_policy_it_does_not_score(tmp_path, capsys):
    for argv in (["--policy", "greedy", "random", "--versus", "oracle"], ["--policy", "greedy", "--versus", "greedy"]):
        with pytest.raises(SystemExit):
            evaluate.main(argv + ["--episodes", "2", "--out", str(tmp_path / "x.json")])
        assert "--versus" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_runs_a_grid_float32_cannot_solve_in_float64(tmp_path):
    """--grid 16 is beyond float32's reach: the CLI switches to float64 (in its own process) and scores."""
    import subprocess
    import sys

    cfg = tmp_path / "short.yaml"
    cfg.write_text("env:\n  t_max: 4\n")
    out = tmp_path / "g16.json"
    cmd = [sys.executable, "-m", "gsljax.evaluate", "--policy", "greedy", "--episodes", "2", "--grid", "16"]
    cmd += ["--config", str(cfg), "--out", str(out), "--no-figures", "--quiet"]
    res = subprocess.run(
        cmd, capture_output=True, text=True, timeout=600, cwd=Path(__file__).parent.parent, env=subprocess_env()
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert "running in float64" in res.stdout
    r = json.loads(out.read_text())
    assert r["config"]["scenario"]["shape"] == [16, 16] and np.isfinite(r["E_con"]["mean"])
