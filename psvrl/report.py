"""``python -m psvrl.report``: thesis-style figures and a metrics table from run directories.

Examples:
    python -m psvrl.report runs/a2c_seed0 runs/a2c_seed1 out=report
    python -m psvrl.report runs/a2c_seed0 episode.rrd out=report baseline=none
    python -m psvrl.report runs/qt_servo runs/qt_a2c heldout=16 out=docs/report

Each input is a run directory of ``python -m psvrl.train`` (``metrics.csv``, ``best.pt``)
or a recording of ``python -m psvrl.record`` (``.rrd``). Written to ``out`` (each file
atomically):

* ``reward_per_episode.png``: accumulated reward per training episode of every run, raw
  and as a moving average (like thesis figure 3.5, one line per run);
* ``validation.png`` where a run directory holds ``validation.json``: the learning curves of
  every run's validations (the validation schedules ``best.pt`` is chosen on, never the
  held-out ones) against the frames trained: the return, and each tracked output's MSE
  (``TaskSpec.comparison.outputs``), one colour per run;
* ``heldout.png`` with ``heldout=N``: each run's held-out learning curve, the tracked outputs'
  MSE on the N held-out schedules (``psvrl.compare``'s) of every checkpoint the run kept
  (``RUN/checkpoints``: the newest ``checkpoint.keep`` of them, every ``checkpoint.every`` batches) and of
  its ``last.pt``, against the frames each was saved at; ``report.json`` holds the points;
* ``servo_<name>.png`` per input: the task's servo figure (``TaskSpec.report``; for
  ``qt_servo`` h1 and h2 against their setpoints and the manipulated variables v1, v2, like
  figure 3.7): a run's ``best.pt`` on the standard schedule (or ``schedule=FILE.csv``),
  beside the PI baseline on the same schedule unless ``baseline=none``; for a recording,
  the controllers it holds (its first episode);
* ``metrics.md``: the task's metrics (``qt_servo``: level MSE, IAE and the VC of the paired
  pump) per input, as ``psvrl.evaluate`` computes them, plus the PI baseline;
  ``report.json`` the same numbers;
* ``compare.md`` with ``heldout=N`` (N > 0): the tables of ``psvrl.compare`` for the runs'
  ``best.pt`` and the PI, on the standard schedule and on N held-out schedules, with the
  task's extra analyses (``qt_servo``: the MSE split into setpoint transients and the rest;
  the results tables of docs/results/); with ``oracle=mpc`` also the no-preview MPC, the
  process-shift set and the gap-to-oracle table (``psvrl.compare``'s third table; the MPC
  takes minutes per set).

The task of a run directory is its checkpoint's, of a recording the one it was recorded
from; the inputs of one report are of one task.

A missing or damaged input stops the command with status 2 and a message naming it.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from psvrl.cli import reporting_bugs
from psvrl.files import atomic_path, atomic_write, check_output_path
from psvrl.recording import SHARED_ROOT, RecordingError, read_recording, series_values
from psvrl.tables import ReportSpec
from psvrl.tasks import TaskSpec, get_task, task_part

__all__ = ["ReportError", "Trajectory", "load_metrics_csv", "main", "report"]

SETTINGS = ("out", "schedule", "baseline", "heldout", "oracle")


class ReportError(ValueError):
    """An input the report cannot use (missing, not a run directory, damaged)."""


@dataclass
class Trajectory:
    """One controller's episode: the series of its task's recording spec, at ``T + 1`` state times.

    ``series`` holds float64 arrays by series path: ``T + 1`` samples of state series, ``T`` of
    input and outcome series; ``limits`` the value of each constraint of the spec.
    """

    label: str
    time: np.ndarray  # [T + 1] s
    series: dict[str, np.ndarray]
    limits: dict[str, float] = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)


@dataclass
class Entry:
    """One input of the report and what was taken from it."""

    name: str
    source: Path
    task: str = ""
    returns: list[float] = field(default_factory=list)
    frames: int | None = None
    trajectories: list[Trajectory] = field(default_factory=list)
    metrics: dict[str, dict] = field(default_factory=dict)  # label -> metrics


def report_spec(task_name: str) -> ReportSpec:
    """The report spec of task ``task_name``; a ReportError names what it lacks (a report, a recording spec)."""
    try:
        task_part(task_name, "recording", "recording spec (TaskSpec.recording)")
        return task_part(task_name, "report", "report (TaskSpec.report)")
    except ValueError as exc:
        raise ReportError(str(exc)) from None


# ---------------------------------------------------------------------- inputs
def load_metrics_csv(run_dir: Path) -> tuple[list[float], int | None]:
    """Accumulated reward per episode and the last frame count of ``run_dir/metrics.csv``."""
    path = run_dir / "metrics.csv"
    if not path.is_file():
        raise ReportError(
            f"{str(run_dir)!r} is not a psvrl run directory: metrics.csv is missing "
            "(a run directory of python -m psvrl.train holds config.yaml, metrics.csv, best.pt)"
        )
    try:
        with path.open(newline="") as handle:
            rows = list(csv.DictReader(handle))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ReportError(f"{str(path)!r} cannot be read ({exc})") from None
    if not rows:
        raise ReportError(f"{str(path)!r} holds no episodes")
    if "return" not in rows[0]:
        raise ReportError(f"{str(path)!r} has no 'return' column (columns: {list(rows[0])})")
    returns = []
    for i, row in enumerate(rows, start=2):  # line 1 is the header
        try:
            value = float(row["return"])
        except (TypeError, ValueError):
            raise ReportError(f"{str(path)!r} line {i}: return={row['return']!r} is not a number") from None
        if not math.isfinite(value):
            raise ReportError(f"{str(path)!r} line {i}: return={row['return']!r} is not finite")
        returns.append(value)
    try:
        frames = int(rows[-1]["frames"]) if rows[-1].get("frames") else None
    except ValueError:
        frames = None
    return returns, frames


def trajectory_from_rollout(rollout: Any, task: Mapping[str, Any], label: str) -> Trajectory:
    """The :class:`Trajectory` of a ``[T]`` rollout (or the first episode of ``[N, T]``) of task ``task``.

    Its metrics are the task's ``ReportSpec.series_metrics`` of the series, else ``TaskSpec.metrics`` of the rollout.
    """
    if rollout.ndim == 2:
        rollout = rollout[0]
    task_spec = get_task(str(task["name"]))
    spec, recording = report_spec(task_spec.name), task_spec.recording
    dt = float(recording.dt(task)) if recording.dt is not None else float(task["dt"])
    steps = rollout.shape[0]
    # an optional series (an agent group the run did not have) is left out where the rollout lacks it
    series = {s.path: series_values(rollout, s)[0] for s in recording.series if not s.optional or s.present(rollout)}
    trajectory = Trajectory(
        label=label,
        time=np.arange(steps + 1) * dt,
        series=series,
        limits={c.path: float(c.value(task)) for c in recording.constraints},
    )
    trajectory.metrics = spec.series_metrics(series) if spec.series_metrics is not None else task_spec.metrics(rollout)
    return trajectory


def _probe(task_spec: TaskSpec) -> str:
    """The first per-controller state series of a task's recording: what marks an agent's episode."""
    for series in task_spec.recording.series:
        if series.timing == "state" and not series.shared:
            return series.path
    raise ReportError(f"task {task_spec.name!r}: its recording spec has no per-controller state series")


def trajectories_from_recording(path: Path) -> tuple[str, list[Trajectory]]:
    """The task and the first episode of every controller in a recording of :mod:`psvrl.record`."""
    rec = read_recording(path)
    task_name = rec.application_id.removeprefix("psvrl_")
    spec = report_spec(task_name)
    task_spec = get_task(task_name)
    if spec.series_metrics is None:
        raise ReportError(
            f"recording {str(path)!r}: task {task_name!r} measures no recorded series (ReportSpec.series_metrics); "
            "report its run directory instead"
        )
    probe = _probe(task_spec)
    agents = sorted({e.split("/")[1] for e in rec.scalars if e.endswith(f"/episode_0/{probe}")})
    if not agents:
        raise ReportError(f"recording {str(path)!r} holds no {task_name} episode (no /*/episode_0/{probe})")

    def series(entity: str) -> tuple[np.ndarray, np.ndarray]:
        if entity not in rec.scalars:
            raise ReportError(f"recording {str(path)!r} lacks {entity}")
        s = rec.scalars[entity]
        return s.time, s.values

    shared = {s.path: series(f"/{SHARED_ROOT}/episode_0/{s.path}")[1] for s in task_spec.recording.series if s.shared}
    limits = {c.path: float(series(f"/constraints/{c.path}")[1][0]) for c in task_spec.recording.constraints}
    out = []
    for agent in ("policy", "pi"):  # the policy first, then its baseline
        if agent not in agents:
            continue
        prefix = f"/{agent}/episode_0"
        time, _ = series(f"{prefix}/{probe}")
        values = dict(shared)
        for s in task_spec.recording.series:
            if not s.shared and not (s.optional and f"{prefix}/{s.path}" not in rec.scalars):
                values[s.path] = series(f"{prefix}/{s.path}")[1]
        for s in task_spec.recording.series:
            if s.path in values and len(values[s.path]) != len(time) - (s.timing != "state"):
                raise ReportError(f"recording {str(path)!r}: the series of {agent!r} have inconsistent lengths")
        trajectory = Trajectory("PI" if agent == "pi" else agent, time, values, limits)
        trajectory.metrics = spec.series_metrics(values)
        out.append(trajectory)
    return task_name, out


def _servo_from_run(run_dir: Path, schedule: str, baseline: bool) -> tuple[str, list[Trajectory], int | None]:
    from psvrl.checkpoint import CheckpointError, load_checkpoint
    from psvrl.experiment import HELDOUT_SEED, evaluate_policy
    from psvrl.policies import make_policy, policy_from_checkpoint

    best = run_dir / "best.pt"
    try:
        checkpoint = load_checkpoint(best)
    except CheckpointError as exc:
        raise ReportError(f"run directory {str(run_dir)!r}: {exc}") from None
    task = dict(checkpoint["task"])
    try:
        report_spec(str(task.get("name")))
    except ReportError as exc:
        raise ReportError(f"run directory {str(run_dir)!r}: {exc}") from None
    make_env = get_task(task["name"]).make_env
    env = make_env(task, num_envs=0, seed=HELDOUT_SEED, setpoints=schedule)
    policy = policy_from_checkpoint(checkpoint, env)
    _, rollout = evaluate_policy(env, policy, progress=f"report {run_dir.name}/best.pt")
    trajectories = [trajectory_from_rollout(rollout, task, "best.pt")]
    if baseline:
        env = make_env(task, num_envs=0, seed=HELDOUT_SEED, setpoints=schedule)
        env, pi, _ = make_policy("pi", task, env)
        _, rollout = evaluate_policy(env, pi, progress="report PI")
        trajectories.append(trajectory_from_rollout(rollout, task, "PI"))
    return str(task["name"]), trajectories, checkpoint.get("frames")


def load_entry(path: Path, name: str, schedule: str, baseline: bool) -> Entry:
    """Read one input (run directory or ``.rrd``) and simulate what its figures need."""
    if not path.exists():
        raise ReportError(f"{str(path)!r}: no such run directory or recording")
    entry = Entry(name=name, source=path)
    if path.is_file():
        if path.suffix != ".rrd":
            raise ReportError(f"{str(path)!r}: allowed are run directories and .rrd recordings")
        try:
            entry.task, entry.trajectories = trajectories_from_recording(path)
        except RecordingError as exc:
            raise ReportError(str(exc)) from None
        if not baseline:
            entry.trajectories = [t for t in entry.trajectories if t.label != "PI"]
    else:
        entry.returns, entry.frames = load_metrics_csv(path)
        entry.task, entry.trajectories, frames = _servo_from_run(path, schedule, baseline)
        entry.frames = entry.frames if entry.frames is not None else frames
    entry.metrics = {t.label: t.metrics for t in entry.trajectories}
    return entry


# ---------------------------------------------------------------------- figures
def _atomic_savefig(fig: Any, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)


def moving_average(values: Sequence[float], window: int) -> np.ndarray:
    """Mean of the last ``window`` values at each episode (fewer at the start)."""
    v = np.asarray(values, dtype=np.float64)
    csum = np.concatenate([[0.0], np.cumsum(v)])
    idx = np.arange(1, len(v) + 1)
    lo = np.maximum(0, idx - window)
    return (csum[idx] - csum[lo]) / (idx - lo)


def plot_rewards(entries: Sequence[Entry], path: Path) -> Path:
    """Figure 3.5: accumulated reward per episode, one colour per run."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, entry in enumerate(entries):
        color = f"C{i % 10}"
        episodes = np.arange(1, len(entry.returns) + 1)
        window = max(1, len(entry.returns) // 20)
        ax.plot(episodes, entry.returns, color=color, alpha=0.25, linewidth=0.8)
        ax.plot(episodes, moving_average(entry.returns, window), color=color, linewidth=1.8,
                label=f"{entry.name} (mean of {window})")  # fmt: skip
    ax.set_xlabel("episode")
    ax.set_ylabel("accumulated reward")
    ax.set_title("Accumulated reward per episode (cf. thesis fig. 3.5)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)
    return path


def load_validations(run_dir: Path) -> list[dict]:
    """``RUN_DIR/validation.json`` (every validation of a run, in order); empty where there is none."""
    path = run_dir / "validation.json"
    if not run_dir.is_dir() or not path.is_file():
        return []
    try:
        rows = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReportError(f"{path}: not a validation log of psvrl.train ({exc})") from None
    if not isinstance(rows, list) or not all(isinstance(r, dict) and "frames" in r for r in rows):
        raise ReportError(f"{path}: not a validation log of psvrl.train (a list of validations with their frames)")
    return rows


def plot_validation(entries: Sequence[Entry], path: Path) -> Path | None:
    """Learning curves: each run's validation return and tracked outputs' MSE against frames."""
    import matplotlib.pyplot as plt

    from psvrl.tables import metric_at

    logs = [(e, load_validations(e.source)) for e in entries]
    logs = [(e, rows) for e, rows in logs if rows]
    if not logs:
        return None
    comparison = get_task(logs[0][0].task).comparison
    outputs = list(comparison.outputs) if comparison is not None else []
    panels = [("validation return", ("episode_return",))] + [
        (f"validation {o.name} MSE [{o.unit}]", tuple(o.mse)) for o in outputs
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 3.6), squeeze=False)
    for k, (title, key) in enumerate(panels):
        ax = axes[0, k]
        for i, (entry, rows) in enumerate(logs):
            points = []
            for row in rows:
                try:
                    points.append((row["frames"], float(metric_at(row, key))))
                except (KeyError, TypeError, ValueError):
                    continue
            if points:
                x, y = zip(*points)
                ax.plot(x, y, color=f"C{i % 10}", marker="o", markersize=2.5, linewidth=1.4, label=entry.name)
        ax.set_title(title)
        ax.set_xlabel("frames")
        ax.grid(alpha=0.3)
        if k > 0:
            ax.set_yscale("log")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)
    return path


def heldout_curve(entry: Entry, heldout: int) -> list[dict]:
    """``[{"frames", "checkpoint", "metrics"}]``: the run's kept checkpoints and ``last.pt`` on the
    ``heldout`` schedules of ``psvrl.compare`` (the same set, seed and metrics), by frames."""
    from psvrl.checkpoint import load_checkpoint
    from psvrl.compare import compare

    paths = sorted((entry.source / "checkpoints").glob("batch_*.pt")) if entry.source.is_dir() else []
    if (entry.source / "last.pt").is_file():
        paths.append(entry.source / "last.pt")
    points = {}
    for path in paths:
        try:
            frames = int(load_checkpoint(path)["frames"])
        except Exception as exc:  # noqa: BLE001 (any unreadable checkpoint is named)
            raise ReportError(f"{path}: not a readable checkpoint of psvrl.train ({exc})") from None
        if frames in points:
            continue  # last.pt is the newest checkpoint's state where the run ended on one
        metrics = compare([str(path)], heldout, task_name=entry.task, standard=False)[str(path)]["heldout"]
        points[frames] = {"frames": frames, "checkpoint": path.name, "metrics": metrics}
    return [points[f] for f in sorted(points)]


def plot_heldout(curves: Mapping[str, list[dict]], task_name: str, path: Path) -> Path | None:
    """The held-out learning curves: each tracked output's held-out MSE against frames, one colour per run."""
    import matplotlib.pyplot as plt

    from psvrl.tables import metric_at

    curves = {name: points for name, points in curves.items() if points}
    comparison = get_task(task_name).comparison
    if not curves or comparison is None or not comparison.outputs:
        return None
    outputs = list(comparison.outputs)
    fig, axes = plt.subplots(1, len(outputs), figsize=(5.0 * len(outputs), 3.6), squeeze=False)
    for k, output in enumerate(outputs):
        ax = axes[0, k]
        for i, (name, points) in enumerate(curves.items()):
            x = [p["frames"] for p in points]
            y = [float(metric_at(p["metrics"], tuple(output.mse))) for p in points]
            ax.plot(x, y, color=f"C{i % 10}", marker="o", markersize=3, linewidth=1.4, label=name)
        ax.set_title(f"held-out {output.name} MSE [{output.unit}]")
        ax.set_xlabel("frames")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)
    return path


def plot_servo(entry: Entry, path: Path) -> Path:
    """The task's servo figure (``ReportSpec.plots``; ``qt_servo``: figure 3.7), every controller of ``entry`` in each panel."""
    import matplotlib.pyplot as plt

    task_spec = get_task(entry.task)
    spec, recording = report_spec(entry.task), task_spec.recording
    plots = spec.plots if spec.plots is not None else recording.columns[0]
    held = set(entry.trajectories[0].series)
    plots = [plot for plot in plots if any(p in held for p in plot.series)]  # not of absent optional series
    by_path = {s.path: s for s in recording.series}
    limits = {c.path: c for c in recording.constraints}
    ncols = max(1, min(spec.grid_columns, len(plots)))
    nrows = -(-len(plots) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.5 * ncols, 3.25 * nrows), sharex=True, squeeze=False)
    styles = {0: {"linestyle": "-", "linewidth": 1.4}, 1: {"linestyle": "--", "linewidth": 1.1}}
    unit, seconds = spec.time_unit
    reference = entry.trajectories[0]

    def times(traj: Trajectory, timing: str) -> np.ndarray:
        time = traj.time / seconds
        return {"state": time, "input": time[:-1], "outcome": time[1:]}[timing]

    for k, plot in enumerate(plots):
        ax = axes.flat[k]
        own = [p for p in plot.series if not by_path[p].shared]
        for p in plot.series:
            series = by_path[p]
            if p not in held:
                continue
            if series.shared:  # once, in black (setpoints: a staircase)
                x, y = times(reference, series.timing), reference.series[p]
                if series.step_after:
                    ax.step(x, y, where="post", color="k", linewidth=1.0, label=series.name)
                else:
                    ax.plot(x, y, color="k", linewidth=1.0, label=series.name)
                continue
            for i, traj in enumerate(entry.trajectories):
                label = traj.label if len(own) == 1 else f"{series.name} ({traj.label})"
                x, y = times(traj, series.timing), traj.series[p]
                if series.step_after:
                    ax.step(x, y, where="post", color=f"C{i}", label=label, **styles[min(i, 1)])
                else:
                    ax.plot(x, y, color=f"C{i}", label=label, **styles[min(i, 1)])
        for c in plot.constraints:
            value = reference.limits[c]
            ax.axhline(value, color="C3", linewidth=0.8, linestyle=":", label=f"{limits[c].name} ({value:g})")
        ax.set_title(plot.name)
        ax.ticklabel_format(
            axis="y", useOffset=False
        )  # a near-constant series (the PSV's constant ore) reads as its value
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        if k + ncols >= len(plots):  # the lowest panel of its column
            ax.set_xlabel(f"time [{unit}]")
            ax.xaxis.set_tick_params(labelbottom=True)
    for ax in axes.flat[len(plots) :]:
        ax.set_visible(False)
    fig.suptitle(spec.title.format(name=entry.name))
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------- table
def metrics_table(entries: Sequence[Entry]) -> str:
    """Markdown: one row per controller of each input, the PI baseline once per distinct result.

    The number columns are the task's (``ReportSpec.columns``); the inputs are of one task.
    """
    columns = report_spec(entries[0].task).columns
    lines = [
        "| input | controller | frames | episodes | last-10 % mean return | "
        + " | ".join(c.header for c in columns)
        + " |",
        "|---" * (5 + len(columns)) + "|",
    ]
    seen_pi: list[dict] = []
    for entry in entries:
        for label, m in entry.metrics.items():
            if label == "PI":
                if any(m == other for other in seen_pi):
                    continue  # the same baseline on the same schedule: one row is enough
                seen_pi.append(m)
            learnt = label != "PI" and entry.returns
            tail = entry.returns[-max(1, len(entry.returns) // 10) :] if learnt else []
            lines.append(
                f"| {entry.name} | {label} | {entry.frames if learnt and entry.frames is not None else '-'} | "
                f"{len(entry.returns) if learnt else '-'} | {(sum(tail) / len(tail)) if tail else float('nan'):.1f} | "
                + " | ".join(c.cell(m) for c in columns)
                + " |"
            )
    return "\n".join(lines).replace("| nan |", "| - |")


# ---------------------------------------------------------------------- command
def _names(paths: Sequence[Path]) -> list[str]:
    """Short unique names: the folder or file name, with its parent where two would clash."""
    names = [p.stem if p.is_file() else p.name for p in paths]
    for i, name in enumerate(names):
        if names.count(name) > 1:
            names[i] = f"{paths[i].parent.name}/{name}"
    return names


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "run"


def report(inputs: Sequence[Path], out: Path, *, schedule: str = "standard", baseline: bool = True,
           heldout: int = 0, oracle: str = "", log: Callable[[str], None] = print) -> dict:  # fmt: skip
    """Write the figures and tables of ``inputs`` to ``out``; returns ``{"files", "metrics"}``."""
    import matplotlib

    matplotlib.use("Agg")
    if not inputs:
        raise ReportError("give at least one run directory or .rrd recording")
    if out.exists() and not out.is_dir():
        raise ReportError(f"out={str(out)!r} is a file; allowed is a directory (created if missing)")
    # a folder that can be written, or a new one in an existing folder: checked before any work
    check_output_path(out / "metrics.md" if out.is_dir() else out)
    entries = [load_entry(path, name, schedule, baseline) for path, name in zip(inputs, _names(inputs))]
    tasks = sorted({e.task for e in entries})
    if len(tasks) > 1:
        raise ReportError(f"the inputs are of tasks {tasks}; a report reads inputs of one task")
    if oracle and heldout > 0 and oracle not in get_task(tasks[0]).baselines:
        raise ReportError(
            f"oracle={oracle!r} is not a baseline of task {tasks[0]!r}; its baselines: {sorted(get_task(tasks[0]).baselines)}"
        )
    out.mkdir(exist_ok=True)
    files = []
    runs = [e for e in entries if e.returns]
    if runs:
        files.append(plot_rewards(runs, out / "reward_per_episode.png"))
        curves = plot_validation(runs, out / "validation.png")
        if curves is not None:
            files.append(curves)
    for entry in entries:
        files.append(plot_servo(entry, out / f"servo_{_slug(entry.name)}.png"))
    table = metrics_table(entries)
    note = (
        f"Schedule: {schedule} (recordings: the schedule they were recorded on). Generated by `python -m psvrl.report`."
    )
    atomic_write(out / "metrics.md", f"{table}\n\n{note}\n")
    files.append(out / "metrics.md")
    summary = {e.name: {"source": str(e.source), "frames": e.frames, "episodes": len(e.returns), "metrics": e.metrics}
               for e in entries}  # fmt: skip
    if heldout > 0:
        files.append(_write_compare(entries, out / "compare.md", heldout, baseline, oracle, tasks[0]))
        curves = {e.name: heldout_curve(e, heldout) for e in runs}
        drawn = plot_heldout(curves, tasks[0], out / "heldout.png")
        if drawn is not None:
            files.append(drawn)
            for name, points in curves.items():
                summary[name]["heldout_curve"] = points
    atomic_write(out / "report.json", json.dumps(summary, indent=2))  # once, with the curves
    files.append(out / "report.json")
    for path in files:
        log(f"wrote {path}")
    return {"files": files, "metrics": summary, "table": table}


def _write_compare(entries: Sequence[Entry], path: Path, heldout: int, baseline: bool, oracle: str,
                   task_name: str) -> Path:  # fmt: skip
    """``psvrl.compare``'s tables for the runs' ``best.pt`` (and the PI, and the MPC) into ``path``."""
    from psvrl.compare import analysis_markdown, compare, comparison_of, gap_markdown, to_markdown

    policies = {e.name: str(Path(e.source) / "best.pt") for e in entries if (Path(e.source) / "best.pt").is_file()}
    if not policies:
        raise ReportError("heldout=N compares the runs' best.pt, and no input is a run directory with one")
    shift = dict(comparison_of(task_name).shift) if oracle else None
    results = compare(list(policies.values()), heldout, shift=shift, task_name=task_name)
    results = {name: results[spec] for name, spec in policies.items()}
    if baseline or oracle:
        results.update(compare(["pi"], heldout, shift=shift, task_name=task_name))
    if oracle:
        results.update(compare([oracle], heldout, shift=shift, task_name=task_name))
    gaps = gap_markdown(results, heldout, oracle, task_name) if oracle else ""
    text = (
        f"{to_markdown(results, heldout, task_name)}\n\n"
        + "".join(f"{table}\n\n" for table in analysis_markdown(results, heldout, None, task_name))
        + (f"{gaps}\n\n" if gaps else "")
        + f"Generated by `python -m psvrl.report ... heldout={heldout}{' oracle=mpc' if oracle else ''}` "
        "(rows: each run's best.pt, then the PI" + (", then the MPC)" if oracle else ").") + "\n"
    )
    atomic_write(path, text)
    return path


def _split_settings(argv: Sequence[str]) -> tuple[list[str], dict[str, str]]:
    """``out=DIR``-style settings apart from the positional inputs (a path that exists stays an input)."""
    inputs, settings = [], {}
    for arg in argv:
        key, sep, value = arg.partition("=")
        if sep and not Path(arg).exists() and re.fullmatch(r"[A-Za-z_]\w*", key):
            if key not in SETTINGS:
                raise ReportError(f"unknown setting {arg!r}; allowed: {', '.join(k + '=...' for k in SETTINGS)}")
            settings[key] = value
        else:
            inputs.append(arg)
    return inputs, settings


@reporting_bugs
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m psvrl.report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("inputs", nargs="*", help="run directories of psvrl.train and/or .rrd recordings")
    parser.add_argument("--out", default=None, help="output directory (same as out=DIR)")
    args_in = list(sys.argv[1:] if argv is None else argv)
    try:
        positional, settings = _split_settings(args_in)
    except ReportError as exc:
        parser.exit(2, f"error: {exc}\n")
    args = parser.parse_args(positional)
    out = settings.get("out") or args.out
    if not out:
        parser.exit(2, "error: out=DIR is required (the folder the figures and tables are written to)\n")
    baseline = settings.get("baseline", "pi")
    if baseline not in ("pi", "none"):
        parser.exit(2, f"error: baseline={baseline!r}; allowed: pi, none\n")
    oracle = settings.get("oracle", "")
    if oracle not in ("", "mpc"):
        parser.exit(2, f"error: oracle={oracle!r}; allowed: mpc (the no-preview MPC beside the runs, with heldout=N)\n")
    heldout = settings.get("heldout", "0")
    if not heldout.isdigit():
        parser.exit(2, f"error: heldout={heldout!r}; allowed: a whole number of held-out schedules (0: none)\n")
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        parser.exit(2, "error: psvrl.report needs matplotlib (pip install matplotlib)\n")
    import torch

    from psvrl.checkpoint import CheckpointError
    from psvrl.envs.schedules import ScheduleError

    torch.set_num_threads(1)
    try:
        report([Path(p) for p in args.inputs], Path(out), schedule=settings.get("schedule", "standard"),
               baseline=baseline == "pi", heldout=int(heldout), oracle=oracle)  # fmt: skip
    except (ReportError, ValueError, ScheduleError, CheckpointError) as exc:
        parser.exit(2, f"error: {exc}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
