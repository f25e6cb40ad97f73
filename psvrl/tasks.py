"""Task registry: one entry per task, each naming its env factory and defaults.

``python -m psvrl.train task=NAME`` looks the name up here; a new task registers itself
with :func:`register_task` and is then picked up by the tests that loop over the registry.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from psvrl.envs.factory import make_qt_env
from psvrl.envs.psv_factory import make_psv_env
from psvrl.metrics import format_tracking_table, tracking_metrics
from psvrl.psv_metrics import format_psv_table, psv_metrics

__all__ = ["TASKS", "TaskSpec", "get_task", "register_task"]


@dataclass(frozen=True)
class TaskSpec:
    """What the trainer needs to know of a task.

    Attributes:
        name: the Hydra ``task.name``.
        make_env: ``make_env(task_cfg, num_envs=, seed=, setpoints=)`` -> transformed env.
        pretrained: file name of the shipped policy under ``psvrl/pretrained/`` (or None).
        trainable: whether ``psvrl.train`` can train it yet (False: the env exists, the
            agent's trainer does not).
        metrics: ``metrics(rollout) -> dict``, the task's evaluation figures
            (``psvrl.evaluate``, ``psvrl.experiment.evaluate_policy``).
        format_table: ``format_table(metrics_dict) -> str``, how ``psvrl.evaluate`` prints them.
    """

    name: str
    make_env: Callable[..., Any]
    pretrained: str | None = None
    trainable: bool = True
    metrics: Callable[..., dict] = tracking_metrics
    format_table: Callable[[dict], str] = format_tracking_table


TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec) -> None:
    if spec.name in TASKS:
        raise KeyError(f"task {spec.name!r} is already registered")
    TASKS[spec.name] = spec


def get_task(name: str) -> TaskSpec:
    if name not in TASKS:
        raise ValueError(f"task {name!r} is not known; registered tasks: {sorted(TASKS)}")
    return TASKS[name]


register_task(TaskSpec("qt_servo", make_qt_env, pretrained="qt_servo.pt"))
# §4.3.5; schema PSVTaskConfig in psvrl/envs/psv_factory.py. Its env (and gymnasium id) exist,
# the interface agent's trainer (coerced learning, Tables 4.2-4.3) does not yet.
register_task(
    TaskSpec("psv_interface", make_psv_env, trainable=False, metrics=psv_metrics, format_table=format_psv_table)
)
