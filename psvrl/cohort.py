"""``python -m psvrl.cohort MULTIRUN_DIR [out=FILE.md]``: the worker-cohort tables (§3.4.2-3.4.4).

Reads every job directory of a ``python -m psvrl.train --multirun sweep=cohort`` sweep and
builds, per cohort (collector kind x batch treatment x number of workers), as median and
range across its seeds, beside the published numbers the sweep's task gives
(``TaskSpec.cohort``; for ``qt_servo`` the thesis's Tables 3.2-3.4):

* the training table (``qt_servo``: Table 3.2) from each job's ``metrics.csv`` (one row per
  finished training episode): highest accumulated reward, convergence episode (first
  episode within 10 % of the best, :func:`psvrl.metrics.convergence_episode`) and the
  variance of accumulated reward after convergence. As in the thesis, the variance of every
  job of a study is taken over the same number of episodes, set by the slowest-converging
  job (the episodes it has left).
* the task's tables of each job's ``eval.json`` (``qt_servo``: Tables 3.3-3.4, MSE, IAE and
  VC of the job's best policy, ``best.pt`` chosen on the validation schedules, on the
  standard schedule).
* A collection table (not in the thesis): training wall time, frames per second, gradient
  updates, and for asynchronous jobs how stale their frames were (mean weight versions
  behind the learner, the stale share, the mean truncated-IS weight of stale frames).

Asynchronous jobs are a separate study per ``algo.stale_correction``.

A job without ``eval.json`` is listed as failed with the reason: the first line of its
``error.txt`` (written by ``psvrl.train`` in a multirun), else the last error line of its
log, else that it never finished; the other jobs' results are kept.

Example:
    python -m psvrl.cohort multirun/cohort/total-multi_sync/2026-01-01_12-00-00 out=cohort.md
"""

from __future__ import annotations

import csv
import json
import statistics
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from psvrl.cli import reporting_bugs
from psvrl.files import atomic_write, check_output_path
from psvrl.metrics import convergence_episode
from psvrl.tables import CohortSpec, metric_at
from psvrl.tasks import get_task

__all__ = ["Job", "build_tables", "cohort_spec", "main", "read_jobs"]

KIND_LABELS = {"single": "A2C (sync)", "multi_sync": "A2C (sync)", "multi_async": "A3C-like (async)"}


@dataclass
class Job:
    """One job directory of a sweep and what it left."""

    path: Path
    kind: str = "?"
    batch: str = "?"
    workers: int = 0
    seed: int = 0
    task: str = "?"
    correction: str = "none"
    batches: int = 0
    returns: list[float] = field(default_factory=list)
    eval: dict | None = None
    error: str | None = None

    @property
    def study(self) -> tuple[str, str]:
        label = KIND_LABELS.get(self.kind, self.kind)
        if self.kind == "multi_async":
            label += ", truncated IS" if self.correction == "truncated_is" else ", no correction"
        return label, self.batch or "as configured"


def _job_config(path: Path) -> dict:
    """The resolved config the run wrote, else the one Hydra composed (jobs that failed early)."""
    for candidate in (path / "config.yaml", path / ".hydra" / "config.yaml"):
        if candidate.is_file():
            try:
                cfg = yaml.safe_load(candidate.read_text(encoding="utf-8")) or {}
            except (yaml.YAMLError, UnicodeDecodeError) as exc:
                first = " ".join(str(exc).split())[:200]
                raise ValueError(f"job config {str(candidate)!r} is not YAML ({first})") from None
            if not isinstance(cfg, dict):
                raise ValueError(
                    f"job config {str(candidate)!r} holds a {type(cfg).__name__}, not a mapping of config keys"
                )
            return cfg
    return {}


def _updates(collector: dict, job: Job) -> int:
    """Gradient updates the job's config asks for (jobs whose eval.json predates its count).

    0 where the config is not resolved (a job that failed before writing its own).
    """
    try:
        frames_per_batch = int(collector.get("frames_per_batch", 0) or 0)
        total = int(collector.get("total_frames", 0) or 0)
    except (TypeError, ValueError):
        return 0
    if job.kind == "multi_async" and job.workers:
        frames_per_batch //= job.workers  # each worker's share is one update
    return -(-total // frames_per_batch) if frames_per_batch > 0 else 0


def _failure(path: Path) -> str:
    error = path / "error.txt"
    if error.is_file():
        lines = [line for line in error.read_text().splitlines() if line.strip()]
        return lines[0].strip() if lines else "error.txt is empty"  # psvrl.train puts the error first
    for log in sorted(path.glob("*.log")):
        lines = [line for line in log.read_text(errors="replace").splitlines() if "error" in line.lower()]
        if lines:
            return lines[-1].strip()
    return "no eval.json: the job did not finish (killed, still running, or resumable with resume=JOB_DIR)"


def read_jobs(multirun_dir: str | Path) -> list[Job]:
    """Every job directory (one holding ``.hydra/``) under ``multirun_dir``, in job order."""
    root = Path(multirun_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"{str(root)!r} is not a directory")
    dirs = sorted({p.parent.parent for p in root.rglob(".hydra/config.yaml")}, key=lambda p: (len(p.parts), str(p)))
    jobs = []
    for path in dirs:
        cfg = _job_config(path)
        collector, cohort = (cfg.get(k) if isinstance(cfg.get(k), dict) else {} for k in ("collector", "cohort"))
        job = Job(
            path=path,
            kind=str(collector.get("kind", "?")),
            batch=str(cohort.get("batch", "")),
            workers=int(collector.get("num_workers", 0) or 0),
            seed=int(cfg.get("seed", 0) or 0),
            task=str(cfg["task"].get("name", "?") if isinstance(cfg.get("task"), dict) else "?"),
            # runs from before the option existed had no stale-frame correction
            correction=str(
                cfg["algo"].get("stale_correction", "none") if isinstance(cfg.get("algo"), dict) else "none"
            ),
        )
        metrics = path / "metrics.csv"
        if metrics.is_file():
            try:
                with metrics.open(newline="", encoding="utf-8") as handle:
                    job.returns = [float(row["return"]) for row in csv.DictReader(handle) if row.get("return")]
            except (ValueError, UnicodeDecodeError, csv.Error) as exc:
                raise ValueError(f"{str(metrics)!r}: a return that is not a number ({exc})") from None
        job.batches = _updates(collector, job)
        if (path / "eval.json").is_file():
            try:
                job.eval = json.loads((path / "eval.json").read_text(encoding="utf-8"))
            except (ValueError, UnicodeDecodeError) as exc:
                raise ValueError(f"{str(path / 'eval.json')!r} is not JSON ({exc})") from None
            if not isinstance(job.eval, dict):
                raise ValueError(f"{str(path / 'eval.json')!r} holds a {type(job.eval).__name__}, not an object")
        else:
            job.error = _failure(path)
        if job.eval is not None and not job.returns:
            job.eval, job.error = None, "eval.json but no finished training episode in metrics.csv"
        jobs.append(job)
    return jobs


def _spread(values: list[float], fmt: str) -> str:
    if not values:
        return "–"
    med = statistics.median(values)
    if len(values) == 1:
        return f"{med:{fmt}}"
    return f"{med:{fmt}} [{min(values):{fmt}}, {max(values):{fmt}}]"


def _cohorts(group: list[Job]) -> list[tuple[int, list[Job]]]:
    """The jobs of ``group`` by number of workers, fewest first."""
    return [(w, [j for j in group if j.workers == w]) for w in sorted({j.workers for j in group})]


def _thesis(table: dict, workers: int, index: int, fmt: str) -> str:
    return f"{table[workers][index]:{fmt}}" if workers in table else "–"


def cohort_spec(jobs: list[Job]) -> CohortSpec:
    """The cohort spec of the finished jobs' task (``TaskSpec.cohort``, else the training figures alone).

    A ValueError where the finished jobs trained several tasks or an unknown one.
    """
    tasks = sorted({j.task for j in jobs if j.eval is not None})
    if len(tasks) > 1:
        raise ValueError(f"the sweep's jobs trained tasks {tasks}; the cohort tables compare jobs of one task")
    if not tasks:
        return CohortSpec()
    return get_task(tasks[0]).cohort or CohortSpec()


def summary_table(jobs: list[Job]) -> list[str]:
    """One row per study and cohort: updates, the task's summary figures, highest reward, staleness."""
    done = [j for j in jobs if j.eval is not None]
    columns = cohort_spec(jobs).summary
    lines = [
        "| study | batch | workers | jobs | updates | "
        + "".join(f"{c.header} | " for c in columns)
        + "highest reward | versions behind |",
        "|---" * (7 + len(columns)) + "|",
    ]
    for label, batch in sorted({j.study for j in done}):
        group = [j for j in done if j.study == (label, batch)]
        for workers, cohort in _cohorts(group):
            updates = [float(j.eval.get("updates", j.batches)) for j in cohort]
            behind = [float((j.eval.get("staleness") or {}).get("mean_versions_behind", 0.0)) for j in cohort]
            lines.append(
                f"| {label} | {batch} | {workers} | {len(cohort)} | {_spread(updates, '.0f')} "
                + "".join(f"| {_spread([float(metric_at(j.eval, c.path)) for j in cohort], c.fmt)} " for c in columns)
                + f"| {_spread([max(j.returns) for j in cohort], '.0f')} | {_spread(behind, '.2f')} |"
            )
    return lines


def build_tables(jobs: list[Job]) -> str:
    """The Markdown report: a summary over every study, one block of the training table, the
    task's tables (``qt_servo``: Tables 3.2-3.4) and the collection table per study, then the
    failed jobs."""
    lines: list[str] = []
    spec = cohort_spec(jobs)
    done = [j for j in jobs if j.eval is not None]
    studies = sorted({j.study for j in done})
    if done:
        seeds = sorted({j.seed for j in done})
        lines += [
            "### Summary",
            "",
            (
                f"Median [min, max] over seeds {seeds}: updates, {spec.summary_what} of each job's best policy on the "
                "standard schedule, highest accumulated training reward, mean weight versions a frame is "
                "behind the learner."
            ),
            "",
            *summary_table(jobs),
            "",
        ]
    for study in studies:
        group = [j for j in done if j.study == study]
        conv = {id(j): convergence_episode(j.returns) for j in group}
        window = min(len(j.returns) - conv[id(j)] for j in group)  # episodes the slowest one has left
        label, batch = study
        seeds = sorted({j.seed for j in group})
        reference = spec.training_reference
        lines += [
            f"### {label}, batch treatment: {batch}",
            "",
            (
                f"Median [min, max] over seeds {seeds}; {spec.reference_note}"
                f"Variance over the {window} episodes after convergence (set by the slowest job)."
            ),
            "",
            f"**{spec.training_title}**",
            "",
            "| workers | jobs | episodes | highest reward | thesis | convergence episode | thesis | variance after convergence | thesis |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for workers, cohort in _cohorts(group):
            best = [max(j.returns) for j in cohort]
            conv_w = [float(conv[id(j)]) for j in cohort]
            var = [_variance(j.returns[conv[id(j)] : conv[id(j)] + window]) for j in cohort]
            episodes = _spread([float(len(j.returns)) for j in cohort], ".0f")
            lines.append(
                f"| {workers} | {len(cohort)} | {episodes} | {_spread(best, '.1f')} | {_thesis(reference, workers, 0, '.1f')} "
                f"| {_spread(conv_w, '.0f')} | {_thesis(reference, workers, 1, '.0f')} "
                f"| {_spread(var, '.0f')} | {_thesis(reference, workers, 2, '.0f')} |"
            )
        for table in spec.tables:
            lines += [
                "",
                f"**{table.title}**",
                "",
                "| workers | " + " | ".join(f"{c.header} | thesis" for c in table.columns) + " |",
                "|---" * (1 + 2 * len(table.columns)) + "|",
            ]
            for workers, cohort in _cohorts(group):
                cells = []
                for index, column in enumerate(table.columns):
                    values = [float(metric_at(j.eval, column.path)) for j in cohort]
                    cells += [_spread(values, column.fmt), _thesis(table.reference, workers, index, column.fmt)]
                lines.append(f"| {workers} | " + " | ".join(cells) + " |")
        lines += _collection_table(group)
        lines.append("")
    failed = [j for j in jobs if j.eval is None]
    if not done:
        lines += ["No job of this sweep finished.", ""]
    if failed:
        lines += [
            f"**Failed jobs ({len(failed)} of {len(jobs)})**",
            "",
            "| job | kind | batch | workers | seed | why |",
            "|---|---|---|---|---|---|",
        ]
        for j in failed:
            why = (j.error or "").replace("|", "\\|")
            lines.append(f"| {j.path.name} | {j.kind} | {j.batch or '–'} | {j.workers} | {j.seed} | {why} |")
        lines.append("")
    return "\n".join(lines)


def _collection_table(group: list[Job]) -> list[str]:
    """Wall time, throughput, updates and staleness of each cohort (from eval.json)."""
    lines = [
        "",
        "**Collection (training wall time on this machine; staleness of asynchronous frames)**",
        "",
        "| workers | train wall [s] | frames/s | updates | versions behind | stale share | IS weight |",
        "|---|---|---|---|---|---|---|",
    ]
    for workers, cohort in _cohorts(group):
        wall = [float(j.eval["train_wall_s"]) for j in cohort if j.eval.get("train_wall_s")]
        fps = [float(j.eval["frames"]) / float(j.eval["train_wall_s"]) for j in cohort if j.eval.get("train_wall_s")]
        updates = [float(j.eval.get("updates", j.batches)) for j in cohort if j.eval.get("updates", j.batches)]
        stale = [j.eval.get("staleness") or {} for j in cohort]
        behind = [float(s["mean_versions_behind"]) for s in stale if "mean_versions_behind" in s]
        share = [float(s["stale_fraction"]) for s in stale if "stale_fraction" in s]
        weight = [
            float(s["mean_is_weight"])
            for s, j in zip(stale, cohort)
            if s.get("mean_is_weight") is not None and j.correction == "truncated_is"  # none: never weighed
        ]
        lines.append(
            f"| {workers} | {_spread(wall, '.0f')} | {_spread(fps, '.0f')} | {_spread(updates, '.0f')} "
            f"| {_spread(behind, '.2f')} | {_spread(share, '.3f')} | {_spread(weight, '.3f')} |"
        )
    return lines


def _variance(values: list[float]) -> float:
    return statistics.variance(values) if len(values) >= 2 else 0.0


@reporting_bugs
def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    out = None
    rest = []
    for arg in args:
        if arg.startswith("out="):
            out = arg[len("out=") :]
        else:
            rest.append(arg)
    if len(rest) != 1 or rest[0] in ("-h", "--help"):
        print("usage: python -m psvrl.cohort MULTIRUN_DIR [out=FILE.md]", file=sys.stderr)
        return 2
    if out:
        try:
            check_output_path(out)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    try:
        jobs = read_jobs(rest[0])
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not jobs:
        print(f"error: no Hydra job directory (with .hydra/config.yaml) under {rest[0]!r}", file=sys.stderr)
        return 2
    try:
        text = build_tables(jobs)
    except ValueError as exc:  # jobs of several tasks, an unknown task
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(text)
    if out:
        atomic_write(out, text)
    return 0


def _entry() -> Any:
    sys.exit(main())


if __name__ == "__main__":
    _entry()
