"""Gymnasium ids for the psvrl tasks, for Stable-Baselines3 and other gymnasium users.

``import psvrl.gym`` registers

* ``psvrl/QuadrupleTank-v0``: the quadruple-tank servo task (thesis chapter 3,
  :func:`psvrl.envs.factory.make_qt_env`);
* ``psvrl/PSVInterface-v0``: the PSV interface-level task (thesis §4.3.5,
  :func:`psvrl.envs.psv_factory.make_psv_env`).

Each is a single-env numpy :class:`gymnasium.Env` over the task's batched TorchRL env at batch
size ``()``, with its transforms: the observation is the task's flat, normalised
``"observation"`` (float32), the action a float32 ``Box(-1, 1)`` mapped affinely onto the
env's action bounds, ``reset(seed=...)`` reseeds the env (the same seed gives the same
episode), and an episode ends in ``truncated`` at the task's length (it never terminates).
``info`` carries the named measurements and setpoints of the step. Keyword arguments of
``gymnasium.make`` go to the task: ``gymnasium.make("psvrl/PSVInterface-v0",
task={"ore": "noise", "episode_hours": 400}, seed=3)``.

Gymnasium 1.x has no plugin entry points: a process that did not import this module can use
the ``"psvrl.gym:psvrl/QuadrupleTank-v0"`` form of the id, which imports it first (needed by
``AsyncVectorEnv`` workers under the spawn start method).

Example:
    >>> import gymnasium, psvrl.gym
    >>> env = gymnasium.make("psvrl/QuadrupleTank-v0", task={"episode_steps": 10})
    >>> obs, info = env.reset(seed=0)
    >>> obs.dtype, env.action_space.shape
    (dtype('float32'), (2,))
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from psvrl.gym_common import import_torchrl  # noqa: I001  (before anything imports torchrl)
from psvrl.gym_qt import QuadrupleTankGymEnv, QuadrupleTankVectorEnv, task_dict
from torchrl.envs.utils import step_mdp

__all__ = [
    "ENV_IDS",
    "PSVInterfaceGymEnv",
    "QuadrupleTankGymEnv",
    "QuadrupleTankVectorEnv",
    "TorchRLGymEnv",
    "import_torchrl",
    "register_envs",
]

# id -> (entry point, vector entry point, max_episode_steps: the task's default length)
ENV_IDS = {
    "psvrl/QuadrupleTank-v0": ("psvrl.gym_qt:QuadrupleTankGymEnv", "psvrl.gym_qt:QuadrupleTankVectorEnv", 1800),
    "psvrl/PSVInterface-v0": ("psvrl.gym:PSVInterfaceGymEnv", None, 4000),
}


class TorchRLGymEnv(gymnasium.Env):
    """A task's TorchRL env at batch size ``()`` as a numpy gymnasium env.

    Args:
        make_env: the task's factory, ``make_env(task, num_envs=0, seed=...)``.
        task: the task config (a dataclass or mapping).
        seed: the env's seed until ``reset(seed=...)`` gives another.
        info_keys: named keys copied (as float32 arrays, named by their joined key) into ``info``.
        render_mode: only ``None`` (these envs do not render).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        make_env: Callable[..., Any],
        task: Any,
        *,
        seed: int = 0,
        info_keys: Sequence[tuple[str, ...]] = (),
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"render_mode={render_mode!r}: psvrl envs do not render (allowed: None)")
        self.render_mode = render_mode
        self._env = make_env(task, num_envs=0, seed=int(seed))
        if self._env.batch_size != torch.Size([]):
            raise ValueError("TorchRLGymEnv wraps an env of batch size ()")
        obs_spec = self._env.observation_spec["observation"]
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=tuple(obs_spec.shape), dtype=np.float32)
        action_spec = self._env.action_spec
        self._action_low = action_spec.space.low.to(torch.float32)
        self._action_high = action_spec.space.high.to(torch.float32)
        self._action_dtype = action_spec.dtype
        self.action_space = spaces.Box(-1.0, 1.0, shape=tuple(action_spec.shape), dtype=np.float32)
        self._info_keys = tuple(tuple(k) for k in info_keys)
        self._td = None

    @property
    def torchrl_env(self):
        """The wrapped TorchRL env (with its transforms)."""
        return self._env

    def _obs(self, td) -> np.ndarray:
        return td["observation"].detach().cpu().numpy().astype(np.float32)

    def _info(self, td) -> dict[str, np.ndarray]:
        return {"/".join(k): td[k].detach().cpu().numpy().astype(np.float32) for k in self._info_keys}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(int(seed))
        self._td = self._env.reset()
        return self._obs(self._td), self._info(self._td)

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        a = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(self.action_space.shape).clamp(-1.0, 1.0)
        scaled = self._action_low + (a + 1.0) * 0.5 * (self._action_high - self._action_low)
        td = self._td.set("action", scaled.to(self._action_dtype))
        td = self._env.step(td)
        nxt = td["next"]
        obs, info = self._obs(nxt), self._info(nxt)
        reward = float(nxt["reward"].reshape(()))
        terminated = bool(nxt["terminated"].reshape(()))
        truncated = bool(nxt["truncated"].reshape(())) if "truncated" in nxt.keys() else False
        self._td = step_mdp(td)
        return obs, reward, terminated, truncated, info


class PSVInterfaceGymEnv(TorchRLGymEnv):
    """``psvrl/PSVInterface-v0``: the PSV interface-level task (§4.3.5), one env.

    Observation: the task's normalised flat observation (``task.observation``); action:
    ``Box(-1, 1)``, the normalised move of F_m (eqs 4.31-4.33); reward eq 4.37; one step is
    1 h of 60 one-minute plant iterations; truncated after ``task.episode_hours`` (4000 h,
    §4.4.2). ``info["expert/action"]`` is the interface PI's move (coerced learning, eq 4.52).
    """

    def __init__(self, task: Mapping | Any | None = None, *, seed: int = 0, render_mode: str | None = None) -> None:
        from psvrl.envs.psv_factory import PSVTaskConfig, make_psv_env

        super().__init__(
            make_psv_env,
            task_dict(PSVTaskConfig(), task),
            seed=seed,
            info_keys=[
                ("measurement", "interface"),
                ("setpoint", "interface"),
                ("measurement", "tailings_density"),
                ("measurement", "recovery_rate"),
                ("plant", "F_m"),
                ("plant", "F_t"),
                ("expert", "action"),
            ],
            render_mode=render_mode,
        )


def register_envs() -> None:
    """Register :data:`ENV_IDS` with gymnasium (again importing this module is harmless)."""
    for env_id, (entry_point, vector_entry_point, max_steps) in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id, entry_point=entry_point, vector_entry_point=vector_entry_point, max_episode_steps=max_steps
            )


register_envs()
