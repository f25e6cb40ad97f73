"""Deterministic evaluation episodes and the seeds of the schedules policies are picked and judged on.

Kept apart from :mod:`psvrl.experiment` so that what the experiment's callbacks and the
recorder need (an evaluation rollout) does not import the experiment: ``experiment ->
callbacks -> record`` then has no way back (``tests/test_imports.py``).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from psvrl.metrics import cost_report
from psvrl.tasks import task_of_env

__all__ = ["HELDOUT_SEED", "VALIDATION_SEED", "evaluate_policy", "with_costs"]

# Seeds of the random setpoint schedules used to pick the best policy (validation) and to
# judge it (held out). Training workers use cfg.seed + 1000 i, far from both.
VALIDATION_SEED = 900_001
HELDOUT_SEED = 700_001


@torch.no_grad()
def evaluate_policy(
    env, policy, steps: int | None = None, metrics: Callable[[TensorDictBase], dict] | None = None
) -> tuple[dict, TensorDictBase]:
    """One deterministic episode per env copy; returns ``metrics(rollout)`` and the rollout.

    ``metrics`` defaults to the metrics of the env's task (``psvrl.tasks.TaskSpec.metrics``,
    found by :func:`psvrl.tasks.task_of_env`). Where the task declares costs
    (``TaskSpec.costs``) and the env writes them, the metrics carry them under ``"costs"``
    (:func:`psvrl.metrics.cost_report`).
    """
    metrics = metrics or task_of_env(env).metrics
    steps = steps or env.base_env.episode_steps
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(steps, policy, break_when_any_done=False)
    return with_costs(metrics(rollout), rollout, env), rollout


def with_costs(metrics: dict, rollout: TensorDictBase, env) -> dict:
    """``metrics`` with the rollout's declared costs under ``"costs"`` (:func:`psvrl.metrics.cost_report`):
    empty where the env's task declares none (``TaskSpec.costs``), so that every task's JSON says
    what it was held to; unchanged where the env writes no cost vector (a bare env)."""
    task = task_of_env(env)
    if not task.costs:
        return {**metrics, "costs": {}}
    if ("next", "cost") not in rollout.keys(True):
        return metrics
    hours = task.cost_step_hours(env) if callable(task.cost_step_hours) else task.cost_step_hours
    return {**metrics, "costs": cost_report(rollout, task.costs, hours)}
