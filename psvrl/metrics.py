"""Learning metrics of Table 3.2 (convergence, variance after it), the same for every task.

A task's control metrics are its own (``TaskSpec.metrics``; the quadruple tank's Tables
3.3-3.4 in :mod:`psvrl.tasks.qt_servo`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["convergence_episode", "cost_report", "variance_after_convergence"]


def cost_report(rollout, costs: Sequence, step_hours: float = 1.0) -> dict:
    """Each declared cost of ``rollout`` (``[..., T]``, its ``("next", "cost")`` ``[..., T, n]``),
    against its budget: ``{name: {unit, total, hours, worst, budget, held, held_episodes, steps}}``.

    ``total``: the cost summed over the episode (mean over leading episodes); ``hours``: the
    hours of the steps with any of this cost (``step_hours`` each); ``worst``: the highest
    cost of one step (of any episode); ``budget``: ``budget_rate x T x step_hours``
    (:class:`psvrl.tasks.CostSpec`: a rate per hour, per step where a step is not in hours);
    ``held``: the mean total within the budget (the constrained MDP's constraint is on the
    expectation); ``held_episodes``: the share of episodes within it; ``steps``: ``T``.
    """
    cost = rollout["next", "cost"].double()
    if cost.shape[-1] != len(costs):
        raise ValueError(f"the env writes {cost.shape[-1]} costs, the task declares {len(costs)}")
    steps = cost.shape[-2]
    report = {}
    for i, spec in enumerate(costs):
        per_step = cost[..., i]
        total = per_step.sum(-1).reshape(-1)
        budget = float(spec.budget_rate) * steps * float(step_hours)  # a rate per hour of the episode
        limit = budget * (1 + 1e-9) + 1e-12  # room for the round-off of a sum that equals its budget
        report[spec.name] = {
            "unit": spec.unit,
            "total": float(total.mean()),
            "hours": float((per_step > 0).double().sum(-1).mean()) * float(step_hours),
            "worst": float(per_step.max()) if per_step.numel() else 0.0,
            "budget": budget,
            "held": bool(float(total.mean()) <= limit),
            "held_episodes": float((total <= limit).double().mean()),
            "steps": int(steps),
        }
    return report


def convergence_episode(returns: Sequence[float] | torch.Tensor, tolerance: float = 0.10) -> int:
    """First episode (0-based) whose accumulated reward is within ``tolerance`` of the best (§3.4.2).

    Rewards are penalties (negative), so "within 10 %" means ``|best - r| <= 0.1 |best|``.
    """
    r = torch.as_tensor(returns, dtype=torch.float64)
    if r.numel() == 0:
        raise ValueError("convergence_episode needs at least one episode return")
    if not 0.0 <= tolerance:
        raise ValueError(f"tolerance={tolerance!r} must be >= 0")
    best = r.max()
    hits = ((best - r) <= tolerance * best.abs()).nonzero()
    return int(hits[0])


def variance_after_convergence(
    returns: Sequence[float] | torch.Tensor, tolerance: float = 0.10, window: int | None = None
) -> float:
    """Variance of accumulated reward from the convergence episode on (Table 3.2).

    Args:
        returns: accumulated reward per episode.
        tolerance: as in :func:`convergence_episode`.
        window: number of episodes after convergence to use (the thesis takes the same count
            for every cohort, set by the slowest one); ``None`` uses all that follow.
    """
    r = torch.as_tensor(returns, dtype=torch.float64)
    start = convergence_episode(r, tolerance)
    tail = r[start:] if window is None else r[start : start + window]
    if tail.numel() < 2:
        return 0.0
    return float(tail.var())
