"""Gymnasium envs of every registered task, from its TorchRL env: ``psvrl/<task>-v0``.

:mod:`psvrl.gym` registers, for every task of :data:`psvrl.tasks.TASKS` (a task added by a
module of its own gets one with no further code), ``psvrl/<task>-v0`` (the task's name as in
``task=``, e.g. ``psvrl/cstr_servo-v0``) with a single-env and a vector entry point. Where a
hand-written float env is faster (the quadruple tank, the PSV interface task), the id points at
it instead (``psvrl/qt_servo-v0`` is ``psvrl/QuadrupleTank-v0``); everywhere else the env here
steps the task's own TorchRL env (``TaskSpec.make_env``, every transform, cost and controller
in the loop as training sees them) and converts at the boundary:

* observation: the gym agent's flat observation (its group's ``observation_key``, the
  normalised actor input), float32, unbounded;
* action: ``Box(-1, 1)`` per action entry, mapped linearly onto the TorchRL action spec's
  bounds (values outside are clipped, as a drive saturates);
* reward: the group's reward (``reward_key``) as a float; ``truncated`` at the task's episode
  length (its ``StepCounter``), ``terminated`` never (servo tasks have no terminal state);
* ``info["cost"]``: the task's cost vector of the step (hours of each limit's violation,
  ``TaskSpec.costs``) where the task declares costs.

The gym agent is the task's one group without a controller (the single agent, or the
supervisor of ``psv_hierarchy``); the others act by their controllers inside ``step``. A task
whose config leaves several groups to learn needs ``group=NAME``. ``task={...}`` replaces
fields of the task's config (its schema's defaults otherwise), ``seed`` seeds its draws.
``render_mode="rgb_array"`` is drawn only by the hand-written envs; record an episode for
the Rerun viewer with ``python -m psvrl.record`` instead.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from psvrl.gym_common import BatchedVectorEnv, OneCopyEnv, check_action, find_transform, import_torchrl

import_torchrl()

import torch
from torchrl.envs import StepCounter
from torchrl.envs.utils import step_mdp

__all__ = ["TaskGymEnv", "TaskVectorEnv", "task_env_id"]


def task_env_id(task_name: str) -> str:
    """The gymnasium id of task ``task_name``: ``psvrl/<task_name>-v0``."""
    return f"psvrl/{task_name}-v0"


def _task_config(task_name: str, task: Mapping | Any | None) -> dict:
    from psvrl.gym_qt import task_dict
    from psvrl.tasks import get_task

    return task_dict(get_task(task_name).schema(), task)


class _TaskCopies:
    """``n`` copies of a task's TorchRL env in one batch, behind :class:`BatchedVectorEnv`'s contract."""

    def __init__(self, task_name: str, task: Mapping | Any | None, n: int, seed: int, group: str | None) -> None:
        from psvrl.groups import task_groups
        from psvrl.tasks import get_task

        config = _task_config(task_name, task)
        spec = get_task(task_name)
        with torch.no_grad():
            self.env = env = spec.make_env(config, num_envs=n, seed=int(seed))
        groups = task_groups(task_name, env)
        free = [g for g in groups if g.controller is None]
        if group is not None:
            names = [g.name for g in free]
            if group not in names:
                raise ValueError(f"group={group!r}; task {task_name!r} has the learnable group(s) {names}")
            free = [g for g in free if g.name == group]
        if len(free) != 1:
            raise ValueError(
                f"task {task_name!r} leaves the groups {[g.name for g in free]} to learn: the gymnasium env "
                "drives one; give group=NAME (the others then need a controller in the task's config)"
            )
        self.group = agent = free[0]
        others = [g for g in groups if g is not agent]
        # a group left without a controller is driven by the gym agent's choice only if it is the agent
        self.controllers = [g.controller(env) for g in others if g.controller is not None]
        self.n, self.task_name = int(n), task_name
        action = env.full_action_spec[agent.action_key]
        self.action_low = torch.as_tensor(action.space.low, dtype=action.dtype).expand(action.shape).clone()
        self.action_high = torch.as_tensor(action.space.high, dtype=action.dtype).expand(action.shape).clone()
        self.action_dtype = action.dtype
        self.action_shape = tuple(action.shape[1:])
        obs = env.observation_spec[agent.observation_key]
        dim = int(np.prod(obs.shape[1:]))
        self.low = np.full(dim, -np.inf, np.float32)
        self.high = np.full(dim, np.inf, np.float32)
        counter = find_transform(env, StepCounter)
        self.max_steps = int(counter.max_steps) if counter is not None and counter.max_steps is not None else 2**62
        self.steps = np.zeros(self.n, np.int64)
        self.td = None
        self._cost = None  # the last step's cost vector [N, k], where the task declares costs

    def seed(self, seed: int) -> None:
        self.env.set_seed(int(seed))

    @torch.no_grad()
    def reset_copies(self, mask: np.ndarray) -> None:
        mask = np.asarray(mask, bool)
        if self.td is None or mask.all():
            self.td = self.env.reset()
        else:
            td = self.td.clone(False)
            td.set("_reset", torch.as_tensor(mask).reshape(self.n, 1))
            self.td = self.env.reset(td)
        self.steps[mask] = 0

    def reset_copy(self, i: int, seed: int) -> None:
        if self.n != 1:
            raise ValueError(
                f"reset(seed=[...]) with one seed per copy: the TorchRL env of {self.task_name!r} seeds its copies "
                "together; give one int seed"
            )
        self.seed(seed)
        self.reset_copies(np.ones(1, bool))

    @torch.no_grad()
    def advance(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = torch.as_tensor(np.clip(actions, -1.0, 1.0), dtype=self.action_dtype).reshape(self.n, *self.action_shape)
        td = self.td
        td.set(self.group.action_key, self.action_low + (a + 1.0) * 0.5 * (self.action_high - self.action_low))
        for controller in self.controllers:
            controller(td)
        out = self.env.step(td)
        nxt = out["next"]
        reward = nxt[self.group.reward_key].reshape(self.n, -1).sum(-1).double().numpy()
        self.steps += 1
        truncated = self.steps >= self.max_steps
        if "truncated" in nxt.keys():
            truncated |= nxt["truncated"].reshape(self.n).numpy()
        self._cost = nxt["cost"].reshape(self.n, -1).double().numpy().copy() if "cost" in nxt.keys() else None
        self.td = step_mdp(out, keep_other=True)
        return reward, truncated

    def observation(self) -> np.ndarray:
        return self.td[self.group.observation_key].reshape(self.n, -1).to(torch.float32).numpy().copy()

    def info(self) -> dict:
        return {} if self._cost is None else {"cost": self._cost.copy()}

    def draw(self, i: int) -> np.ndarray:
        raise ValueError(
            "render_mode='rgb_array' is drawn by the hand-written envs only (psvrl/QuadrupleTank-v0, psvrl/PSVInterface-v0)"
        )


def _check_render(render_mode: str | None, task_name: str) -> None:
    if render_mode is not None:
        raise ValueError(
            f"render_mode={render_mode!r}; allowed for {task_env_id(task_name)}: None (record an episode for the "
            "Rerun viewer with python -m psvrl.record)"
        )


class TaskGymEnv(OneCopyEnv):
    """One copy of task ``task_name``'s TorchRL env as a gymnasium env (module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, task_name: str, task: Mapping | Any | None = None, *, seed: int = 0, group: str | None = None,
                 render_mode: str | None = None) -> None:  # fmt: skip
        _check_render(render_mode, task_name)
        self._start(render_mode)
        self._copies = _TaskCopies(task_name, task, 1, seed, group)
        self.observation_space = spaces.Box(self._copies.low, self._copies.high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=self._copies.action_shape, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self._copies.seed(int(seed))
        self._copies.reset_copies(np.ones(1, bool))
        self._state = "running"
        return self._copies.observation()[0], {}

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._check_running()
        a = check_action(action, self._copies.action_shape)
        reward, truncated = self._copies.advance(a[None])
        if truncated[0]:
            self._state = "ended"
        info = {k: v[0] for k, v in self._copies.info().items()}
        return self._copies.observation()[0], float(reward[0]), False, bool(truncated[0]), info


class TaskVectorEnv(BatchedVectorEnv):
    """``num_envs`` copies of task ``task_name``'s TorchRL env in one batch (module docstring)."""

    metadata = {"render_modes": [], "autoreset_mode": gymnasium.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, task: Mapping | Any | None = None, *, task_name: str, group: str | None = None,
                 **kwargs: Any) -> None:  # fmt: skip
        _check_render(kwargs.get("render_mode"), task_name)
        self._task_name, self._group = task_name, group
        super().__init__(num_envs, task, **kwargs)

    def _make_copies(self, task: Any, num_envs: int, seed: int) -> _TaskCopies:
        copies = _TaskCopies(self._task_name, task, num_envs, seed, self._group)
        self.action_shape = copies.action_shape
        return copies
