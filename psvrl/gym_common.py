"""What the gymnasium envs of :mod:`psvrl.gym` share: action checks, bounds, drawing, imports.

Nothing here is physics. :func:`import_torchrl` imports TorchRL without letting it set the
process's multiprocessing start method (TorchRL 0.14 calls ``set_start_method("spawn")`` on
import when none is set, which breaks a gymnasium user's script that has no ``__main__``
guard; TorchRL's own workers take a spawn *context* explicitly, so they do not need the
global setting).
"""

from __future__ import annotations

import math
import multiprocessing
from collections.abc import Sequence

import numpy as np

__all__ = ["Canvas", "check_action", "final_info", "import_torchrl", "seeds_for"]


def import_torchrl() -> None:
    """Import torchrl, leaving ``multiprocessing``'s start method as it was before."""
    before = multiprocessing.get_start_method(allow_none=True)
    import torchrl  # noqa: F401

    if multiprocessing.get_start_method(allow_none=True) != before:
        multiprocessing.set_start_method(before, force=True)  # None restores "not set"


import_torchrl()


def check_action(action, shape: tuple[int, ...], *, batch: int | None = None) -> np.ndarray:
    """``action`` as a float32 array of ``shape`` (``(batch, *shape)`` for a vector env).

    Raises:
        ValueError: naming the value, for a wrong shape or a non-finite entry. Nothing is
            stepped, so the env's state is as it was.
    """
    want = shape if batch is None else (batch, *shape)
    if type(action) is np.ndarray and action.dtype == np.float32 and action.shape == want and batch is None:
        if all(map(math.isfinite, action.tolist())):  # the common case, cheaply
            return action
    try:
        a = np.asarray(action, dtype=np.float32)
    except (TypeError, ValueError) as err:
        raise ValueError(f"action {action!r} is not a number array of shape {want}: {err}") from None
    if a.shape != want:
        if a.size == int(np.prod(want)) and a.ndim <= len(want) and (batch is None or a.ndim == 0 or a.shape[0] == batch):
            a = a.reshape(want)  # e.g. a scalar for a one-dimensional action
        else:
            raise ValueError(f"action of shape {a.shape}: expected shape {want} (allowed: values in [-1, 1])")
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))[0]
        raise ValueError(
            f"action {a.tolist()!r} has a non-finite entry {a[tuple(bad)]!r} at index {tuple(int(i) for i in bad)}; "
            "allowed: finite values in [-1, 1] (values outside are clipped)"
        )
    return a


def seeds_for(seed: int | Sequence[int | None] | None, num_envs: int) -> list[int | None]:
    """Per-copy seeds of a vector ``reset(seed=...)``: ``s`` gives ``s, s+1, ...``, as gymnasium's vector envs."""
    if seed is None:
        return [None] * num_envs
    if isinstance(seed, (int, np.integer)):
        return [int(seed) + i for i in range(num_envs)]
    seeds = list(seed)
    if len(seeds) != num_envs:
        raise ValueError(f"reset(seed=...) got {len(seeds)} seeds for num_envs={num_envs}")
    return [None if s is None else int(s) for s in seeds]


def final_info(ended: np.ndarray, final_obs: np.ndarray, infos: dict) -> dict:
    """Gymnasium 1.x's same-step autoreset entries: ``final_obs``/``final_info`` with their masks."""
    obs = np.empty(len(ended), dtype=object)
    info = np.empty(len(ended), dtype=object)
    for i in np.flatnonzero(ended):
        obs[i] = final_obs[i].copy()  # copies: the caller overwrites these rows with the reset's
        info[i] = {k: np.copy(v[i]) for k, v in infos.items() if not k.startswith("_")}
    return {"final_obs": obs, "_final_obs": ended.copy(), "final_info": info, "_final_info": ended.copy()}


class Canvas:
    """An RGB image drawn with numpy rectangles (enough for tanks and bars; no new dependency)."""

    BACKGROUND = (245, 245, 245)
    OUTLINE = (90, 90, 90)
    WATER = (60, 120, 220)
    SETPOINT = (220, 40, 40)
    PUMP = (40, 160, 80)

    def __init__(self, height: int = 256, width: int = 256) -> None:
        self.image = np.empty((height, width, 3), dtype=np.uint8)
        self.image[:] = self.BACKGROUND

    def rect(self, top: float, left: float, bottom: float, right: float, color: tuple[int, int, int]) -> None:
        """Fill the pixels from (top, left) to (bottom, right), clipped to the image."""
        h, w = self.image.shape[:2]
        t, b = int(round(np.clip(top, 0, h))), int(round(np.clip(bottom, 0, h)))
        lft, r = int(round(np.clip(left, 0, w))), int(round(np.clip(right, 0, w)))
        if b > t and r > lft:
            self.image[t:b, lft:r] = color

    def vessel(self, top: float, left: float, bottom: float, right: float, fill: float, color=WATER) -> None:
        """An outlined box filled from below to ``fill`` (a fraction, clipped to [0, 1])."""
        self.rect(top - 2, left - 2, bottom + 2, right + 2, self.OUTLINE)
        self.rect(top, left, bottom, right, self.BACKGROUND)
        fill = float(np.clip(fill, 0.0, 1.0)) if np.isfinite(fill) else 0.0
        self.rect(bottom - fill * (bottom - top), left, bottom, right, color)

    def mark(self, top: float, left: float, bottom: float, right: float, fraction: float, color=SETPOINT) -> None:
        """A horizontal line at ``fraction`` of the box's height (a setpoint)."""
        if np.isfinite(fraction):
            y = bottom - float(np.clip(fraction, 0.0, 1.0)) * (bottom - top)
            self.rect(y - 1, left - 4, y + 1, right + 4, color)
