"""Quadruple-tank plant: eqs 3.8-3.11 of the thesis as a pure batched torch function.

The plant knows nothing of TorchRL. State is the four tank levels ``h = (h1, h2, h3, h4)``
in cm, inputs are the two pump voltages ``v = (v1, v2)`` in V; both carry a leading batch
shape. Parameters live in a frozen dataclass with units (Table 3.1) that turns into a
per-batch-element :class:`~tensordict.TensorDict`, so each env copy may carry its own plant.

Deviations from the thesis (see ``docs/qt_model.md``):

* Table 3.1's listed h3 = 6.6 cm and h4 = 9.57 cm are not an equilibrium of its own
  parameters; the steady state is computed from the parameters instead
  (:func:`steady_state_levels`), giving about (10.5, 15.9, 4.6, 6.5) cm at 3.15 V.
* The tank height (20 cm) and the pump range (0-6 V) are not in the thesis: the height is
  that of Johansson's laboratory process (ref. [32] of the thesis), the pump range is ours.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDict

from psvrl.envs.plants import PlantSpec, register_plant

__all__ = [
    "PlantCoefficients",
    "QuadrupleTankParams",
    "derivatives",
    "derivatives_from_coefficients",
    "euler_step",
    "euler_step_from_coefficients",
    "plant_coefficients",
    "steady_state_levels",
    "steady_state_voltages",
]


@dataclass(frozen=True)
class QuadrupleTankParams:
    """Physical parameters of the quadruple-tank process (Table 3.1 unless noted).

    The defaults are the thesis's non-minimum-phase setting (gamma1 + gamma2 = 0.7 < 1).
    Pass ``gamma1=0.7, gamma2=0.6`` (Johansson's P- operating point) for a minimum-phase
    plant.
    """

    A1: float = 28.0  # cm^2, tank 1 cross-section (Table 3.1)
    A2: float = 32.0  # cm^2, tank 2 cross-section (Table 3.1)
    A3: float = 28.0  # cm^2, tank 3 cross-section (Table 3.1)
    A4: float = 32.0  # cm^2, tank 4 cross-section (Table 3.1)
    a1: float = 0.071  # cm^2, outlet hole of tank 1 (Table 3.1)
    a2: float = 0.057  # cm^2, outlet hole of tank 2 (Table 3.1)
    a3: float = 0.071  # cm^2, outlet hole of tank 3 (Table 3.1)
    a4: float = 0.057  # cm^2, outlet hole of tank 4 (Table 3.1)
    k1: float = 3.14  # cm^3/(V s), pump 1 gain (Table 3.1)
    k2: float = 3.29  # cm^3/(V s), pump 2 gain (Table 3.1)
    gamma1: float = 0.35  # -, share of pump 1 flow to tank 1 (Table 3.1)
    gamma2: float = 0.35  # -, share of pump 2 flow to tank 2 (Table 3.1)
    g: float = 981.0  # cm/s^2, gravity (Table 3.1 prints the unit as cm^2/s^2)
    tank_height: float = 20.0  # cm, Johansson's laboratory tanks (thesis ref. [32])
    v_min: float = 0.0  # V, pump range lower end (our choice; the thesis gives none)
    v_max: float = 6.0  # V, pump range upper end (our choice: about twice v0 = 3.15 V)

    def __post_init__(self) -> None:
        problems = []
        for name in ("A1", "A2", "A3", "A4", "a1", "a2", "a3", "a4", "k1", "k2", "g", "tank_height"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                problems.append(f"{name}={value!r} must be a finite number > 0")
        for name in ("gamma1", "gamma2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 < value < 1.0):
                problems.append(f"{name}={value!r} must lie strictly between 0 and 1")
        for big, small in (("A1", "a1"), ("A2", "a2"), ("A3", "a3"), ("A4", "a4")):
            if not problems and getattr(self, small) >= getattr(self, big):
                problems.append(
                    f"{small}={getattr(self, small)!r} must be smaller than {big}={getattr(self, big)!r}"
                    " (an outlet hole larger than its tank)"
                )
        if not (
            isinstance(self.v_min, (int, float))
            and isinstance(self.v_max, (int, float))
            and 0.0 <= self.v_min < self.v_max
        ):
            problems.append(f"pump range v_min={self.v_min!r}, v_max={self.v_max!r}: need 0 <= v_min < v_max")
        if problems:
            raise ValueError("invalid quadruple-tank parameters: " + "; ".join(problems))

    @property
    def minimum_phase(self) -> bool:
        """True where gamma1 + gamma2 > 1 (Johansson 2000): one input mostly feeds its own level."""
        return self.gamma1 + self.gamma2 > 1.0

    def replace(self, **changes: float) -> QuadrupleTankParams:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_tensordict(self, batch_size: tuple[int, ...] | torch.Size = (), dtype=torch.float32) -> TensorDict:
        """Parameters as a TensorDict with one entry per field, expanded to ``batch_size``."""
        shape = torch.Size(batch_size)
        return TensorDict(
            {f.name: torch.full(shape, float(getattr(self, f.name)), dtype=dtype) for f in dataclasses.fields(self)},
            batch_size=shape,
        )


def _stack_params(params: TensorDict, *names: str) -> torch.Tensor:
    return torch.stack([params[n] for n in names], dim=-1)


class PlantCoefficients(NamedTuple):
    """The per-copy constants of eqs 3.8-3.11, gathered once from a parameter TensorDict.

    :func:`derivatives` and :func:`euler_step` read eight parameters by name and stack them
    on every call; an env that steps the same plants millions of times builds these once
    (:func:`plant_coefficients`) and calls the ``*_from_coefficients`` variants, which give
    bit-identical results. Every field has the parameters' batch shape plus a last dimension
    of 4 (one column per tank, already expanded: torch's CPU kernels are several times
    slower when they broadcast a ``[..., 1]`` operand).
    """

    two_g: torch.Tensor  # cm/s^2, 2 g of Torricelli's law
    hole: torch.Tensor  # cm^2, outlet holes a1..a4
    area: torch.Tensor  # cm^2, cross-sections A1..A4
    pump_gain: torch.Tensor  # cm^3/(V s): gamma1 k1, gamma2 k2, (1-gamma2) k2, (1-gamma1) k1
    pump_of_tank: torch.Tensor  # int64 [4]: the pump that feeds each tank, (v1, v2, v2, v1)
    empty: torch.Tensor  # cm, zero: the lower clip of the levels
    height: torch.Tensor  # cm, tank height: the upper clip of the levels


def plant_coefficients(params: TensorDict) -> PlantCoefficients:
    """Gather the constants of eqs 3.8-3.11 from ``params`` (batch shape ``[...]``)."""
    k1, k2 = params["k1"], params["k2"]
    g1, g2 = params["gamma1"], params["gamma2"]

    def per_tank(x: torch.Tensor) -> torch.Tensor:
        return x.unsqueeze(-1).expand(*x.shape, 4).contiguous()

    height = per_tank(params["tank_height"])
    return PlantCoefficients(
        two_g=per_tank(2.0 * params["g"]),
        hole=_stack_params(params, "a1", "a2", "a3", "a4"),
        area=_stack_params(params, "A1", "A2", "A3", "A4"),
        # the products are taken in the order eqs 3.8-3.11 are written, (gamma k) v, so the
        # flows round exactly as in the equations
        pump_gain=torch.stack([g1 * k1, g2 * k2, (1.0 - g2) * k2, (1.0 - g1) * k1], dim=-1),
        pump_of_tank=torch.tensor([0, 1, 1, 0], device=height.device),
        empty=torch.zeros_like(height),
        height=height,
    )


def derivatives_from_coefficients(h: torch.Tensor, v: torch.Tensor, coeffs: PlantCoefficients) -> torch.Tensor:
    """dh/dt of eqs 3.8-3.11 in cm/s from prepared coefficients (see :func:`derivatives`)."""
    outflow = coeffs.hole * torch.sqrt(coeffs.two_g * h.clamp_min(0.0))  # cm^3/s, Torricelli
    inflow = coeffs.pump_gain * v.index_select(-1, coeffs.pump_of_tank)
    if inflow.shape != outflow.shape:  # levels with more batch dimensions than the voltages
        inflow = inflow.expand(torch.broadcast_shapes(inflow.shape, outflow.shape)).clone()
    # tank 3 drains into tank 1 (eq 3.8), tank 4 into tank 2 (eq 3.9)
    inflow.narrow(-1, 0, 2).add_(outflow.narrow(-1, 2, 2))
    return (inflow - outflow) / coeffs.area


def euler_step_from_coefficients(
    h: torch.Tensor, v: torch.Tensor, coeffs: PlantCoefficients, dt: float, substeps: int = 1
) -> torch.Tensor:
    """:func:`euler_step` from prepared coefficients (bit-identical results)."""
    if substeps < 1:
        raise ValueError(f"substeps={substeps!r} must be an integer >= 1")
    h_dt = dt / substeps
    for _ in range(substeps):
        h = torch.clamp(h + derivatives_from_coefficients(h, v, coeffs) * h_dt, coeffs.empty, coeffs.height)
    return h


def derivatives(h: torch.Tensor, v: torch.Tensor, params: TensorDict) -> torch.Tensor:
    """dh/dt of eqs 3.8-3.11 in cm/s.

    Args:
        h: levels ``[..., 4]`` in cm (negative values are treated as empty tanks).
        v: pump voltages ``[..., 2]`` in V.
        params: parameter TensorDict with batch shape ``h.shape[:-1]`` (or broadcastable).

    Returns:
        ``[..., 4]`` level rates in cm/s.
    """
    return derivatives_from_coefficients(h, v, plant_coefficients(params))


def euler_step(h: torch.Tensor, v: torch.Tensor, params: TensorDict, dt: float, substeps: int = 1) -> torch.Tensor:
    """Advance the levels by ``dt`` seconds with ``substeps`` explicit Euler steps (thesis §3.4).

    Levels are clipped to ``[0, tank_height]`` after every sub-step: a tank cannot hold a
    negative volume, and water above the rim spills over (lost, not passed on).
    """
    if substeps < 1:
        raise ValueError(f"substeps={substeps!r} must be an integer >= 1")
    return euler_step_from_coefficients(h, v, plant_coefficients(params), dt, substeps)


def steady_state_levels(v: torch.Tensor, params: TensorDict) -> torch.Tensor:
    """Equilibrium levels ``[..., 4]`` (cm) for constant voltages ``v`` ``[..., 2]``.

    From dh/dt = 0 in eqs 3.8-3.11: tank 3 passes on all it gets from pump 2, tank 4 all
    from pump 1, and each bottom tank passes on its direct share plus the upper tank's.
    Levels above the tank height are returned as computed (not clipped), so a caller can
    tell an unreachable steady state.
    """
    k1, k2 = params["k1"], params["k2"]
    g1, g2 = params["gamma1"], params["gamma2"]
    two_g = 2.0 * params["g"]
    q1, q2 = k1 * v[..., 0], k2 * v[..., 1]
    out = torch.stack([g1 * q1 + (1 - g2) * q2, g2 * q2 + (1 - g1) * q1, (1 - g2) * q2, (1 - g1) * q1], dim=-1)
    hole = _stack_params(params, "a1", "a2", "a3", "a4")
    return (out / hole) ** 2 / two_g.unsqueeze(-1)


def steady_state_voltages(h12: torch.Tensor, params: TensorDict) -> torch.Tensor:
    """Voltages ``[..., 2]`` whose equilibrium has bottom levels ``h12`` ``[..., 2]`` (cm).

    Solves the linear 2x2 system of the bottom-tank balances for the pump flows. The result
    may be negative or above the pump range when the levels are not reachable.
    """
    k1, k2 = params["k1"], params["k2"]
    g1, g2 = params["gamma1"], params["gamma2"]
    two_g = 2.0 * params["g"]
    out1 = params["a1"] * torch.sqrt(two_g * h12[..., 0].clamp_min(0.0))
    out2 = params["a2"] * torch.sqrt(two_g * h12[..., 1].clamp_min(0.0))
    # [g1, 1-g2; 1-g1, g2] @ [q1, q2] = [out1, out2]
    det = g1 * g2 - (1 - g1) * (1 - g2)
    q1 = (g2 * out1 - (1 - g2) * out2) / det
    q2 = (g1 * out2 - (1 - g1) * out1) / det
    return torch.stack([q1 / k1, q2 / k2], dim=-1)


register_plant(PlantSpec("quadruple_tank", QuadrupleTankParams, derivatives=derivatives, step=euler_step))
