"""Gymnasium ids for the psvrl tasks, for Stable-Baselines3 and other gymnasium users.

``import psvrl.gym`` registers

* ``psvrl/QuadrupleTank-v0``: the quadruple-tank servo task (thesis chapter 3,
  :func:`psvrl.envs.factory.make_qt_env`), :mod:`psvrl.gym_qt`;
* ``psvrl/PSVInterface-v0``: the PSV interface-level task (thesis §4.3.5,
  :func:`psvrl.envs.psv_factory.make_psv_env`), :mod:`psvrl.gym_psv`.

Each id has a single env (``gymnasium.make``) and a vector env on one batched plant
(``gymnasium.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")``), both
following the TorchRL task env of the same seed and actions. The observation is the task's
flat, normalised ``"observation"`` (float32) in a Box with finite bounds from the physical
ranges, the action a float32 ``Box(-1, 1)`` mapped onto the env's action bounds,
``reset(seed=...)`` reseeds the env (the same seed gives the same episode), and an episode
ends in ``truncated`` at the task's length (it never terminates; ``max_episode_steps`` is
registered: 1800 and 4000). ``render_mode="rgb_array"`` draws the plant. ``info`` carries
the named measurements and setpoints of the step. Keyword arguments of ``gymnasium.make`` go
to the task: ``gymnasium.make("psvrl/PSVInterface-v0", task={"ore": "noise", "episode_hours":
400}, seed=3)``. :mod:`psvrl.sb3` hands the vector envs to Stable-Baselines3.

Importing this module does not change the process's multiprocessing start method (TorchRL
would set ``spawn``; see :func:`psvrl.gym_common.import_torchrl`). Gymnasium 1.x has no
plugin entry points: a process that did not import this module can use the
``"psvrl.gym:psvrl/QuadrupleTank-v0"`` form of the id, which imports it first (needed by
``AsyncVectorEnv`` workers under the spawn start method).

Example:
    >>> import gymnasium, psvrl.gym
    >>> env = gymnasium.make("psvrl/QuadrupleTank-v0", task={"episode_steps": 10})
    >>> obs, info = env.reset(seed=0)
    >>> obs.dtype, env.action_space.shape
    (dtype('float32'), (2,))
"""

from __future__ import annotations

import gymnasium

from psvrl.gym_common import import_torchrl
from psvrl.gym_psv import PSVInterfaceGymEnv, PSVInterfaceVectorEnv
from psvrl.gym_qt import QuadrupleTankGymEnv, QuadrupleTankVectorEnv

__all__ = [
    "ENV_IDS",
    "PSVInterfaceGymEnv",
    "PSVInterfaceVectorEnv",
    "QuadrupleTankGymEnv",
    "QuadrupleTankVectorEnv",
    "import_torchrl",
    "register_envs",
]

# id -> (entry point, vector entry point, max_episode_steps: the task's default length)
ENV_IDS = {
    "psvrl/QuadrupleTank-v0": ("psvrl.gym_qt:QuadrupleTankGymEnv", "psvrl.gym_qt:QuadrupleTankVectorEnv", 1800),
    "psvrl/PSVInterface-v0": ("psvrl.gym_psv:PSVInterfaceGymEnv", "psvrl.gym_psv:PSVInterfaceVectorEnv", 4000),
}


def register_envs() -> None:
    """Register :data:`ENV_IDS` with gymnasium (again importing this module is harmless)."""
    for env_id, (entry_point, vector_entry_point, max_steps) in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id, entry_point=entry_point, vector_entry_point=vector_entry_point, max_episode_steps=max_steps
            )


register_envs()
