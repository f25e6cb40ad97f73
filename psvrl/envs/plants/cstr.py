"""Continuous stirred-tank reactor (CSTR): the exothermic first-order irreversible A -> B with a cooling jacket.

The textbook exothermic CSTR of Seborg, Edgar, Mellichamp & Doyle, *Process Dynamics and
Control* (Wiley), with the parameter values pc-gym's ``cstr`` model and APMonitor's CSTR
benchmark reproduce (the section is not cited here because it was not checked against the
book; the check is the documented steady state C_A = 0.5 mol/L, T = 350 K at T_c = 300 K,
which these values give to 1e-4, ``tests/envs/test_cstr_plant.py``). State
``x = (C_A, T)``: the concentration of A (mol/L) and the reactor temperature (K); the input is
the coolant (jacket) temperature ``T_c`` (K). Time is in minutes. Both carry a leading batch
shape; no TorchRL here.

    dC_A/dt = q/V (C_Af - C_A) - k0 exp(-E/(R T)) C_A
    dT/dt   = q/V (T_f - T) + (-dH_r)/(rho C) k0 exp(-E/(R T)) C_A + UA/(V rho C) (T_c - T)

At ``T_c = 300 K`` the reactor has three steady states: (0.8773 mol/L, 324.5 K) stable,
(0.500, 350.0 K) a saddle, (0.2088, 369.7 K) unstable (checked in
``tests/envs/test_cstr_plant.py``). The low-conversion branch exists up to ``T_c`` of about
303 K; above it the reactor ignites. The actuator range ``[295, 302] K`` (pc-gym's action
range) keeps it on that branch.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict

from psvrl.envs.plants import PlantSpec, register_plant

__all__ = [
    "CSTRParams",
    "derivatives",
    "rk4_step",
    "steady_state_of_concentration",
    "steady_states",
]


@dataclass(frozen=True)
class CSTRParams:
    """Parameters of the CSTR (Seborg et al.'s example; the same as pc-gym's ``cstr``)."""

    q: float = 100.0  # L/min, feed and outlet flow
    V: float = 100.0  # L, reactor volume
    rho: float = 1000.0  # g/L, density of the mixture
    C: float = 0.239  # J/(g K), heat capacity of the mixture
    dH_r: float = -5.0e4  # J/mol, heat of reaction (exothermic: negative)
    E_R: float = 8750.0  # K, activation energy over the gas constant
    k0: float = 7.2e10  # 1/min, pre-exponential factor
    UA: float = 5.0e4  # J/(min K), jacket heat-transfer coefficient times area
    T_f: float = 350.0  # K, feed temperature
    C_Af: float = 1.0  # mol/L, feed concentration of A
    Tc_min: float = 295.0  # K, coolant temperature range lower end (pc-gym's action range)
    Tc_max: float = 302.0  # K, upper end: below the low branch's fold (~303 K), so no ignition

    def __post_init__(self) -> None:
        problems = []
        for name in ("q", "V", "rho", "C", "E_R", "k0", "UA", "T_f", "C_Af", "Tc_min", "Tc_max"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                problems.append(f"{name}={value!r} must be a finite number > 0")
        if not (isinstance(self.dH_r, (int, float)) and math.isfinite(self.dH_r)):
            problems.append(f"dH_r={self.dH_r!r} must be a finite number")
        if not problems and not self.Tc_min < self.Tc_max:
            problems.append(f"coolant range Tc_min={self.Tc_min!r}, Tc_max={self.Tc_max!r}: need Tc_min < Tc_max")
        if problems:
            raise ValueError("invalid CSTR parameters: " + "; ".join(problems))

    def to_tensordict(self, batch_size: tuple[int, ...] | torch.Size = (), dtype=torch.float32) -> TensorDict:
        """Parameters as a TensorDict with one entry per field, expanded to ``batch_size``."""
        values = TensorDict({k: torch.tensor(float(v), dtype=dtype) for k, v in dataclasses.asdict(self).items()}, [])
        return values.expand(torch.Size(batch_size)).clone()


def derivatives(x: torch.Tensor, tc: torch.Tensor, params: TensorDict) -> torch.Tensor:
    """``d(C_A, T)/dt`` in (mol/(L min), K/min).

    Args:
        x: ``[..., 2]`` state ``(C_A mol/L, T K)``.
        tc: ``[..., 1]`` coolant temperature (K).
        params: parameter TensorDict with batch shape ``x.shape[:-1]`` (or broadcastable).
    """
    ca, temp = x[..., 0], x[..., 1]
    flow = params["q"] / params["V"]  # 1/min
    rate = params["k0"] * torch.exp(-params["E_R"] / temp) * ca  # mol/(L min)
    heat = params["rho"] * params["C"]  # J/(L K)
    dca = flow * (params["C_Af"] - ca) - rate
    dtemp = (
        flow * (params["T_f"] - temp)
        + (-params["dH_r"]) / heat * rate
        + params["UA"] / (params["V"] * heat) * (tc[..., 0] - temp)
    )
    return torch.stack([dca, dtemp], dim=-1)


def rk4_step(x: torch.Tensor, tc: torch.Tensor, params: TensorDict, dt: float, substeps: int = 1) -> torch.Tensor:
    """Advance ``x`` by ``dt`` minutes with ``substeps`` classical Runge-Kutta steps, ``tc`` held.

    The concentration is kept non-negative after each sub-step (a fixed-step integrator far
    from the branch could overshoot it; on the low branch it never binds).
    """
    if substeps < 1:
        raise ValueError(f"substeps={substeps!r} must be an integer >= 1")
    h = dt / substeps
    for _ in range(substeps):
        k1 = derivatives(x, tc, params)
        k2 = derivatives(x + k1 * (h / 2), tc, params)
        k3 = derivatives(x + k2 * (h / 2), tc, params)
        k4 = derivatives(x + k3 * h, tc, params)
        x = x + (k1 + 2 * k2 + 2 * k3 + k4) * (h / 6)
        x = torch.stack([x[..., 0].clamp_min(0.0), x[..., 1]], dim=-1)
    return x


def steady_state_of_concentration(ca: torch.Tensor, params: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
    """``(T, T_c)`` (K) of the steady state with concentration ``ca`` (mol/L), in closed form.

    The mass balance gives the rate constant, ``k(T) = q/V (C_Af - C_A) / C_A``, hence ``T``;
    the energy balance then gives the coolant temperature that holds it. ``ca`` must lie
    strictly between 0 and ``C_Af``.
    """
    flow = params["q"] / params["V"]
    k = flow * (params["C_Af"] - ca) / ca
    temp = params["E_R"] / torch.log(params["k0"] / k)
    heat = params["rho"] * params["C"]
    generated = flow * (params["T_f"] - temp) + (-params["dH_r"]) / heat * k * ca  # K/min
    tc = temp - generated * params["V"] * heat / params["UA"]
    return temp, tc


def steady_states(
    tc: float, params: CSTRParams, t_low: float = 250.0, t_high: float = 500.0
) -> list[tuple[float, float]]:
    """Every steady state ``(C_A, T)`` at coolant temperature ``tc`` (K), lowest temperature first.

    The mass balance gives ``C_A(T)``; the roots of the energy balance in ``T`` are bracketed
    on a 0.05 K grid over ``[t_low, t_high]`` and refined by bisection (float64 numpy).
    """
    p = params

    def ca_of(temp: np.ndarray) -> np.ndarray:
        return p.q / p.V * p.C_Af / (p.q / p.V + p.k0 * np.exp(-p.E_R / temp))

    def energy(temp: np.ndarray) -> np.ndarray:
        rate = p.k0 * np.exp(-p.E_R / temp) * ca_of(temp)
        heat = p.rho * p.C
        return p.q / p.V * (p.T_f - temp) + (-p.dH_r) / heat * rate + p.UA / (p.V * heat) * (tc - temp)

    grid = np.arange(t_low, t_high, 0.05)
    values = energy(grid)
    out = []
    for i in np.nonzero(np.sign(values[:-1]) != np.sign(values[1:]))[0]:
        lo, hi = grid[i], grid[i + 1]
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if np.sign(energy(np.array(mid))) == np.sign(energy(np.array(lo))):
                lo = mid
            else:
                hi = mid
        temp = 0.5 * (lo + hi)
        out.append((float(ca_of(np.array(temp))), float(temp)))
    return out


register_plant(PlantSpec("cstr", CSTRParams, derivatives=derivatives, step=rk4_step))
