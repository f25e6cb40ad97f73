"""The run directory of ``python -m psvrl.train``: checked before Hydra writes anything into it.

Hydra creates ``hydra.run.dir`` and writes ``.hydra/{config,hydra,overrides}.yaml`` and a log
file there before the task function runs, so a training that is then refused (a second
training into the same directory, a bad resume, ``algo.lr=-1``) would already have changed
the file system: the first run's ``.hydra`` record rewritten, an empty run directory left
behind. :class:`RunDirGuard`, a Hydra callback of ``psvrl/conf/config.yaml``, runs before that:

1. it pins ``hydra.run.dir`` (so ``${now:...}`` resolves once) and refuses, with exit status
   2 and nothing created, a fresh run into a directory that already holds files, and a
   resume of a directory that is not a resumable run;
2. it turns Hydra's own record off (``hydra.output_subdir`` null; the job log goes to
   stdout, ``psvrl/conf/config.yaml``) and remembers which folders Hydra is about to create.

``psvrl.train`` then validates the whole configuration (building the experiment) and only
after that calls :func:`write_record`, which writes the same ``.hydra`` record atomically
(``.hydra/resume-STAMP/`` for a resume, beside the first start's) and opens ``train.log``;
a refused run calls :func:`discard_created`, which removes the folders this invocation
created (they are empty then). A ``--multirun`` sweep keeps Hydra's own record: every job
gets a new directory and a failed job's record is what ``psvrl.cohort`` reports it by.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf, open_dict, read_write

from psvrl.cli import refuse
from psvrl.files import atomic_write, check_output_dir

__all__ = [
    "RunDirGuard",
    "RunPlan",
    "current_plan",
    "discard_created",
    "discard_refused_sweep",
    "open_train_log",
    "write_record",
]

try:  # Hydra >= 1.1
    from hydra.experimental.callback import Callback
except ImportError:  # pragma: no cover - Hydra is pinned >= 1.3
    Callback = object  # type: ignore[assignment,misc]


@dataclass
class RunPlan:
    """What the guard decided for this invocation (read by ``psvrl.train``)."""

    run_dir: Path
    record_subdir: str
    created: list[Path] = field(default_factory=list)  # folders that did not exist, deepest first


_PLAN: RunPlan | None = None
_SWEEP: RunPlan | None = None  # the sweep directory of a --multirun, and the folders it creates


def current_plan() -> RunPlan | None:
    """The plan of the current single run, or None (multirun, or the guard is not configured)."""
    return _PLAN


def _missing_folders(path: Path) -> list[Path]:
    missing = []
    probe = path.absolute()
    while not probe.exists() and probe != probe.parent:
        missing.append(probe)
        probe = probe.parent
    return missing


def _job_config(config: DictConfig) -> DictConfig:
    job = OmegaConf.create(OmegaConf.to_container(config, resolve=False))
    with open_dict(job):
        del job["hydra"]
    return job


class RunDirGuard(Callback):
    """Hydra callback: check the run directory before Hydra creates or writes into it."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        global _PLAN
        from psvrl.checkpoint import CheckpointError

        resume = str(OmegaConf.select(config, "resume", default="") or "")
        run_dir = Path(str(OmegaConf.select(config, "hydra.run.dir")))
        subdir = OmegaConf.select(config, "hydra.output_subdir")
        with read_write(config.hydra):
            config.hydra.run.dir = str(run_dir)  # resolved once: ${now:...} must not move
            config.hydra.output_subdir = None  # psvrl.train writes the record after validation
        if resume:
            from psvrl.resume import resume_config

            if not run_dir.exists():
                refuse(f"resume={resume!r}: no such directory; give the directory of a training run")
            if not run_dir.is_dir():
                refuse(f"resume={resume!r} is a file; give the directory of a training run")
            overrides = list(OmegaConf.select(config, "hydra.overrides.task", default=[]) or [])
            try:
                resume_config(run_dir, _job_config(config), overrides)
            except (CheckpointError, ValueError) as exc:
                refuse(str(exc))
        elif run_dir.exists():
            if not run_dir.is_dir():
                refuse(f"hydra.run.dir={str(run_dir)!r} is a file; give a new directory for the run")
            entries = sorted(p.name for p in run_dir.iterdir())
            if entries:
                shown = ", ".join(entries[:6]) + (", ..." if len(entries) > 6 else "")
                what = "a training run" if {"config.yaml", "metrics.csv", "checkpoints"} & set(entries) else "files"
                refuse(
                    f"run directory {str(run_dir)!r} already holds {what} ({shown}); it is left untouched: choose "
                    "a new hydra.run.dir, or continue a run there with resume=RUN_DIR"
                )
        if not resume:
            try:  # under a file, in a read-only folder: refused before Hydra creates anything
                check_output_dir(run_dir, what="hydra.run.dir", parents=True)
            except ValueError as exc:
                refuse(str(exc))
        _PLAN = RunPlan(run_dir, str(subdir or ".hydra"), _missing_folders(run_dir))

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        if OmegaConf.select(config, "resume", default=""):
            refuse(
                f"resume={OmegaConf.select(config, 'resume')!r} continues one run; it cannot be part of a "
                "--multirun sweep (run python -m psvrl.train resume=RUN_DIR for each run)"
            )
        global _SWEEP
        sweep_dir = OmegaConf.select(config, "hydra.sweep.dir")
        if sweep_dir:
            try:
                check_output_dir(str(sweep_dir), what="hydra.sweep.dir", parents=True)
            except ValueError as exc:
                refuse(str(exc))
            with read_write(config.hydra):
                config.hydra.sweep.dir = str(sweep_dir)  # resolved once, as the run directory
            _SWEEP = RunPlan(Path(str(sweep_dir)), "", _missing_folders(Path(str(sweep_dir))))


def discard_refused_sweep() -> None:
    """After a ``--multirun`` that failed before any job started (a bad override of a sweep: Hydra
    composes each job's config only after writing ``multirun.yaml``): remove that file and the
    folders this invocation created, so that a refused sweep leaves nothing. A sweep with a job
    directory is a sweep that ran, and is left as it is."""
    if _SWEEP is None or not _SWEEP.run_dir.is_dir():
        return
    entries = {p.name for p in _SWEEP.run_dir.iterdir()}
    if entries - {"multirun.yaml"}:
        return
    (_SWEEP.run_dir / "multirun.yaml").unlink(missing_ok=True)
    if _SWEEP.created:
        discard_created(_SWEEP)


def discard_created(plan: RunPlan | None) -> None:
    """Remove the folders this invocation created, where they are still empty (a refused run)."""
    if plan is None:
        return
    for folder in plan.created:  # deepest first
        try:
            folder.rmdir()
        except OSError:  # not empty (something else wrote there) or already gone: leave it
            return


def write_record(plan: RunPlan, job_config: DictConfig) -> Path:
    """Write Hydra's record of this run (config, hydra, overrides) atomically; returns its folder.

    Args:
        plan: the guard's plan of this run.
        job_config: the config Hydra handed to the task function (saved unresolved, as Hydra does).
    """
    from hydra.core.hydra_config import HydraConfig

    hydra_cfg = HydraConfig.get()
    folder = plan.run_dir / plan.record_subdir
    folder.mkdir(parents=True, exist_ok=True)
    hydra_node = OmegaConf.create({"hydra": OmegaConf.to_container(hydra_cfg, resolve=False)})
    hydra_node.hydra.output_subdir = plan.record_subdir
    atomic_write(folder / "config.yaml", OmegaConf.to_yaml(job_config))
    atomic_write(folder / "hydra.yaml", OmegaConf.to_yaml(hydra_node))
    atomic_write(folder / "overrides.yaml", OmegaConf.to_yaml(OmegaConf.create(list(hydra_cfg.overrides.task))))
    return folder


def open_train_log(run_dir: Path) -> logging.Handler:
    """Send psvrl's log records to ``RUN_DIR/train.log`` (appending on resume), as Hydra's job log did."""
    handler = logging.FileHandler(run_dir / "train.log", mode="a", encoding="utf-8")
    handler.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    if root.level > logging.INFO or root.level == logging.NOTSET:
        root.setLevel(logging.INFO)
    return handler
