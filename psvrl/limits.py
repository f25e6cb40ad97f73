"""Sizes that make a command run for hours: refused unless the user opts in.

A count or a length far above what any study of the thesis uses is more often a typo
(``task.episode_steps=100000000`` for ``1000000``) than a plan; such a run would compute
silently for hours or fill the memory before it failed. Each limit below is far above its
default and above every figure the README reports; ``PSVRL_ALLOW_LONG=1`` in the environment
lifts them all (the message names it). No psvrl import here: every layer may check a size.
"""

from __future__ import annotations

import os

__all__ = ["LIMITS", "OPT_IN", "check_size"]

OPT_IN = "PSVRL_ALLOW_LONG"

# name -> (limit, its scale: the default or what a run near the limit costs)
LIMITS: dict[str, tuple[int, str]] = {
    "episode_steps": (1_000_000, "555 x the thesis's 1800-step episode, §3.4"),
    "episode_hours": (100_000, "25 x the thesis's 4000 h episode, §4.4.2, which evaluates in about 2 minutes"),
    "points": (10_001, "the default is 21; 20,001 points took 36 s per grade on a 2-core machine"),
    "grid": (1_001, "the default is 17 grades"),
    "episodes": (4_096, "env copies of the task in memory at once; the default is 16"),
}


def check_size(name: str, value: int, *, option: str | None = None) -> None:
    """Refuse ``value`` above ``LIMITS[name]`` unless ``PSVRL_ALLOW_LONG=1``: a ``ValueError`` naming
    the option, the limit, what a run at the limit costs and the opt-in."""
    limit, cost = LIMITS[name]
    if value > limit and os.environ.get(OPT_IN, "") != "1":
        raise ValueError(
            f"{option or name}={value} is above {limit:,} ({cost}); if you mean it, set {OPT_IN}=1 in the "
            "environment to run it"
        )
