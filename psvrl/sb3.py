"""Stable-Baselines3 on psvrl's batched gymnasium vector envs (optional extra ``sb3``).

SB3's own ``make_vec_env`` steps one gymnasium env per copy in a Python loop
(``DummyVecEnv``); :func:`make_sb3_vec_env` instead hands SB3 one
:class:`SB3VecEnv` over the vector env of the id (``gymnasium.make_vec(...,
vectorization_mode="vector_entry_point")``), which steps all copies as one batched plant.
The vector env runs with gymnasium's same-step autoreset, which is SB3's convention: an
ended copy's last observation is ``infos[i]["terminal_observation"]`` and
``infos[i]["TimeLimit.truncated"]`` says the episode was cut by time (so SB3 bootstraps
it), and the returned observation is already the next episode's first.

Example:
    >>> from stable_baselines3 import PPO
    >>> from psvrl.sb3 import make_sb3_vec_env
    >>> venv = make_sb3_vec_env("psvrl/QuadrupleTank-v0", n_envs=16, seed=0)
    >>> model = PPO("MlpPolicy", venv, n_steps=128, seed=0).learn(4096)  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv, VecMonitor
from tensordict.nn import TensorDictModule

import psvrl.gym  # noqa: F401  (registers the ids; imports torchrl keeping the start method)

__all__ = ["SB3VecEnv", "as_torchrl_policy", "make_sb3_vec_env"]


class SB3VecEnv(VecEnv):
    """An SB3 :class:`~stable_baselines3.common.vec_env.VecEnv` over one gymnasium vector env.

    Args:
        env: a gymnasium vector env whose ``metadata["autoreset_mode"]`` is
            :attr:`~gymnasium.vector.AutoresetMode.SAME_STEP` (see :func:`make_sb3_vec_env`).

    ``seed(s)`` (SB3 seeds copy ``i`` with ``s + i``) is passed to the next ``reset`` as
    ``reset(seed=s)``, which seeds psvrl's batched plant once; other seed lists are passed
    per copy. ``get_attr`` answers with the vector env's attribute for every copy, and
    ``env_method`` calls the vector env's method once per index asked.
    """

    def __init__(self, env: gymnasium.vector.VectorEnv) -> None:
        if env.metadata.get("autoreset_mode") != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"SB3VecEnv needs a vector env with autoreset_mode=SameStep, got {env.metadata.get('autoreset_mode')!r}"
            )
        self.env = env
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        seeds: Any = self._seeds
        if all(s is None for s in seeds):
            seeds = None
        elif all(s is not None for s in seeds) and seeds == list(range(seeds[0], seeds[0] + self.num_envs)):
            seeds = seeds[0]  # SB3's seed(s): one seed for the batched plant
        obs, _ = self.env.reset(seed=seeds)
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        obs, reward, terminated, truncated, info = self.env.step(self._actions)
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if dones.any():
            final = info["final_obs"]
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = final[i]
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs, reward.astype(np.float32), dones, infos

    def close(self) -> None:
        self.env.close()

    def _indices(self, indices) -> list[int]:
        return list(self._get_indices(indices))

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        value = getattr(self.env, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self.env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        method = getattr(self.env, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        frames = self.env.render()
        return [None] * self.num_envs if frames is None else list(frames)


def make_sb3_vec_env(
    env_id: str = "psvrl/QuadrupleTank-v0", n_envs: int = 1, *, seed: int | None = None, monitor: bool = True, **kwargs
) -> VecEnv:
    """SB3's ``make_vec_env`` for a psvrl id: ``n_envs`` copies in one batched vector env.

    Args:
        env_id: a psvrl gymnasium id (with a vector entry point).
        n_envs: env copies.
        seed: seeds the batched plant (SB3's ``seed(seed)``), or None for the env's default.
        monitor: wrap in SB3's ``VecMonitor`` (episode returns and lengths in ``infos``,
            what SB3's ``ep_rew_mean`` logging reads), as ``make_vec_env`` wraps ``Monitor``.
        kwargs: passed to the vector env (e.g. ``task={...}``, ``render_mode="rgb_array"``).
    """
    env = gymnasium.make_vec(
        env_id,
        num_envs=n_envs,
        vectorization_mode="vector_entry_point",
        autoreset_mode=AutoresetMode.SAME_STEP,
        **kwargs,
    )
    venv: VecEnv = SB3VecEnv(env)
    if seed is not None:
        venv.seed(seed)
    return VecMonitor(venv) if monitor else venv


class _Predict(torch.nn.Module):
    """``model.predict`` (deterministic) from the normalised observation to the env's action units."""

    def __init__(self, model, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        self.model, self.low, self.high = model, low, high

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        a, _ = self.model.predict(observation.detach().cpu().numpy(), deterministic=True)
        a = torch.as_tensor(a, dtype=self.low.dtype).clamp(-1.0, 1.0).reshape(observation.shape[:-1] + self.low.shape)
        return self.low + (a + 1.0) * 0.5 * (self.high - self.low)  # Box(-1, 1) onto the env's bounds, as the gym envs


def as_torchrl_policy(model, env) -> TensorDictModule:
    """An SB3 model trained on a psvrl id as a policy of the task's TorchRL env ``env``.

    So psvrl's own evaluation (:func:`psvrl.experiment.evaluate_policy`, the Tables 3.3-3.4
    metrics) can score it beside ``policy=pi`` on the same schedule. ``env`` must give the
    observation the model was trained on (the same ``task``).
    """
    space = env.action_spec.space
    low, high = space.low.reshape(env.action_spec.shape[-1:]), space.high.reshape(env.action_spec.shape[-1:])
    return TensorDictModule(_Predict(model, low.float(), high.float()), in_keys=["observation"], out_keys=["action"])
