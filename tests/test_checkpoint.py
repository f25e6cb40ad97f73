"""Checkpoints: atomic writes, safe loading, clear errors, policy export."""

from __future__ import annotations

import pytest
import torch

from psvrl.checkpoint import CheckpointError, export_policy, load_checkpoint, save_checkpoint


def test_round_trip_and_export(tmp_path) -> None:
    src = save_checkpoint(
        tmp_path / "best.pt",
        {"actor": {"w": torch.ones(2)}, "critic": {"w": torch.zeros(3)}, "optimizer": {"state": {}},
         "model": {"head": "target"}, "task": {"name": "qt_servo"}, "obs_dim": 10, "frames": 5},
    )  # fmt: skip
    data = load_checkpoint(src)
    assert data["obs_dim"] == 10 and torch.equal(data["actor"]["w"], torch.ones(2))
    small = load_checkpoint(export_policy(src, tmp_path / "policy.pt"))
    assert "critic" not in small and "optimizer" not in small
    assert small["model"] == {"head": "target"} and torch.equal(small["actor"]["w"], torch.ones(2))


def test_failed_save_keeps_the_previous_file(tmp_path) -> None:
    path = save_checkpoint(tmp_path / "last.pt", {"frames": 1})
    with pytest.raises(Exception):
        save_checkpoint(path, {"frames": 2, "bad": lambda: None})  # not picklable
    assert load_checkpoint(path)["frames"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]  # no temporary file left behind


def test_corrupt_or_foreign_files_are_clear_errors(tmp_path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="not a torch checkpoint"):
        load_checkpoint(bad)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.ones(1)}, foreign)
    with pytest.raises(CheckpointError, match="not a psvrl checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(CheckpointError, match="no such file"):
        load_checkpoint(tmp_path / "missing.pt")
