"""Every Hydra config composes against its schema; bad overrides fail clearly."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError, ValidationError

from psvrl.config import register_configs

CONF = Path(__file__).resolve().parents[1] / "psvrl" / "conf"
register_configs()


def _groups() -> list[tuple[str, str]]:
    return [(d.name, f.stem) for d in sorted(CONF.iterdir()) if d.is_dir() for f in sorted(d.glob("*.yaml"))]


@pytest.mark.parametrize(("group", "option"), _groups())
def test_every_group_option_composes(group: str, option: str) -> None:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"{group}={option}"])
    OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    if "# @package _global_" in (CONF / group / f"{option}.yaml").read_text():
        return  # a preset over the whole config (finetune=...): no node of its own
    assert cfg[group] is not None


def test_evaluate_config_composes_with_standard_schedule() -> None:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=["policy=pi"])
    assert cfg.task.setpoints == "standard"
    assert cfg.task.name == "qt_servo"


def test_overrides_reach_typed_fields() -> None:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(
            config_name="config",
            overrides=[
                "collector=multi_sync",
                "collector.num_workers=4",
                "algo.lr=3e-4",
                "seed=1",
                "task.plant.gamma1=0.30",
            ],
        )
    assert cfg.collector.num_workers == 4 and cfg.algo.lr == pytest.approx(3e-4)
    assert cfg.seed == 1 and cfg.task.plant.gamma1 == pytest.approx(0.30)


@pytest.mark.parametrize(
    ("override", "error"),
    [
        ("algo.lr=abc", ValidationError),
        ("algo.foo=1", ConfigKeyError),
        ("task.plant.gamma9=0.3", ConfigKeyError),
        ("collector.num_workers=two", ValidationError),
    ],
)
def test_bad_overrides_are_rejected(override: str, error: type[Exception]) -> None:
    with (
        initialize_config_dir(config_dir=str(CONF), version_base="1.3"),
        pytest.raises((error, ConfigCompositionException)),
    ):
        compose(config_name="config", overrides=[override])


def test_unknown_group_option_names_the_options() -> None:
    with (
        initialize_config_dir(config_dir=str(CONF), version_base="1.3"),
        pytest.raises(ConfigCompositionException, match="algo/sac"),
    ):
        compose(config_name="config", overrides=["algo=sac"])
