"""Conventional control of the PSV: interface-level PI via F_m and tailings-density PI via F_t.

Both loops are decentralised PI controllers in velocity form, sampled every control step
(1 h, §4.3.5), batched over env copies and free of TorchRL:

* **Interface level** (the "conventional controller" of Table 4.2): error ``e = I - I_SP``
  (eq 4.54). In this model the interface (froth thickness, eq 4.28) rises with F_m (less
  overflow, so the froth thickens; ``docs/psv_model.md``), so ``dF_m = -(Kp (e_p,k - e_p,k-1)
  + Kp dt / Ti e_k)`` with the setpoint-weighted proportional error ``e_p = I - beta I_SP``
  (:func:`interface_move`; ``beta = 0``, P on measurement, by default).
* **Tailings density** (sanding prevention, §4.4.4): error ``e = rho_t - rho_SP``; more F_t
  thins the tailings, so ``dF_t = +(Kp (e_k - e_{k-1}) + Kp dt / Ti e_k)``. §4.4.4 activates
  this control only when the density exceeds the sanding threshold, so the default mode is
  ``"limit"``: F_t is raised above its nominal value while rho_t is above the setpoint and
  walks back down to nominal (never below it) once the density is under it. Mode
  ``"regulate"`` is a plain two-sided PI to the setpoint over the whole eq 4.49 range; with it
  a richer ore (lighter tailings) makes the loop cut F_t, which raises the froth overflow
  faster than F_m's ±20 % can follow, and the interface runs away (the two loops interact:
  F_t's ±20 % is 0.26 m^3/s, F_m's only 0.12 m^3/s).

Each output is clipped to ±20 % of its nominal value (eqs 4.33 and 4.49). The velocity form is
the anti-windup: the integral lives in the flow itself, so while a flow sits on its bound the
controller accumulates nothing and leaves the bound on the first step its error changes sign
(``tests/controllers/test_psv_pi.py::test_no_windup_after_long_saturation``). The move is the
same kind of action the RL agents emit (ΔF_m, ΔF_t of eqs 4.31-4.32 and 4.47-4.48).

A regulated-interface baseline for recovery (Table 4.3's comparison) is the interface PI at a
fixed setpoint: :func:`closed_loop` with a constant setpoint.

The interface gains are chosen by :mod:`psvrl.controllers.psv_tune` (a grid search on training
schedules only; integrator gain of the interface: 3600 / A = 7.3 m per m^3/s per hour). The
density gains were chosen by the step tests of ``python -m psvrl.psv_report``
(tailings-density gain about -150 kg/m^3 per m^3/s), not on the 4000 h evaluation run.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from psvrl.envs.plants.psv import (
    SECONDS_PER_HOUR,
    PSVInputs,
    PSVParams,
    PSVState,
    outputs,
    plant_coefficients,
    step_from_coefficients,
)
from psvrl.modules.models import LoopGains

__all__ = [
    "SANDING_EXPERT_KEY",
    "ClosedLoopTrace",
    "PSVDensityExpert",
    "PSVDensityLoop",
    "PSVDensityLoopInit",
    "PSVInterfaceExpert",
    "PSVInterfacePIPolicy",
    "PSVPIController",
    "PSVPIGains",
    "PSVPIState",
    "PSVSandingPIPolicy",
    "closed_loop",
    "interface_move",
]


@dataclass(frozen=True)
class PSVPIGains:
    """Gains of the two loops. Kp in (m^3/s)/m and (m^3/s)/(kg/m^3); Ti in hours."""

    # interface loop: chosen by `python -m psvrl.controllers.psv_tune` on training schedules
    # (least IAE over setpoint moves and ±30 % hourly ore noise, no overshoot also at Kp x/÷ 1.25;
    # docs/psv_model.md). Before: 0.06, 3 h, beta 1
    interface_kp: float = 0.1
    interface_ti: float = 6.0
    interface_setpoint_weight: float = 0.5  # beta: P acts on I - beta I_SP (0: P on measurement, 1: on the error)
    density_kp: float = 2.0e-3
    density_ti: float = 2.0
    # the plant-floor layering's feedforward from the on-line grade analyser (task.ore_analyser=nir):
    # dF_m += K_ff (g_k - g_k-1), g the analyser's bitumen volume fraction; (m^3/s) per unit of
    # fraction. 0: none (the thesis's PI). Chosen by `python -m psvrl.controllers.psv_tune --feedforward`.
    interface_feedforward: float = 0.0
    bound: float = 0.2  # ±20 % of nominal (eqs 4.33, 4.49)
    density_mode: str = "limit"  # "limit": sanding prevention only above the setpoint (§4.4.4); "regulate": two-sided

    def __post_init__(self) -> None:
        for name in ("interface_kp", "interface_ti", "density_kp", "density_ti"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PSVPIGains.{name}={getattr(self, name)!r} must be > 0")
        if not math.isfinite(self.interface_feedforward):
            raise ValueError(f"PSVPIGains.interface_feedforward={self.interface_feedforward!r} must be finite")
        if not 0 <= self.interface_setpoint_weight <= 1:
            raise ValueError(
                f"PSVPIGains.interface_setpoint_weight={self.interface_setpoint_weight!r} must lie in [0, 1]"
            )
        if not 0 < self.bound < 1:
            raise ValueError(f"PSVPIGains.bound={self.bound!r} must lie in (0, 1)")
        if self.density_mode not in ("limit", "regulate"):
            raise ValueError(f"PSVPIGains.density_mode={self.density_mode!r} must be 'limit' or 'regulate'")


def interface_move(
    kp, ti_hours, setpoint_weight, level, previous_level, setpoint, previous_setpoint, dt_hours: float = 1.0
):
    """The interface PI's move dF_m (m^3/s), velocity form with setpoint weighting.

    ``dF_m = -Kp [(e_p,k - e_p,k-1) + dt / Ti e_k]`` with ``e = I - I_SP`` (eq 4.54) and the
    proportional error ``e_p = I - beta I_SP``. With ``beta = 1`` it is the textbook PI; with
    ``beta = 0`` (P on measurement) a setpoint step acts only through the integral term, so it
    gives no proportional kick (the kick of ``beta = 1`` is what drove the interface 2.85 m past
    an 18.8 m setpoint). Disturbance rejection does not depend on ``beta``. Levels in model m
    for the gains of :class:`PSVPIGains` (per model metre); any tensor shapes that broadcast.
    """
    error = level - setpoint
    proportional = (level - previous_level) - setpoint_weight * (setpoint - previous_setpoint)
    return -kp * (proportional + dt_hours / ti_hours * error)


class PSVPIState(NamedTuple):
    """Previous interface level and setpoint, previous density error ``[...]``, and whether
    there are any (False right after a reset)."""

    interface_level: torch.Tensor
    interface_setpoint: torch.Tensor
    density_error: torch.Tensor
    started: torch.Tensor  # bool


class PSVPIController:
    """The two PI loops, stepping batched measurements to new flows.

    Args:
        nominal_middlings_flow: F_m-bar (m^3/s), the centre of the eq 4.33 bounds.
        nominal_tailings_flow: F_t-bar (m^3/s), the centre of the eq 4.49 bounds.
        gains: loop gains.
        dt_hours: control sample time (1 h, §4.3.5).
    """

    def __init__(
        self,
        nominal_middlings_flow: float,
        nominal_tailings_flow: float,
        gains: PSVPIGains | None = None,
        dt_hours: float = 1.0,
    ) -> None:
        self.gains = gains or PSVPIGains()
        self.dt_hours = float(dt_hours)
        b = self.gains.bound
        self.middlings_bounds = ((1 - b) * nominal_middlings_flow, (1 + b) * nominal_middlings_flow)
        self.tailings_bounds = ((1 - b) * nominal_tailings_flow, (1 + b) * nominal_tailings_flow)
        self.nominal_tailings_flow = float(nominal_tailings_flow)

    def reset(self, like: torch.Tensor) -> PSVPIState:
        zero = torch.zeros_like(like)
        return PSVPIState(zero, zero.clone(), zero.clone(), torch.zeros(like.shape, dtype=torch.bool))

    def __call__(
        self,
        memory: PSVPIState,
        interface_level: torch.Tensor,
        interface_setpoint: torch.Tensor,
        tailings_density: torch.Tensor,
        density_setpoint: torch.Tensor,
        middlings_flow: torch.Tensor,
        tailings_flow: torch.Tensor,
        density_loop: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor, PSVPIState]:
        """New (F_m, F_t) and controller memory. ``density_loop=False`` holds F_t."""
        g = self.gains
        e_d = tailings_density - density_setpoint
        # no proportional kick on the first step after a reset
        prev_level = torch.where(memory.started, memory.interface_level, interface_level)
        prev_setpoint = torch.where(memory.started, memory.interface_setpoint, interface_setpoint)
        prev_d = torch.where(memory.started, memory.density_error, e_d)
        d_fm = interface_move(
            g.interface_kp, g.interface_ti, g.interface_setpoint_weight,
            interface_level, prev_level, interface_setpoint, prev_setpoint, self.dt_hours,
        )  # fmt: skip
        f_m = (middlings_flow + d_fm).clamp(*self.middlings_bounds)
        f_t = self.tailings_flow(e_d, prev_d, tailings_flow) if density_loop else tailings_flow
        return f_m, f_t, PSVPIState(interface_level, interface_setpoint, e_d, torch.ones_like(memory.started))

    def tailings_flow(
        self, error: torch.Tensor, previous_error: torch.Tensor, tailings_flow: torch.Tensor
    ) -> torch.Tensor:
        """The density loop alone: new F_t from the density error ``rho_t - rho_SP`` and the previous one."""
        g = self.gains
        d_ft = g.density_kp * ((error - previous_error) + self.dt_hours / g.density_ti * error)
        low, high = self.tailings_bounds
        if g.density_mode == "limit":
            low = self.nominal_tailings_flow  # only ever raised above nominal, to prevent sanding
            # under the setpoint (and not rising across it) the flow only walks back to nominal
            d_ft = torch.where(error > 0, d_ft, d_ft.clamp_max(0.0))
        return (tailings_flow + d_ft).clamp(low, high)


class ClosedLoopTrace(NamedTuple):
    """Hourly samples ``[..., hours + 1]`` (row 0 is the start) and per-minute RR ``[..., minutes]``."""

    interface_level: torch.Tensor
    thesis_interface_level: torch.Tensor
    interface_setpoint: torch.Tensor
    tailings_density: torch.Tensor
    middlings_flow: torch.Tensor
    tailings_flow: torch.Tensor
    froth_flow: torch.Tensor
    recovery_rate: torch.Tensor  # hourly sample of eq 4.13
    recovery_rate_minutes: torch.Tensor  # eq 4.13 after every 1-minute iteration
    ore_bitumen: torch.Tensor  # ore bitumen volume fraction, mean over each hour
    final_state: PSVState


def closed_loop(
    params: PSVParams,
    state: PSVState,
    inputs: PSVInputs,
    setpoints: torch.Tensor,
    ore: Callable[[int, int], tuple[torch.Tensor, torch.Tensor | None]] | None = None,
    controller: PSVPIController | None = None,
    density_setpoint: float = 1460.0,
    density_loop: bool = True,
    dt: float = 60.0,
    nominal_middlings_flow: float | None = None,
    record_minutes: bool = False,
) -> ClosedLoopTrace:
    """Run the PI loops on the plant: one control move per hour, ``3600/dt`` plant steps in each.

    Args:
        params: plant parameters (one plant for the whole batch).
        state, inputs: start state and inputs, batch shape ``[B]`` (or ``()``).
        setpoints: interface setpoints (model metres) ``[..., hours]``.
        ore: a disturbance of :mod:`psvrl.envs.plants.psv_disturbances`, called as
            ``ore(hour, step)`` before every plant step (default: hold ``inputs.ore``).
        controller: defaults to :class:`PSVPIController` around ``nominal_middlings_flow``
            (default ``inputs.middlings_flow``) and ``params.tailings_flow``.
        density_setpoint: tailings density setpoint (kg/m^3): 1460, a 20 kg/m^3 margin under the
            1480 sanding threshold of §4.4.4.
        dt: plant step (s), the thesis's 1-minute iteration by default.
        record_minutes: also record RR after every plant step (costs a second rate evaluation).
    """
    hours = setpoints.shape[-1]
    c = plant_coefficients(params.to_tensordict(state.froth_volume.shape, dtype=state.froth.dtype))
    if controller is None:
        f_bar = float(inputs.middlings_flow.flatten()[0]) if nominal_middlings_flow is None else nominal_middlings_flow
        controller = PSVPIController(f_bar, params.tailings_flow)
    steps = round(SECONDS_PER_HOUR / dt)
    memory = controller.reset(state.froth_volume)
    cols: dict[str, list[torch.Tensor]] = {k: [] for k in ClosedLoopTrace._fields[:8]}
    rr_minutes, bitumen = [], []

    def record(o, sp):
        cols["interface_level"].append(o.interface_level)
        cols["thesis_interface_level"].append(o.thesis_interface_level)
        cols["interface_setpoint"].append(sp)
        cols["tailings_density"].append(o.tailings_density)
        cols["middlings_flow"].append(o.middlings_flow)
        cols["tailings_flow"].append(o.tailings_flow)
        cols["froth_flow"].append(o.froth_flow)
        cols["recovery_rate"].append(o.recovery_rate)

    o = outputs(state, inputs, c)
    record(o, setpoints[..., 0])
    for k in range(hours):
        f_m, f_t, memory = controller(
            memory,
            o.interface_level,
            setpoints[..., k],
            o.tailings_density,
            torch.full_like(o.tailings_density, density_setpoint),
            inputs.middlings_flow,
            inputs.tailings_flow,
            density_loop=density_loop,
        )
        inputs = inputs._replace(middlings_flow=f_m, tailings_flow=f_t)
        bitumen_sum = torch.zeros_like(o.interface_level)
        for i in range(steps):
            if ore is not None:
                fractions, flow = ore(k, i)
                inputs = inputs._replace(ore=fractions, ore_flow=inputs.ore_flow if flow is None else flow)
            bitumen_sum = bitumen_sum + inputs.ore[..., :3].sum(-1)
            state, _ = step_from_coefficients(state, inputs, c, dt)
            if record_minutes:
                rr_minutes.append(outputs(state, inputs, c).recovery_rate)
        o = outputs(state, inputs, c)
        record(o, setpoints[..., k])
        bitumen.append(bitumen_sum / steps)
    stacked = {k: torch.stack(v, dim=-1) for k, v in cols.items()}
    return ClosedLoopTrace(
        **stacked,
        recovery_rate_minutes=torch.stack(rr_minutes, dim=-1) if rr_minutes else torch.empty(0),
        ore_bitumen=torch.stack(bitumen, dim=-1),
        final_state=state,
    )


class PSVDensityLoop(TensorDictModuleBase):
    """The sanding loop on F_t as a TensorDict module (§4.4.4): the PSV task env runs it inside the env.

    Reads the tailings density, its setpoint, the loop's previous error (its memory) and the
    F_t in force; writes the F_t command for the coming control step and the present error as
    the new memory. ``active=False`` holds F_t (``task.density_control=off``) and still keeps
    the error. The factory puts it in a :class:`~psvrl.envs.transforms.ControllerInLoop`
    before the plant's hour, with :class:`PSVDensityLoopInit` at reset.

    Args:
        nominal_tailings_flow: F_t-bar (m^3/s), the centre of the eq 4.49 bounds.
        gains: the density gains and mode of :class:`PSVPIGains`.
        active: run the PI (True) or hold F_t.
        dt_hours: control sample time (1 h, §4.3.5).
    """

    in_keys = [
        ("measurement", "tailings_density"),
        ("setpoint", "tailings_density"),
        ("controller", "density_error"),
        ("plant", "F_t"),
    ]
    out_keys = [("command", "F_t"), ("controller", "density_error")]

    def __init__(
        self, nominal_tailings_flow: float, gains: PSVPIGains | None = None, active: bool = True, dt_hours: float = 1.0
    ) -> None:
        super().__init__()
        self.gains = gains or PSVPIGains()
        # only the density loop of the controller is used (its F_m bounds do not matter here)
        self.controller = PSVPIController(1.0, nominal_tailings_flow, self.gains, dt_hours=dt_hours)
        self.active = bool(active)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        error = tensordict.get(("measurement", "tailings_density")) - tensordict.get(("setpoint", "tailings_density"))
        f_t = tensordict.get(("plant", "F_t"))
        if self.active:
            f_t = self.controller.tailings_flow(error, tensordict.get(("controller", "density_error")), f_t)
        tensordict.set(("command", "F_t"), f_t)
        tensordict.set(("controller", "density_error"), error)
        return tensordict


class PSVDensityLoopInit(TensorDictModuleBase):
    """The density loop's memory at reset: the present error (so its first move has no kick)."""

    in_keys = [("measurement", "tailings_density"), ("setpoint", "tailings_density")]
    out_keys = [("controller", "density_error")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        error = tensordict.get(("measurement", "tailings_density")) - tensordict.get(("setpoint", "tailings_density"))
        tensordict.set(("controller", "density_error"), error)
        return tensordict


class PSVInterfaceExpert(TensorDictModuleBase):
    """The interface PI's move, normalised like the agent's action: ``("expert", "action")``.

    The "conventional controller" of Table 4.2 (:func:`interface_move`, error of eq 4.54) on
    the new observation and the previous one (``("previous", ...)``, which
    :class:`~psvrl.envs.transforms.ControllerInLoop` offers; at reset the present values, so
    there is no kick): what coerced learning (eq 4.52) compares the agent's move with, and
    what :class:`PSVInterfacePIPolicy` plays. Levels are thesis m; the gains are per model
    metre, hence ``thesis_level_per_metre``.

    Args:
        gains: the interface gains of :class:`PSVPIGains`.
        thesis_level_per_metre: thesis m per model m (docs/psv_model.md).
        action_flow: |dF_m| (m^3/s) of a move ``|a| = 1``.
        dt_hours: the control step (1 h, §4.3.5; shorter in the plant-floor layering).
        feedforward: read the on-line analyser's grade ``("measurement", "ore_grade")`` and add
            ``interface_feedforward`` times its change over the step (the plant-floor layering).
    """

    GRADE = ("measurement", "ore_grade")

    def __init__(
        self,
        gains: PSVPIGains,
        thesis_level_per_metre: float,
        action_flow: float,
        dt_hours: float = 1.0,
        feedforward: bool = False,
    ) -> None:
        super().__init__()
        self.gains, self.per_metre, self.action_flow = gains, float(thesis_level_per_metre), float(action_flow)
        self.dt_hours, self.feedforward = float(dt_hours), bool(feedforward)
        self.in_keys = [
            ("measurement", "interface"),
            ("setpoint", "interface"),
            ("previous", "measurement", "interface"),
            ("previous", "setpoint", "interface"),
        ] + ([self.GRADE, ("previous", *self.GRADE)] if self.feedforward else [])
        self.out_keys = [("expert", "action"), ("expert", "error"), ("expert", "error_previous")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        g, per_metre = self.gains, self.per_metre
        level, setpoint, previous_level, previous_setpoint = (tensordict.get(k) for k in self.in_keys[:4])
        move = interface_move(
            g.interface_kp, g.interface_ti, g.interface_setpoint_weight,
            level / per_metre, previous_level / per_metre, setpoint / per_metre, previous_setpoint / per_metre,
            self.dt_hours,
        )  # fmt: skip
        feedforward = None
        if self.feedforward:
            grade, previous_grade = tensordict.get(self.GRADE), tensordict.get(("previous", *self.GRADE))
            feedforward = g.interface_feedforward * (grade - previous_grade)
            move = move + feedforward
        tensordict.set(("expert", "action"), (move / self.action_flow).clamp(-1.0, 1.0))
        # the same PI in the generic velocity form kp (e - e_prev) + kp dt / Ti e of the PI heads
        # (psvrl.modules.models.LoopGains), thesis m: e = I_SP - I, and e - e_prev the change of
        # the proportional error beta I_SP - I, so e_prev = (1 - beta) I_SP + beta I_SP,prev - I_prev
        beta = g.interface_setpoint_weight
        error_previous = (1 - beta) * setpoint + beta * previous_setpoint - previous_level
        if (
            feedforward is not None
        ):  # folded into e_prev, so that kp (e - e_prev) carries it: the heads start as this PI
            # (the move over the heads' kp, interface_kp / (per_metre action_flow) per thesis m)
            error_previous = error_previous - feedforward * per_metre / g.interface_kp
        tensordict.set(("expert", "error"), setpoint - level)
        tensordict.set(("expert", "error_previous"), error_previous)
        return tensordict

    def loop_gains(self) -> LoopGains:
        """This PI as :class:`psvrl.modules.models.LoopGains` on the normalised action (a step of 1 h)."""
        kp = self.gains.interface_kp / (self.per_metre * self.action_flow)  # action units per thesis m
        return LoopGains(
            kp=(kp,), ti=(self.gains.interface_ti,), actuator_of_loop=(0,),
            error_key=("expert", "error"), error_previous_key=("expert", "error_previous"),
        )  # fmt: skip


class PSVInterfacePIPolicy(TensorDictModuleBase):
    """The interface PI of the PSV task env as a TensorDict policy (writes ``"action"``).

    The task env (:func:`psvrl.envs.psv_factory.make_psv_env`) writes the conventional
    interface controller's move into ``("expert", "action")`` at every step
    (:class:`PSVInterfaceExpert`, velocity form, eq 4.54's error, bounded like the agent's
    action); this policy plays it, so the conventional controller runs wherever an agent does
    (rollouts, evaluation, the coerced-learning bound of §4.3.4). The sanding PI runs inside
    the env (``density_control=pi``, :class:`PSVDensityLoop`).
    """

    in_keys = [("expert", "action")]
    out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set("action", tensordict.get(("expert", "action")).clone())
        return tensordict


# where the sanding agent group's expert move lives: beside its action ("sanding", "action"),
# at the group's ``algo.bc.expert_key`` ("expert.action"), so algo=coerced's loss_bc finds it
SANDING_EXPERT_KEY = ("sanding", "expert", "action")


class PSVDensityExpert(TensorDictModuleBase):
    """The density PI's move, normalised like the sanding agent's action: ``("sanding", "expert", "action")``.

    :meth:`PSVPIController.tailings_flow` (the loop of :class:`PSVDensityLoop`, limit mode by
    default) on the new observation and the previous one (``("previous", ...)`` from
    :class:`~psvrl.envs.transforms.ControllerInLoop`; at reset the present values, so there is
    no kick, as :class:`PSVDensityLoopInit` does), as the move ``(F_t,new - F_t) / action_flow``
    clipped to [-1, 1]. Played through the sanding agent's gate
    (:class:`~psvrl.envs.transforms.LimitingAction`, open above the density setpoint) it is
    the density loop of ``density_control=pi`` again, to round-off, as long as the loop's
    moves stay within ``action_flow`` per hour (``tests/envs/test_psv_sanding.py``).

    Args:
        nominal_tailings_flow: F_t-bar (m^3/s).
        gains: the density gains and mode of :class:`PSVPIGains`.
        action_flow: |dF_t| (m^3/s) of a move ``|a| = 1``.
        dt_hours: the control step (1 h, §4.3.5).
    """

    in_keys = [
        ("measurement", "tailings_density"),
        ("setpoint", "tailings_density"),
        ("previous", "measurement", "tailings_density"),
        ("previous", "setpoint", "tailings_density"),
        ("plant", "F_t"),
    ]
    out_keys = [SANDING_EXPERT_KEY]

    def __init__(
        self, nominal_tailings_flow: float, gains: PSVPIGains, action_flow: float, dt_hours: float = 1.0
    ) -> None:
        super().__init__()
        self.controller = PSVPIController(1.0, nominal_tailings_flow, gains, dt_hours=dt_hours)
        self.action_flow = float(action_flow)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        density, setpoint, previous_density, previous_setpoint, f_t = (tensordict.get(k) for k in self.in_keys)
        f_new = self.controller.tailings_flow(density - setpoint, previous_density - previous_setpoint, f_t)
        tensordict.set(SANDING_EXPERT_KEY, ((f_new - f_t) / self.action_flow).clamp(-1.0, 1.0))
        return tensordict


class PSVSandingPIPolicy(TensorDictModuleBase):
    """The density PI as the sanding agent group's policy: plays ``("sanding", "expert", "action")``
    (:class:`PSVDensityExpert`) as ``("sanding", "action")`` (``task.density_control=agent``)."""

    in_keys = [SANDING_EXPERT_KEY]
    out_keys = [("sanding", "action")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(("sanding", "action"), tensordict.get(SANDING_EXPERT_KEY).clone())
        return tensordict
