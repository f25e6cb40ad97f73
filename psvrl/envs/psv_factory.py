"""The PSV interface-level task (thesis §4.3.5): its config schema and its env factory.

:func:`make_psv_env` builds :class:`~psvrl.envs.psv.PSVInterfaceEnv` and the transforms the
task needs (step counting with truncation at the episode length, the flat actor input, a
fixed normalisation, reward sums), as :func:`psvrl.envs.factory.make_qt_env` does for the
quadruple tank. The task's typed schema is
:class:`psvrl.tasks.psv_interface_schema.PSVTaskConfig`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import CatTensors, Compose, ObservationNorm, RewardSum, StepCounter, TransformedEnv

from psvrl.envs.plants.psv import PSVParams
from psvrl.envs.psv import PSV_STANDARD_SCHEDULE, SPREAD_FIELDS, PSVInterfaceEnv, read_level_schedule_csv
from psvrl.tasks.psv_interface_schema import PSVTaskConfig

__all__ = [
    "PSV_CRITIC_OBSERVATIONS",
    "PSV_OBSERVATIONS",
    "make_psv_env",
    "psv_observation_norm",
    "psv_plant_params",
    "psv_spread_params",
]

# Which named keys make up the flat actor input "observation".
PSV_OBSERVATIONS: dict[str, list] = {
    "thesis": [("measurement", "interface"), ("setpoint", "interface")],  # eq 4.29
    # eq 4.29 + the held F_m and the last hour's interface change: the interface integrates
    # F_m and the action moves F_m, so without them the next level is not a function of the
    # observation and the action (docs/psv_model.md, "The interface-level env").
    "markov": [
        ("measurement", "interface"),
        ("setpoint", "interface"),
        ("plant", "F_m"),
        ("measurement", "interface_change"),
    ],
}
# The critic's input: the actor's, or eq 4.34's [dI] alone (written as "critic_observation").
PSV_CRITIC_OBSERVATIONS: dict[str, list | None] = {
    "actor": None,
    "thesis": [("setpoint", "interface_error")],  # eq 4.34-4.35
}


def _as_dict(cfg: Any) -> dict:
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    if dataclasses.is_dataclass(cfg):
        return dataclasses.asdict(cfg)
    return dict(cfg)


def psv_plant_params(task: Mapping) -> PSVParams:
    """The plant of ``task["plant"]`` (all or some PSVParams fields), validated by PSVParams."""
    plant = task.get("plant") or {}
    plant = _as_dict(plant) if not isinstance(plant, Mapping) else dict(plant)
    known = {f.name for f in dataclasses.fields(PSVParams)}
    unknown = sorted(set(plant) - known)
    if unknown:
        raise ValueError(f"task.plant: unknown PSVParams field(s) {unknown}")
    return PSVParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in plant.items()})


def psv_spread_params(base: PSVParams, n: int, spread: float, seed: int) -> list[PSVParams]:
    """``n`` plants whose settling parameters (:data:`~psvrl.envs.psv.SPREAD_FIELDS`: each
    particle diameter and the viscosity) are ``base``'s times ``1 + spread U(-1, 1)``,
    independently, from a generator of their own (``seed``)."""
    gen = torch.Generator().manual_seed(int(seed) + 7919)
    plants = []
    for _ in range(n):
        changes = {}
        for name in SPREAD_FIELDS:
            value = getattr(base, name)
            if isinstance(value, tuple):
                f = 1.0 + spread * (2.0 * torch.rand(len(value), generator=gen, dtype=torch.float64) - 1.0)
                changes[name] = tuple(v * float(x) for v, x in zip(value, f))
            else:
                changes[name] = value * (1.0 + spread * (2.0 * float(torch.rand((), generator=gen, dtype=torch.float64)) - 1.0))
        plants.append(base.replace(**changes))
    return plants


def _resolve_setpoints(spec: str) -> str | tuple:
    if spec in ("random", "constant"):
        return spec
    if spec == "standard":
        return PSV_STANDARD_SCHEDULE
    path = Path(spec).expanduser()
    if path.suffix.lower() != ".csv" and not path.exists():
        raise ValueError(f"setpoints={spec!r}: allowed are 'random', 'constant', 'standard' or the path of a CSV file")
    return tuple(read_level_schedule_csv(path))


def psv_observation_norm(keys: list, task: Mapping, nominal_middlings_flow: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Fixed loc/scale from the physical ranges: the setpoint range and the eq 4.33 F_m range map to ±2."""
    low, high = float(task["setpoint_low"]), float(task["setpoint_high"])
    half = (high - low) / 4
    loc, scale = [], []
    for key in keys:
        if key == ("plant", "F_m"):
            bound = float(task["middlings_bound"])  # eq 4.33
            loc.append(nominal_middlings_flow)
            scale.append(2 * bound * nominal_middlings_flow / 4)
        elif key[-1] in ("interface_change", "interface_error"):
            loc.append(0.0)
            scale.append(half)  # a quarter of the range -> 1
        else:
            loc.append((low + high) / 2)
            scale.append(half)
    return torch.tensor(loc), torch.tensor(scale)


def make_psv_env(
    task: Any,
    *,
    num_envs: int = 0,
    seed: int = 0,
    setpoints: str | None = None,
    device: str | torch.device = "cpu",
) -> TransformedEnv:
    """The PSV interface-level env of ``task`` with its transforms.

    Args:
        task: a :class:`PSVTaskConfig` (dataclass, DictConfig or mapping).
        num_envs: env copies batched in the env; 0 gives batch size ``()``.
        seed: seeds setpoint draws, random starts and ore noise.
        setpoints: overrides ``task.setpoints``.
        device: where the env's tensors live.

    Example:
        >>> env = make_psv_env(PSVTaskConfig(episode_hours=10), num_envs=2)
        >>> env.rollout(3)["next", "observation"].shape
        torch.Size([2, 3, 4])
    """
    task = {**_as_dict(PSVTaskConfig()), **_as_dict(task)}
    if task["observation"] not in PSV_OBSERVATIONS:
        raise ValueError(f"task.observation={task['observation']!r}; allowed: {sorted(PSV_OBSERVATIONS)}")
    if task["critic_observation"] not in PSV_CRITIC_OBSERVATIONS:
        allowed = sorted(PSV_CRITIC_OBSERVATIONS)
        raise ValueError(f"task.critic_observation={task['critic_observation']!r}; allowed: {allowed}")
    params = psv_plant_params(task)
    spread = float(task["param_spread"])
    if not 0.0 <= spread < 1.0:
        raise ValueError(f"task.param_spread={spread!r} must lie in [0, 1)")
    copies = psv_spread_params(params, num_envs, spread, seed) if spread > 0 and num_envs else None
    env = PSVInterfaceEnv(
        params,
        batch_size=(num_envs,) if num_envs else (),
        episode_hours=int(task["episode_hours"]),
        steps_per_hour=int(task["steps_per_hour"]),
        substeps=int(task["substeps"]),
        schedule=_resolve_setpoints(setpoints or task["setpoints"]),
        setpoint_period_hours=int(task["setpoint_period_hours"]),
        setpoint_range=(float(task["setpoint_low"]), float(task["setpoint_high"])),
        setpoint_move_max=None if task["setpoint_move_max"] is None else float(task["setpoint_move_max"]),
        initial=task["initial"],
        ore=task["ore"],
        ore_noise=float(task["ore_noise"]),
        ore_hold=task["ore_hold"],
        density_control=task["density_control"],
        density_setpoint=float(task["density_setpoint"]),
        action_scale=float(task["action_scale"]),
        middlings_bound=float(task["middlings_bound"]),
        reward_lambda=float(task["reward_lambda"]),
        seed=seed,
        device=device,
        plant_copies=copies,
    )
    keys = PSV_OBSERVATIONS[task["observation"]]
    loc, scale = psv_observation_norm(keys, task, env.nominal_middlings_flow)
    transforms = [
        StepCounter(max_steps=int(task["episode_hours"])),  # truncation at 4000 h (§4.4.2)
        CatTensors(in_keys=keys, out_key="observation", del_keys=False, sort=False),
        ObservationNorm(loc=loc.to(device), scale=scale.to(device), in_keys=["observation"], standard_normal=True),
    ]
    critic_keys = PSV_CRITIC_OBSERVATIONS[task["critic_observation"]]
    if critic_keys is not None:
        c_loc, c_scale = psv_observation_norm(critic_keys, task, env.nominal_middlings_flow)
        transforms += [
            CatTensors(in_keys=critic_keys, out_key="critic_observation", del_keys=False, sort=False),
            ObservationNorm(
                loc=c_loc.to(device), scale=c_scale.to(device), in_keys=["critic_observation"], standard_normal=True
            ),
        ]
    transforms.append(RewardSum())
    return TransformedEnv(env, Compose(*transforms))
