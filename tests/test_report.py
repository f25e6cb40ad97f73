"""The static report: figures and the metrics table from a tiny run directory and a recording."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from psvrl.config import register_configs
from psvrl.evaluate import evaluate
from psvrl.record import record
from psvrl.report import Entry, main, moving_average, report

REPO = Path(__file__).resolve().parents[1]
register_configs()
PNG = b"\x89PNG\r\n\x1a\n"


def _compose(name: str, *overrides: str):
    with initialize_config_dir(config_dir=str(REPO / "psvrl" / "conf"), version_base="1.3"):
        return compose(config_name=name, overrides=list(overrides))


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("report_rec") / "pi_vs_pretrained.rrd"
    return record(_compose("record", "compare=pi", "task.episode_steps=90", f"out={out}"))


def _rows(table: str) -> list[list[str]]:
    lines = [line for line in table.splitlines() if line.startswith("|")]
    return [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]


def test_report_of_a_run_and_a_recording(tiny_recorded_run: Path, recording, tmp_path: Path) -> None:
    out = tmp_path / "report"
    result = report([tiny_recorded_run, recording["path"]], out, log=lambda _: None)
    names = sorted(p.name for p in out.iterdir())
    run, rec = tiny_recorded_run.name, recording["path"].stem
    assert names == sorted(
        [
            "reward_per_episode.png",
            "validation.png",
            f"servo_{run}.png",
            f"servo_{rec}.png",
            "metrics.md",
            "report.json",
        ]
    )
    for png in out.glob("*.png"):
        data = png.read_bytes()
        assert data.startswith(PNG) and len(data) > 20_000, png.name  # a drawn figure, not an empty canvas
    rows = _rows((out / "metrics.md").read_text())
    assert [(r[0], r[1]) for r in rows] == [(run, "best.pt"), (run, "PI"), (rec, "policy"), (rec, "PI")]

    # the run's row is what `psvrl.evaluate policy=RUN/best.pt` reports on the standard schedule
    expected = evaluate(_compose("evaluate", f"policy={tiny_recorded_run / 'best.pt'}", "task.episode_steps=64"))
    best = rows[0]
    assert best[5:11] == [
        f"{expected['h1']['mse']:.4f}", f"{expected['h2']['mse']:.4f}", f"{expected['h1']['iae']:.1f}",
        f"{expected['h2']['iae']:.1f}", f"{expected['h1']['vc']:.4f}", f"{expected['h2']['vc']:.4f}",
    ]  # fmt: skip
    episodes = len((tiny_recorded_run / "metrics.csv").read_text().splitlines()) - 1
    assert best[2] == "512" and best[3] == str(episodes)

    # the recording's rows are recomputed from its series: the metrics psvrl.record computed
    got = result["metrics"][rec]["metrics"]
    for agent, label in (("policy", "policy"), ("pi", "PI")):
        want = recording["metrics"][agent]
        for level in ("h1", "h2"):
            for name in ("mse", "iae", "vc"):
                assert got[label][level][name] == pytest.approx(want[level][name], rel=1e-4), (agent, level, name)
        assert got[label]["episode_return"] == pytest.approx(want["episode_return"], rel=1e-5)
    assert json.loads((out / "report.json").read_text())[run]["frames"] == 512


def test_cli_takes_out_as_written(tiny_recorded_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli"
    proc = subprocess.run(
        [sys.executable, "-m", "psvrl.report", str(tiny_recorded_run), f"out={out}", "baseline=none"],
        cwd=REPO, capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"wrote {out / 'metrics.md'}" in proc.stdout
    assert [r[1] for r in _rows((out / "metrics.md").read_text())] == ["best.pt"]  # baseline=none: no PI row


def _fails(capsys: pytest.CaptureFixture, argv: list[str], message: str) -> None:
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert message in err, err


def test_missing_and_damaged_inputs_are_named(tiny_recorded_run: Path, tmp_path: Path, capsys) -> None:
    out = f"out={tmp_path / 'r'}"
    _fails(capsys, [str(tmp_path / "nowhere"), out], "nowhere': no such run directory or recording")
    empty = tmp_path / "empty"
    empty.mkdir()
    _fails(capsys, [str(empty), out], "is not a psvrl run directory: metrics.csv is missing")

    broken = tmp_path / "broken"
    shutil.copytree(tiny_recorded_run, broken)
    lines = (broken / "metrics.csv").read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[2].split(",")
    cells[header.index("return")] = "abc"
    lines[2] = ",".join(cells)
    (broken / "metrics.csv").write_text("\n".join(lines) + "\n")
    _fails(capsys, [str(broken), out], "line 3: return='abc' is not a number")

    no_best = tmp_path / "no_best"
    shutil.copytree(tiny_recorded_run, no_best)
    (no_best / "best.pt").write_bytes(b"not a checkpoint")
    _fails(capsys, [str(no_best), out], "is not a torch checkpoint")

    bad_rrd = tmp_path / "bad.rrd"
    bad_rrd.write_bytes(b"no rerun data here")
    _fails(capsys, [str(bad_rrd), out], "cannot be read as a Rerun .rrd file")

    _fails(capsys, [str(tiny_recorded_run)], "out=DIR is required")
    _fails(capsys, [str(tiny_recorded_run), out, "colour=red"], "unknown setting 'colour=red'")
    _fails(capsys, [str(tiny_recorded_run), out, "baseline=mpc"], "baseline='mpc'; allowed: pi, none")
    assert not (tmp_path / "r").exists()  # nothing is written when an input is bad


def test_moving_average() -> None:
    np.testing.assert_allclose(moving_average([1, 2, 3, 4], 2), [1.0, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(moving_average([5.0], 10), [5.0])


def test_heldout_writes_the_compare_tables(tiny_recorded_run: Path, tmp_path: Path, capsys) -> None:
    """``heldout=N`` adds psvrl.compare's tables for the run's best.pt and the PI."""
    import json
    import shutil

    from psvrl.compare import compare

    run = tmp_path / tiny_recorded_run.name  # a copy that kept one checkpoint: best.pt's state
    shutil.copytree(tiny_recorded_run, run)
    (run / "checkpoints").mkdir(exist_ok=True)
    shutil.copy(run / "best.pt", run / "checkpoints" / "batch_00000001.pt")
    out = tmp_path / "held"
    result = report([run], out, heldout=2, log=lambda _: None)
    text = (out / "compare.md").read_text()
    assert out / "compare.md" in result["files"] and out / "heldout.png" in result["files"]
    name = run.name
    assert f"| {name} | 2 held-out (mean) |" in text and "| pi | 2 held-out (mean) |" in text
    assert "after a change" in text  # the transient split
    # the run's row is psvrl.compare's number for its best.pt
    direct = compare([str(run / "best.pt")], 2, standard=False)[str(run / "best.pt")]  # held out only
    assert f"| {name} | 2 held-out (mean) | {direct['heldout']['h1']['mse']:.4f} |" in text
    # the held-out learning curve: the kept checkpoint (best.pt's weights, 0 frames) and last.pt
    curve = json.loads((out / "report.json").read_text())[name]["heldout_curve"]
    assert [(p["frames"], p["checkpoint"]) for p in curve] == [(0, "batch_00000001.pt"), (512, "last.pt")]
    for key in ("h1", "h2"):
        assert curve[0]["metrics"][key]["mse"] == pytest.approx(direct["heldout"][key]["mse"], rel=1e-6)
    _fails(capsys, [str(tiny_recorded_run), f"out={tmp_path / 'x'}", "heldout=two"], "heldout='two'")
    _fails(capsys, [str(tiny_recorded_run), f"out={tmp_path / 'x'}", "heldout=2", "oracle=lqr"], "oracle='lqr'")


def test_report_of_a_cstr_run_and_recording(tiny_cstr_run: Path, tmp_path: Path) -> None:
    """Another task's run directory and recording: its figure and columns, read from the task."""
    torch.set_num_threads(1)
    rec = record(_compose(
        "record", "task=cstr_servo", f"policy={tiny_cstr_run / 'best.pt'}", "compare=pi", "task.episode_steps=40",
        f"out={tmp_path / 'cstr.rrd'}",
    ))  # fmt: skip
    out = tmp_path / "report"
    result = report([tiny_cstr_run, rec["path"]], out, heldout=1, log=lambda _: None)
    run = tiny_cstr_run.name
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [
            "reward_per_episode.png",
            "validation.png",
            f"servo_{run}.png",
            "servo_cstr.png",
            "metrics.md",
            "report.json",
            "compare.md",
            "heldout.png",
        ]
    )
    for png in out.glob("servo_*.png"):
        assert png.read_bytes().startswith(PNG) and png.stat().st_size > 20_000, png.name
    table = (out / "metrics.md").read_text()
    assert table.splitlines()[0].endswith("| C_A MSE [mol²/L²] | C_A IAE [mol/L] | T_c variance [K²] | return |")
    # the run's row: the task's metrics of best.pt on the standard schedule (float32 there, float64 here)
    expected = evaluate(
        _compose("evaluate", "task=cstr_servo", f"policy={tiny_cstr_run / 'best.pt'}", "task.episode_steps=32")
    )
    got = result["metrics"][run]["metrics"]["best.pt"]
    for name in ("mse", "iae", "tc_var", "episode_return"):
        assert got[name] == pytest.approx(expected[name], rel=1e-4, abs=1e-9), name
    # the recording's rows are recomputed from its series: the metrics psvrl.record computed
    for agent, label in (("policy", "policy"), ("pi", "PI")):
        for name in ("mse", "iae", "tc_var", "episode_return"):
            want = rec["metrics"][agent][name]
            assert result["metrics"]["cstr"]["metrics"][label][name] == pytest.approx(want, rel=1e-4, abs=1e-9)
    compared = (out / "compare.md").read_text()
    assert f"| {run} | 1 held-out (mean) |" in compared and "| pi | standard |" in compared
    assert "C_A MSE [mol²/L²]" in compared and "after a change" not in compared  # no transient split for this task


def test_inputs_of_two_tasks_and_a_missing_oracle_are_refused(
    tiny_recorded_run: Path, tiny_cstr_run: Path, tmp_path: Path, capsys
) -> None:
    out = f"out={tmp_path / 'r'}"
    _fails(capsys, [str(tiny_recorded_run), str(tiny_cstr_run), out], "a report reads inputs of one task")
    _fails(
        capsys,
        [str(tiny_cstr_run), out, "heldout=1", "oracle=mpc"],
        "oracle='mpc' is not a baseline of task 'cstr_servo'",
    )
    assert not (tmp_path / "r").exists()


def test_a_recording_of_a_task_without_series_metrics_is_named(tmp_path: Path, capsys) -> None:
    """The PSV's recording holds hourly samples only: the report asks for its run directory instead."""
    rec = record(
        _compose("record", "task=psv_interface", "policy=pi", "task.episode_hours=4", f"out={tmp_path / 'psv.rrd'}")
    )
    _fails(capsys, [str(rec["path"]), f"out={tmp_path / 'r'}"], "task 'psv_interface' measures no recorded series")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("sanding", [False, True])
def test_a_psv_run_is_reported_with_or_without_its_sanding_agent(tmp_path: Path, sanding: bool) -> None:
    """A PSV run directory: figures 4.9-4.12's panels of the run's best.pt beside the PI; the
    sanding agent's series (optional in the recording spec) are drawn only where the run had it."""
    from tests.conftest import _train_run

    args = [
        "task=psv_interface", "collector.envs_per_worker=2", "collector.frames_per_batch=20",
        "collector.total_frames=40", "task.episode_hours=10", "task.train_episode_hours=10",
        "task.steps_per_hour=6", "eval_every=1", "progress=false", "num_threads=1",
    ]  # fmt: skip
    if sanding:
        args += ["task.density_control=agent", "task.interface_control=pi", "task.ore=noise"]
    run = _train_run(args, tmp_path / "run")
    result = report([run], tmp_path / "out", log=lambda _: None)
    names = {Path(f).name for f in result["files"]}
    assert {"reward_per_episode.png", "servo_run.png", "metrics.md"} <= names
    assert "interface" in (tmp_path / "out" / "metrics.md").read_text().lower()


def test_validation_curves_are_drawn_from_the_runs_validation_log(tiny_recorded_run: Path, tmp_path: Path) -> None:
    """``validation.png``: the learning curves of the validations ``best.pt`` is chosen on; a run
    without validations has none, a damaged log is named."""
    import json
    import shutil

    from psvrl.report import ReportError, load_validations, plot_validation

    rows = load_validations(tiny_recorded_run)
    logged = json.loads((tiny_recorded_run / "validation.json").read_text())
    assert rows == logged and len(rows) >= 2 and rows[0]["frames"] < rows[-1]["frames"]
    entry = Entry(name="run", source=tiny_recorded_run, task="qt_servo")
    path = plot_validation([entry], tmp_path / "validation.png")
    assert path is not None and path.read_bytes().startswith(PNG) and path.stat().st_size > 20_000
    bare = tmp_path / "bare"
    shutil.copytree(tiny_recorded_run, bare)
    (bare / "validation.json").unlink()
    assert plot_validation([Entry(name="bare", source=bare, task="qt_servo")], tmp_path / "none.png") is None
    (bare / "validation.json").write_text('{"frames": 1}')
    with pytest.raises(ReportError, match="validation.json: not a validation log"):
        load_validations(bare)
