"""Shipped configs load, equal the library defaults, and the demo CLI runs end to end."""

from pathlib import Path

import pytest
import yaml

from gsljax import __main__ as demo
from gsljax import config, inverse, scenario

ROOT = Path(__file__).resolve().parents[1]


def test_core_yaml_equals_defaults():
    data = yaml.safe_load((ROOT / "configs" / "core.yaml").read_text())
    assert config.from_dict(scenario.ScenarioConfig, data["scenario"]) == scenario.ScenarioConfig()
    assert config.from_dict(inverse.SBLConfig, data["inverse"]) == inverse.SBLConfig()


def test_unknown_key_rejected(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("inverse:\n  tau_z: 3\n")
    with pytest.raises(ValueError, match="unknown key"):
        demo.main(["--config", str(bad), "--scenarios", "2", "--steps", "3"])


def test_demo_cli_end_to_end(capsys):
    demo.main(["--scenarios", "8", "--steps", "20", "--config", str(ROOT / "configs" / "core.yaml")])
    out = capsys.readouterr().out
    assert "EMD(u_hat, u)" in out and "nan" not in out.lower()


def test_env_yaml_equals_defaults():
    from gsljax import evaluate
    from gsljax.env import EnvConfig

    assert evaluate.load_env_config(str(ROOT / "configs" / "env.yaml")) == EnvConfig()


def test_default_yaml_is_the_cli_default():
    from gsljax import train

    assert train.load_config(str(ROOT / "configs" / "default.yaml")) == train.load_config(None, base=train.DEFAULT_RUN)
