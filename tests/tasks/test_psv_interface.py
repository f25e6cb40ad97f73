"""The psv_interface task trains: `python -m psvrl.train task=psv_interface` with coerced learning, end to end."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from psvrl.tasks import get_task
from psvrl.train import with_task_overrides

REPO = Path(__file__).resolve().parents[2]


def test_the_task_picks_its_training_defaults_and_the_command_line_wins() -> None:
    spec = get_task("psv_interface")
    assert spec.trainable and spec.train_env is not None and spec.validation_env is not None
    argv = with_task_overrides(["train", "task=psv_interface", "model=tanh", "eval_every=2"])
    assert argv == ["train", "task=psv_interface", "model=tanh", "eval_every=2", "algo=coerced", "collector=psv"]
    # a plant variant's yaml names the task through its defaults
    assert "algo=coerced" in with_task_overrides(["train", "task=psv_interface_extended"])
    assert with_task_overrides(["train", "task=qt_servo"]) == ["train", "task=qt_servo"]
    assert with_task_overrides(["train"]) == ["train"]


def test_tiny_coerced_training_end_to_end(tmp_path: Path) -> None:
    run = tmp_path / "run"
    args = [
        "task=psv_interface", "progress=false", f"hydra.run.dir={run}", "collector.envs_per_worker=4",
        "collector.frames_per_batch=40", "collector.total_frames=120", "task.episode_hours=10",
        "task.train_episode_hours=10", "task.coerce.hours=15", "algo.bc.decay_frames=60", "eval_every=0",
        "checkpoint.every=0",
    ]  # fmt: skip
    proc = subprocess.run(
        [sys.executable, "-m", "psvrl.train", *args],
        cwd=REPO, capture_output=True, text=True, timeout=300, env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    config = (run / "config.yaml").read_text()
    assert "name: coerced" in config and "head: move" in config  # the task's train_overrides
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert len(rows) == 4 * 3  # 4 copies x 3 episodes of 10 h
    # loss_bc is logged with its weight, which falls linearly to 0 at 60 frames
    weights = {int(r["frames"]): float(r["bc_weight"]) for r in rows}
    assert weights == pytest.approx({40: 1.0 - 40 / 60, 80: 0.0, 120: 0.0})
    assert all(r["loss_bc"] != "" for r in rows)
    result = json.loads((run / "eval.json").read_text())
    assert set(result["interface"]) == {"mse", "iae", "vc"} and result["hours"] == 10
    assert "heldout_random_16" in result
