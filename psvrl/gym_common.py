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
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

__all__ = [
    "BatchedVectorEnv", "Canvas", "OneCopyEnv", "check_action", "final_info", "find_transform", "import_torchrl", "seeds_for",
]  # fmt: skip


def import_torchrl() -> None:
    """Import torchrl, leaving ``multiprocessing``'s start method as it was before."""
    before = multiprocessing.get_start_method(allow_none=True)
    import torchrl  # noqa: F401

    if multiprocessing.get_start_method(allow_none=True) != before:
        multiprocessing.set_start_method(before, force=True)  # None restores "not set"


import_torchrl()


def find_transform(env, kind: type, module: type | None = None):
    """The first transform of ``env`` that is a ``kind`` (and whose ``module`` is a ``module``,
    for :class:`~psvrl.envs.transforms.ControllerInLoop`), or None: where the gym envs read the
    task env's constants."""
    for t in env.transform:
        if isinstance(t, kind) and (module is None or isinstance(getattr(t, "module", None), module)):
            return t
    return None


def check_action(action, shape: tuple[int, ...], *, batch: int | None = None) -> np.ndarray:
    """``action`` as a float32 array of ``shape`` (``(batch, *shape)`` for a vector env).

    Raises:
        ValueError: naming the value, for a wrong shape or a non-finite entry. Nothing is
            stepped, so the env's state is as it was.
    """
    want = shape if batch is None else (batch, *shape)
    if (
        type(action) is np.ndarray
        and action.dtype == np.float32
        and action.shape == want
        and batch is None
        and all(map(math.isfinite, action.tolist()))  # the common case, cheaply
    ):
        return action
    try:
        a = np.asarray(action, dtype=np.float32)
    except (TypeError, ValueError) as err:
        raise ValueError(f"action {action!r} is not a number array of shape {want}: {err}") from None
    if a.shape != want:
        if (
            a.size == int(np.prod(want))
            and a.ndim <= len(want)
            and (batch is None or a.ndim == 0 or a.shape[0] == batch)
        ):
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


class OneCopyEnv(gymnasium.Env):
    """What the single gymnasium envs share: the render-mode check, the step-after-end guard, ``render``.

    A subclass calls :meth:`_start` in ``__init__``, sets ``self._state = "running"`` in
    ``reset``, calls :meth:`_check_running` first in ``step`` and ``"ended"`` at truncation;
    ``self._copies.draw(0)`` is its frame.
    """

    def _start(self, render_mode: str | None) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}; allowed: None, 'rgb_array'")
        self.render_mode = render_mode
        self._state = "new"  # new | running | ended

    def _check_running(self) -> None:
        if self._state != "running":
            why = "the episode ended" if self._state == "ended" else "the env was never reset"
            raise RuntimeError(f"step() called but {why}: call reset() first")

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._copies.draw(0)


class BatchedVectorEnv(gymnasium.vector.VectorEnv):
    """A gymnasium 1.x vector env over one batched set of task copies (gymnasium's autoreset modes).

    ``copies`` holds the batched state and provides ``low``/``high`` (the single observation
    bounds), ``max_steps``, ``seed(s)`` (seeds the batched draws), ``reset_copies(mask)`` (one
    batched reset), ``reset_copy(i, seed)`` (copy ``i`` on its own seed), ``advance(actions)``
    (normalised actions ``[N, *action_shape]`` -> ``(reward [N], truncated [N])``),
    ``observation()`` ``[N, D]``, ``info()`` (arrays ``[N, ...]``) and ``draw(i)`` (an RGB image).
    Subclasses document the task, set ``action_shape`` and build the copies in
    ``_make_copies(task, num_envs, seed)``; this class is gymnasium's contract and its
    constructor (``num_envs``, ``task``, ``seed``, ``render_mode``, ``autoreset_mode``,
    ``max_episode_steps``).
    """

    action_shape: tuple[int, ...] = ()  # of one copy's normalised action; set by the subclass

    def __init__(
        self,
        num_envs: int = 1,
        task: Any = None,
        *,
        seed: int = 0,
        render_mode: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        max_episode_steps: int | None = None,
    ) -> None:
        self._check_num_envs(num_envs)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}; allowed: None, 'rgb_array'")
        try:
            self.autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            allowed = [m.value for m in AutoresetMode]
            raise ValueError(f"autoreset_mode={autoreset_mode!r}; allowed: {allowed}") from None
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        self._copies = copies = self._make_copies(task, int(num_envs), int(seed))
        self.num_envs, self.render_mode = int(copies.n), render_mode
        if max_episode_steps is not None:  # what gymnasium's TimeLimit does for the single env
            if not (isinstance(max_episode_steps, (int, np.integer)) and max_episode_steps >= 1):
                raise ValueError(f"max_episode_steps={max_episode_steps!r}; allowed: an integer >= 1 or None")
            copies.max_steps = min(copies.max_steps, int(max_episode_steps))
        self._action_shape = tuple(self.action_shape)
        self.single_observation_space = spaces.Box(copies.low, copies.high, dtype=np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=self._action_shape, dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._ended = np.zeros(self.num_envs, bool)
        self._was_reset = False

    def _make_copies(self, task: Any, num_envs: int, seed: int):
        """The batched task copies (the contract of the class docstring) for ``task`` overrides."""
        raise NotImplementedError

    @staticmethod
    def _check_num_envs(num_envs) -> None:
        if not (isinstance(num_envs, (int, np.integer)) and not isinstance(num_envs, bool) and num_envs >= 1):
            raise ValueError(f"num_envs={num_envs!r}; allowed: an integer >= 1")

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        mask = np.ones(self.num_envs, bool)
        if options is not None and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"])
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_:
                raise ValueError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},)")
        copies = self._copies
        if seed is None or isinstance(seed, (int, np.integer)):
            if seed is not None:  # one seed for the batched draws, as the TorchRL env's set_seed(seed)
                copies.seed(int(seed))
            copies.reset_copies(mask)
        else:  # one seed per copy: each starts as the single env reset with its seed
            seeds = seeds_for(seed, self.num_envs)
            for i in np.flatnonzero(mask):
                if seeds[i] is None:
                    raise ValueError("reset(seed=[...]) needs an int for every copy it resets")
                copies.reset_copy(int(i), seeds[i])
        self._ended[mask] = False
        self._was_reset = True
        return copies.observation(), self._masked(copies.info())

    def _masked(self, info: dict) -> dict:
        """Gymnasium's vector ``info``: every key ``k`` with its ``_k`` mask of the copies it holds."""
        every = np.ones(self.num_envs, bool)
        info.update({f"_{k}": every for k in list(info) if not k.startswith("_")})
        return info

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        if not self._was_reset:
            raise RuntimeError("step() called before reset(): call reset() first")
        a = check_action(actions, self._action_shape, batch=self.num_envs)
        copies = self._copies
        restart = self._ended.copy() if self.autoreset_mode == AutoresetMode.NEXT_STEP else None
        if self.autoreset_mode == AutoresetMode.DISABLED and self._ended.any():
            raise RuntimeError(
                f"copies {np.flatnonzero(self._ended).tolist()} ended: reset them with "
                "reset(options={'reset_mask': mask}) before step() (autoreset_mode='Disabled')"
            )
        reward, truncated = copies.advance(a)
        terminated = np.zeros(self.num_envs, bool)
        if restart is not None and restart.any():  # NextStep: this step restarts them instead
            copies.reset_copies(restart)
            reward[restart], truncated[restart] = 0.0, False
        obs, info = copies.observation(), copies.info()
        self._ended = truncated.copy()
        if self.autoreset_mode == AutoresetMode.SAME_STEP and truncated.any():
            info.update(final_info(truncated, obs, info))
            copies.reset_copies(truncated)
            fresh, fresh_info = copies.observation(), copies.info()
            obs[truncated] = fresh[truncated]
            for k, v in fresh_info.items():
                info[k][truncated] = v[truncated]
            self._ended[:] = False
        return obs, reward, terminated, truncated, self._masked(info)

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode != "rgb_array":
            return None
        return tuple(self._copies.draw(i) for i in range(self.num_envs))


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
        t, b = round(float(np.clip(top, 0, h))), round(float(np.clip(bottom, 0, h)))
        lft, r = round(float(np.clip(left, 0, w))), round(float(np.clip(right, 0, w)))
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
