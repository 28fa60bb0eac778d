"""The comparison figure of training runs (``python -m gsljax.plots``): inputs checked, the figure written."""

import json

import numpy as np
import pytest

from gsljax import figures
from gsljax.evaluation import compare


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
    assert figures._agent_curves(_summary(20.0), "e_source").shape == (1, 9)
    assert figures._agent_curves(_summary(20.0, seeds=3), "e_source").shape == (3, 9)


def test_compare_runs_cli(tmp_path, capsys):
    for name, s in (("a", _summary(20.0)), ("b", _summary(25.0, seeds=3)), ("c", _summary(25.0, episodes=99))):
        (tmp_path / name).mkdir()
        (tmp_path / name / "eval.json").write_text(json.dumps(s))
    out = tmp_path / "fig.png"
    compare.main(["--run", f"A={tmp_path / 'a'}", "--run", f"B={tmp_path / 'b'}", "--out", str(out)])
    assert out.stat().st_size > 10_000
    bad = [
        (["--run", f"A={tmp_path / 'a'}", "--run", f"C={tmp_path / 'c'}"], "scores would not compare"),
        (["--run", f"A={tmp_path / 'nowhere'}"], "does not exist"),
        (["--run", str(tmp_path / "a")], "expected LABEL=DIR"),
    ]
    for args, msg in bad:
        with pytest.raises(SystemExit):
            compare.main(args + ["--out", str(out)])
        assert msg in capsys.readouterr().err
    with pytest.raises(ValueError, match="no runs"):
        figures.compare_runs({}, out)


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
    cols = figures._read_metrics(tmp_path / "a" / "metrics.csv")
    assert cols["env_steps"][-1] == 6 * 102400 and int(np.isfinite(cols["eval_E_source"]).sum()) == 3
    out = tmp_path / "fig5.png"
    compare.main(["--convergence", "--run", f"A={tmp_path / 'a'}", "--run", f"B={tmp_path / 'b'}", "--out", str(out)])
    assert out.stat().st_size > 10_000 and "wrote" in capsys.readouterr().out
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "metrics.csv").write_text("chunk,loss\n0,1.0\n")
    for args, msg in (
        (["--run", f"N={tmp_path / 'nowhere'}"], "not a training run"),
        (["--run", f"C={tmp_path / 'c'}"], "expected rows with columns"),
    ):
        with pytest.raises(SystemExit):
            compare.main(["--convergence", *args, "--out", str(out)])
        assert msg in capsys.readouterr().err
    with pytest.raises(ValueError, match="no runs"):
        figures.convergence({}, out)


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
    drawn = figures.convergence(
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
    old = figures._read_metrics("tests/data/run_2026_12_15/metrics.csv")  # logged before the SE columns
    assert np.isnan(old["eval_E_source_se"]).all() and np.isfinite(old["mean_return"]).all()


@pytest.mark.slow  # a CLI end to end (training, evaluation, the study): the slow tier's kind
def test_convergence_greedy_on_the_running_episodes(tmp_path):
    """The running curves' reference: Greedy scored on the trainer's running-evaluation episodes, equal to the
    evaluator's Greedy on those episodes (``--seed RUNNING_SEED --episodes eval_episodes``) and not to the final
    evaluation's; runs that differ only in the observation share it (Greedy reads the model, not the
    observation); a run without a config.yaml or without a running evaluation adds none."""
    import dataclasses

    import yaml

    from gsljax import config as config_lib
    from gsljax.evaluation import evaluate, rollout
    from gsljax.training import run as train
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
    ((text, g),) = compare.running_references(runs).items()
    assert text == "Greedy, running-evaluation episodes (4)"
    (tmp_path / "env.yaml").write_text(yaml.safe_dump({"env": config_lib.to_dict(cfg.env)}))
    argv = ["--policy", "greedy", "--episodes", "4", "--config", str(tmp_path / "env.yaml"), "--no-figures", "--quiet"]
    on = evaluate.main(argv + ["--seed", str(rollout.RUNNING_SEED), "--out", str(tmp_path / "g.json")])
    np.testing.assert_allclose([g["mean"], g["se"]], [on["E_source"]["mean"], on["E_source"]["se"]], rtol=1e-6)
    off = evaluate.main(argv + ["--seed", str(rollout.DEFAULT_SEED), "--out", str(tmp_path / "f.json")])
    assert off["E_source"]["mean"] != g["mean"]  # the final evaluation's episodes are others
    out = tmp_path / "fig5.png"
    compare.main(["--convergence", *(f"--run={k}={d}" for k, d in runs.items()), "--out", str(out)])
    assert out.stat().st_size > 10_000


def test_runs_table_from_the_runs_eval_json(tmp_path, capsys):
    """Table 1 from finished runs: a --seeds run's row is the mean ± SE over its seeds' scores and of their
    paired ratios to Greedy (computed here by hand), with each seed's score; a one-seed run's row is its
    score ± over episodes; Greedy and Random come from the first run; --table is refused with --convergence."""
    from gsljax.evaluation import scores

    def vs(ratio):
        one = {"difference": {"mean": 0.0, "se": 0.1}, "ratio": {"mean": ratio, "se": 0.01}}
        return {"E_source": one, "E_con": one}

    multi = _summary(20.0, seeds=3)  # seeds score 20, 21, 22 (E_con 21, 22, 23)
    for i, r in enumerate((0.8, 0.9, 1.3)):
        multi[f"agent_seed{i}"]["vs_greedy"] = vs(r)
    multi["agent"] = scores.over_seeds({n: multi[n] for n in multi["agent"]["seeds"]}, "greedy")
    single = _summary(27.0)
    single["agent"]["vs_greedy"] = vs(0.9)
    table = compare.runs_table({"Three seeds": multi, "One seed": single})
    cells = [[c.strip() for c in line.split("|")[1:-1]] for line in table.splitlines() if line.startswith("| ")]
    rows = {c[0]: c[1:] for c in cells}
    se = 1 / np.sqrt(3)  # the standard error of (20, 21, 22) and of (21, 22, 23)
    r_se = np.std([0.8, 0.9, 1.3], ddof=1) / np.sqrt(3)  # of the ratios, whose mean is 1
    three = ["3", f"21.00 ± {se:.2f}", f"22.00 ± {se:.2f}", "20.00, 21.00, 22.00", f"1.000 ± {r_se:.3f}"]
    assert rows["Three seeds"] == three + [f"1.000 ± {r_se:.3f}"]
    assert rows["One seed"] == ["1", "27.00 ± 0.50", "28.00 ± 0.40", "27.00", "0.900 ± 0.010", "0.900 ± 0.010"]
    assert rows["Greedy"][1:3] == ["30.00 ± 0.50", "31.00 ± 0.40"] and rows["Random"][1] == "75.00 ± 0.50"
    for name, s in (("a", multi), ("b", single)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "eval.json").write_text(json.dumps(s))
    md = tmp_path / "table1.md"
    args = ["--run", f"A={tmp_path / 'a'}", "--run", f"B={tmp_path / 'b'}", "--out", str(tmp_path / "f.png")]
    compare.main(args + ["--table", str(md)])
    assert md.read_text() == compare.runs_table({"A": multi, "B": single}) and "wrote" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        compare.main(args + ["--table", str(md), "--convergence"])
    assert "without --convergence" in capsys.readouterr().err
    for bad in (["--table", str(tmp_path / "no" / "t.md")], ["--out", str(tmp_path / "no" / "f.png")]):
        with pytest.raises(SystemExit) as exit_:
            compare.main(args + bad)
        assert exit_.value.code == 2 and "does not exist" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no runs"):
        compare.runs_table({})
