"""Deterministic evaluation episodes and the seeds of the schedules policies are picked and judged on.

Kept apart from :mod:`psvrl.experiment` so that what the experiment's callbacks and the
recorder need (an evaluation rollout) does not import the experiment: ``experiment ->
callbacks -> record`` then has no way back (``tests/test_imports.py``).
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Callable

import torch
from tensordict import LazyStackedTensorDict, TensorDict, TensorDictBase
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
    "gc_paused",
    "progress_bar",
    "stack_steps",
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


@torch.inference_mode()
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
    with gc_paused():
        return with_costs(metrics(rollout), rollout, env), rollout


@torch.inference_mode()
def deterministic_rollout(env, policy, steps: int | None = None, progress: str | None = None) -> TensorDictBase:
    """One deterministic episode of ``steps`` (default: the env's episode) per env copy, with the
    progress bar of :func:`progress_bar` where ``progress`` labels one.

    The episode is TorchRL's ``env.rollout(steps, policy, break_when_any_done=False)`` (the same
    reset, ``policy`` call, ``step_and_maybe_reset`` and ``step`` at the end, the same tensordict),
    with the steps stacked by :func:`stack_steps` instead of tensordict's generic stack, which
    costs more than a tenth of a 4000 h PSV episode (``tests/test_rollouts.py`` holds the two
    equal). Under ``torch.inference_mode``: no autograd records, which a batch-() env's small
    tensor operations pay for (about a fifth of the PSV's hour); what it returns is not for
    autograd. ``policy``: a callable on a tensordict (a TensorDict module).
    """
    steps = steps or env.base_env.episode_steps
    bar = progress_bar(env, steps, progress) if progress else None
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC), gc_paused():
            return _rollout(env, policy if bar is None else Ticking(policy, bar), steps)
    finally:
        if bar is not None:
            if bar.format_dict["elapsed"] >= bar.delay:  # shown: end on the final count, whatever
                bar.refresh()  # tqdm's refresh interval skipped (a log keeps it)
            bar.close()


@contextlib.contextmanager
def gc_paused():
    """Python's cyclic garbage collector off for the block (then on again if it was on).

    A rollout keeps every step's tensordict alive, so the collector's full passes, each walking
    every tracked object (about 380,000 after psvrl's imports), came three times in a 4000 h PSV
    episode and took 1.1 s of its 14 s (measured with ``gc.callbacks``); an episode creates next
    to no reference cycles, and what it does create is collected at the next pass after the block.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _rollout(env, policy, steps: int) -> TensorDictBase:
    """``env.rollout(steps, policy, break_when_any_done=False)`` (TorchRL's ``_rollout_nonstop``)
    with :func:`stack_steps`."""
    if steps < 1:
        raise ValueError(f"a rollout needs steps >= 1, not {steps!r}")
    tensordict = env.reset()
    kept = []
    for i in range(steps):
        out = policy(tensordict)
        if out is not tensordict:  # a policy that does not write in place (TorchRL's update)
            tensordict.update(out)
        if i == steps - 1:
            kept.append(env.step(tensordict))
            break
        step, tensordict = env.step_and_maybe_reset(tensordict)
        kept.append(step)
    return stack_steps(kept, len(env.batch_size)).refine_names(..., "time")


def stack_steps(steps: list[TensorDictBase], dim: int) -> TensorDictBase:
    """The tensordicts of a rollout's steps stacked along ``dim`` (a new ``time`` dim after the
    env's batch dims), as ``LazyStackedTensorDict.maybe_dense_stack`` stacks them where they
    all hold the same keys and tensors: one ``torch.stack`` per leaf, nested tensordicts keeping
    their own batch sizes. Anything else (keys that differ between steps, non-tensor leaves)
    goes to tensordict's stack."""
    try:
        return _stack_alike(steps, dim)
    except _NotAlike:
        return LazyStackedTensorDict.maybe_dense_stack(steps, dim)


class _NotAlike(Exception):
    pass


def _stack_alike(tds: list[TensorDictBase], dim: int) -> TensorDictBase:
    first = tds[0]
    keys = list(first.keys())
    names = set(keys)  # the same keys, in whatever order a step wrote them
    columns: dict = {key: [] for key in keys}
    appends = [(key, columns[key].append) for key in keys]
    for td in tds:  # each step's entries read once (``items``: a third of the time of a ``get`` per key)
        if type(td) is not type(first) or td.batch_size != first.batch_size:
            raise _NotAlike
        entries = dict(td.items())
        if entries.keys() != names:
            raise _NotAlike
        for key, append in appends:
            append(entries[key])
    out = {}
    for key in keys:
        values = columns[key]
        head = values[0]
        if isinstance(head, TensorDictBase):
            out[key] = _stack_alike(values, dim)
        elif type(head) is torch.Tensor and all(type(v) is torch.Tensor for v in values):
            out[key] = torch.stack(values, dim)
        else:
            raise _NotAlike
    batch = list(first.batch_size)
    batch.insert(dim, len(tds))
    return TensorDict(out, batch_size=batch, device=first.device, names=None)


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
