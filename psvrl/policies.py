"""Build any policy the entry points accept: ``pretrained``, a baseline of the task (``pi``, ``mpc``) or a checkpoint path.

The baselines and the actor's task-specific arguments are the task's (:class:`psvrl.tasks.TaskSpec`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import TransformedEnv

from psvrl.checkpoint import (
    DEFAULT_GROUP,
    CheckpointError,
    checkpoint_groups,
    group_entry,
    load_checkpoint,
    load_weights,
)
from psvrl.config import ModelConfig
from psvrl.groups import compose_policy, rekey_actor, task_groups
from psvrl.modules import make_actor
from psvrl.tasks import TASKS, TaskSpec, explicit_fields, get_task, task_of_env

__all__ = [
    "actor_from_checkpoint",
    "checkpoint_task_overrides",
    "collect_expert",
    "controller_model",
    "group_actor_from_checkpoint",
    "load_task_checkpoint",
    "make_policy",
    "policy_from_checkpoint",
    "policy_path",
    "pretrained_path",
]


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
    task_spec = get_task(checkpoint["task"]["name"])
    actor = make_actor(model, obs_dim, env.action_spec_unbatched, **task_spec.actor_kwargs(env))
    load_weights(actor, group_entry(checkpoint)["actor"], "the checkpoint's actor")  # either layout
    return actor.eval()


def policy_from_checkpoint(checkpoint: dict, env: TransformedEnv) -> nn.Module:
    """The acting policy of ``checkpoint`` on ``env``: every agent group of its task, each actor
    with its stored weights, the groups a controller runs by their controller.

    A single-agent task's policy is :func:`actor_from_checkpoint`'s actor itself (as before
    agent groups); with several groups, their modules one after the other
    (:func:`psvrl.groups.compose_policy`).
    """
    task_spec = get_task(checkpoint["task"]["name"])
    groups = task_groups(task_spec.name, env)
    if len(groups) == 1 and groups[0].controller is None:
        return actor_from_checkpoint(checkpoint, env)
    acting = []
    for group in groups:
        if group.controller is not None:
            acting.append(group.controller(env))
            continue
        acting.append(_group_actor(checkpoint, group, env, task_spec))
    return compose_policy(acting).eval()


def _group_actor(checkpoint: dict, group: Any, env: TransformedEnv, task_spec: TaskSpec) -> nn.Module:
    entries = checkpoint_groups(checkpoint)
    if group.name not in entries:
        raise CheckpointError(f"the checkpoint holds no agent group {group.name!r}; it has {sorted(entries)}")
    obs_dim = env.observation_spec[group.observation_key].shape[-1]
    if int(entries[group.name].get("obs_dim", obs_dim)) != obs_dim:
        raise CheckpointError(
            f"agent group {group.name!r} was trained with a {entries[group.name]['obs_dim']}-value "
            f"observation, the env gives {obs_dim}"
        )
    actor = rekey_actor(
        group.build_actor(ModelConfig(**checkpoint["model"]), env, obs_dim, task_spec.actor_kwargs), group
    )
    load_weights(actor, entries[group.name]["actor"], f"the checkpoint's agent group {group.name!r}")
    return actor.eval()


def group_actor_from_checkpoint(checkpoint: dict, group_name: str, env: TransformedEnv) -> nn.Module:
    """One agent group's actor of ``checkpoint`` on ``env`` (an env of the checkpoint's task
    whose groups include ``group_name``), with its stored weights: a group loaded alone, e.g.
    the interface or the sanding agent under the PSV's supervisor (:mod:`psvrl.tasks.psv_hierarchy`)."""
    task_spec = get_task(checkpoint["task"]["name"])
    groups = {g.name: g for g in task_groups(task_spec.name, env)}
    if group_name not in groups:
        raise CheckpointError(f"the env has no agent group {group_name!r} (its groups: {sorted(groups)})")
    group = groups[group_name]
    if len(groups) == 1 and group_name == DEFAULT_GROUP and group.controller is None:
        return actor_from_checkpoint(checkpoint, env)
    return _group_actor(checkpoint, group, env, task_spec)


def make_policy(spec: str, task: Any, env: TransformedEnv, mpc: Any = None) -> tuple[TransformedEnv, nn.Module, dict]:
    """``(env, policy, info)`` for ``spec`` = ``pretrained`` | a baseline of the task | PATH of a checkpoint.

    The baselines are the task's (``TaskSpec.baselines``: ``pi`` for every task so far, ``mpc``
    for the quadruple tank). For a checkpoint, ``task.observation`` is taken from the
    checkpoint, so a policy is always fed the observation it was trained on; the caller
    builds ``env`` for it. ``task`` without a ``name`` (a BC expert's env) is looked up by
    its env's class. ``mpc`` holds the baseline options of the root configs (their ``mpc``
    node, :class:`psvrl.config.MPCConfig`, which only the MPC reads); the MPC's
    ``info["mpc"]`` is its live solver stats.
    """
    task = dict(task or {})
    task_spec = get_task(task["name"]) if "name" in task else task_of_env(env)
    name, arg = _baseline_arg(task_spec, spec)
    if arg is not None:  # a baseline with an argument, e.g. psv_hierarchy's fixed:X
        return task_spec.baselines[name](task, env, {"arg": arg})
    if _is_baseline(task_spec, spec):
        return task_spec.baselines[spec](task, env, mpc)
    checkpoint = load_task_checkpoint(spec, task_spec.name)
    return env, policy_from_checkpoint(checkpoint, env), {"policy": str(spec), "frames": checkpoint.get("frames")}


def _baseline_arg(task_spec: TaskSpec, spec: str) -> tuple[str, str | None]:
    """``("fixed", "25.5")`` for ``spec="fixed:25.5"`` where ``fixed`` is a baseline of the task
    (a baseline's argument after a colon); ``(spec, None)`` otherwise."""
    name, sep, arg = str(spec).partition(":")
    if sep and name in task_spec.baselines and not Path(spec).exists():
        return name, arg
    return spec, None


def _is_baseline(task_spec: TaskSpec, spec: str) -> bool:
    """Whether ``spec`` is a baseline of the task; another task's baseline raises, naming this task's."""
    if spec in task_spec.baselines or _baseline_arg(task_spec, spec)[1] is not None:
        return True
    if any(spec in t.baselines for t in TASKS.values()):
        task_spec.baseline(spec)  # raises
    return False


@torch.no_grad()
def collect_expert(make_env: Callable[..., Any], expert: str, num_envs: int, steps: int, seed: int) -> TensorDictBase:
    """Roll the expert ``expert`` (a baseline of the task, e.g. ``pi``) out on ``num_envs`` random
    schedules for ``steps`` steps each: the data of the BC warm start (``algo.bc_expert``)."""
    env = make_env(num_envs=num_envs, seed=seed, setpoints="random")
    env, policy, _ = make_policy(expert, {}, env)
    rollout = env.rollout(steps, policy, break_when_any_done=False)
    # every key of the steps (the actor's inputs are the task's: its observation, an actuator's state)
    return rollout.exclude("next").reshape(-1)


def policy_path(spec: str, task_name: str, what: str = "policy") -> Path:
    """The checkpoint file ``spec`` names (``pretrained``: the task's shipped policy); errors say what is wrong."""
    if spec == "pretrained":
        return pretrained_path(task_name)
    names = ["pretrained", *(get_task(task_name).baselines if what == "policy" else ())]
    allowed = ", ".join(repr(name) for name in names) + " or the path of a checkpoint file"
    path = Path(spec)
    if path.exists():
        if path.is_dir():
            raise ValueError(f"{what}={spec!r} is a directory; give a checkpoint file in it (best.pt or last.pt)")
        return path
    if path.suffix or len(path.parts) > 1:  # meant as a file
        raise ValueError(f"{what}={spec!r}: no such checkpoint file (allowed: {allowed})")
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


def checkpoint_task_overrides(spec: str, task_name: str, task: Mapping | None = None) -> dict:
    """The task keys a checkpoint fixes, or {} for a baseline of the task: the task's
    ``TaskSpec.checkpoint_keys`` (its observation layout, ...), where its agent groups are
    not the single default one the task's ``TaskSpec.group_keys`` (which decide the groups,
    e.g. the PSV's ``density_control``), and the controller's own model it was trained with
    (``TaskSpec.controller_model``: ``qt_servo``'s ``model_plant``, its plant where a checkpoint
    predates the key), each field of it under the field ``task`` (the user's config) sets
    explicitly: ``task.plant.*`` moves the plant, not what the policy's inputs are computed with."""
    task_spec = get_task(task_name)
    if _is_baseline(task_spec, spec):
        return {}
    checkpoint = load_task_checkpoint(spec, task_name)
    saved = checkpoint["task"]
    overrides = {key: saved[key] for key in task_spec.checkpoint_keys if key in saved}
    if sorted(checkpoint_groups(checkpoint)) != [DEFAULT_GROUP]:
        overrides.update({key: saved[key] for key in task_spec.group_keys if key in saved})
    overrides.update(controller_model(task_spec, task or {}, saved))
    return overrides


def controller_model(task_spec: TaskSpec, task: Mapping, saved: Mapping | None = None) -> dict:
    """The task keys of the controller's own model (``TaskSpec.controller_model``), resolved:
    those of ``saved`` (a checkpoint's task: the model its policy was trained with), else of
    ``task``, each field under the one ``task`` sets explicitly; {} where the task has none."""
    if task_spec.controller_model is None:
        return {}
    resolved = task_spec.controller_model(saved if saved is not None else task)
    return {key: {**model, **explicit_fields(task.get(key))} for key, model in resolved.items()}
