"""``finetune=qt_servo``: phase 2 from the shipped policy with the ablation's chosen settings (docs/design.md)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module

from psvrl.checkpoint import load_checkpoint
from psvrl.config import register_configs
from psvrl.policies import pretrained_path
from psvrl.train import check_finetune_preset

register_configs()


def _compose(overrides: list[str]):
    with initialize_config_module("psvrl.conf", version_base="1.3"):
        return compose("config", overrides)


def test_the_preset_is_the_shipped_policys_network_on_the_spread_plants() -> None:
    cfg = _compose(["finetune=qt_servo"])
    shipped = load_checkpoint(pretrained_path("qt_servo"))
    assert cfg.init_policy == "pretrained"
    for key in ("actor_hidden", "actor_activation", "head", "distribution"):  # what the actor's weights need
        assert cfg.model[key] == shipped["model"][key], key
    assert cfg.task.observation == shipped["task"]["observation"]
    assert cfg.task.param_spread == shipped["task"]["param_spread"] == 0.15  # the DAgger run's spread
    assert cfg.algo.name == "a2c" and cfg.collector.total_frames == 4_000_000
    # the command line still wins over the preset
    cfg = _compose(["finetune=qt_servo", "task.param_spread=0.0", "collector.total_frames=1000"])
    assert cfg.task.param_spread == 0.0 and cfg.collector.total_frames == 1000
    assert _compose([]).init_policy == ""  # no preset: no fine-tuning


def test_a_preset_run_starts_from_the_shipped_actor(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    import logging

    from psvrl.experiment import Experiment

    caplog.set_level(logging.INFO)

    cfg = _compose([
        "finetune=qt_servo", "collector.total_frames=512", "collector.envs_per_worker=4",
        "collector.frames_per_batch=256", "task.episode_steps=64", "eval_every=1", "eval_background=false",
        "progress=false",
    ])  # fmt: skip
    result = Experiment(cfg, tmp_path / "run").run()
    first = json.loads((tmp_path / "run" / "validation.json").read_text())[0]
    assert first["frames"] == 0 and result["frames"] == 512
    assert "actor initialised from pretrained" in caplog.text
    # the critic warms up first (25 batches), so the actor of every checkpoint is still the shipped one
    import torch

    shipped, best = load_checkpoint(pretrained_path("qt_servo"))["actor"], load_checkpoint(tmp_path / "run" / "best.pt")
    actor = best["groups"]["agent"]["actor"]
    assert shipped.keys() == actor.keys()
    assert all(torch.equal(shipped[k], actor[k]) for k in shipped)


def test_a_preset_of_another_task_is_refused_by_name() -> None:
    check_finetune_preset(None, "psv_interface")
    check_finetune_preset("qt_servo", "qt_servo")
    with pytest.raises(
        ValueError, match=r"finetune=qt_servo is the fine-tuning preset of task 'qt_servo'.*'psv_interface'"
    ):
        check_finetune_preset("qt_servo", "psv_interface")
