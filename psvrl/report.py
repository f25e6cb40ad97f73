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
* ``servo_<name>.png`` per input: h1 and h2 against their setpoints and the manipulated
  variables v1, v2 (like figure 3.7): a run's ``best.pt`` on the standard schedule (or
  ``schedule=FILE.csv``), beside the PI baseline on the same schedule unless
  ``baseline=none``; for a recording, the controllers it holds (its first episode);
* ``metrics.md``: level MSE, IAE and the VC of the paired pump per input, as
  ``psvrl.evaluate`` computes them, plus the PI baseline; ``report.json`` the same numbers;
* ``compare.md`` with ``heldout=N`` (N > 0): the tables of ``psvrl.compare`` for the runs'
  ``best.pt`` and the PI, on the standard schedule and on N held-out schedules, with the
  MSE split into setpoint transients and the rest (the README's results tables); with
  ``oracle=mpc`` also the no-preview MPC, the process-shift set and the gap-to-oracle table
  (``psvrl.compare``'s third table; the MPC takes minutes per set).

A missing or damaged input stops the command with status 2 and a message naming it.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from psvrl.files import atomic_path, atomic_write, check_output_path
from psvrl.recording import SHARED_ROOT, RecordingError, read_recording
from psvrl.tasks.qt_servo import ACTUATOR_KEY, LEVELS, LEVELS_KEY, PAIRED_PUMP, SETPOINT_KEY
from psvrl.tasks.qt_servo_schema import QTTaskConfig

__all__ = ["ReportError", "Trajectory", "load_metrics_csv", "main", "report"]

SETTINGS = ("out", "schedule", "baseline", "heldout", "oracle")


class ReportError(ValueError):
    """An input the report cannot use (missing, not a run directory, damaged)."""


@dataclass
class Trajectory:
    """One controller's episode: states at ``T + 1`` times, setpoints and rewards at ``T`` steps."""

    label: str
    time: np.ndarray  # [T + 1] s
    levels: np.ndarray  # [T + 1, 4] cm
    voltages: np.ndarray  # [T + 1, 2] V
    setpoints: np.ndarray  # [T, 2] cm, in force during step k
    rewards: np.ndarray  # [T]

    def metrics(self) -> dict:
        """MSE, IAE, VC per bottom tank and the return, by the formulas of :func:`psvrl.tasks.qt_servo.tracking_metrics`."""
        error = self.setpoints - self.levels[1:, :2]
        out: dict = {}
        for i, name in enumerate(LEVELS):
            e = error[:, i]
            v = self.voltages[1:, PAIRED_PUMP[name]]
            out[name] = {"mse": float(np.mean(e**2)), "iae": float(np.abs(e).sum()), "vc": float(np.var(v, ddof=1))}
        out["episode_return"] = float(self.rewards.sum())
        return out


@dataclass
class Entry:
    """One input of the report and what was taken from it."""

    name: str
    source: Path
    returns: list[float] = field(default_factory=list)
    frames: int | None = None
    trajectories: list[Trajectory] = field(default_factory=list)
    metrics: dict[str, dict] = field(default_factory=dict)  # label -> metrics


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


def trajectory_from_rollout(rollout: Any, dt: float, label: str) -> Trajectory:
    """The :class:`Trajectory` of a ``[T]`` rollout (or the first episode of ``[N, T]``)."""
    if rollout.ndim == 2:
        rollout = rollout[0]

    def states(key: tuple[str, ...]) -> np.ndarray:
        return np.concatenate([rollout[key][:1].numpy(), rollout[("next", *key)].numpy()], 0).astype(np.float64)

    steps = rollout.shape[0]
    return Trajectory(
        label=label,
        time=np.arange(steps + 1) * dt,
        levels=states(LEVELS_KEY),
        voltages=states(ACTUATOR_KEY),
        setpoints=rollout[SETPOINT_KEY].numpy().astype(np.float64),
        rewards=rollout["next", "reward"].reshape(-1).numpy().astype(np.float64),
    )


def trajectories_from_recording(path: Path) -> list[Trajectory]:
    """The first episode of every controller in a recording of :mod:`psvrl.record` (QT layout)."""
    rec = read_recording(path)
    agents = sorted({e.split("/")[1] for e in rec.scalars if e.endswith("/episode_0/level/h1")})
    if not agents:
        raise ReportError(f"recording {str(path)!r} holds no quadruple-tank episode (no /*/episode_0/level/h1)")

    def series(entity: str) -> tuple[np.ndarray, np.ndarray]:
        if entity not in rec.scalars:
            raise ReportError(f"recording {str(path)!r} lacks {entity}")
        s = rec.scalars[entity]
        return s.time, s.values

    setpoints = np.stack([series(f"/{SHARED_ROOT}/episode_0/setpoint/h{i}")[1] for i in (1, 2)], -1)
    out = []
    for agent in ("policy", "pi"):  # the policy first, then its baseline
        if agent not in agents:
            continue
        prefix = f"/{agent}/episode_0"
        time, _ = series(f"{prefix}/level/h1")
        levels = np.stack([series(f"{prefix}/level/h{i}")[1] for i in range(1, 5)], -1)
        voltages = np.stack([series(f"{prefix}/pump/v{i}")[1] for i in (1, 2)], -1)
        rewards = series(f"{prefix}/reward")[1]
        if not (len(levels) == len(voltages) == len(setpoints) + 1 == len(rewards) + 1):
            raise ReportError(f"recording {str(path)!r}: the series of {agent!r} have inconsistent lengths")
        out.append(Trajectory("PI" if agent == "pi" else agent, time, levels, voltages, setpoints, rewards))
    return out


def _servo_from_run(run_dir: Path, schedule: str, baseline: bool) -> tuple[list[Trajectory], int | None]:
    from psvrl.checkpoint import CheckpointError, load_checkpoint
    from psvrl.experiment import HELDOUT_SEED, evaluate_policy
    from psvrl.policies import actor_from_checkpoint, make_policy
    from psvrl.tasks import get_task

    best = run_dir / "best.pt"
    try:
        checkpoint = load_checkpoint(best)
    except CheckpointError as exc:
        raise ReportError(f"run directory {str(run_dir)!r}: {exc}") from None
    task = dict(checkpoint["task"])
    if task.get("name") != QTTaskConfig.name:  # the figures and tables are the quadruple tank's (chapter 3)
        raise ReportError(f"run directory {str(run_dir)!r} trained task {task.get('name')!r}; psvrl.report reads {QTTaskConfig.name!r} runs")
    make_env = get_task(task["name"]).make_env
    env = make_env(task, num_envs=0, seed=HELDOUT_SEED, setpoints=schedule)
    actor = actor_from_checkpoint(checkpoint, env)
    _, rollout = evaluate_policy(env, actor)
    trajectories = [trajectory_from_rollout(rollout, float(task["dt"]), "best.pt")]
    if baseline:
        env = make_env(task, num_envs=0, seed=HELDOUT_SEED, setpoints=schedule)
        env, pi, _ = make_policy("pi", task, env)
        _, rollout = evaluate_policy(env, pi)
        trajectories.append(trajectory_from_rollout(rollout, float(task["dt"]), "PI"))
    return trajectories, checkpoint.get("frames")


def load_entry(path: Path, name: str, schedule: str, baseline: bool) -> Entry:
    """Read one input (run directory or ``.rrd``) and simulate what its figures need."""
    if not path.exists():
        raise ReportError(f"{str(path)!r}: no such run directory or recording")
    entry = Entry(name=name, source=path)
    if path.is_file():
        if path.suffix != ".rrd":
            raise ReportError(f"{str(path)!r}: allowed are run directories and .rrd recordings")
        try:
            entry.trajectories = trajectories_from_recording(path)
        except RecordingError as exc:
            raise ReportError(str(exc)) from None
        if not baseline:
            entry.trajectories = [t for t in entry.trajectories if t.label != "PI"]
    else:
        entry.returns, entry.frames = load_metrics_csv(path)
        entry.trajectories, frames = _servo_from_run(path, schedule, baseline)
        entry.frames = entry.frames if entry.frames is not None else frames
    entry.metrics = {t.label: t.metrics() for t in entry.trajectories}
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


def plot_servo(entry: Entry, path: Path, v_range: tuple[float, float] = (0.0, 6.0)) -> Path:
    """Figure 3.7: h1, h2 against setpoints (top), manipulated variables v1, v2 (bottom)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
    styles = {0: {"linestyle": "-", "linewidth": 1.4}, 1: {"linestyle": "--", "linewidth": 1.1}}
    reference = entry.trajectories[0]
    for col, name in enumerate(LEVELS):
        ax = axes[0, col]
        ax.step(reference.time[:-1], reference.setpoints[:, col], where="post", color="k", linewidth=1.0,
                label="setpoint")  # fmt: skip
        for i, traj in enumerate(entry.trajectories):
            ax.plot(traj.time, traj.levels[:, col], color=f"C{i}", label=traj.label, **styles[min(i, 1)])
        ax.set_ylabel(f"{name} [cm]")
        ax.set_title(f"{name} against setpoint")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    for col in range(2):
        ax = axes[1, col]
        for i, traj in enumerate(entry.trajectories):
            ax.plot(traj.time, traj.voltages[:, col], color=f"C{i}", label=traj.label, **styles[min(i, 1)])
        for bound in v_range:
            ax.axhline(bound, color="C3", linewidth=0.8, linestyle=":")
        ax.set_ylabel(f"v{col + 1} [V]")
        ax.set_title(f"manipulated variable v{col + 1} (pump range {v_range[0]:g}-{v_range[1]:g} V)")
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    fig.suptitle(f"Servo tracking: {entry.name} (cf. thesis fig. 3.7)")
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------- table
def metrics_table(entries: Sequence[Entry]) -> str:
    """Markdown: one row per controller of each input, the PI baseline once per distinct result."""
    lines = [
        "| input | controller | frames | episodes | last-10 % mean return | h1 MSE [cm²] | h2 MSE [cm²] | "
        "h1 IAE [cm] | h2 IAE [cm] | VC h1↔v2 [V²] | VC h2↔v1 [V²] | return |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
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
                f"{m['h1']['mse']:.4f} | {m['h2']['mse']:.4f} | {m['h1']['iae']:.1f} | {m['h2']['iae']:.1f} | "
                f"{m['h1']['vc']:.4f} | {m['h2']['vc']:.4f} | {m['episode_return']:.1f} |"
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
    out.mkdir(exist_ok=True)
    files = []
    runs = [e for e in entries if e.returns]
    if runs:
        files.append(plot_rewards(runs, out / "reward_per_episode.png"))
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
    atomic_write(out / "report.json", json.dumps(summary, indent=2))
    files.append(out / "report.json")
    if heldout > 0:
        files.append(_write_compare(entries, out / "compare.md", heldout, baseline, oracle))
    for path in files:
        log(f"wrote {path}")
    return {"files": files, "metrics": summary, "table": table}


def _write_compare(entries: Sequence[Entry], path: Path, heldout: int, baseline: bool, oracle: str = "") -> Path:
    """``psvrl.compare``'s tables for the runs' ``best.pt`` (and the PI, and the MPC) into ``path``."""
    from psvrl.compare import DEFAULT_SHIFT, compare, gap_markdown, split_markdown, to_markdown

    policies = {e.name: str(Path(e.source) / "best.pt") for e in entries if (Path(e.source) / "best.pt").is_file()}
    if not policies:
        raise ReportError("heldout=N compares the runs' best.pt, and no input is a run directory with one")
    shift = DEFAULT_SHIFT if oracle else None
    results = compare(list(policies.values()), heldout, shift=shift)
    results = {name: results[spec] for name, spec in policies.items()}
    if baseline or oracle:
        results.update(compare(["pi"], heldout, shift=shift))
    if oracle:
        results.update(compare(["mpc"], heldout, shift=shift))
    gaps = gap_markdown(results, heldout) if oracle else ""
    text = (
        f"{to_markdown(results, heldout)}\n\n{split_markdown(results, heldout, 150)}\n\n"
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
