"""``python -m psvrl.train``: train a controller (Hydra entry point; default task=qt_servo).

Examples:
    python -m psvrl.train
    python -m psvrl.train collector=multi_sync collector.num_workers=4 algo.lr=3e-4 seed=1
    python -m psvrl.train task.plant.gamma1=0.30 hydra.run.dir=runs/gamma030
    python -m psvrl.train resume=runs/gamma030   # go on after a crash or kill (psvrl.resume)
    python -m psvrl.train --multirun sweep=cohort  # the worker-cohort study; then python -m psvrl.cohort DIR

In a ``--multirun`` sweep a failing job writes its traceback to ``JOB_DIR/error.txt`` and
the sweep goes on with the next job: Hydra 1.3's basic sweeper launches all jobs of its
batch (one batch unless ``hydra.sweeper.max_batch_size`` is set) and only then re-raises the
first failure, so the command still exits non-zero. ``python -m psvrl.cohort`` lists the
failed jobs and their errors.
"""

from __future__ import annotations

import functools
import json
import sys
import traceback
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from psvrl.cli import refusing, with_override_check
from psvrl.config import register_configs
from psvrl.tasks import get_task

register_configs()


def _discarding_refused_sweep(main):
    """A ``--multirun`` that fails before its first job leaves no ``multirun.yaml`` (psvrl.rundir)."""

    @functools.wraps(main)
    def entry(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except BaseException:
            from psvrl.rundir import discard_refused_sweep

            discard_refused_sweep()
            raise

    return entry


@_discarding_refused_sweep
@with_override_check
@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> None:
    from psvrl.experiment import Experiment
    from psvrl.rundir import current_plan, discard_created, open_train_log, write_record

    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    if hydra_cfg.mode == RunMode.MULTIRUN:
        try:
            if cfg.resume:
                raise ValueError("resume=RUN_DIR continues one run; it cannot be part of a --multirun sweep")
            experiment = Experiment(cfg, run_dir)
            open_train_log(run_dir)
            result = experiment.run()
        except Exception as exc:
            # Hydra only prints a failed job's error at the end: keep it with the job (first
            # line: the error in one line), and raise, never sys.exit, which would end the sweep
            summary = " ".join(f"{type(exc).__name__}: {exc}".split())
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / "error.txt").write_text(f"{summary}\n\n{traceback.format_exc()}")
            raise
        print(f"run directory: {run_dir} (episode_return {result['episode_return']:.1f})")
        return
    # one run: nothing is written into the run directory before the whole config is validated
    # (RunDirGuard checked the directory itself before Hydra created it)
    plan = current_plan()
    job_cfg = cfg
    try:  # a bad configuration or checkpoint is refused (psvrl.cli); either way Hydra's folders go
        experiment = refusing(_build_experiment, cfg, run_dir, list(hydra_cfg.overrides.task))
    except BaseException:
        discard_created(plan)
        raise
    run_dir = experiment.run_dir  # a resumed run's own directory
    if plan is not None:
        write_record(plan, job_cfg)
    open_train_log(run_dir)
    result = refusing(experiment.run)
    keys = (*get_task(experiment.task["name"]).summary_keys, "train_wall_s")
    print(json.dumps({k: result[k] for k in keys}, indent=1))
    print(f"run directory: {run_dir}")


def _build_experiment(cfg: DictConfig, run_dir: Path, overrides: list[str]):
    """The run's :class:`~psvrl.experiment.Experiment`; with ``resume=RUN_DIR``, that run's, continued."""
    from psvrl.experiment import Experiment

    check_finetune_preset(HydraConfig.get().runtime.choices.get("finetune"), str(cfg.task.name))
    if cfg.resume:
        from psvrl.resume import resume_config

        run_dir = Path(cfg.resume).resolve()
        cfg = resume_config(run_dir, cfg, overrides)
    return Experiment(cfg, run_dir, resume=bool(cfg.resume))


CONF_DIR = Path(__file__).resolve().parent / "conf"


def check_finetune_preset(preset: str | None, task_name: str) -> None:
    """``finetune=NAME`` is the fine-tuning preset of task NAME (``conf/finetune/NAME.yaml``): refused with another task."""
    if preset in (None, "null") or preset == task_name:
        return
    available = sorted(p.stem for p in (CONF_DIR / "finetune").glob("*.yaml"))
    raise ValueError(
        f"finetune={preset} is the fine-tuning preset of task {preset!r}, and this run's task is {task_name!r}; "
        f"allowed: finetune=TASK for the tasks with one ({', '.join(available)}), with task=TASK"
    )


def _task_name(choice: str, depth: int = 0) -> str:
    """The ``name`` of ``task/CHOICE.yaml`` (psvrl's, or an installed task package's: :func:`psvrl.tasks.task_yaml`),
    following its defaults (e.g. a plant variant's yaml)."""
    from omegaconf import OmegaConf

    from psvrl.tasks import task_yaml

    path = task_yaml(choice)
    if path is None:
        raise OSError(f"no task/{choice}.yaml")
    node = OmegaConf.create(path.read_text(encoding="utf-8"))
    if "name" in node or depth > 4:
        return str(node.get("name", choice))
    for entry in node.get("defaults", []):
        if isinstance(entry, str) and entry != "_self_" and not entry.startswith("/"):
            return _task_name(entry, depth + 1)
    return choice


def with_task_overrides(argv: list[str]) -> list[str]:
    """``argv`` plus the task's ``TaskSpec.train_overrides`` for the keys it does not set.

    ``python -m psvrl.train task=psv_interface`` then trains with that task's model, algo,
    collector and validation interval (``model=psv algo=coerced ...``) while ``model=NAME``
    or ``eval_every=N`` on the command line still wins. Only a plain ``task=NAME`` override is
    read; without one (the root's default task) nothing is added.

    ``resume=RUN_DIR`` without ``task=``: the run's task (``task.name`` of its ``config.yaml``)
    is added instead, so that Hydra composes that task's schema before the run's own config
    is merged into it (:func:`psvrl.resume.resume_config`); nothing else is added.
    """
    resumes = [a.split("=", 1)[1] for a in argv[1:] if a.startswith("resume=")]
    if resumes and resumes[-1] and not any(a.startswith("task=") for a in argv[1:]):
        name = _saved_task_name(resumes[-1])
        return [*argv, f"task={name}"] if name else argv
    tasks = [a.split("=", 1)[1] for a in argv[1:] if a.startswith("task=")]
    if len(tasks) != 1:
        return argv
    try:
        overrides = get_task(_task_name(tasks[0])).train_overrides
    except (ValueError, OSError):
        return argv  # an unknown task or config: Hydra reports it
    given = {a.split("=", 1)[0].lstrip("+~").split("@", 1)[0] for a in argv[1:] if "=" in a}
    return [*argv, *(f"{key}={value}" for key, value in overrides.items() if key not in given)]


def _saved_task_name(run_dir: str) -> str | None:
    """``task.name`` of ``RUN_DIR/config.yaml``; None where it cannot be read (resume reports why)."""
    import yaml

    try:
        saved = yaml.safe_load((Path(run_dir) / "config.yaml").read_text())
        name = saved["task"]["name"]
    except (OSError, TypeError, KeyError, yaml.YAMLError):
        return None
    return name if isinstance(name, str) and name.isidentifier() else None


if __name__ == "__main__":
    from psvrl.errors import reporting_bugs

    sys.argv = reporting_bugs(with_task_overrides)(sys.argv)
    main()
