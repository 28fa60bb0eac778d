"""The comparison figure of training runs (``python -m gsljax.plots``): inputs checked, the figure written."""

import json

import numpy as np
import pytest

from gsljax import plots


def _summary(mean, seeds=1, episodes=10, seed=0, t=8):
    def score(m):
        return {"E_source": {"mean": m, "se": 0.5}, "E_con": {"mean": m + 1, "se": 0.4}}

    def entry(m):
        curve = list(np.linspace(1.0, 0.1, t + 1))
        return {**score(m), "per_step": {"e_source": curve, "e_con": curve}}

    s = {"greedy": entry(30.0), "random": entry(75.0), "episodes": episodes, "seed": seed}
    if seeds == 1:
        s["agent"] = entry(mean)
    else:
        names = [f"agent_seed{i}" for i in range(seeds)]
        s.update({n: entry(mean + i) for i, n in enumerate(names)})
        s["agent"] = {"seeds": names, **score(mean + (seeds - 1) / 2)}
    return s


def test_agent_curves_one_row_per_seed():
    assert plots._agent_curves(_summary(20.0), "e_source").shape == (1, 9)
    assert plots._agent_curves(_summary(20.0, seeds=3), "e_source").shape == (3, 9)


def test_compare_runs_cli(tmp_path, capsys):
    for name, s in (("a", _summary(20.0)), ("b", _summary(25.0, seeds=3)), ("c", _summary(25.0, episodes=99))):
        (tmp_path / name).mkdir()
        (tmp_path / name / "eval.json").write_text(json.dumps(s))
    out = tmp_path / "fig.png"
    plots.main(["--run", f"A={tmp_path / 'a'}", "--run", f"B={tmp_path / 'b'}", "--out", str(out)])
    assert out.stat().st_size > 10_000
    bad = [
        (["--run", f"A={tmp_path / 'a'}", "--run", f"C={tmp_path / 'c'}"], "scores would not compare"),
        (["--run", f"A={tmp_path / 'nowhere'}"], "does not exist"),
        (["--run", str(tmp_path / "a")], "expected LABEL=DIR"),
    ]
    for args, msg in bad:
        with pytest.raises(SystemExit):
            plots.main(args + ["--out", str(out)])
        assert msg in capsys.readouterr().err
    with pytest.raises(ValueError, match="no runs"):
        plots.compare_runs({}, out)


def _metrics(path, chunks=6, every=2, start=8.0):
    rows = ["chunk,update,env_steps,episodes,mean_return,eval_E_source"]
    for c in range(chunks):
        ev = 40.0 - c if (c + 1) % every == 0 or c == chunks - 1 else float("nan")
        rows.append(f"{c},{20 * (c + 1)},{102400 * (c + 1)},900,{start + c},{ev}")
    path.mkdir()
    (path / "metrics.csv").write_text("\n".join(rows) + "\n")


def test_convergence_figure_from_metrics_csv(tmp_path, capsys):
    """Fig. 5: learning curves of several runs from their metrics.csv (NaN rows of the running evaluation
    skipped), Greedy's line from the first run's eval.json where it has one; bad input named."""
    _metrics(tmp_path / "a")
    _metrics(tmp_path / "b", start=5.0)
    (tmp_path / "a" / "eval.json").write_text(json.dumps(_summary(20.0)))
    cols = plots._read_metrics(tmp_path / "a" / "metrics.csv")
    assert cols["env_steps"][-1] == 6 * 102400 and int(np.isfinite(cols["eval_E_source"]).sum()) == 3
    out = tmp_path / "fig5.png"
    plots.main(["--convergence", "--run", f"A={tmp_path / 'a'}", "--run", f"B={tmp_path / 'b'}", "--out", str(out)])
    assert out.stat().st_size > 10_000 and "wrote" in capsys.readouterr().out
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "metrics.csv").write_text("chunk,loss\n0,1.0\n")
    for args, msg in (
        (["--run", f"N={tmp_path / 'nowhere'}"], "not a training run"),
        (["--run", f"C={tmp_path / 'c'}"], "expected rows with columns"),
    ):
        with pytest.raises(SystemExit):
            plots.main(["--convergence", *args, "--out", str(out)])
        assert msg in capsys.readouterr().err
    with pytest.raises(ValueError, match="no runs"):
        plots.convergence({}, out)


def test_convergence_draws_seed_bands_and_final_scores(tmp_path):
    """A --seeds run's CSV carries the standard errors over seeds: ± one SE is drawn around its curves, where
    the rows have one (a run resumed across the columns' introduction has empty cells first); the final
    evaluation's agent score over seeds is drawn at the last step. Older CSVs (no SE columns) still read."""
    rows = ["chunk,update,env_steps,episodes,mean_return,eval_E_source,mean_return_se,eval_E_source_se"]
    rows += ["0,20,102400,900,8.0,40.0,,", "1,40,204800,900,9.0,nan,0.25,nan", "2,60,307200,900,10.0,38.0,0.5,1.5"]
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "metrics.csv").write_text("\n".join(rows) + "\n")
    _metrics(tmp_path / "b")
    final = _summary(36.0, seeds=3)  # agent over seeds: 37.0 +- 0.5
    drawn = plots.convergence(
        {"A": tmp_path / "a" / "metrics.csv", "B": tmp_path / "b" / "metrics.csv"},
        tmp_path / "f.png",
        reference=final,
        finals={"A": final},
    )
    a = drawn["A"]
    np.testing.assert_array_equal(a["return_se"], [np.nan, 0.25, 0.5])
    np.testing.assert_array_equal(a["eval_steps"], [102400, 307200])
    np.testing.assert_array_equal(a["E_source_se"], [np.nan, 1.5])
    assert a["final"] == (307200.0, 37.0, 0.5)
    assert drawn["B"]["final"] is None and np.isnan(drawn["B"]["E_source_se"]).all()
    old = plots._read_metrics("tests/data/run_2026_12_15/metrics.csv")  # logged before the SE columns
    assert np.isnan(old["eval_E_source_se"]).all() and np.isfinite(old["mean_return"]).all()


def test_convergence_greedy_on_the_running_episodes(tmp_path):
    """The running curves' reference: Greedy scored on the trainer's running-evaluation episodes, equal to the
    evaluator's Greedy on those episodes (``--seed RUNNING_SEED --episodes eval_episodes``) and not to the final
    evaluation's; runs that differ only in the observation share it (Greedy reads the model, not the
    observation); a run without a config.yaml or without a running evaluation adds none."""
    import dataclasses

    import yaml

    from gsljax import config as config_lib
    from gsljax import evaluate, train
    from tests.conftest import TINY

    cfg = train.load_config(None, TINY + ["eval_episodes=4"])
    runs = {}
    for label, obs, n in (("A", "compact", 4), ("B", "compact_model", 4), ("Z", "compact", 0)):
        runs[label] = tmp_path / label
        _metrics(runs[label])
        c = dataclasses.replace(cfg, eval_episodes=n, env=dataclasses.replace(cfg.env, observation=obs))
        (runs[label] / "config.yaml").write_text(yaml.safe_dump(config_lib.to_dict(c), sort_keys=False))
    runs["C"] = tmp_path / "c"
    _metrics(runs["C"])
    ((text, g),) = plots._running_references(runs).items()
    assert text == "Greedy, running-evaluation episodes (4)"
    (tmp_path / "env.yaml").write_text(yaml.safe_dump({"env": config_lib.to_dict(cfg.env)}))
    argv = ["--policy", "greedy", "--episodes", "4", "--config", str(tmp_path / "env.yaml"), "--no-figures", "--quiet"]
    on = evaluate.main(argv + ["--seed", str(evaluate.RUNNING_SEED), "--out", str(tmp_path / "g.json")])
    np.testing.assert_allclose([g["mean"], g["se"]], [on["E_source"]["mean"], on["E_source"]["se"]], rtol=1e-6)
    off = evaluate.main(argv + ["--seed", str(evaluate.DEFAULT_SEED), "--out", str(tmp_path / "f.json")])
    assert off["E_source"]["mean"] != g["mean"]  # the final evaluation's episodes are others
    out = tmp_path / "fig5.png"
    plots.main(["--convergence", *(f"--run={k}={d}" for k, d in runs.items()), "--out", str(out)])
    assert out.stat().st_size > 10_000
