"""Checkpoints: atomic writes, safe loading, clear errors, policy export."""

from __future__ import annotations

import pickle

import pytest
import torch

from psvrl.checkpoint import (
    CheckpointError,
    checkpoint_groups,
    export_policy,
    group_entry,
    load_checkpoint,
    save_checkpoint,
)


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


def test_the_same_payload_gives_the_same_bytes(tmp_path) -> None:
    """The archive's root folder is torch's fixed name, not the random temporary file's, so a
    rerun's checkpoint can be compared byte for byte with the first (the CSTR declaration's check)."""
    payload = {"actor": {"w": torch.arange(3.0)}, "model": {}, "task": {"name": "qt_servo"}, "frames": 7}
    a, b = save_checkpoint(tmp_path / "a" / "last.pt", payload), save_checkpoint(tmp_path / "b" / "best.pt", payload)
    assert a.read_bytes() == b.read_bytes()


def test_failed_save_keeps_the_previous_file(tmp_path) -> None:
    policy = {"actor": {"w": torch.ones(2)}, "model": {}, "task": {"name": "qt_servo"}}
    path = save_checkpoint(tmp_path / "last.pt", {**policy, "frames": 1})
    with pytest.raises((pickle.PicklingError, AttributeError)):
        save_checkpoint(path, {**policy, "frames": 2, "bad": lambda: None})  # not picklable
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


def test_export_keeps_each_groups_actor_only(tmp_path) -> None:
    groups = {
        "agent": {
            "actor": {"w": torch.ones(2)},
            "critic": {"w": torch.zeros(3)},
            "optimizer": {"state": {}},
            "obs_dim": 10,
        },
        "other": {"actor": {"w": torch.full((2,), 2.0)}, "critic": {"w": torch.zeros(3)}, "obs_dim": 4},
    }
    src = save_checkpoint(
        tmp_path / "best.pt", {"groups": groups, "model": {}, "task": {"name": "qt_servo"}, "obs_dim": 10}
    )
    small = load_checkpoint(export_policy(src, tmp_path / "policy.pt"))
    assert set(small["groups"]) == {"agent", "other"} and "actor" not in small
    assert all(set(entry) == {"actor", "obs_dim"} for entry in small["groups"].values())
    assert torch.equal(group_entry(small, "other")["actor"]["w"], torch.full((2,), 2.0))
    with pytest.raises(CheckpointError, match=r"agent groups \['agent', 'other'\]: name the one"):
        group_entry(small)
    with pytest.raises(CheckpointError, match="no agent group 'nope'"):
        group_entry(small, "nope")


def test_checkpoints_from_before_groups_read_as_the_group_agent(tmp_path) -> None:
    legacy = {"actor": {"w": torch.ones(2)}, "critic": {"w": torch.zeros(3)}, "optimizer": {"state": {}}, "obs_dim": 10}
    data = load_checkpoint(save_checkpoint(tmp_path / "old.pt", {**legacy, "model": {}, "task": {"name": "qt_servo"}}))
    groups = checkpoint_groups(data)
    assert list(groups) == ["agent"] and set(groups["agent"]) == {"actor", "critic", "optimizer", "obs_dim"}
    assert torch.equal(group_entry(data)["actor"]["w"], torch.ones(2))
    with pytest.raises(CheckpointError, match="holds no actor"):
        checkpoint_groups({"model": {}})


def test_shipped_policy_from_before_groups_still_loads() -> None:
    """psvrl/pretrained/qt_servo.pt has the top-level layout: its actor is rebuilt with its weights."""
    from psvrl.policies import actor_from_checkpoint, load_task_checkpoint
    from psvrl.tasks import get_task

    checkpoint = load_task_checkpoint("pretrained", "qt_servo")
    assert "actor" in checkpoint and "groups" not in checkpoint  # the layout this test is about
    env = get_task("qt_servo").make_env(dict(checkpoint["task"]), num_envs=2, seed=0)
    state = actor_from_checkpoint(checkpoint, env).state_dict()
    assert state.keys() == checkpoint["actor"].keys()
    assert all(torch.equal(state[k], v) for k, v in checkpoint["actor"].items())
