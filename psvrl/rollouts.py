"""Deterministic evaluation episodes and the seeds of the schedules policies are picked and judged on.

Kept apart from :mod:`psvrl.experiment` so that what the experiment's callbacks and the
recorder need (an evaluation rollout) does not import the experiment: ``experiment ->
callbacks -> record`` then has no way back (``tests/test_imports.py``).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from psvrl.metrics import cost_report
from psvrl.tasks import task_of_env

__all__ = [
    "HELDOUT_SEED",
    "VALIDATION_SEED",
    "Ticking",
    "deterministic_rollout",
    "evaluate_policy",
    "progress_bar",
    "with_costs",
]

# Seeds of the random setpoint schedules used to pick the best policy (validation) and to
# judge it (held out). Training workers use cfg.seed + 1000 i, far from both.
VALIDATION_SEED = 900_001
HELDOUT_SEED = 700_001


# a progress bar appears once an episode has run this long (seconds): short ones stay quiet
PROGRESS_DELAY_S = 3.0


class Ticking(TensorDictModuleBase):
    """``policy`` that moves a progress bar on by one env step per call."""

    def __init__(self, policy, bar) -> None:
        super().__init__()
        self.policy, self.bar = policy, bar
        self.in_keys = list(getattr(policy, "in_keys", []))
        self.out_keys = list(getattr(policy, "out_keys", []))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        out = self.policy(td)
        self.bar.update(1)
        return out


def progress_bar(env, steps: int, desc: str):
    """A tqdm bar (on stderr) of ``steps`` env steps, counted in plant hours where a step is an
    hour or more (the PSV's), else in steps; shown only after :data:`PROGRESS_DELAY_S`."""
    from tqdm import tqdm

    hours = task_of_env(env).step_hours(env)
    copies = max(1, int(env.batch_size.numel())) if len(env.batch_size) else 1
    unit, scale = ("h", hours * copies) if hours >= 1.0 else ("step", copies)
    return tqdm(total=steps, desc=desc, unit=unit, unit_scale=scale if scale != 1 else False, delay=PROGRESS_DELAY_S,
                dynamic_ncols=True, leave=False)  # fmt: skip


@torch.no_grad()
def evaluate_policy(
    env,
    policy,
    steps: int | None = None,
    metrics: Callable[[TensorDictBase], dict] | None = None,
    progress: str | None = None,
) -> tuple[dict, TensorDictBase]:
    """One deterministic episode per env copy; returns ``metrics(rollout)`` and the rollout.

    ``metrics`` defaults to the metrics of the env's task (``psvrl.tasks.TaskSpec.metrics``,
    found by :func:`psvrl.tasks.task_of_env`). Where the task declares costs
    (``TaskSpec.costs``) and the env writes them, the metrics carry them under ``"costs"``
    (:func:`psvrl.metrics.cost_report`). ``progress``: the label of a progress bar on stderr
    (plant hours, or steps, per second, all copies counted), shown once the episode has run a few
    seconds (:func:`progress_bar`); None: no bar.
    """
    metrics = metrics or task_of_env(env).metrics
    rollout = deterministic_rollout(env, policy, steps, progress)
    return with_costs(metrics(rollout), rollout, env), rollout


@torch.no_grad()
def deterministic_rollout(env, policy, steps: int | None = None, progress: str | None = None) -> TensorDictBase:
    """One deterministic episode of ``steps`` (default: the env's episode) per env copy, with the
    progress bar of :func:`progress_bar` where ``progress`` labels one."""
    steps = steps or env.base_env.episode_steps
    bar = progress_bar(env, steps, progress) if progress else None
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return env.rollout(steps, policy if bar is None else Ticking(policy, bar), break_when_any_done=False)
    finally:
        if bar is not None:
            if bar.format_dict["elapsed"] >= bar.delay:  # shown: end on the final count, whatever
                bar.refresh()  # tqdm's refresh interval skipped (a log keeps it)
            bar.close()


def with_costs(metrics: dict, rollout: TensorDictBase, env) -> dict:
    """``metrics`` with the rollout's declared costs under ``"costs"`` (:func:`psvrl.metrics.cost_report`):
    empty where the env's task declares none (``TaskSpec.costs``), so that every task's JSON says
    what it was held to; unchanged where the env writes no cost vector (a bare env)."""
    task = task_of_env(env)
    if not task.costs:
        return {**metrics, "costs": {}}
    if ("next", "cost") not in rollout.keys(True):
        return metrics
    return {**metrics, "costs": cost_report(rollout, task.costs, task.step_hours(env))}
