"""Shipped configs load, equal the library defaults, and the demo CLI runs end to end."""

import dataclasses
from pathlib import Path

import pytest
import yaml

from gsljax import __main__ as demo
from gsljax import config, inverse
from gsljax.physics import scenario

ROOT = Path(__file__).resolve().parents[1]


def test_core_yaml_equals_defaults():
    data = yaml.safe_load((ROOT / "configs" / "core.yaml").read_text())
    assert config.from_dict(scenario.ScenarioConfig, data["scenario"]) == scenario.ScenarioConfig()
    assert config.from_dict(inverse.SBLConfig, data["inverse"]) == inverse.SBLConfig()


def test_unknown_key_rejected(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("inverse:\n  tau_z: 3\n")
    with pytest.raises(SystemExit):
        demo.main(["--config", str(bad), "--scenarios", "2", "--steps", "3"])
    assert "inverse: unknown key(s) ['tau_z']" in capsys.readouterr().err


def test_demo_cli_end_to_end(capsys):
    small = ["--set", "scenario.shape=[6, 6]", "--set", "scenario.border=1", "--set", "inverse.iterations=5"]
    demo.main(["--scenarios", "8", "--steps", "20", "--config", str(ROOT / "configs" / "core.yaml")] + small)
    out = capsys.readouterr().out
    assert "8 scenarios on 6x6" in out and "5 iterations" in out
    assert "EMD(u_hat, u)" in out and "nan" not in out.lower()


def test_env_yaml_equals_defaults():
    from gsljax.env import EnvConfig
    from gsljax.evaluation import evaluate

    assert evaluate.load_env_config(str(ROOT / "configs" / "env.yaml")) == EnvConfig()


def test_default_yaml_is_the_cli_default():
    from gsljax.training import run as train

    assert train.load_config(str(ROOT / "configs" / "default.yaml")) == train.TrainConfig()


# ---------------------------------------------------------------------------------------------------------
# Configs convert their fields to the declared types (gsljax.config.convert_fields)


def test_yaml_numbers_without_a_dot_are_numbers(tmp_path):
    """PyYAML reads ``1e-4`` (no dot) as the string '1e-4'; the config must still hold the float."""
    from gsljax.training import run as train

    path = tmp_path / "run.yaml"
    path.write_text("lr: 1e-4\ntotal_env_steps: 2e6\nnormalize_advantages: 'false'\nenv:\n  inverse:\n    tau_s: 1e3\n")
    assert yaml.safe_load(path.read_text())["lr"] == "1e-4"  # what PyYAML does
    cfg = train.load_config(str(path))
    assert cfg.lr == 1e-4 and type(cfg.lr) is float
    assert cfg.total_env_steps == 2_000_000 and type(cfg.total_env_steps) is int
    assert cfg.normalize_advantages is False
    assert cfg.env.inverse.tau_s == 1000.0 and type(cfg.env.inverse.tau_s) is float
    # --set values go the same way.
    cfg = train.load_config(None, ["lr=5e-4", "env.scenario.shape=[6, 7]", "seed=3"])
    assert cfg.lr == 5e-4 and cfg.env.shape == (6, 7) and cfg.seed == 3


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: inverse.SBLConfig(tau_s="abc"), "SBLConfig.tau_s: expected a number, got 'abc'"),
        (lambda: inverse.SBLConfig(iterations=2.5), "SBLConfig.iterations: expected an integer, got 2.5"),
        (lambda: inverse.SBLConfig(iterations=True), "SBLConfig.iterations: expected an integer, got True"),
        (lambda: inverse.SBLConfig(tau_m=[1.0]), r"SBLConfig.tau_m: expected a number, got \[1.0\]"),
        (lambda: inverse.SBLConfig(learn_tau_m="maybe"), "SBLConfig.learn_tau_m: expected true or false, got 'maybe'"),
        (lambda: scenario.ScenarioConfig(shape=(5,)), "ScenarioConfig.shape: expected tuple"),
        (lambda: scenario.ScenarioConfig(shape="5x5"), "ScenarioConfig.shape: expected tuple"),
        (lambda: scenario.ScenarioConfig(max_sources="many"), "ScenarioConfig.max_sources: expected an integer"),
    ],
)
def test_values_that_do_not_convert_name_their_field(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_conversions_by_type():
    cfg = inverse.SBLConfig(tau_s="1e3", tau_m=10000, iterations="12", prior_every=5.0)
    assert (cfg.tau_s, cfg.tau_m, cfg.iterations, cfg.prior_every) == (1000.0, 10000.0, 12, 5)
    assert all(
        type(v) is t
        for v, t in zip((cfg.tau_s, cfg.tau_m, cfg.iterations, cfg.prior_every), (float, float, int, int), strict=True)
    )
    assert scenario.ScenarioConfig(shape=[9, "8"]).shape == (9, 8)
    assert cfg == inverse.SBLConfig(tau_s=1000.0, tau_m=1e4, iterations=12, prior_every=5)  # converted: equal


def test_bad_yaml_and_set_values_are_clear(tmp_path):
    from gsljax.training import run as train

    path = tmp_path / "run.yaml"
    path.write_text("env:\n  inverse:\n    tau_s: abc\n")
    with pytest.raises(ValueError, match="SBLConfig.tau_s: expected a number, got 'abc'"):
        train.load_config(str(path))
    path.write_text("lr: [1, 2\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        train.load_config(str(path))
    with pytest.raises(ValueError, match="cannot read the config"):
        train.load_config(str(tmp_path / "missing.yaml"))
    with pytest.raises(ValueError, match="TrainConfig.num_envs: expected an integer, got 'lots'"):
        train.load_config(None, ["num_envs=lots"])


def test_retired_env_keys_still_load():
    """Run directories saved before the EMD options object wrote ``emd_solver``/``emd_epsilon``/``emd_iterations``."""
    from gsljax import metrics
    from gsljax.env import EnvConfig

    cfg = config.from_dict(EnvConfig, {"emd_solver": "sinkhorn", "emd_epsilon": None, "emd_iterations": 50})
    assert cfg.emd == metrics.EMDOptions("sinkhorn", None, 50)


def test_emd_options_validate_and_resolve():
    from gsljax import metrics

    assert metrics.EMDOptions("sinkhorn").resolved() == ("sinkhorn", metrics.EPSILON, metrics.ITERATIONS)
    assert metrics.EMDOptions("dual", "0.1", "3").resolved() == ("dual", 0.1, 3)
    for kw, match in (
        ({"solver": "pot"}, "EMDOptions.solver: unknown EMD solver 'pot'"),
        ({"epsilon": 0.0}, "EMDOptions.epsilon: must be a finite number > 0"),
        ({"iterations": 0}, "EMDOptions.iterations: must be an integer >= 1"),
    ):
        with pytest.raises(ValueError, match=match):
            metrics.EMDOptions(**kw)


def test_sections_loader_with_overrides(tmp_path):
    from gsljax.evaluation import evaluate

    cfg = evaluate.load_env_config(
        str(ROOT / "configs" / "env.yaml"), overrides=["env.t_max=50", "env.emd.solver=sinkhorn"]
    )
    assert cfg.t_max == 50 and cfg.emd.solver == "sinkhorn"
    with pytest.raises(ValueError, match=r"unknown section\(s\) \['train'\]"):
        evaluate.load_env_config(None, overrides=["train.lr=1"])


def test_the_randomised_config_is_the_main_job_in_randomised_worlds():
    from gsljax.evaluation import evaluate
    from gsljax.training import run as train

    cfg = train.load_config(str(ROOT / "configs" / "robust" / "randomised.yaml"))
    assert cfg.env.truth.randomize and not cfg.env.truth.matched
    assert (cfg.ppo_epochs, cfg.ppo_minibatches) == (4, 4)  # the main job's PPO when the recorded run trained
    assert not cfg.lr_anneal  # and its constant learning rate
    # The paper's estimate, as the recorded run was trained (configs/paper.yaml).
    assert cfg.env.inverse == evaluate.load_env_config(str(ROOT / "configs" / "paper.yaml")).inverse
    default = train.TrainConfig()
    env = dataclasses.replace(cfg.env, truth=default.env.truth, inverse=default.env.inverse)
    assert dataclasses.replace(cfg, env=env, lr_anneal=default.lr_anneal) == default


def test_the_sensors_config_is_the_main_job_with_real_sensors():
    from gsljax.training import run as train

    cfg = train.load_config(str(ROOT / "configs" / "robust" / "sensors.yaml"))
    truth = cfg.env.truth
    assert truth.randomize and (truth.noise, truth.gain_noise, truth.lag) == (0.05, 0.2, 1.0)
    default = train.TrainConfig()
    # Everything else the main job's: its estimate (the learnt noise), PPO and schedule; the world the model's.
    assert dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, truth=default.env.truth)) == default
    assert dataclasses.replace(truth, noise=0.0, gain_noise=0.0, lag=0.0, randomize=False) == default.env.truth


def test_the_noisy_config_is_the_sensors_config_read_again_on_a_lookahead():
    from gsljax.training import run as train

    cfg = train.load_config(str(ROOT / "configs" / "robust" / "noisy.yaml"))
    sensors = train.load_config(str(ROOT / "configs" / "robust" / "sensors.yaml"))
    assert (cfg.env.reward, cfg.prior, cfg.prior_horizon, cfg.prior_criterion) == (
        "concentration_decrease", "lookahead", 2, "window"
    )  # fmt: skip
    assert cfg.train_env.inverse.noise_temper == cfg.env.inverse.noise_temper == 4.0  # learns on what it is scored on
    same = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, reward="concentration"), prior=None)
    assert dataclasses.replace(same, train_noise_temper=sensors.train_noise_temper) == sensors


@pytest.mark.parametrize(
    "make, match",
    [
        (
            lambda: _cls("rl.actor_critic", "TrainConfig")(lr=0.0),
            r"TrainConfig\.lr: must be a finite number > 0, got 0\.0",
        ),
        (
            lambda: _cls("rl.actor_critic", "TrainConfig")(seed=-1),
            r"TrainConfig\.seed: must be an integer >= 0, got -1",
        ),
        (lambda: _cls("rl.actor_critic", "TrainConfig")(ppo_minibatches=0), r"TrainConfig\.ppo_minibatches: .*>= 1"),
        (lambda: _cls("env", "EnvConfig")(t_max=0), r"EnvConfig\.t_max: must be an integer >= 1, got 0"),
        (lambda: _cls("physics.scenario", "ScenarioConfig")(border=-1), r"ScenarioConfig\.border: .*>= 0, got -1"),
        (lambda: _cls("truth", "TruthConfig")(lag=float("nan")), r"TruthConfig\.lag: must be a finite number >= 0"),
        (lambda: _cls("truth", "TruthConfig")(noise=-0.1), r"TruthConfig\.noise: must be a finite number >= 0"),
        (lambda: _cls("field.robot", "RobotConfig")(dt_s="inf"), r"RobotConfig\.dt_s: must be a finite number > 0"),
        (lambda: _cls("field.robot", "RobotConfig")(margin_m=-1), r"RobotConfig\.margin_m: .*>= 0, got -1\.0"),
    ],
)
def test_every_config_names_the_field_out_of_its_range(make, match):
    """One prologue (config.convert_fields with its ranges) in every config class: a value of the right type
    but out of range is refused with the class, the field, the range and the value."""
    with pytest.raises(ValueError, match=match):
        make()


def _cls(module: str, name: str):
    import importlib

    return getattr(importlib.import_module(f"gsljax.{module}"), name)
