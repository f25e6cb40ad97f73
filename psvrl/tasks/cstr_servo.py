"""The CSTR concentration-tracking task ``cstr_servo``, a declared servo task (:mod:`psvrl.tasks.servo`).

The plant is :mod:`psvrl.envs.plants.cstr` (Seborg et al.'s exothermic CSTR). The agent moves
the coolant temperature ``T_c`` (held in the plant's ``[Tc_min, Tc_max]`` = ``[295, 302] K``,
below the low-conversion branch's fold) to make the concentration ``C_A`` follow setpoints in
0.85-0.92 mol/L; a control step of 15 s, two RK4 sub-steps, ``T_c`` held.

Declared here: the states ``C_A`` and ``T``, the input ``T_c``, the tracked ``C_A`` and its
standard schedule, the PI's loop with gains by the SIMC rules from the plant's step response
(:func:`simc_gains`), the error integral's 60 s time constant, and the config schema
:class:`CSTRTaskConfig` (``psvrl/conf/task/cstr_servo.yaml``; :func:`_settings` maps its
scalar fields onto the declared task's settings). The env (keys ``("plant", "x")`` =
``(C_A, T)``, ``("plant", "u")`` = ``T_c``, ``("plant", "y")``, ``("setpoint", "y")``), its
transforms, the reward, ``policy=pi``, the actor's loop, the metrics (MSE and IAE of ``C_A``,
the variance of ``T_c``, the return), the recording and the tables follow from the declaration.
It ships no policy.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict

from psvrl.envs.plants.cstr import CSTRParams, rk4_step, steady_state_of_concentration
from psvrl.tasks.servo import Loop, ServoTask, Tracked, Variable, register_servo_task

__all__ = ["CSTR", "STANDARD_CSTR_SCHEDULE", "CSTRTaskConfig", "make_cstr_env", "simc_gains"]

# The plant's fields as a mutable Hydra schema (task.plant.UA=4.5e4 works); the frozen
# CSTRParams built from it validates the values.
CSTRPlantConfig = dataclasses.make_dataclass(
    "CSTRPlantConfig", [(f.name, float, f.default) for f in dataclasses.fields(CSTRParams)]
)


@dataclass
class CSTRTaskConfig:
    """The CSTR servo task; every key of ``psvrl/conf/task/cstr_servo.yaml``."""

    name: str = "cstr_servo"
    plant: Any = field(default_factory=CSTRPlantConfig)
    episode_steps: int = 240  # 60 min at 15 s
    dt: float = 15.0  # s per control step (0.25 min)
    substeps: int = 2  # RK4 sub-steps per control step
    dtc_max: float = 1.0  # K, largest move of T_c per step (the action bound)
    error_scale: float = 0.01  # mol/L: the reward's error unit
    reward_lambda: float = 0.1  # weight of |dT_c| / dtc_max in the reward
    setpoint_low: float = 0.85  # mol/L, random setpoints' range (low branch)
    setpoint_high: float = 0.92  # mol/L
    hold_min_steps: int = 40  # a random setpoint holds 10-20 min
    hold_max_steps: int = 80
    initial: str = "random"  # nominal (the first setpoint's steady state) | random (a random C_A's)
    setpoints: str = "random"  # random | standard
    eval_setpoints: str = "standard"
    observation: str = "error_integral"  # error_integral | error (without the error integral)


# (time_min, C_A setpoint mol/L), each holding from its time on; starts at the nominal 0.88.
STANDARD_CSTR_SCHEDULE: tuple[tuple[float, float], ...] = ((0.0, 0.88), (10.0, 0.85), (25.0, 0.91), (40.0, 0.87),
                                                           (50.0, 0.90))  # fmt: skip


@functools.cache
def _tensors(plant: CSTRParams) -> TensorDict:
    return plant.to_tensordict()  # float32, as the plant's functions take them


def _step(x: torch.Tensor, u: torch.Tensor, plant: CSTRParams, dt: float, substeps: int) -> torch.Tensor:
    return rk4_step(x, u, _tensors(plant), dt / 60.0, substeps)  # the plant's time is in minutes


def _steady_state(y: torch.Tensor, plant: CSTRParams) -> tuple[torch.Tensor, torch.Tensor]:
    temp, tc = steady_state_of_concentration(y[..., 0], _tensors(plant))
    return torch.stack([y[..., 0], temp], dim=-1), tc.unsqueeze(-1)


@functools.cache
def simc_gains(plant: CSTRParams, ca: float = 0.88, dt: float = 15.0, step_k: float = 0.5) -> tuple[float, float]:
    """PI gains ``(Kc K/(mol/L), Ti s)`` by Skogestad's SIMC rules, from the plant's step response at ``ca``.

    From the steady state of ``ca``, ``T_c`` steps by ``step_k`` K; a first-order fit gives the
    gain ``K`` (settled change of ``C_A`` per K) and ``tau`` (the time to 63 % of it); with the
    delay ``theta = dt/2`` (the sample-and-hold) and ``tau_c = tau / 2``: ``Kc = tau / (K (tau_c
    + theta))``, ``Ti = min(tau, 4 (tau_c + theta))``. ``Kc < 0``: a warmer coolant lowers ``C_A``.
    """
    params = plant.to_tensordict(dtype=torch.float64)
    temp, tc = steady_state_of_concentration(torch.tensor(ca, dtype=torch.float64), params)
    x = torch.stack([torch.tensor(ca, dtype=torch.float64), temp])
    u = (tc + step_k).reshape(1)
    h = 1.0 / 60.0  # min: 1 s steps of the response
    response = [x[0]]
    for _ in range(60 * 30):  # 30 min: settled (tau is about 2 min)
        x = rk4_step(x, u, params, h)
        response.append(x[0])
    change = torch.stack(response) - ca
    gain = float(change[-1]) / step_k
    tau = float((change.abs() >= 0.632 * abs(float(change[-1]))).nonzero()[0, 0]) * h * 60.0  # s
    theta = dt / 2
    tau_c = tau / 2
    return tau / (gain * (tau_c + theta)), min(tau, 4 * (tau_c + theta))


def _settings(task: dict) -> dict:
    """The declared task's settings from :class:`CSTRTaskConfig`'s scalar fields."""
    if not (isinstance(task["substeps"], int) and task["substeps"] >= 1):
        raise ValueError(f"cstr_servo: task.substeps={task['substeps']!r} is not allowed (an integer >= 1)")
    return {**task, "setpoint_low": [task["setpoint_low"]], "setpoint_high": [task["setpoint_high"]],
            "du_max": [task["dtc_max"]], "error_scale": [task["error_scale"]],
            "step_options": {"substeps": task["substeps"]}}  # fmt: skip


_D = CSTRTaskConfig()  # the defaults: the schema is their one source
_C_A = Tracked("c_a", _D.setpoint_low, _D.setpoint_high, _D.error_scale, formats=(".3e", ".4f", ".2e"),
               standard=tuple((60.0 * t, v) for t, v in STANDARD_CSTR_SCHEDULE))  # fmt: skip
CSTR = register_servo_task(
    ServoTask(
        name="cstr_servo",
        states=(
            Variable("c_a", "mol/L", 0.0, "C_Af", scale=0.05, label="C_A"),
            Variable("T", "K", -math.inf, math.inf, loc=323.0, scale=10.0),  # the low branch: about 317-329 K
        ),
        inputs=(Variable("tc", "K", "Tc_min", "Tc_max", label="T_c", var_format=".4f"),),
        outputs=(_C_A,),
        loops=(Loop("c_a", "tc", note="Kc={kp:.2f} K L/mol, Ti={ti:.1f} s"),),
        gains=lambda plant, dt: (simc_gains(plant, dt=dt),),
        params=CSTRParams,
        step=_step,
        steady_state=_steady_state,
        du_max=(_D.dtc_max,),
        dt=_D.dt,
        episode_steps=_D.episode_steps,
        hold_steps=(_D.hold_min_steps, _D.hold_max_steps),
        reward_lambda=_D.reward_lambda,
        initial=_D.initial,
        integral_tau=60.0,  # s: an error held for a minute adds itself to the integral
        schema=CSTRTaskConfig,
        settings=_settings,
        option_names=(("du_max", "dtc_max"),),
        source="Seborg et al.'s exothermic CSTR (psvrl.envs.plants.cstr); not from the thesis.",
    )
)
make_cstr_env = CSTR.make_env  # make_cstr_env(task, num_envs=0, seed=0, setpoints=None)
