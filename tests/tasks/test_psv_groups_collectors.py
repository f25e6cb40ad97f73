"""The PSV's two agent groups (interface and sanding) through resume and the multi-process collectors.

Issue 10's acceptance for agent groups: resume, reproducibility and every collector kind keep
working with several groups, on the task that has them (``task.density_control=agent``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from psvrl.checkpoint import load_checkpoint
from tests.test_resume import _eval, _finish, _kill_after, _rows, _train

JOINT = [
    "task=psv_interface", "progress=false", "num_threads=1", "collector.envs_per_worker=2",
    "collector.frames_per_batch=20", "task.episode_hours=10", "task.train_episode_hours=10",
    "task.steps_per_hour=6", "task.density_control=agent", "task.ore=noise", "task.density_setpoint=1440",
    "algo.train_groups=[agent,psv_sanding]", "eval_every=2",
]  # fmt: skip


def _state(run: Path) -> dict:
    last = load_checkpoint(run / "last.pt")
    assert sorted(last["groups"]) == ["agent", "psv_sanding"]
    return {f"{g}.{part}.{k}": v for g, entry in last["groups"].items() for part in ("actor", "critic")
            for k, v in entry[part].items()}  # fmt: skip


def _reference_and_resumed(base: list[str], tmp_path: Path) -> tuple[Path, Path]:
    """An uninterrupted run of ``base`` and one SIGKILLed after its batch-4 checkpoint, then resumed."""
    args = [*base, "collector.total_frames=200", "checkpoint.every=2", "checkpoint.keep=5"]
    reference, killed = tmp_path / "reference", tmp_path / "killed"
    done = _finish(_train(*args, f"hydra.run.dir={reference}"), timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    proc = _train(*args, f"hydra.run.dir={killed}")
    _kill_after(proc, killed / "checkpoints" / "batch_00000004.pt")
    assert not (killed / "last.pt").exists()
    done = _finish(_train(f"resume={killed}"), timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    return reference, killed


def test_a_killed_two_group_run_resumes_to_the_uninterrupted_end_state(tmp_path: Path) -> None:
    reference, killed = _reference_and_resumed(JOINT, tmp_path)
    a, b = _state(reference), _state(killed)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # both groups, bit for bit
    assert _rows(reference) == _rows(killed)
    header = (killed / "metrics.csv").read_text().splitlines()[0]
    assert "agent/loss_bc" in header and "psv_sanding/loss_objective" in header
    assert json.loads((reference / "validation.json").read_text()) == json.loads(
        (killed / "validation.json").read_text()
    )
    assert _eval(reference) == _eval(killed)


@pytest.mark.parametrize("kind", ["multi_sync", "multi_async"])
def test_two_groups_train_in_worker_processes(tmp_path: Path, kind: str) -> None:
    run = tmp_path / kind
    args = [*JOINT, f"collector={kind}", "collector.num_workers=2", "collector.total_frames=80", "checkpoint.every=0"]
    done = _finish(_train(*args, f"hydra.run.dir={run}"), timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    _state(run)
    rows = _rows(run)
    assert rows and all(r["agent/loss_objective"] != "" and r["psv_sanding/loss_objective"] != "" for r in rows)
    assert "sanding" in json.loads((run / "eval.json").read_text())
    shutil.rmtree(run)


# the sanding agent alone under the constrained term, keeping the interface's costs: setpoints
# drawn in 27.5-30 m put the interface above 28.2 m, so the costs and the multipliers move
CONSTRAINED = [
    *[a for a in JOINT if not a.startswith("algo.train_groups")], "task.interface_control=pi",
    "algo.terms=[bc,constraint]", "algo.constraint.costs=[interface_outside,interface_excess]",
    "algo.constraint.kp=0.5", "task.setpoint_low=27.5", "task.setpoint_high=30",
]  # fmt: skip


def test_a_killed_constrained_run_resumes_to_the_uninterrupted_end_state(tmp_path: Path) -> None:
    """The constrained term's state (cost critic, multipliers with the PID's integral and last cost)
    goes through a checkpoint: the resumed run ends bit for bit where the uninterrupted one does,
    metrics.csv's lambda, cost and budget columns included."""
    reference, killed = _reference_and_resumed(CONSTRAINED, tmp_path)
    a, b = load_checkpoint(reference / "last.pt"), load_checkpoint(killed / "last.pt")
    assert sorted(a["groups"]) == ["psv_sanding"]  # the interface acts by its PI
    ca, cb = a["groups"]["psv_sanding"]["constraint"], b["groups"]["psv_sanding"]["constraint"]
    for part in ("cost_critic", "multiplier"):
        assert ca[part].keys() == cb[part].keys()
        assert all(torch.equal(ca[part][k], cb[part][k]) for k in ca[part]), part
    assert float(ca["multiplier"]["value"].max()) > 0  # the multipliers did move
    rows = _rows(reference)
    assert rows == _rows(killed)
    assert {"lambda/interface_outside", "cost/interface_excess", "budget/interface_outside"} <= set(rows[0])
    assert len({r["lambda/interface_excess"] for r in rows}) > 1
    assert _eval(reference) == _eval(killed)
