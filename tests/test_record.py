"""Rerun recordings of episodes: read back with Rerun's own reader and checked against the rollout."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from psvrl.config import register_configs
from psvrl.envs.qt_factory import make_qt_env
from psvrl.experiment import evaluate_policy
from psvrl.loggers import RerunLogger
from psvrl.policies import make_policy
from psvrl.record import record
from psvrl.recording import RecordingError, read_recording, record_episodes
from psvrl.tasks.qt_servo import QT_RECORDING
from psvrl.tasks.qt_servo_schema import QTTaskConfig

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "psvrl" / "conf"
register_configs()
STEPS = 60  # 5 min of plant time: short, the checks are about layout and lengths


def _compose(*overrides: str):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="record", overrides=list(overrides))


def _pi_rollout(task: dict, num_envs: int, setpoints: str, seed: int = 5):
    env = make_qt_env(task, num_envs=num_envs, seed=seed, setpoints=setpoints)
    env, policy, _ = make_policy("pi", task, env)
    return evaluate_policy(env, policy)[1]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory):
    """The pretrained policy and its PI baseline, 60 steps of the standard schedule, recorded."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("rec") / "episode.rrd"
    cfg = _compose("policy=pretrained", "compare=pi", f"task.episode_steps={STEPS}", f"out={out}")
    result = record(cfg)
    return result, read_recording(out), cfg


def test_entities_timelines_and_lengths_match_the_episode(recorded) -> None:
    result, rec, cfg = recorded
    assert result["path"].is_file() and rec.application_id == "psvrl_qt_servo"
    assert rec.timelines == {"step", "time"}
    dt = float(cfg.task.dt)
    expected = {"state": STEPS + 1, "input": STEPS, "outcome": STEPS}
    first = {"state": 0, "input": 0, "outcome": 1}
    for series in QT_RECORDING.series:
        roots = ["schedule"] if series.shared else ["policy", "pi"]
        for root in roots:
            s = rec.scalars[f"/{root}/episode_0/{series.path}"]
            assert len(s.values) == expected[series.timing], series.path
            np.testing.assert_array_equal(s.step, np.arange(first[series.timing], first[series.timing] + len(s.values)))
            np.testing.assert_allclose(s.time, s.step * dt)  # one mapping between the two timelines
            assert "SeriesLines:names" in rec.static[f"/{root}/episode_0/{series.path}"]
    # nothing the spec does not describe, besides the drawing, the summary and the recording's name
    described = {
        f"/{r}/episode_0/{s.path}"
        for s in QT_RECORDING.series
        for r in (["schedule"] if s.shared else ["policy", "pi"])
    }
    drawing = {f"/{a}/episode_0/tanks/{p}" for a in ("policy", "pi") for p in ("walls", "water", "setpoint")}
    constraints = {"/constraints/pump_min", "/constraints/pump_max", "/constraints/tank_height"}
    assert rec.entities == described | drawing | constraints | {"/summary", "/__properties"}
    assert rec.rows["/policy/episode_0/tanks/water"] == STEPS + 1


def test_values_are_those_of_the_rollout(recorded) -> None:
    result, rec, _ = recorded
    for agent in ("policy", "pi"):
        rollout = result["rollouts"][agent]
        levels = torch.cat([rollout["plant", "h"][:1], rollout["next", "plant", "h"]]).double().numpy()
        for i in range(4):
            np.testing.assert_array_equal(rec.scalars[f"/{agent}/episode_0/level/h{i + 1}"].values, levels[:, i])
        np.testing.assert_array_equal(
            rec.scalars[f"/{agent}/episode_0/action/dv2"].values, rollout["action"][:, 1].double().numpy()
        )
        reward = rec.scalars[f"/{agent}/episode_0/reward"].values
        np.testing.assert_array_equal(reward, rollout["next", "reward"][:, 0].double().numpy())
        np.testing.assert_allclose(reward.sum(), result["metrics"][agent]["episode_return"], rtol=1e-5)
    setpoint = result["rollouts"]["policy"]["setpoint", "h"][:, 0].double().numpy()
    np.testing.assert_array_equal(rec.scalars["/schedule/episode_0/setpoint/h1"].values, setpoint)
    # the two controllers start from the same state and differ afterwards
    h1 = {a: rec.scalars[f"/{a}/episode_0/level/h1"].values for a in ("policy", "pi")}
    assert h1["policy"][0] == h1["pi"][0] and not np.array_equal(h1["policy"], h1["pi"])


def test_constraints_and_blueprint(recorded) -> None:
    _, rec, cfg = recorded
    end = STEPS * float(cfg.task.dt)
    for name, value in (("pump_min", 0.0), ("pump_max", 6.0), ("tank_height", 20.0)):
        s = rec.scalars[f"/constraints/{name}"]
        np.testing.assert_array_equal(s.values, [value, value])
        np.testing.assert_array_equal(s.time, [0.0, end])
    assert rec.has_blueprint
    kinds = sorted(kind for kind, _ in rec.views.values())
    assert kinds == ["2D", "2D", "TextDocument"] + ["TimeSeries"] * 8
    for name, (kind, contents) in rec.views.items():
        if kind == "TimeSeries":  # every plot shows entities that exist: no dangling paths
            assert contents and set(contents) <= rec.entities, name
    assert rec.views["h1 against setpoint [cm]"][1] == [
        "/schedule/episode_0/setpoint/h1", "/policy/episode_0/level/h1", "/pi/episode_0/level/h1",
    ]  # fmt: skip
    assert "/constraints/pump_max" in rec.views["v2, pump 2 [V]"][1]


def test_several_episodes_each_get_their_paths_and_views(tmp_path: Path) -> None:
    task = dataclasses.asdict(QTTaskConfig(episode_steps=20))
    rollout = _pi_rollout(task, num_envs=3, setpoints="random")
    path = record_episodes({"pi": rollout}, task, tmp_path / "three.rrd", drawing=False)
    rec = read_recording(path)
    setpoints = [rec.scalars[f"/schedule/episode_{k}/setpoint/h1"].values for k in range(3)]
    for k in range(3):
        np.testing.assert_array_equal(setpoints[k], rollout[k]["setpoint", "h"][:, 0].double().numpy())
        assert len(rec.scalars[f"/pi/episode_{k}/level/h2"].values) == 21
        assert f"h2 against setpoint [cm] · episode {k}" in rec.views
    assert not np.array_equal(setpoints[0], setpoints[1])  # random schedules differ per episode
    assert not any("tanks" in e for e in rec.entities)  # drawing=False


def test_controllers_on_different_schedules_are_refused(tmp_path: Path) -> None:
    task = dataclasses.asdict(QTTaskConfig(episode_steps=20))
    out = tmp_path / "bad.rrd"
    with pytest.raises(ValueError, match="differs between 'policy' and 'pi'"):
        record_episodes({"policy": _pi_rollout(task, 0, "standard"), "pi": _pi_rollout(task, 0, "random")}, task, out)
    assert list(tmp_path.iterdir()) == []  # neither the file nor its temporary remains


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("episodes=0", "episodes=0: allowed is an integer >= 1"),
        ("compare=mpc", "compare='mpc': allowed are ''"),
        ("out=episode.txt", "out='episode.txt': allowed is the path of a .rrd file"),
        ("policy=nowhere.pt", "policy='nowhere.pt': no such checkpoint file (allowed: 'pretrained', 'pi'"),
        ("task.name=psv", "task 'psv' is not known; registered tasks: "),
    ],
)
def test_bad_settings_name_the_value(override: str, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        record(_compose(override, "task.episode_steps=5"))


def test_cli_exits_2_and_leaves_out_untouched(tmp_path: Path) -> None:
    out = tmp_path / "keep.rrd"
    out.write_bytes(b"keep me")
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run(
        [sys.executable, "-m", "psvrl.record", f"policy={tmp_path / 'missing.pt'}", f"out={out}"],
        cwd=REPO, capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "missing.pt" in proc.stderr and "allowed" in proc.stderr
    assert out.read_bytes() == b"keep me"


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the truncated file lost its footer
def test_reading_missing_or_damaged_recordings_fails_clearly(recorded, tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="no such file"):
        read_recording(tmp_path / "none.rrd")
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(b"RRF2" + bytes(range(256)) * 4)
    with pytest.raises(RecordingError, match="cannot be read as a Rerun .rrd file"):
        read_recording(garbage)
    truncated = tmp_path / "truncated.rrd"
    data = recorded[0]["path"].read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError):
        read_recording(truncated)
    other = tmp_path / "other.rrd"
    logger = RerunLogger(exp_name="x", log_dir=str(tmp_path), file_name="other.rrd", application_id="not_psvrl")
    logger.log_scalar("a", 1.0)
    logger.shutdown()
    with pytest.raises(RecordingError, match="holds no psvrl recording"):
        read_recording(other)


def test_training_records_the_last_selected_validations(tiny_recorded_run: Path) -> None:
    validations = json.loads((tiny_recorded_run / "validation.json").read_text())
    assert len(validations) == 6  # the clone, 4 batches, the end
    files = sorted((tiny_recorded_run / "recordings").iterdir())
    # every 2nd validation is recorded and only the last 2 are kept
    assert [f.name for f in files] == [
        f"validation_{i:04d}_frames_{validations[i - 1]['frames']:010d}.rrd" for i in (4, 6)
    ]
    rec = read_recording(files[-1])
    assert len(rec.scalars["/policy/episode_0/level/h1"].values) == 65  # task.episode_steps=64, plus the start
    assert len(rec.scalars["/pi/episode_0/pump/v1"].values) == 65
    # the policy's episode is the first validation episode: its return is in the summary row
    assert rec.scalars["/policy/episode_0/reward"].values.sum() < 0
    assert "/policy/episode_1/level/h1" not in rec.scalars  # recording.episodes=1


def test_rerun_training_curves(tiny_recorded_run: Path) -> None:
    from rerun.chunk import RrdReader

    path = tiny_recorded_run / "training.rrd"
    reader = RrdReader(path)
    assert [s.application_id for s in reader.recordings()] == ["psvrl_training"] and reader.blueprints()
    steps: dict[str, list[int]] = {}
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        if "frames" in batch.schema.names:
            steps.setdefault(chunk.entity_path, []).extend(batch.column("frames").to_pylist())
    validations = json.loads((tiny_recorded_run / "validation.json").read_text())
    assert sorted(steps["/eval/episode_return"]) == [v["frames"] for v in validations]
    assert sorted(steps["/train/loss_critic"]) == [128, 256, 384, 512]  # one per batch
    assert {"/eval/h1_mse", "/eval/h2_vc", "/train/return"} <= set(steps)


def test_logger_steps_and_shutdown(tmp_path: Path) -> None:
    logger = RerunLogger(exp_name="unit", log_dir=str(tmp_path))
    for value in (1.0, 2.0, 3.0):
        logger.log_scalar("train/x", value)  # no step: 0, 1, 2
    logger.log_scalar("train/x", torch.tensor(4.0), step=10)
    logger.log_histogram("hist", torch.arange(10.0), step=1)
    logger.log_hparams({"lr": 0.1})
    logger.shutdown()
    with pytest.raises(RuntimeError, match="shut down"):
        logger.log_scalar("train/x", 5.0)
    from rerun.chunk import RrdReader

    values, steps = [], []
    for chunk in RrdReader(tmp_path / "training.rrd").stream():
        if chunk.entity_path == "/train/x":
            batch = chunk.to_record_batch()
            steps += batch.column("frames").to_pylist()
            values += [v[0] for v in batch.column("Scalars:scalars").to_pylist()]
    assert steps == [0, 1, 2, 10] and values == [1.0, 2.0, 3.0, 4.0]


def test_record_cost_benchmark_runs_small() -> None:
    from benchmarks.record_cost import measure

    rows = measure(steps=30, repeats=1)
    assert {r["controllers"] for r in rows} == {"policy", "policy + pi"}
    for r in rows:
        assert r["bytes"] > 0 and r["episode_s"] > 0 and r["record_s"] > 0
    by = {(r["controllers"], r["drawing"]): r["bytes"] for r in rows}
    assert by[("policy + pi", True)] > by[("policy", True)] > by[("policy", False)]
