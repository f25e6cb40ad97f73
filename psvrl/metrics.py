"""Learning metrics of Table 3.2 (convergence, variance after it), the same for every task.

A task's control metrics are its own (``TaskSpec.metrics``; the quadruple tank's Tables
3.3-3.4 in :mod:`psvrl.tasks.qt_servo`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["convergence_episode", "variance_after_convergence"]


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
