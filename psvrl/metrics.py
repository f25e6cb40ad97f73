"""Control-quality and learning metrics of Tables 3.2-3.4."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

__all__ = [
    "convergence_episode",
    "format_tracking_table",
    "tracking_metrics",
    "transient_split",
    "variance_after_convergence",
]

# Table 3.3/3.4 pairing for VC: tank 1 with pump 2, tank 2 with pump 1 (§3.4.4).
PAIRED_PUMP = {"h1": 1, "h2": 0}


def tracking_metrics(rollout: TensorDictBase) -> dict:
    """MSE, IAE and VC per bottom tank of one or more episodes (Tables 3.3-3.4).

    Args:
        rollout: a TorchRL rollout ``[..., T]`` with ``("setpoint", "h")``,
            ``("next", "plant", "h")``, ``("next", "plant", "v")`` and ``("next", "reward")``.

    Returns:
        ``{"h1": {"mse", "iae", "vc"}, "h2": {...}, "episode_return"}``. MSE is the mean of the
        squared level error per sample (cm^2); IAE the sum of absolute errors over samples
        (cm; the thesis's Table 3.3 scale, ~1800 samples of ~0.2 cm); VC the variance of the
        paired pump's voltage over the episode (V^2). Means are taken over leading episodes.
    """
    error = rollout["setpoint", "h"] - rollout["next", "plant", "h"][..., :2]
    voltage = rollout["next", "plant", "v"]
    out: dict = {}
    for i, name in enumerate(("h1", "h2")):
        e = error[..., i]
        out[name] = {
            "mse": float((e**2).mean()),
            "iae": float(e.abs().sum(-1).mean()),
            "vc": float(voltage[..., PAIRED_PUMP[name]].var(dim=-1).mean()),
        }
    out["episode_return"] = float(rollout["next", "reward"].sum(dim=(-2, -1)).mean())
    return out


def format_tracking_table(result: dict) -> str:
    """The figures of :func:`tracking_metrics` as a Markdown table (Tables 3.3-3.4)."""
    lines = ["| level | MSE [cm^2] | IAE [cm] | VC [V^2] |", "|---|---|---|---|"]
    for name in ("h1", "h2"):
        m = result[name]
        lines.append(f"| {name} | {m['mse']:.4f} | {m['iae']:.2f} | {m['vc']:.4f} |")
    lines.append(f"episode return: {result['episode_return']:.2f}")
    return "\n".join(lines)


def transient_split(rollout: TensorDictBase, window: int = 150) -> dict:
    """Level MSE split into the ``window`` steps after each setpoint change and the rest.

    A change is a step whose setpoint differs from the previous step's; the episode's first
    step counts as one. ``{"h1": {"transient", "steady"}, "h2": {...}}`` in cm², means over all
    samples of each part (and over leading episodes). It tells how much of a controller's MSE
    is settling after a move and how much a steady offset.
    """
    if window < 1:
        raise ValueError(f"window={window!r} must be >= 1 step")
    setpoint = rollout["setpoint", "h"]  # [..., T, 2]
    error = setpoint - rollout["next", "plant", "h"][..., :2]
    changed = torch.ones(setpoint.shape[:-1], dtype=torch.bool)
    changed[..., 1:] = (setpoint[..., 1:, :] != setpoint[..., :-1, :]).any(-1)
    steps = torch.arange(changed.shape[-1])
    last_change = torch.where(changed, steps, torch.zeros_like(steps)).cummax(-1).values
    transient = (steps - last_change) < window  # [..., T]
    out: dict = {}
    for i, name in enumerate(("h1", "h2")):
        sq = error[..., i] ** 2
        out[name] = {
            "transient": float(sq[transient].mean()) if transient.any() else float("nan"),
            "steady": float(sq[~transient].mean()) if (~transient).any() else float("nan"),
        }
    return out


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
