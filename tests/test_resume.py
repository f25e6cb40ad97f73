"""Resumable runs and reproducibility: SIGKILL a tiny training run, resume it, compare.

The reference is an uninterrupted run of the same config. With the in-process collector a
resumed run must end bit for bit where the reference does (weights, optimiser, metrics.csv
returns and losses, validation.json, eval.json); a second uninterrupted run of the same
seed must too (same seed -> same result on CPU).
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from psvrl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from psvrl.resume import ADDED_KEYS, checkpoint_paths, load_resumable

REPO = Path(__file__).resolve().parents[1]
# 2048 frames / 128 a batch = 16 batches; a checkpoint every 4, the newest 2 kept.
RUN = [
    "collector.total_frames=2048",
    "collector.envs_per_worker=4",
    "collector.frames_per_batch=128",
    "task.episode_steps=48",  # episodes end inside batches: the carried state matters
    "eval_every=3",
    "checkpoint.every=4",
    "checkpoint.keep=2",
    "progress=false",
    "num_threads=1",
]
TIMING = ("wall_s", "frames_per_s")  # the only columns allowed to differ


def _train(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.Popen(
        [sys.executable, "-m", "psvrl.train", *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _finish(proc: subprocess.Popen, timeout: float = 240) -> subprocess.CompletedProcess:
    out, err = proc.communicate(timeout=timeout)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _kill_after(proc: subprocess.Popen, path: Path, timeout: float = 400) -> None:
    """SIGKILL ``proc`` as soon as ``path`` exists (it must still be running then)."""
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            pytest.fail(f"the run ended before {path.name} was written: {proc.stderr.read()[-2000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"no {path.name} after {timeout} s")
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    if proc.returncode != -signal.SIGKILL:
        pytest.fail(f"the run finished before it could be killed (rc {proc.returncode}): make it longer")


def _rows(run_dir: Path) -> list[dict]:
    with (run_dir / "metrics.csv").open(newline="") as handle:
        return [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(handle)]


def _eval(run_dir: Path) -> dict:
    result = json.loads((run_dir / "eval.json").read_text())
    for key in ("train_wall_s", "peak_rss_mb"):
        result.pop(key)
    return result


def _assert_same_state(a: Path, b: Path) -> None:
    last_a, last_b = load_checkpoint(a / "last.pt"), load_checkpoint(b / "last.pt")
    assert list(last_a["groups"]) == list(last_b["groups"]) == ["agent"]  # the one agent group
    group_a, group_b = last_a["groups"]["agent"], last_b["groups"]["agent"]
    for part in ("actor", "critic"):
        assert group_a[part].keys() == group_b[part].keys()
        for name in group_a[part]:
            assert torch.equal(group_a[part][name], group_b[part][name]), f"{part}.{name} differs"
    opt_a, opt_b = group_a["optimizer"]["state"], group_b["optimizer"]["state"]
    assert opt_a.keys() == opt_b.keys()
    for index in opt_a:
        for key in opt_a[index]:
            assert torch.equal(torch.as_tensor(opt_a[index][key]), torch.as_tensor(opt_b[index][key])), (index, key)
    assert (last_a["frames"], last_a["batches"]) == (last_b["frames"], last_b["batches"]) == (2048, 16)
    rows_a, rows_b = _rows(a), _rows(b)
    assert len(rows_a) == len(rows_b) > 0
    assert rows_a == rows_b  # every episode's return and the losses of its batch, as written
    assert json.loads((a / "validation.json").read_text()) == json.loads((b / "validation.json").read_text())
    assert _eval(a) == _eval(b)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """An uninterrupted run, a second one of the same seed, and one SIGKILLed after batch 8."""
    root = tmp_path_factory.mktemp("resume")
    dirs = {name: root / name for name in ("reference", "again", "killed")}
    procs = {name: _train(*RUN, f"hydra.run.dir={path}") for name, path in dirs.items()}
    _kill_after(procs["killed"], dirs["killed"] / "checkpoints" / "batch_00000008.pt")
    dirs["legacy"] = root / "legacy"
    shutil.copytree(dirs["killed"], dirs["legacy"])
    _to_layout_before_groups(dirs["legacy"])
    for name in ("reference", "again"):
        done = _finish(procs[name])
        assert done.returncode == 0, done.stderr[-3000:]
    return dirs


def _drop_added(config: dict) -> dict:
    """The config as the code before ``ADDED_KEYS`` existed wrote it."""
    for key in ADDED_KEYS:
        section, name = key.split(".")
        config[section].pop(name, None)
    return config


def _to_layout_before_groups(run_dir: Path) -> None:
    """Rewrite a killed run's resumable checkpoints and config.yaml as the code before agent
    groups wrote them: actor, critic and optimiser at the top level, no ADDED_KEYS settings."""
    import yaml

    for path in checkpoint_paths(run_dir):
        data = load_checkpoint(path)
        data.update({k: v for k, v in data.pop("groups")["agent"].items() if k != "obs_dim"})
        data["config"] = json.dumps(_drop_added(json.loads(data["config"])))
        save_checkpoint(path, {k: v for k, v in data.items() if k != "format"})
    config = run_dir / "config.yaml"
    config.write_text(yaml.safe_dump(_drop_added(yaml.safe_load(config.read_text())), sort_keys=False))


def test_run_started_before_agent_groups_resumes(runs: dict[str, Path]) -> None:
    """A run whose checkpoints and config.yaml have the layout from before agent groups resumes
    to the uninterrupted run's end state (the new settings take their defaults)."""
    legacy = runs["legacy"]
    newest = load_checkpoint(checkpoint_paths(legacy)[-1])
    assert "groups" not in newest and "actor" in newest and "terms" not in json.loads(newest["config"])["algo"]
    proc = _finish(_train(f"resume={legacy}", "progress=false"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    _assert_same_state(runs["reference"], legacy)


def test_same_seed_gives_the_same_run(runs: dict[str, Path]) -> None:
    _assert_same_state(runs["reference"], runs["again"])
    returns = [float(r["return"]) for r in _rows(runs["reference"])]
    assert len(set(returns)) > 1  # real episodes, not a constant


def test_killed_run_resumes_to_the_uninterrupted_end_state(runs: dict[str, Path], tmp_path: Path) -> None:
    killed = runs["killed"]
    assert not (killed / "eval.json").exists() and not (killed / "last.pt").exists()
    kept = checkpoint_paths(killed)
    assert kept and len(kept) <= 2  # checkpoint.keep=2 (the newest may be batch 12 if it got there)
    # a SIGKILL between creating a write's temporary file and renaming it leaves the temporary file
    leftovers = [killed / "checkpoints" / ".batch_00000012.pt.k1ll3d00.tmp", killed / ".metrics.csv.k1ll3d00.tmp"]
    for path in leftovers:
        path.write_bytes(b"")
    # an override that changes the run is refused, and nothing in the run is touched
    before = {p.name: p.read_bytes() for p in kept}
    proc = _finish(_train(f"resume={killed}", "algo.lr=0.1"))
    assert proc.returncode == 2 and "algo.lr" in proc.stderr, proc.stderr[-2000:]
    assert {p.name: p.read_bytes() for p in checkpoint_paths(killed)} == before
    assert all(path.exists() for path in leftovers)
    proc = _finish(_train(f"resume={killed}", "progress=false"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not any(path.exists() for path in leftovers)  # the resumed run removed them and said so
    assert sum(f"removed {path}" in proc.stdout + proc.stderr for path in leftovers) == 2, proc.stdout[-2000:]
    _assert_same_state(runs["reference"], killed)
    assert (killed / "provenance.resume-1.json").is_file() and (killed / "provenance.json").is_file()
    # the run has finished: resuming it again is refused
    proc = _finish(_train(f"resume={killed}"))
    assert proc.returncode == 2 and "has finished" in proc.stderr


def test_fresh_run_still_refuses_an_existing_run_dir(runs: dict[str, Path]) -> None:
    before = (runs["reference"] / "best.pt").read_bytes()
    proc = _finish(_train(*RUN, f"hydra.run.dir={runs['reference']}"))
    assert proc.returncode == 2 and "already holds a training run" in proc.stderr
    assert (runs["reference"] / "best.pt").read_bytes() == before


def test_corrupt_or_foreign_checkpoint_is_a_clear_error(runs: dict[str, Path], tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(runs["reference"], run)
    config = json.loads(load_checkpoint(checkpoint_paths(run)[-1])["config"])
    assert load_resumable(run, config)["batches"] == 16
    newest = checkpoint_paths(run)[-1]
    # another config than the checkpoint's
    changed = json.loads(json.dumps(config))
    changed["algo"]["lr"] = 0.123
    with pytest.raises(CheckpointError, match=r"another config.*algo\.lr"):
        load_resumable(run, changed)
    # a truncated file: a clear error, the file left where it is, the older one named
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="cannot be read.*move it out"):
        load_resumable(run, config)
    assert newest.read_bytes() == data[: len(data) // 2]


@pytest.mark.parametrize(
    "kind",
    [
        "multi_sync",
        pytest.param(
            "ray",
            marks=pytest.mark.skipif(
                importlib.util.find_spec("ray") is None,
                reason="the optional extra `ray` is not installed (make test installs it)",
            ),
        ),
    ],
)
def test_multi_process_run_resumes_with_right_counters(tmp_path: Path, kind: str) -> None:
    """Workers' envs are not checkpointed: a resumed run goes on with fresh episodes (psvrl.resume).

    With ``ray`` the killed run's local Ray loses its driver; it winds itself down, and the
    resumed run starts its own.
    """
    run = tmp_path / "multi"
    args = [
        f"collector={kind}",
        "collector.num_workers=2",
        "collector.envs_per_worker=2",
        "collector.frames_per_batch=64",
        "collector.total_frames=576",  # 9 batches: fresh episodes after the resume at step 64 end at the last (64 + 2 x 40)
        "task.episode_steps=40",
        "eval_every=0",
        "checkpoint.every=4",
        "progress=false",
        "algo.bc_expert=",
    ]
    proc = _train(*args, f"hydra.run.dir={run}")
    _kill_after(proc, run / "checkpoints" / "batch_00000004.pt")
    state = load_checkpoint(checkpoint_paths(run)[-1])
    assert state["collector"] is None  # nothing of the workers is in it
    done = _finish(_train(f"resume={run}"))
    assert done.returncode == 0, done.stderr[-3000:]
    rows = _rows(run)
    assert [int(r["episode"]) for r in rows] == list(range(1, len(rows) + 1))  # none lost, none twice
    batches = [int(r["batch"]) for r in rows]
    assert batches == sorted(batches) and batches[-1] == 9
    assert int(rows[-1]["frames"]) == 576 == _eval(run)["frames"]
    assert load_checkpoint(run / "last.pt")["batches"] == 9
