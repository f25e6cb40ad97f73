"""End to end: a tiny `python -m psvrl.train` run whose checkpoint `psvrl.evaluate` then loads."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.fs_snapshot import changes, snapshot

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "collector.total_frames=512",
    "collector.envs_per_worker=4",
    "collector.frames_per_batch=128",
    "task.episode_steps=64",
    "eval_every=2",
    "progress=false",
    "num_threads=1",
]


def _run(module: str, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run(
        [sys.executable, "-m", module, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout, env=env
    )


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("run")
    proc = _run("psvrl.train", *TINY, f"hydra.run.dir={run_dir}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir


def test_train_writes_run_directory(tiny_run: Path) -> None:
    for name in ("config.yaml", "provenance.json", "metrics.csv", "best.pt", "last.pt", "eval.json", "validation.json"):
        assert (tiny_run / name).is_file(), name
    provenance = json.loads((tiny_run / "provenance.json").read_text())
    import tensordict
    import torch
    import torchrl

    assert provenance["versions"]["torch"] == torch.__version__
    assert provenance["versions"]["torchrl"] == torchrl.__version__
    assert provenance["versions"]["tensordict"] == tensordict.__version__
    assert provenance["versions"]["psvrl"]
    assert provenance["git"] is None or len(provenance["git"]["commit"]) == 40
    rows = list(csv.DictReader((tiny_run / "metrics.csv").open()))
    # 512 frames over 4 copies = 128 steps each = 2 episodes of 64 steps per copy.
    assert len(rows) == 8
    assert {"return", "loss_objective", "loss_critic", "loss_entropy", "frames_per_s"} <= set(rows[0])
    result = json.loads((tiny_run / "eval.json").read_text())
    assert set(result["h1"]) == {"mse", "iae", "vc"} and result["frames"] == 512


def test_evaluate_loads_the_checkpoint(tiny_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    proc = _run("psvrl.evaluate", f"policy={tiny_run / 'best.pt'}", "task.episode_steps=64", f"out={out}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert set(result) >= {"h1", "h2", "episode_return"}
    assert result["h1"]["mse"] >= 0 and "| h1 |" in proc.stdout


def test_bad_plant_override_fails_clearly(tmp_path: Path) -> None:
    proc = _run("psvrl.train", *TINY, "task.plant.gamma1=1.5", f"hydra.run.dir={tmp_path / 'bad'}")
    assert proc.returncode != 0
    assert "gamma1=1.5" in proc.stderr and "between 0 and 1" in proc.stderr


def test_bad_policy_leaves_existing_output_untouched(tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    out.write_text("keep me")
    proc = _run("psvrl.evaluate", f"policy={tmp_path / 'missing.pt'}", f"out={out}")
    assert proc.returncode == 2
    assert "missing.pt" in proc.stderr and "allowed" in proc.stderr
    assert out.read_text() == "keep me"


def test_corrupt_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"not a checkpoint")
    proc = _run("psvrl.evaluate", f"policy={bad}")
    assert proc.returncode == 2
    assert "is not a torch checkpoint" in proc.stderr


@pytest.mark.parametrize("kind", ["multi_sync", "multi_async"])
def test_multi_process_collectors_train_under_spawn(tmp_path: Path, kind: str) -> None:
    proc = _run(
        "psvrl.train",
        f"collector={kind}",
        "collector.num_workers=2",
        "collector.envs_per_worker=2",
        "collector.frames_per_batch=64",
        "collector.total_frames=256",
        "task.episode_steps=32",
        "eval_every=0",
        "progress=false",
        f"hydra.run.dir={tmp_path / 'ms'}",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = list(csv.DictReader((tmp_path / "ms" / "metrics.csv").open()))
    if kind == "multi_sync":
        # 256 frames over 2 workers x 2 copies = 64 steps each = 2 episodes of 32 steps per copy.
        assert int(rows[-1]["frames"]) == 256
        assert len(rows) == 8
    else:
        # The async collector counts frames as its workers produce them, so it may stop after
        # yielding fewer than total_frames; every yielded batch is 32 frames of one worker.
        frames = int(rows[-1]["frames"])
        assert 128 <= frames <= 256 and frames % 32 == 0
        assert len(rows) >= 2
    stale = json.loads((tmp_path / "ms" / "eval.json").read_text())["staleness"]
    assert stale["correction"] == "truncated_is"
    if kind == "multi_sync":  # every frame comes from the weights just sent: nothing to correct
        assert stale["mean_versions_behind"] == 0 and stale["stale_fraction"] == 0 and stale["mean_is_weight"] is None
        assert all(float(r["staleness"]) == 0 for r in rows)
    else:
        # two workers step while the learner updates: the one not just served is behind
        assert stale["stale_fraction"] > 0 and stale["mean_versions_behind"] > 0
        assert 0 < stale["mean_is_weight"] <= 1


def test_evaluate_reads_a_schedule_file(tmp_path: Path) -> None:
    schedule = tmp_path / "sched.csv"
    schedule.write_text("time_s,h1_sp,h2_sp\n0,12,14\n150,9,12\n")
    out = tmp_path / "pi.json"
    proc = _run("psvrl.evaluate", "policy=pi", f"task.setpoints={schedule}", "task.episode_steps=60", f"out={out}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(out.read_text())["schedule"] == str(schedule)
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,h1_sp,h2_sp\n0,12,14\n-5,9,12\n")
    proc = _run("psvrl.evaluate", "policy=pi", f"task.setpoints={bad}")
    assert proc.returncode == 2 and "row 3" in proc.stderr


def test_train_refuses_to_overwrite_a_run(tiny_run: Path) -> None:
    # every file of the first run (its .hydra record included) stays byte-identical
    before = snapshot(tiny_run)
    assert ".hydra/overrides.yaml" in before and "train.log" in before
    proc = _run("psvrl.train", *TINY, "checkpoint.every=0", f"hydra.run.dir={tiny_run}")
    assert proc.returncode == 2 and "already holds a training run" in proc.stderr
    assert changes(before, snapshot(tiny_run)) == []


def test_train_log_and_file_modes(tiny_run: Path) -> None:
    log = (tiny_run / "train.log").read_text()
    assert "training task=qt_servo" in log and "validation at" in log and "eval.json written" in log
    mask = os.umask(0)
    os.umask(mask)
    for name in ("best.pt", "last.pt", "metrics.csv", "eval.json"):
        assert (tiny_run / name).stat().st_mode & 0o777 == 0o666 & ~mask, name


def test_train_starts_from_a_checkpoints_actor(tiny_run: Path, tmp_path: Path) -> None:
    # init_policy=PATH: the first validation (frames 0) is the loaded actor's, so it scores
    # exactly what the checkpoint scored on the same validation schedules
    import torch

    saved = torch.load(tiny_run / "best.pt", weights_only=True)
    run_dir = tmp_path / "fine_tune"
    proc = _run("psvrl.train", *TINY, f"init_policy={tiny_run / 'best.pt'}", f"hydra.run.dir={run_dir}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    first = json.loads((run_dir / "validation.json").read_text())[0]
    assert first["frames"] == 0 and first["episode_return"] == saved["validation"]["episode_return"]
    assert "actor initialised from" in (run_dir / "train.log").read_text()


def test_evaluate_episodes_is_the_final_evaluations_heldout_set() -> None:
    """``episodes=N`` batches N episodes in one env (figures averaged): with ``task.setpoints=random``
    and the default seed, what a run's final evaluation writes as ``heldout_random_16``."""
    import dataclasses

    import pytest
    from omegaconf import OmegaConf

    from psvrl.evaluate import evaluate
    from psvrl.experiment import HELDOUT_SEED, evaluate_policy
    from psvrl.policies import make_policy
    from psvrl.tasks import get_task
    from psvrl.tasks.qt_servo_schema import QTTaskConfig

    task = {**dataclasses.asdict(QTTaskConfig()), "episode_steps": 60, "setpoints": "random"}
    result = evaluate(OmegaConf.create({"task": task, "policy": "pi", "seed": HELDOUT_SEED, "out": "", "episodes": 3}))
    env = get_task("qt_servo").make_env(task, num_envs=3, seed=HELDOUT_SEED, setpoints="random")
    env, policy, _ = make_policy("pi", task, env)
    expected, _ = evaluate_policy(env, policy, metrics=get_task("qt_servo").metrics)
    assert result["episodes"] == 3 and result["h1"] == expected["h1"] and result["h2"] == expected["h2"]
    with pytest.raises(ValueError, match="episodes=0"):
        evaluate(OmegaConf.create({"task": task, "policy": "pi", "seed": 0, "out": "", "episodes": 0}))
