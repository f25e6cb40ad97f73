"""Gymnasium ids for the psvrl tasks, for Stable-Baselines3 and other gymnasium users.

``import psvrl.gym`` registers

* ``psvrl/QuadrupleTank-v0``: the quadruple-tank servo task (thesis chapter 3,
  :func:`psvrl.envs.qt_factory.make_qt_env`), :mod:`psvrl.gym_qt`;
* ``psvrl/PSVInterface-v0``: the PSV interface-level task (thesis §4.3.5,
  :func:`psvrl.envs.psv_factory.make_psv_env`), :mod:`psvrl.gym_psv`;
* ``psvrl/<task>-v0`` for every registered task (``psvrl/cstr_servo-v0``,
  ``psvrl/psv_hierarchy-v0``, a task of one's own), from one loop: the task's TorchRL env
  behind gymnasium's API (:mod:`psvrl.gym_task`), or the hand-written env above where there
  is one (``psvrl/qt_servo-v0`` and ``psvrl/psv_interface-v0`` are the two ids above).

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
from psvrl.gym_task import TaskGymEnv, TaskVectorEnv, task_env_id

__all__ = [
    "ENV_IDS",
    "TASK_FAST_IDS",
    "PSVInterfaceGymEnv",
    "PSVInterfaceVectorEnv",
    "QuadrupleTankGymEnv",
    "QuadrupleTankVectorEnv",
    "TaskGymEnv",
    "TaskVectorEnv",
    "import_torchrl",
    "register_envs",
    "task_env_id",
]

# id -> (entry point, vector entry point, max_episode_steps: the task's default length)
ENV_IDS = {
    "psvrl/QuadrupleTank-v0": ("psvrl.gym_qt:QuadrupleTankGymEnv", "psvrl.gym_qt:QuadrupleTankVectorEnv", 1800),
    "psvrl/PSVInterface-v0": ("psvrl.gym_psv:PSVInterfaceGymEnv", "psvrl.gym_psv:PSVInterfaceVectorEnv", 4000),
}


# the tasks whose psvrl/<task>-v0 is a hand-written env of ENV_IDS (faster than the TorchRL env)
TASK_FAST_IDS = {"qt_servo": "psvrl/QuadrupleTank-v0", "psv_interface": "psvrl/PSVInterface-v0"}


def register_envs() -> None:
    """Register :data:`ENV_IDS` and ``psvrl/<task>-v0`` of every task with gymnasium (again is harmless)."""
    from psvrl.tasks import TASKS

    for env_id, (entry_point, vector_entry_point, max_steps) in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id, entry_point=entry_point, vector_entry_point=vector_entry_point, max_episode_steps=max_steps
            )
    for name in TASKS:
        env_id = task_env_id(name)
        if env_id in gymnasium.registry:
            continue
        if name in TASK_FAST_IDS:
            entry_point, vector_entry_point, max_steps = ENV_IDS[TASK_FAST_IDS[name]]
            gymnasium.register(
                id=env_id, entry_point=entry_point, vector_entry_point=vector_entry_point, max_episode_steps=max_steps
            )
        else:  # the task's own StepCounter truncates its episodes
            gymnasium.register(
                id=env_id, entry_point=TaskGymEnv, vector_entry_point=TaskVectorEnv, kwargs={"task_name": name}
            )


register_envs()
