"""Build any policy the entry points accept: ``pretrained``, ``pi`` or a checkpoint path."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

from torch import nn
from torchrl.envs import TransformedEnv

from psvrl.checkpoint import CheckpointError, group_entry, load_checkpoint
from psvrl.config import ModelConfig
from psvrl.controllers.pi import PIGains, attach_pi
from psvrl.modules import make_actor
from psvrl.tasks import get_task

__all__ = [
    "actor_from_checkpoint",
    "checkpoint_task_overrides",
    "load_task_checkpoint",
    "make_policy",
    "pi_gains_for",
    "policy_path",
    "pretrained_path",
]


def pi_gains_for(env: TransformedEnv) -> PIGains:
    """The tuned PI's gains with the pairing of ``env``'s plant (crossed for gamma1 + gamma2 < 1, §3.3).

    With per-copy plants the first copy decides; the gains are those tuned for the thesis's
    plant (``psvrl.controllers.tune`` re-tunes them).
    """
    plant = getattr(env.base_env, "plant", None)
    plant = plant[0] if isinstance(plant, (list, tuple)) else plant
    return PIGains(crossed=not plant.minimum_phase) if plant is not None else PIGains()


def pretrained_path(task_name: str) -> Path:
    spec = get_task(task_name)
    if spec.pretrained is None:
        raise ValueError(f"task {task_name!r} ships no pretrained policy")
    return Path(str(resources.files("psvrl") / "pretrained" / spec.pretrained))


def actor_from_checkpoint(checkpoint: dict, env: TransformedEnv) -> nn.Module:
    """Rebuild the actor stored in ``checkpoint`` for ``env`` and load its weights."""
    model = ModelConfig(**checkpoint["model"])
    obs_dim = env.observation_spec["observation"].shape[-1]
    if obs_dim != checkpoint["obs_dim"]:
        raise CheckpointError(
            f"checkpoint was trained with a {checkpoint['obs_dim']}-dim observation "
            f"(task.observation={checkpoint['task'].get('observation')!r}), the env gives {obs_dim}"
        )
    actor = make_actor(
        model,
        obs_dim,
        env.action_spec_unbatched,
        actuator_spec=env.observation_spec_unbatched["plant", "v"],
        pi_gains=pi_gains_for(env),
        dt=float(env.base_env.dt),
    )
    actor.load_state_dict(group_entry(checkpoint)["actor"])  # either layout (psvrl.checkpoint)
    return actor.eval()


def make_policy(spec: str, task: Any, env: TransformedEnv, mpc: Any = None) -> tuple[TransformedEnv, nn.Module, dict]:
    """``(env, policy, info)`` for ``spec`` = ``pretrained`` | ``pi`` | ``mpc`` | PATH of a checkpoint.

    For a checkpoint, ``task.observation`` is taken from the checkpoint, so a policy is
    always fed the observation it was trained on; the caller builds ``env`` for it.
    ``mpc`` holds the options of ``spec="mpc"`` (:class:`psvrl.config.MPCConfig`); its
    ``info["mpc"]`` is the policy's live :attr:`~psvrl.controllers.mpc.MPCPolicy.stats`.
    """
    if spec == "mpc":
        return _make_mpc(task, env, mpc)
    if spec == "pi" and (task or {}).get("name") == "psv_interface":
        from psvrl.controllers.psv_pi import PSVInterfacePIPolicy
        from psvrl.envs.psv_factory import psv_pi_gains

        return env, PSVInterfacePIPolicy(), {"policy": "pi", "gains": str(psv_pi_gains(env))}
    if spec == "pi":
        gains = pi_gains_for(env)
        env, policy = attach_pi(env, gains)
        return env, policy, {"policy": "pi", "gains": str(gains)}
    checkpoint = load_task_checkpoint(spec, task["name"])
    return env, actor_from_checkpoint(checkpoint, env), {"policy": str(spec), "frames": checkpoint.get("frames")}


def policy_path(spec: str, task_name: str, what: str = "policy") -> Path:
    """The checkpoint file ``spec`` names (``pretrained``: the task's shipped policy); errors say what is wrong."""
    if spec == "pretrained":
        return pretrained_path(task_name)
    allowed = (
        "'pretrained', 'pi', 'mpc' or the path of a checkpoint file"
        if what == "policy"
        else "'pretrained' or the path of a checkpoint file"
    )
    path = Path(spec)
    if path.exists():
        if path.is_dir():
            raise ValueError(f"{what}={spec!r} is a directory; give a checkpoint file in it (best.pt or last.pt)")
        return path
    if path.suffix or len(path.parts) > 1:  # meant as a file
        raise ValueError(
            f"{what}={spec!r}: no such checkpoint file (allowed: {allowed})"
        )
    raise ValueError(f"{what}={spec!r}: allowed are {allowed}")


def load_task_checkpoint(spec: str, task_name: str, what: str = "policy") -> dict:
    """Load the checkpoint ``spec`` names and check that it was trained on ``task_name`` (``what``: the setting named in errors)."""
    path = policy_path(spec, task_name, what)
    checkpoint = load_checkpoint(path)
    trained_on = (checkpoint.get("task") or {}).get("name")
    if trained_on != task_name:
        raise CheckpointError(
            f"checkpoint {str(path)!r} was trained on task {trained_on!r}, not on task={task_name!r}: give a "
            f"{task_name} checkpoint, or evaluate it with task={trained_on}"
        )
    return checkpoint


def _make_mpc(task: Any, env: TransformedEnv, options: Any) -> tuple[TransformedEnv, nn.Module, dict]:
    """The NMPC of ``psvrl.controllers.mpc`` with the model of ``task.plant`` (else the env's plant)."""
    from psvrl.controllers.mpc import MPCPolicy
    from psvrl.envs.factory import plant_params

    task = task or {}
    base = env.base_env
    if task.get("name", "qt_servo") != "qt_servo" or not hasattr(base, "substeps"):
        raise ValueError(f"policy='mpc' is a quadruple-tank controller; task {task.get('name')!r} has none")
    if "plant" in task:
        plant = plant_params(task)
    else:  # no task given (a BC expert): the env's plant, its first copy's where copies differ
        plant = base.plant[0] if isinstance(base.plant, (list, tuple)) else base.plant
    policy = MPCPolicy(plant, options, dt=base.dt, substeps=base.substeps, dv_max=base.dv_max, schedule_source=base)
    return env, policy, {"policy": "mpc", "mpc": policy.stats}


def checkpoint_task_overrides(spec: str, task_name: str) -> dict:
    """The task keys a checkpoint fixes (its observation layout), or {} for ``pi`` and ``mpc``."""
    if spec in ("pi", "mpc"):
        return {}
    return {"observation": load_task_checkpoint(spec, task_name)["task"]["observation"]}

