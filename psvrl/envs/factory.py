"""One factory per task: the plant env plus every transform the task needs.

Nothing here is physics: step counting, flattening named keys into the actor's input,
normalisation and reward sums are TorchRL transforms around the plant env.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import CatTensors, Compose, ObservationNorm, RewardSum, StepCounter, Transform, TransformedEnv

from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams
from psvrl.envs.quadruple_tank import QuadrupleTankEnv
from psvrl.envs.schedules import STANDARD_SCHEDULE, expand_schedule, read_schedule_csv

__all__ = ["OBSERVATIONS", "make_qt_env", "plant_params", "resolve_schedule"]

# Which named keys make up the flat actor input "observation".
OBSERVATIONS: dict[str, list] = {
    "thesis": [("measurement", "h"), ("setpoint", "h")],  # eq 3.12
    "voltages": [("measurement", "h"), ("setpoint", "h"), ("plant", "v")],  # eq 3.12 + v (Markov)
    "voltages_error": [("measurement", "h"), ("setpoint", "h"), ("plant", "v"), ("setpoint", "error")],
    "voltages_integral": [
        ("measurement", "h"),
        ("setpoint", "h"),
        ("plant", "v"),
        ("setpoint", "error"),
        ("setpoint", "error_integral"),
    ],
}


class ErrorIntegral(Transform):
    """Clamped running integral of the tracking error, ``("setpoint", "error_integral")``.

    ``I_{k+1} = clip(I_k + e_{k+1} dt / tau, -limit, limit)``, zero at reset. It gives a
    static policy what a PI's integrator gives the PI: a state that keeps moving until the
    error is zero, so the steady state needs no exact inverse of the plant. The clamp is the
    anti-windup. Units: cm (an error of 1 cm held for ``tau`` seconds adds 1).
    """

    def __init__(self, dt: float, tau: float = 100.0, limit: float = 5.0) -> None:
        super().__init__(in_keys=[("setpoint", "error")], out_keys=[("setpoint", "error_integral")])
        self.dt, self.tau, self.limit = float(dt), float(tau), float(limit)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        previous = tensordict.get(("setpoint", "error_integral"))
        error = next_tensordict["setpoint", "error"]
        next_tensordict.set(
            ("setpoint", "error_integral"), (previous + error * self.dt / self.tau).clamp(-self.limit, self.limit)
        )
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        error = tensordict_reset["setpoint", "error"]
        fresh = torch.zeros_like(error)
        if tensordict is not None and "_reset" in tensordict.keys() and ("setpoint", "error_integral") in tensordict.keys(True):
            keep = ~tensordict["_reset"].reshape(error.shape[:-1]).unsqueeze(-1)
            fresh = torch.where(keep, tensordict["setpoint", "error_integral"], fresh)
        tensordict_reset.set(("setpoint", "error_integral"), fresh)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        error = observation_spec["setpoint", "error"]
        observation_spec["setpoint", "error_integral"] = Bounded(
            -self.limit, self.limit, shape=error.shape, device=error.device
        )
        return observation_spec


class TrackingError(Transform):
    """Writes ``("setpoint", "error") = ("setpoint", "h") - ("measurement", "h")[..., :2]`` (cm)."""

    def __init__(self) -> None:
        super().__init__(in_keys=[("setpoint", "h"), ("measurement", "h")], out_keys=[("setpoint", "error")])

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        error = next_tensordict["setpoint", "h"] - next_tensordict["measurement", "h"][..., :2]
        next_tensordict.set(("setpoint", "error"), error)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        setpoint = observation_spec["setpoint", "h"]
        observation_spec["setpoint", "error"] = Unbounded(shape=setpoint.shape, device=setpoint.device)
        return observation_spec


def _as_dict(cfg: Any) -> dict:
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    if dataclasses.is_dataclass(cfg):
        return dataclasses.asdict(cfg)
    return dict(cfg)


def plant_params(task: Any) -> QuadrupleTankParams:
    """The plant of ``task.plant``, validated (raises ValueError naming the bad value)."""
    return QuadrupleTankParams(**_as_dict(task["plant"] if isinstance(task, Mapping) else task.plant))


def resolve_schedule(spec: str, task: Any, params: QuadrupleTankParams) -> str | torch.Tensor:
    """``"random"``, ``"standard"`` or a CSV path -> what :class:`QuadrupleTankEnv` takes."""
    if spec == "random":
        return "random"
    if spec == "standard":
        rows = STANDARD_SCHEDULE
    else:
        path = Path(spec).expanduser()
        if path.suffix.lower() != ".csv" and not path.exists():
            raise ValueError(f"setpoints={spec!r}: allowed are 'random', 'standard' or the path of a CSV file")
        rows = read_schedule_csv(path, params.to_tensordict())
    return expand_schedule(rows, int(task["episode_steps"]), float(task["dt"]))


def _spread_params(base: QuadrupleTankParams, n: int, spread: float, seed: int) -> list[QuadrupleTankParams]:
    """``n`` plants whose valve ratios, pump gains and outlet holes vary by ±``spread`` (§3.2.3)."""
    gen = torch.Generator().manual_seed(seed + 7919)
    names = ("gamma1", "gamma2", "k1", "k2", "a1", "a2", "a3", "a4")
    factors = 1.0 + spread * (2.0 * torch.rand(n, len(names), generator=gen) - 1.0)
    plants = []
    for row in factors.tolist():
        changes = {name: getattr(base, name) * f for name, f in zip(names, row)}
        changes["gamma1"] = min(max(changes["gamma1"], 0.01), 0.99)
        changes["gamma2"] = min(max(changes["gamma2"], 0.01), 0.99)
        plants.append(base.replace(**changes))
    return plants


def observation_norm(task: Any, params: QuadrupleTankParams) -> tuple[torch.Tensor, torch.Tensor]:
    """Fixed loc/scale from the physical ranges (levels 0..tank height, voltages v_min..v_max)."""
    keys = OBSERVATIONS[task["observation"]]
    loc, scale = [], []
    for key in keys:
        if key[-1] == "v":
            lo, hi = params.v_min, params.v_max
            width = 2
        elif key[-1] in ("error", "error_integral"):
            lo, hi = -params.tank_height / 4, params.tank_height / 4  # +-5 cm -> +-2
            width = 2
        else:
            lo, hi = 0.0, params.tank_height
            width = 4 if key[0] in ("measurement", "plant") else 2
        loc += [(lo + hi) / 2] * width
        scale += [(hi - lo) / 4] * width
    return torch.tensor(loc), torch.tensor(scale)


def make_qt_env(
    task: Any,
    *,
    num_envs: int = 0,
    seed: int = 0,
    setpoints: str | None = None,
    device: str | torch.device = "cpu",
) -> TransformedEnv:
    """The quadruple-tank env of ``task`` with its transforms.

    Args:
        task: a ``QTTaskConfig`` (dataclass, DictConfig or mapping).
        num_envs: env copies batched in the env; 0 gives batch size ``()``.
        seed: seeds the setpoint draws, the noise and the per-copy plant spread.
        setpoints: overrides ``task.setpoints`` (``"random"``, ``"standard"`` or a CSV path).
        device: where the env's tensors live.
    """
    task = _as_dict(task)
    if task["observation"] not in OBSERVATIONS:
        raise ValueError(f"task.observation={task['observation']!r}; allowed: {sorted(OBSERVATIONS)}")
    params = plant_params(task)
    spread = float(task.get("param_spread", 0.0))
    if not 0.0 <= spread < 1.0:
        raise ValueError(f"task.param_spread={spread!r} must lie in [0, 1)")
    batch = (num_envs,) if num_envs else ()
    plants: Any = params
    if spread > 0 and num_envs:
        plants = _spread_params(params, num_envs, spread, seed)
    schedule = resolve_schedule(setpoints or task["setpoints"], task, params)
    env = QuadrupleTankEnv(
        plants,
        batch_size=batch,
        schedule=schedule,
        episode_steps=int(task["episode_steps"]),
        dt=float(task["dt"]),
        substeps=int(task["substeps"]),
        dv_max=float(task["dv_max"]),
        reward_lambda=float(task["reward_lambda"]),
        noise_std=float(task["noise_std"]),
        initial=task["initial"] if schedule == "random" else "nominal",
        seed=seed,
        device=device,
    )
    loc, scale = observation_norm(task, params)
    transforms = Compose(
        StepCounter(max_steps=int(task["episode_steps"])),  # truncation at 2.5 h (§3.4)
        TrackingError(),
        ErrorIntegral(dt=float(task["dt"])),
        CatTensors(in_keys=OBSERVATIONS[task["observation"]], out_key="observation", del_keys=False, sort=False),
        ObservationNorm(loc=loc.to(device), scale=scale.to(device), in_keys=["observation"], standard_normal=True),
        RewardSum(),
    )
    return TransformedEnv(env, transforms)
