"""One factory per task: the plant env plus every transform the task needs.

Nothing here is physics: step counting, flattening named keys into the actor's input,
normalisation and reward sums are TorchRL transforms around the plant env (the generic ones
in :mod:`psvrl.envs.transforms`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import CatTensors, Compose, ObservationNorm, RewardSum, StepCounter, Transform, TransformedEnv

from psvrl.config import MPCConfig, as_dict, check_choice, check_spread
from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams, derivatives_from_coefficients, plant_coefficients
from psvrl.envs.quadruple_tank import QuadrupleTankEnv
from psvrl.envs.schedules import STANDARD_SCHEDULE, expand_schedule, read_schedule_csv
from psvrl.envs.transforms import (  # the tracking terms live with the other generic transforms
    ErrorIntegral,
    LimitCost,
    PreviousError,
    SchedulePreview,
    SquaredErrorReward,
    TrackingError,
    kept_on_partial_reset,
)
from psvrl.tasks import controller_plant

__all__ = [
    "CRITIC_OBSERVATIONS",
    "OBSERVATIONS",
    "PREVIEW_STEPS",
    "QT_REWARD_KEYS",
    "QT_TRACKING",
    "REWARDS",
    "DisturbanceEstimate",
    "ErrorIntegral",
    "PreviousError",
    "SchedulePreview",
    "SquaredErrorReward",
    "TrackingError",
    "make_qt_env",
    "plant_params",
    "resolve_schedule",
]

PREVIEW_STEPS = (6, 24, 60, 120, 240)  # the critic's setpoint preview: 30 s .. 20 min ahead (5 s steps)
# The quadruple tank's tracking keys: the two bottom levels' setpoints against the first two of the
# four measured levels (cm, eq 3.12); the squared reward reads the plant's true levels as eq 3.18 does.
QT_TRACKING = {"setpoint_key": ("setpoint", "h"), "measured_key": ("measurement", "h"), "components": 2}
QT_REWARD_KEYS = {"setpoint_key": ("setpoint", "h"), "measured_key": ("plant", "h"), "components": 2}


class DisturbanceEstimate(Transform):
    """``("estimate", "disturbance")``: the offset-free MPC's constant-disturbance estimate (cm).

    The observer of ``mpc.estimator=offset_free`` (:mod:`psvrl.controllers.mpc`) as an
    observation: with the model's one-step prediction ``p = clip(F(h_prev, v) + w)`` (the env's
    Euler integrator of eqs 3.8-3.11 with the *model's* plant, ``w`` added before the last
    clip), ``w <- w + gain (h - p)`` after every step, zero at reset. On the model's own plant it
    stays 0; on another (a process shift, a copy's spread) it settles where the model predicts
    the measured levels, which is what lets the MPC hold a setpoint without offset. A policy that
    reads it (``task.observation=voltages_integral_disturbance``) can imitate the MPC's response
    to a plant that is not its model; the MPC's own model differs from this one only by its
    rounded clip and square root (<= 5e-4 cm a step).
    """

    KEY = ("estimate", "disturbance")

    def __init__(self, params: TensorDictBase, dt: float, substeps: int = 1, gain: float = 0.1) -> None:
        super().__init__(in_keys=[("measurement", "h"), ("plant", "v")], out_keys=[self.KEY])
        self.coeffs = plant_coefficients(params)
        self.dt, self.substeps, self.gain = float(dt), int(substeps), float(gain)

    def predict(self, h: torch.Tensor, v: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """The model's levels after one sample from ``h`` under ``v``, plus ``w`` before the last clip."""
        c, h_dt = self.coeffs, self.dt / self.substeps
        for i in range(self.substeps):
            h = h + derivatives_from_coefficients(h, v, c) * h_dt
            if i == self.substeps - 1:
                h = h + w
            h = torch.clamp(h, c.empty, c.height)
        return h

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        w = tensordict.get(self.KEY)
        h_prev, h = tensordict["measurement", "h"], next_tensordict["measurement", "h"]
        predicted = self.predict(h_prev, next_tensordict["plant", "v"], w)
        next_tensordict.set(self.KEY, w + self.gain * (h - predicted))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        fresh = torch.zeros_like(tensordict_reset["measurement", "h"])
        tensordict_reset.set(self.KEY, kept_on_partial_reset(tensordict, self.KEY, fresh))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        h = observation_spec["measurement", "h"]
        observation_spec[self.KEY] = Unbounded(shape=h.shape, device=h.device)
        return observation_spec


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
    # + the offset-free MPC's disturbance estimate (DisturbanceEstimate, on the controller's model: task.model_plant)
    "voltages_integral_disturbance": [
        ("measurement", "h"),
        ("setpoint", "h"),
        ("plant", "v"),
        ("setpoint", "error"),
        ("setpoint", "error_integral"),
        ("estimate", "disturbance"),
    ],
}
DISTURBANCE_SCALE = (
    0.05  # cm a step: the estimate's scale in the observation (about 0.04-0.07 under the held-out shift)
)


# What the critic sees (``task.critic_observation``): the actor's observation, or that plus
# a preview of the setpoint schedule (an asymmetric critic, see docs/design.md).
CRITIC_OBSERVATIONS = ("actor", "preview")
REWARDS = ("thesis", "squared")


def plant_params(task: Any) -> QuadrupleTankParams:
    """The plant of ``task.plant``, validated (raises ValueError naming the bad value)."""
    return QuadrupleTankParams(**as_dict(task["plant"] if isinstance(task, Mapping) else task.plant))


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


# cm: the plant clips a level to its tank's height exactly; within 10 µm of it counts as at the brim
QT_BRIM_TOLERANCE = 1e-3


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
        elif key[-1] == "disturbance":
            loc += [0.0] * 4
            scale += [DISTURBANCE_SCALE] * 4
            continue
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
    task: Any, *, num_envs: int = 0, seed: int = 0, setpoints: str | None = None, device: str | torch.device = "cpu"
) -> TransformedEnv:
    """The quadruple-tank env of ``task`` (a ``QTTaskConfig``, DictConfig or mapping) with its transforms.

    The arguments are those of every task's env factory (:attr:`psvrl.tasks.TaskSpec.make_env`);
    ``seed`` seeds the setpoint draws, the measurement noise and the per-copy plant spread,
    ``setpoints`` is ``"random"``, ``"standard"`` or a CSV path.
    """
    task = as_dict(task)
    check_choice(task, "observation", OBSERVATIONS)
    check_choice(task, "initial", ("nominal", "random"))  # checked on every schedule, not only where it is used
    params = plant_params(task)
    spread = check_spread(task)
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
    # the controller's own model (task.model_plant over task.plant; a checkpoint's once loaded):
    # what the policy's inputs are computed with, apart from the plant the env steps
    try:
        model = plant_params({"plant": controller_plant(task)})
    except ValueError as exc:  # a value given deliberately (task.model_plant.KEY=X): name the node
        raise ValueError(f"task.model_plant (the controller's own model): {exc}") from None
    loc, scale = observation_norm(task, model)
    critic_obs = task.get("critic_observation", "actor")
    if critic_obs not in CRITIC_OBSERVATIONS:
        raise ValueError(f"task.critic_observation={critic_obs!r}; allowed: {list(CRITIC_OBSERVATIONS)}")
    extra = []  # reward shaping and the critic's privileged input, when configured
    if critic_obs == "preview":
        height = model.tank_height
        extra += [
            SchedulePreview(loc=height / 2, scale=height / 4, steps=PREVIEW_STEPS, width=2),
            CatTensors(
                in_keys=["observation", ("critic", "preview")], out_key="critic_observation", del_keys=False, sort=False
            ),
        ]
    observer = []  # the disturbance estimate, on the controller's model (not the env's plant)
    if ("estimate", "disturbance") in OBSERVATIONS[task["observation"]]:
        # the gain of the MPC's default estimator: what the policy sees is the default MPC's estimate
        gain = MPCConfig().estimator_gain
        observer.append(
            DisturbanceEstimate(model.to_tensordict(), dt=float(task["dt"]), substeps=int(task["substeps"]), gain=gain)
        )
    reward = task.get("reward", "thesis")
    if reward not in REWARDS:
        raise ValueError(f"task.reward={reward!r}; allowed: {list(REWARDS)}")
    if reward == "squared":
        extra.insert(0, SquaredErrorReward(float(task["reward_lambda"]), float(task["dv_max"]), **QT_REWARD_KEYS))
    transforms = Compose(
        StepCounter(max_steps=int(task["episode_steps"])),  # truncation at 2.5 h (§3.4)
        TrackingError(**QT_TRACKING),
        ErrorIntegral(dt=float(task["dt"])),
        PreviousError(),
        *observer,
        CatTensors(in_keys=OBSERVATIONS[task["observation"]], out_key="observation", del_keys=False, sort=False),
        ObservationNorm(loc=loc.to(device), scale=scale.to(device), in_keys=["observation"], standard_normal=True),
        *extra,
        # the cost vector (TaskSpec.costs, qt_servo: overflow): hours of the steps with a tank at its
        # brim, where the plant clips the level (the water spills); the plant's own height
        LimitCost(("plant", "h"), params.tank_height - QT_BRIM_TOLERANCE, step_hours=float(task["dt"]) / 3600.0),
        RewardSum(),
    )
    return TransformedEnv(env, transforms)
