"""Two tanks in series, both levels tracked by both inflows: a declared psvrl servo task.

The plant (Torricelli's law): ``A dh1/dt = q1 - k1 sqrt(h1)``, ``A dh2/dt = q2 + k1 sqrt(h1) -
k2 sqrt(h2)``: tank 1 drains into tank 2, tank 2 drains out; ``A`` = 1 m^2, ``k1`` = 0.1 and
``k2`` = 0.2 m^2.5/s, levels in [0, 2] m, inflows in [0, 0.3] m^3/s. Two inputs, two outputs,
coupled one way (q1 moves both levels). The baseline PI pairs h1 with q1 and h2 with q2, tuned
by the SIMC rules on the plant linearised at 1 m (tank 1: gain 20 m per m^3/s, time constant
20 s; tank 2 from q2: 10 and 10 s; the delay dt / 2).

Importing this module declares the task (``psvrl.tasks.servo``): its env, PI, metrics,
recording, tables, config schema and Hydra node follow from the declaration. psvrl imports it
through the entry point of group ``psvrl.tasks`` in this package's ``pyproject.toml``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from psvrl.tasks.servo import Loop, ServoTask, Tracked, Variable, register_servo_task


@dataclass(frozen=True)
class TwoTanks:
    area: float = 1.0  # m^2, both tanks
    k1: float = 0.1  # m^2.5/s, tank 1's outlet (into tank 2)
    k2: float = 0.2  # m^2.5/s, tank 2's outlet


def step(x: torch.Tensor, u: torch.Tensor, p: TwoTanks, dt: float) -> torch.Tensor:
    """One control step: explicit Euler in 1 s sub-steps (against time constants of 10-20 s)."""
    h1, h2 = x[..., 0], x[..., 1]
    n = max(1, round(dt))
    for _ in range(n):
        out1 = p.k1 * h1.clamp_min(0).sqrt()
        out2 = p.k2 * h2.clamp_min(0).sqrt()
        h1 = (h1 + (u[..., 0] - out1) / p.area * (dt / n)).clamp(0.0, 2.0)
        h2 = (h2 + (u[..., 1] + out1 - out2) / p.area * (dt / n)).clamp(0.0, 2.0)
    return torch.stack([h1, h2], dim=-1)


def steady_state(setpoints: torch.Tensor, p: TwoTanks) -> tuple[torch.Tensor, torch.Tensor]:
    """The levels at their setpoints and the inflows that hold them."""
    q1 = p.k1 * setpoints[..., 0].sqrt()
    q2 = p.k2 * setpoints[..., 1].sqrt() - q1
    return setpoints.clone(), torch.stack([q1, q2], dim=-1)


TWO_TANKS = register_servo_task(
    ServoTask(
        name="two_tanks",
        states=(Variable("h1", "m", 0.0, 2.0, loc=1.0, scale=0.5), Variable("h2", "m", 0.0, 2.0, loc=1.0, scale=0.5)),
        inputs=(
            Variable("q1", "m³/s", 0.0, 0.3, loc=0.1, scale=0.1),
            Variable("q2", "m³/s", 0.0, 0.3, loc=0.1, scale=0.1),
        ),
        outputs=(
            Tracked("h1", 0.5, 1.5, error_scale=0.05, standard=((0, 1.0), (300, 1.3), (600, 0.7), (900, 1.1))),
            Tracked("h2", 0.5, 1.5, error_scale=0.05, standard=((0, 1.0), (450, 1.2), (750, 0.8))),
        ),
        loops=(Loop("h1", "q1", kp=0.2, ti=20.0), Loop("h2", "q2", kp=0.2, ti=10.0)),
        params=TwoTanks,
        step=step,
        steady_state=steady_state,
        du_max=(0.02, 0.02),
        dt=5.0,
        episode_steps=240,  # 20 min
        hold_steps=(40, 80),  # a random setpoint holds 200-400 s
        source="Example plant of examples/external_task (Torricelli's law); not from the thesis.",
    )
)
