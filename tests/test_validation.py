"""Validations in a second process (psvrl.validation, ``eval_background``): the same run files as
validating in the trainer, a failing worker named, and the callbacks that need the rollouts."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from psvrl.callbacks import Callback

CSTR_RUN = [  # a CSTR run of 8 batches of 128 frames, validated after each (the fewest a process is started for)
    "task=cstr_servo",
    "collector.envs_per_worker=4",
    "collector.frames_per_batch=128",
    "collector.total_frames=1024",
    "task.episode_steps=32",
    "eval_every=1",
    "checkpoint.every=5",
    "progress=false",
    "algo.critic_warmup_batches=1",
]


def _run(run_dir: Path, background: bool, callbacks=None) -> dict:
    from hydra import compose, initialize_config_dir

    from psvrl.config import register_configs
    from psvrl.experiment import Experiment

    register_configs()
    conf = Path(__file__).resolve().parents[1] / "psvrl" / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[*CSTR_RUN, f"eval_background={str(background).lower()}"])
    torch.manual_seed(0)
    return Experiment(cfg, run_dir, callbacks=callbacks or []).run()


def test_background_validations_write_the_same_run_files(tmp_path):
    """validation.json, best.pt and last.pt byte for byte, eval.json but its wall time and memory,
    and the resumable checkpoints' validation rows (taken up before each checkpoint)."""
    from psvrl import experiment

    started = []
    real = experiment.BackgroundValidator

    def counting(*args, **kwargs):
        started.append(1)
        return real(*args, **kwargs)

    experiment.BackgroundValidator = counting
    try:
        _run(tmp_path / "background", True)
    finally:
        experiment.BackgroundValidator = real
    _run(tmp_path / "trainer", False)
    assert started == [1]
    a, b = tmp_path / "background", tmp_path / "trainer"
    for name in ("validation.json", "best.pt", "last.pt"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert len(json.loads((a / "validation.json").read_text())) == 8 + 1  # each batch, then the final one
    skip = {"train_wall_s", "peak_rss_mb"}
    ea, eb = (json.loads((d / "eval.json").read_text()) for d in (a, b))
    assert {k: v for k, v in ea.items() if k not in skip} == {k: v for k, v in eb.items() if k not in skip}
    from psvrl.checkpoint import load_checkpoint

    rows = [
        json.loads(load_checkpoint(d / "checkpoints" / "batch_00000005.pt", policy=False)["eval_rows"]) for d in (a, b)
    ]
    assert rows[0] == rows[1] and len(rows[0]) == 5


def test_a_callback_that_reads_the_rollouts_keeps_the_validations_in_the_trainer(tmp_path, monkeypatch):
    from psvrl import experiment

    def refuse(*args, **kwargs):
        raise AssertionError("no validation process where a callback needs the rollouts")

    monkeypatch.setattr(experiment, "BackgroundValidator", refuse)
    seen = []

    class Reader(Callback):
        def on_validation(self, experiment, metrics, rollout):
            seen.append((experiment.frames, rollout.shape))

    _run(tmp_path / "run", True, callbacks=[Reader()])
    assert [frames for frames, _ in seen] == [128 * k for k in range(1, 9)] + [1024]


def test_a_failing_validation_process_is_named():
    from psvrl.validation import BackgroundValidator, ValidationWorkerError

    policy = torch.nn.Linear(2, 1)
    validator = BackgroundValidator({"name": "no_such_task"}, policy, threads=1, seed=0)
    try:
        validator.submit("context")
        with pytest.raises(ValidationWorkerError, match=r"the validation process failed:\n(.|\n)*no_such_task"):
            validator.take(block=True)
    finally:
        validator.close()


def test_a_daemonic_process_validates_in_the_trainer(tmp_path, monkeypatch):
    """A run inside a pool's worker (daemonic: it may not start processes) validates as before."""
    import multiprocessing

    from psvrl import experiment

    def refuse(*args, **kwargs):
        raise AssertionError("no validation process from a daemonic process")

    monkeypatch.setattr(experiment, "BackgroundValidator", refuse)
    monkeypatch.setitem(multiprocessing.current_process()._config, "daemon", True)
    result = _run(tmp_path / "run", True)
    assert result["frames"] == 1024 and len(json.loads((tmp_path / "run" / "validation.json").read_text())) == 9
