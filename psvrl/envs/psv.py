"""Batched TorchRL environment of the PSV's interface-level agent (thesis §4.3.5, §4.4.2)."""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from psvrl.controllers.psv_pi import PSVPIController, PSVPIGains, PSVPIState, interface_move
from psvrl.envs.plants.psv import (
    BITUMEN,
    CLASSES,
    SECONDS_PER_HOUR,
    PSVInputs,
    PSVParams,
    PSVState,
    nominal_inputs,
    ore_fractions,
    outputs,
    plant_coefficients,
    step_from_coefficients,
)
from psvrl.envs.plants.psv_disturbances import ORE_HOLDS, OreProfile, ProfileOre, WhiteNoiseOre, load_ore_profile
from psvrl.files import check_input_size

__all__ = [
    "PSV_STANDARD_SCHEDULE",
    "SPREAD_FIELDS",
    "PSVInterfaceEnv",
    "expand_level_schedule",
    "read_level_schedule_csv",
]

N_CLASSES = len(CLASSES)
# The plant parameters that may differ between the copies of one env (task.param_spread): the
# settling physics (eqs 4.4-4.5: particle sizes, viscosity), the least known of the model.
# Geometry, ore and flows stay shared, so F_m-bar, the eq 4.33 bounds and the start are the
# nominal plant's, as an operator's design values are for a plant that is not quite known.
SPREAD_FIELDS = ("bitumen_diameters", "solids_diameters", "viscosity")

# (time_h, interface setpoint in thesis m): a fixed evaluation schedule with a setpoint move
# every 400 h (§4.4.2) in both directions and of several sizes, inside 18.8-28.2 m (§4.3.5).
# The thesis's own figure 4.9 values cannot be read from the text; these are ours.
PSV_STANDARD_SCHEDULE: tuple[tuple[float, float], ...] = (
    (0.0, 23.5),
    (400.0, 24.7),
    (800.0, 22.3),
    (1200.0, 26.5),
    (1600.0, 25.3),
    (2000.0, 20.5),
    (2400.0, 21.7),
    (2800.0, 28.2),
    (3200.0, 18.8),
    (3600.0, 23.5),
)


def expand_level_schedule(rows: Sequence[tuple[float, float]], hours: int) -> torch.Tensor:
    """``(time_h, level)`` rows, each holding from its time on, as one setpoint per hour ``[hours]``."""
    rows = list(rows)
    if not rows or float(rows[0][0]) != 0.0:
        raise ValueError("an interface setpoint schedule needs rows (time_h, level) starting at time_h = 0")
    times = torch.tensor([float(r[0]) for r in rows], dtype=torch.float64)
    if bool((times[1:] <= times[:-1]).any()):
        raise ValueError("interface setpoint schedule: time_h must increase strictly")
    values = torch.tensor([float(r[1]) for r in rows], dtype=torch.float64)
    if not bool(torch.isfinite(values).all()):
        raise ValueError("interface setpoint schedule: levels must be finite")
    idx = torch.searchsorted(times, torch.arange(hours, dtype=torch.float64), right=True) - 1
    return values[idx]


def read_level_schedule_csv(path: str | Path) -> list[tuple[float, float]]:
    """Read ``time_h,interface_setpoint`` (thesis m); errors name the file and the line."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"interface setpoint schedule {str(path)!r}: no such file")
    check_input_size(path, "interface setpoint schedule")
    with path.open(newline="", encoding="utf-8-sig") as handle:  # a spreadsheet's byte-order mark is fine
        rows = [(n, r) for n, r in enumerate(csv.reader(handle), start=1) if any(c.strip() for c in r)]
    if not rows or [c.strip() for c in rows[0][1]] != ["time_h", "interface_setpoint"]:
        raise ValueError(f"interface setpoint schedule {path}: the header must be 'time_h,interface_setpoint'")
    out: list[tuple[float, float]] = []
    for line, row in rows[1:]:
        try:
            t, level = (float(c) for c in row)
        except ValueError:
            raise ValueError(
                f"interface setpoint schedule {path}, line {line}: expected two numbers, got {row!r}"
            ) from None
        if not (math.isfinite(t) and math.isfinite(level)):
            raise ValueError(f"interface setpoint schedule {path}, line {line}: values must be finite")
        if (not out and t != 0.0) or (out and t <= out[-1][0]):
            raise ValueError(f"interface setpoint schedule {path}, line {line}: times must start at 0 and increase")
        out.append((t, level))
    if not out:
        raise ValueError(f"interface setpoint schedule {path}: no data rows after the header")
    return out


def _positive_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def _move_ok(move_max: float | None, width: float) -> bool:
    return move_max is None or 0 < move_max <= width / 2  # mirroring needs a move under half the range


class PSVInterfaceEnv(EnvBase):
    """Froth-middlings interface tracking with the middlings withdrawal F_m (thesis §4.3.5).

    Description:
        The Primary Separation Vessel of :mod:`psvrl.envs.plants.psv` (eqs 4.1-4.13 as
        corrected in ``docs/psv_model.md``). Every control step is one hour made of
        ``steps_per_hour`` plant iterations of one minute (§4.3.5). The agent moves F_m to make
        the interface level (eq 4.28, reported on the thesis's 18.8-28.2 m scale) follow a
        setpoint schedule. Unless ``density_control="off"``, the tailings-density PI of
        :mod:`psvrl.controllers.psv_pi` runs inside the env as the conventional sanding loop
        on F_t (§4.4.4: active above its setpoint), once per control step, before the hour's
        plant iterations, as in :func:`psvrl.controllers.psv_pi.closed_loop`. The ore is a
        disturbance: constant, ±30 % white noise of the bitumen content (§4.4.2) or a CSV profile.

    Action Space:
        ``"action"``: the normalised move ``a`` in [-1, 1] (eq 4.31's "normalized action");
        the env scales it, ``dF_m = a * action_scale * F_m_bar`` (m^3/s per hour), updates
        ``F_m <- F_m + dF_m`` (eq 4.32) and clips F_m to ``(1 ± middlings_bound) F_m_bar``
        (eq 4.33, ±20 %). The thesis does not state the scale; the default 0.2 lets one move
        cross half the eq 4.33 range. The vessel cannot deliver more than its feed (§4.2.5):
        where F_m + F_t would exceed the least feed flow of the hour, F_m is cut (then F_t),
        and the effective flows are what ``("plant", "F_m")``, ``("plant", "F_t")`` hold (and
        what the next move starts from); the cut is ``("measurement", "flow_cut")``.

    Observation Space (named keys; scalars are ``[..., 1]``):
        ``("plant", ...)``: the whole plant state (``froth_volume``, ``middlings_volume`` in
        m^3; ``froth``, ``middlings``, ``tailings``, ``mixer`` volume fractions ``[..., 6]``)
        and the held flows ``F_m``, ``F_t`` (m^3/s).
        ``("measurement", ...)``: ``interface`` (thesis m, eq 4.28 mapped), ``interface_change``
        (thesis m over the last hour), ``tailings_density`` (kg/m^3, eq 4.6),
        ``recovery_rate`` (eq 4.13, at the end of the hour), ``froth_flow`` (m^3/s),
        ``ore_bitumen`` (the ore's bitumen volume fraction, mean over the hour). Over the
        hour just run: ``bitumen_in`` (m^3 of bitumen in with the ore), ``bitumen_froth``
        (m^3 out with the froth), ``froth_water_solids`` (m^3 of water and solids out with the
        froth: the froth-treatment load of the economic objective), ``froth_bitumen_change`` (change of the froth's bitumen
        holdup, m^3), ``bitumen_held_change`` (the same for the whole plant, mixer included:
        in - froth out - held change is what the middlings and tailings draws took),
        ``tailings_density_max`` (kg/m^3, highest of any minute), ``interface_min`` /
        ``interface_max`` (thesis m, any minute), ``flow_cut`` (m^3/s by which the commanded
        F_m + F_t were cut to keep F_f >= 0). Over the 2 h supervisory step (this hour and
        the previous one; after a reset the first hour only, and eq 4.13 at the reset itself):
        ``recovery_rate_window`` (bitumen out with the froth / bitumen in with the ore) and
        ``recovery_rate_corrected`` (the same with the froth holdup change added to the
        froth's output, so a drawdown shows as what it is).
        ``("setpoint", ...)``: ``interface`` (thesis m) for the coming hour,
        ``interface_error`` = interface - setpoint (eq 4.35, thesis m), ``tailings_density``.
        ``("controller", "density_error")``: the density PI's previous error (its memory).
        ``("expert", "action")``: the move the interface PI (the "conventional controller" of
        Table 4.2, error of eq 4.54) would take now, normalised like ``"action"``: what
        coerced learning (eq 4.52) compares the agent's move with.
        ``"time_step"``: the index of the coming hour.
        The thesis's actor state is eq 4.29, ``[I, I_SP]``: not Markov, because the
        interface integrates F_m and the action is a move of F_m; the factory's default
        observation adds F_m and the last hour's interface change (docs/psv_model.md).

    Rewards:
        eq 4.37 as printed: ``-|I(t+1) - I_SP(t)|`` in thesis metres, with the level at the end
        of the hour and the setpoint the hour was run for, minus ``reward_lambda * |a|``
        (0 by default; §4.4.2 suggests such a term for a smoother policy).

    Starting State:
        The nominal steady state (``psvrl.envs.plants.psv.nominal_inputs``), F_m = F_m_bar,
        F_t = F_t_bar. ``initial="nominal"``: the interface at 23.5 m; ``"random"``: the froth
        volume moved so the interface is uniform in the setpoint range (the steady
        compositions do not depend on the interface, so F_m_bar still holds it).

    Episode End:
        Never terminates; the factory's :class:`~torchrl.envs.StepCounter` truncates after
        ``episode_hours`` (4000 h, §4.4.2). Past the schedule's end the last setpoint holds.

    Arguments:
        params: the plant (one for every copy).
        batch_size: ``()`` or ``(N,)``.
        episode_hours: length of a setpoint schedule (4000 h, §4.4.2).
        steps_per_hour: plant iterations per control step (60, §4.3.5); substeps: plant
            sub-steps per iteration.
        schedule: ``"random"``, ``"constant"`` (the nominal 23.5 m: the regulated-interface
            baseline of Table 4.3), a number (constant level), rows ``(time_h, level)``, or
            a tensor ``[episode_hours]`` or ``[*batch_size, episode_hours]`` (thesis m).
        setpoint_period_hours: a random setpoint holds this long (400 h, §4.4.2).
        setpoint_range: (low, high) of random setpoints, thesis m (18.8-28.2, §4.3.5).
        setpoint_move_max: a random move is uniform in ±this (thesis m; 1.2, eq 4.41),
            mirrored at the range's ends; ``None`` draws every setpoint uniformly in the range.
        initial: ``"nominal"`` or ``"random"``.
        ore: ``"constant"``, ``"noise"``, an :class:`OreProfile` or the path of a CSV profile
            (``time_h,bitumen_fraction[,ore_flow]``, see :mod:`psv_disturbances`).
        ore_noise: relative amplitude of the white noise of the ore's bitumen volume fraction
            (0.3, §4.4.2); ore_hold: how long a draw holds, ``"minute"`` (each plant iteration),
            ``"hour"`` (each control step, the default) or ``"2h"`` (each lab sample, §4.3.6).
        density_control: ``"pi"`` (the sanding PI on F_t) or ``"off"`` (F_t held at F_t_bar).
        density_setpoint: kg/m^3 (1460: 20 under the 1480 threshold of §4.4.4).
        pi_gains: gains of both PI loops (the density loop and the expert's interface loop).
        action_scale: |dF_m| per hour at |a| = 1, as a fraction of F_m_bar.
        middlings_bound: eq 4.33's ±20 %.
        reward_lambda: weight of the move penalty (0: eq 4.37 as printed).
        seed: seeds setpoint draws, random starts and the ore noise.
        dtype: of every floating tensor (float32 by default; the plant conserves species to
            round-off in either).
        plant_copies: one PSVParams per copy (batched envs only), differing from ``params`` in
            :data:`SPREAD_FIELDS` only: each copy settles by its own physics, while F_m-bar, the
            bounds, the PI and the start state are ``params``' (robustness studies,
            ``task.param_spread``).
    """

    batch_locked = True

    def __init__(
        self,
        params: PSVParams | None = None,
        *,
        batch_size: Sequence[int] | torch.Size = (),
        episode_hours: int = 4000,
        steps_per_hour: int = 60,
        substeps: int = 1,
        schedule: str | float | torch.Tensor | Sequence[tuple[float, float]] = "random",
        setpoint_period_hours: int = 400,
        setpoint_range: tuple[float, float] = (18.8, 28.2),
        setpoint_move_max: float | None = 1.2,
        initial: str = "nominal",
        ore: str | Path | OreProfile = "constant",
        ore_noise: float = 0.3,
        ore_hold: str = "hour",
        density_control: str = "pi",
        density_setpoint: float = 1460.0,
        pi_gains: PSVPIGains | None = None,
        action_scale: float = 0.2,
        middlings_bound: float = 0.2,
        reward_lambda: float = 0.0,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        plant_copies: Sequence[PSVParams] | None = None,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        low, high = (float(x) for x in setpoint_range)
        for name, value, ok in (
            ("episode_hours", episode_hours, _positive_int(episode_hours)),
            ("steps_per_hour", steps_per_hour, _positive_int(steps_per_hour)),
            ("substeps", substeps, _positive_int(substeps)),
            ("setpoint_period_hours", setpoint_period_hours, _positive_int(setpoint_period_hours)),
            ("setpoint_range", setpoint_range, math.isfinite(low) and math.isfinite(high) and low < high),
            ("setpoint_move_max", setpoint_move_max, _move_ok(setpoint_move_max, high - low)),
            ("initial", initial, initial in ("nominal", "random")),
            ("ore_noise", ore_noise, 0 <= ore_noise < 1),
            ("ore_hold", ore_hold, ore_hold in ORE_HOLDS),
            ("density_control", density_control, density_control in ("pi", "off")),
            ("action_scale", action_scale, action_scale > 0),
            ("middlings_bound", middlings_bound, 0 < middlings_bound < 1),
            ("reward_lambda", reward_lambda, reward_lambda >= 0),
        ):
            if not ok:
                raise ValueError(f"PSVInterfaceEnv: {name}={value!r} is not allowed")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"PSVInterfaceEnv: dtype={dtype!r}; allowed: torch.float32, torch.float64")
        self.plant = params or PSVParams()
        self.dtype_ = dtype
        self.episode_hours, self.steps_per_hour, self.substeps = episode_hours, steps_per_hour, substeps
        self.plant_dt = SECONDS_PER_HOUR / steps_per_hour
        self.setpoint_period_hours = setpoint_period_hours
        self.setpoint_range, self.setpoint_move_max = (low, high), setpoint_move_max
        self.initial, self.density_control = initial, density_control
        self.density_setpoint, self.reward_lambda = float(density_setpoint), float(reward_lambda)
        self.gains = pi_gains or PSVPIGains()

        p = self.plant
        if plant_copies is None:
            plant_td = p.to_tensordict(self.batch_size, dtype=dtype)
        else:
            plant_td = self._copies_tensordict(p, plant_copies, dtype)
        self._coeffs = plant_coefficients(plant_td.to(self.device))
        nominal_state, nominal = nominal_inputs(p)  # F_m_bar of eq 4.33 holds the nominal interface
        self.nominal_middlings_flow = float(nominal.middlings_flow)
        self.nominal_tailings_flow = p.tailings_flow
        f_m_bar = self.nominal_middlings_flow
        self.middlings_bounds = ((1 - middlings_bound) * f_m_bar, (1 + middlings_bound) * f_m_bar)  # eq 4.33
        self.action_flow = action_scale * self.nominal_middlings_flow  # m^3/s at |a| = 1
        self._nominal_state = PSVState(*(x.to(self.device, dtype) for x in nominal_state))
        self._density_pi = PSVPIController(self.nominal_middlings_flow, p.tailings_flow, self.gains, dt_hours=1.0)

        self._generator = torch.Generator()
        self._generator.manual_seed(0 if seed is None else int(seed))
        self._fixed_schedule = self._parse_schedule(schedule)
        self.schedule = torch.zeros(*self.batch_size, episode_hours, dtype=dtype, device=self.device)

        # ore disturbance (§4.4.2); the profile is looked up per copy, by each copy's own clock
        self._profile: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None = None
        self._noise: WhiteNoiseOre | None = None
        self._hours_stepped = 0  # the noise's "hour" counter (held draws change every env step)
        if isinstance(ore, OreProfile) or (isinstance(ore, (str, Path)) and str(ore) not in ("constant", "noise")):
            profile = ore if isinstance(ore, OreProfile) else load_ore_profile(ore)
            ProfileOre(p, profile)  # its checks (bitumen + connate water < 1)
            self._profile = (
                torch.tensor(profile.time_h, dtype=torch.float64, device=self.device),
                torch.tensor(profile.bitumen_fraction, dtype=torch.float64, device=self.device),
                None if profile.ore_flow is None else torch.tensor(profile.ore_flow, dtype=dtype, device=self.device),
            )
        elif ore == "noise":
            self._noise = WhiteNoiseOre(
                p, ore_noise, seed=self._noise_seed(seed), hold=ore_hold, batch_shape=self.batch_size
            )
        self.ore = ore
        nominal_ore = ore_fractions(p, dtype=torch.float64).to(self.device, dtype)
        self._constant_ore = nominal_ore.expand(*self.batch_size, N_CLASSES)
        self._make_specs()

    def _copies_tensordict(self, base: PSVParams, copies: Sequence[PSVParams], dtype: torch.dtype) -> TensorDict:
        """Per-copy parameters ``[*batch_size]``; copies may differ from ``base`` in SPREAD_FIELDS only."""
        copies = list(copies)
        if len(copies) != self.batch_size.numel() or not self.batch_size:
            raise ValueError(
                f"PSVInterfaceEnv: plant_copies has {len(copies)} plants; batch_size={tuple(self.batch_size)} needs one per copy"
            )
        for i, q in enumerate(copies):
            other = {f.name for f in dataclasses.fields(PSVParams) if getattr(q, f.name) != getattr(base, f.name)}
            if other - set(SPREAD_FIELDS):
                raise ValueError(
                    f"PSVInterfaceEnv: plant_copies[{i}] differs from params in {sorted(other - set(SPREAD_FIELDS))};"
                    f" only {list(SPREAD_FIELDS)} may vary per copy (the operating point is params')"
                )
        return torch.stack([q.to_tensordict(dtype=dtype) for q in copies]).reshape(self.batch_size)

    @property
    def episode_steps(self) -> int:
        """Control steps (hours) of an episode, the name the evaluation reads (as the QT env's)."""
        return self.episode_hours

    @staticmethod
    def _noise_seed(seed: int | None) -> int:
        return (0 if seed is None else int(seed)) + 104_729  # its own stream, apart from the setpoint draws

    def _parse_schedule(self, schedule) -> torch.Tensor | None:
        hours = self.episode_hours
        if isinstance(schedule, str):
            if schedule == "random":
                return None
            if schedule != "constant":
                raise ValueError(
                    f"PSVInterfaceEnv: schedule={schedule!r}; allowed: 'random', 'constant', a number, rows or a tensor"
                )
            schedule = self.plant.thesis_level_nominal
        if isinstance(schedule, (int, float)):
            values = torch.full((hours,), float(schedule), dtype=torch.float64)
        elif isinstance(schedule, torch.Tensor):
            values = schedule.to(torch.float64)
            if values.shape not in ((hours,), (*self.batch_size, hours)):
                raise ValueError(
                    f"schedule must have shape ({hours},) or (*batch_size, {hours}), got {tuple(values.shape)}"
                )
        else:
            values = expand_level_schedule(schedule, hours)
        if not bool(torch.isfinite(values).all()):
            raise ValueError("PSVInterfaceEnv: schedule values must be finite")
        return values.to(self.device, self.dtype_).expand(*self.batch_size, hours).clone()

    # ---------------------------------------------------------------- specs
    def _make_specs(self) -> None:
        shape, dev, dt = self.batch_size, self.device, self.dtype_
        p = self.plant

        def scalar(lo: float | None = None, hi: float | None = None):
            if lo is None:
                return Unbounded(shape=(*shape, 1), dtype=dt, device=dev)
            return Bounded(lo, hi, shape=(*shape, 1), dtype=dt, device=dev)

        def fractions():
            return Bounded(0.0, 1.0, shape=(*shape, N_CLASSES), dtype=dt, device=dev)

        f_t_lo, f_t_hi = ((1 + s * self.gains.bound) * p.tailings_flow for s in (-1, 1))  # eq 4.49
        self.observation_spec = Composite(
            plant=Composite(
                froth_volume=scalar(0.0, p.settling_volume),
                middlings_volume=scalar(0.0, p.settling_volume),
                froth=fractions(),
                middlings=fractions(),
                tailings=fractions(),
                mixer=fractions(),
                F_m=scalar(*self.middlings_bounds),
                F_t=scalar(f_t_lo, f_t_hi),
                shape=shape,
            ),
            measurement=Composite(
                interface=scalar(),
                interface_change=scalar(),
                tailings_density=scalar(),
                recovery_rate=scalar(),
                froth_flow=scalar(),
                ore_bitumen=scalar(),
                bitumen_in=scalar(),
                bitumen_froth=scalar(),
                froth_water_solids=scalar(),
                bitumen_held_change=scalar(),
                froth_bitumen_change=scalar(),
                recovery_rate_window=scalar(),
                recovery_rate_corrected=scalar(),
                tailings_density_max=scalar(),
                interface_min=scalar(),
                interface_max=scalar(),
                flow_cut=scalar(),
                shape=shape,
            ),
            setpoint=Composite(interface=scalar(), interface_error=scalar(), tailings_density=scalar(), shape=shape),
            controller=Composite(density_error=scalar(), shape=shape),
            expert=Composite(action=scalar(-1.0, 1.0), shape=shape),
            time_step=Unbounded(shape=(*shape, 1), dtype=torch.int64, device=dev),
            shape=shape,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*shape, 1), dtype=dt, device=dev)
        self.reward_spec = Unbounded(shape=(*shape, 1), dtype=dt, device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=dev),
            shape=shape,
        )

    # ---------------------------------------------------------------- helpers
    def _thesis_level(self, froth_volume: torch.Tensor) -> torch.Tensor:
        """Interface on the thesis scale (m) from V_f (eq 4.28, affine map of docs/psv_model.md)."""
        c = self._coeffs
        level = froth_volume / c.area.unsqueeze(-1)
        nominal, per_metre = c.thesis_level_nominal.unsqueeze(-1), c.thesis_level_per_metre.unsqueeze(-1)
        return nominal + (level - c.froth_thickness.unsqueeze(-1)) * per_metre

    def _random_schedules(self, start_level: torch.Tensor) -> torch.Tensor:
        """``[n, episode_hours]`` setpoints: a new one every ``setpoint_period_hours`` (§4.4.2)."""
        n, hours, period = start_level.shape[0], self.episode_hours, self.setpoint_period_hours
        segments = -(-hours // period)
        low, high = self.setpoint_range
        u = torch.rand(n, segments, generator=self._generator, dtype=torch.float64)
        if self.setpoint_move_max is None:
            levels = low + (high - low) * u
        else:
            moves = self.setpoint_move_max * (2.0 * u - 1.0)  # eq 4.41: |move| <= 1.2 m
            level = start_level.to(torch.float64).cpu()
            columns = []
            for k in range(segments):
                proposed = level + moves[:, k]
                # mirrored at the range's ends (a move is at most half the range wide)
                level = torch.where((proposed < low) | (proposed > high), level - moves[:, k], proposed)
                columns.append(level)
            levels = torch.stack(columns, dim=-1)
        return levels.repeat_interleave(period, dim=-1)[:, :hours].to(self.device, self.dtype_)

    def _ore_at(self, time_step: torch.Tensor, minute: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Ore fractions ``[*B, 6]`` and flow ``[*B]`` at minute ``minute`` of each copy's hour."""
        shape = self.batch_size
        flow = self._coeffs.area.new_full(shape, self.plant.ore_flow)
        if self._noise is not None:
            fractions, _ = self._noise(self._hours_stepped, minute)
            return fractions.to(self.device, self.dtype_), flow
        if self._profile is None:
            return self._constant_ore, flow
        times, bitumen, flows = self._profile
        t = time_step.reshape(shape).to(torch.float64) + minute / self.steps_per_hour
        idx = torch.searchsorted(times, t.reshape(-1), right=True).reshape(shape) - 1  # zero-order hold
        fractions = ore_fractions(self.plant, bitumen[idx], dtype=torch.float64).to(self.dtype_)
        if flows is not None:
            flow = flows[idx]
        return fractions, flow

    def _expert_move(
        self, level: torch.Tensor, setpoint: torch.Tensor, previous_level: torch.Tensor, previous_setpoint: torch.Tensor
    ) -> torch.Tensor:
        """The interface PI's normalised move (:func:`~psvrl.controllers.psv_pi.interface_move`).

        Levels are in thesis m; the gains of :class:`PSVPIGains` are per model metre.
        """
        g, per_metre = self.gains, self.plant.thesis_level_per_metre
        move = interface_move(
            g.interface_kp, g.interface_ti, g.interface_setpoint_weight,
            level / per_metre, previous_level / per_metre, setpoint / per_metre, previous_setpoint / per_metre,
        )  # fmt: skip
        return (move / self.action_flow).clamp(-1.0, 1.0)

    def _observe(
        self,
        state: PSVState,
        inputs: PSVInputs,
        time_step: torch.Tensor,
        previous_level: torch.Tensor | None,
        previous_error: torch.Tensor | None,
        ore_bitumen: torch.Tensor,
    ) -> dict:
        o = outputs(state, inputs, self._coeffs)
        level = self._thesis_level(state.froth_volume.unsqueeze(-1))
        setpoint = self._setpoint_at(time_step)
        error = level - setpoint  # eq 4.35
        return {
            ("measurement", "interface"): level,
            ("measurement", "interface_change"): (
                torch.zeros_like(level) if previous_level is None else level - previous_level
            ),
            ("measurement", "tailings_density"): o.tailings_density.unsqueeze(-1),
            ("measurement", "recovery_rate"): o.recovery_rate.unsqueeze(-1),
            ("measurement", "froth_flow"): o.froth_flow.unsqueeze(-1),
            ("measurement", "ore_bitumen"): ore_bitumen,
            ("setpoint", "interface"): setpoint,
            ("setpoint", "interface_error"): error,
            ("setpoint", "tailings_density"): torch.full_like(level, self.density_setpoint),
            ("expert", "action"): self._expert_move(
                level,
                setpoint,
                level if previous_level is None else previous_level,
                # the setpoint the previous hour ran for: I_prev - e_prev (eq 4.35)
                setpoint if previous_error is None else previous_level - previous_error,
            ),
        }

    def _setpoint_at(self, time_step: torch.Tensor) -> torch.Tensor:
        idx = time_step.clamp_max(self.episode_hours - 1)  # past the schedule's end the last value holds
        return torch.gather(self.schedule, -1, idx)

    @staticmethod
    def _plant_entries(state: PSVState, f_m: torch.Tensor, f_t: torch.Tensor) -> dict:
        return {
            ("plant", "froth_volume"): state.froth_volume.unsqueeze(-1),
            ("plant", "middlings_volume"): state.middlings_volume.unsqueeze(-1),
            ("plant", "froth"): state.froth,
            ("plant", "middlings"): state.middlings,
            ("plant", "tailings"): state.tailings,
            ("plant", "mixer"): state.mixer,
            ("plant", "F_m"): f_m,
            ("plant", "F_t"): f_t,
        }

    @staticmethod
    def _state_of(td: TensorDictBase) -> PSVState:
        plant = td.get("plant")
        return PSVState(
            plant.get("froth_volume").squeeze(-1),
            plant.get("middlings_volume").squeeze(-1),
            plant.get("froth"),
            plant.get("middlings"),
            plant.get("tailings"),
            plant.get("mixer"),
        )

    # ---------------------------------------------------------------- EnvBase API
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        shape, dev, dt = self.batch_size, self.device, self.dtype_
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(shape)
        else:
            mask = torch.ones(shape, dtype=torch.bool, device=dev)
        flat_mask = mask.reshape(-1)
        n = int(flat_mask.sum())
        numel = shape.numel()

        # fresh rows: nominal steady state, the froth volume at the start level
        nominal_level = torch.full((n,), self.plant.thesis_level_nominal, dtype=torch.float64)
        if self.initial == "random":
            low, high = self.setpoint_range
            start_level = low + (high - low) * torch.rand(n, generator=self._generator, dtype=torch.float64)
        else:
            start_level = nominal_level
        if self._fixed_schedule is not None:
            new_schedule = self._fixed_schedule.reshape(numel, -1)[flat_mask]
        else:
            new_schedule = self._random_schedules(start_level)
        p = self.plant
        froth_thickness = p.froth_thickness + (start_level - p.thesis_level_nominal) / p.thesis_level_per_metre
        froth_volume = (froth_thickness * self.plant.area).to(dev, dt)
        fresh = PSVState(
            froth_volume,
            self._nominal_state.middlings_volume + self._nominal_state.froth_volume - froth_volume,
            *(x.expand(n, N_CLASSES) for x in self._nominal_state[2:]),
        )

        has_state = tensordict is not None and ("plant", "froth_volume") in tensordict.keys(True)
        keep_old = has_state and not bool(mask.all())
        if keep_old:
            state = self._state_of(tensordict)
            state = PSVState(*(x.reshape(numel, *x.shape[len(shape):]).clone() for x in state))
            f_m = tensordict["plant", "F_m"].reshape(numel, 1).clone()
            f_t = tensordict["plant", "F_t"].reshape(numel, 1).clone()
            t = tensordict["time_step"].reshape(numel, 1).clone()
            density_error = tensordict["controller", "density_error"].reshape(numel, 1).clone()
        else:
            state = PSVState(*(torch.zeros(numel, *x.shape[1:], dtype=dt, device=dev) for x in fresh))
            f_m = torch.zeros(numel, 1, dtype=dt, device=dev)
            f_t = torch.zeros_like(f_m)
            t = torch.zeros(numel, 1, dtype=torch.int64, device=dev)
            density_error = torch.zeros_like(f_m)
        # the schedules live here, not in the tensordict: a partial reset keeps the other rows'
        # (TorchRL's reset hands `_reset` without the observations, so has_state is False then)
        schedule = self.schedule.reshape(numel, -1).clone()
        for old, new in zip(state, fresh):
            old[flat_mask] = new
        f_m[flat_mask] = self.nominal_middlings_flow
        f_t[flat_mask] = self.nominal_tailings_flow
        t[flat_mask] = 0
        schedule[flat_mask] = new_schedule
        self.schedule = schedule.reshape(*shape, self.episode_hours)
        state = PSVState(*(x.reshape(torch.Size([*shape, *x.shape[1:]])) for x in state))
        f_m, f_t, t = f_m.reshape(*shape, 1), f_t.reshape(*shape, 1), t.reshape(*shape, 1)
        density_error = density_error.reshape(*shape, 1)

        if self._noise is None:
            fractions, flow = self._ore_at(t, 0)
        else:  # the nominal grade: a reset draws no noise, so kept rows see the same noise stream
            fractions, flow = self._constant_ore, self._coeffs.area.new_full(shape, self.plant.ore_flow)
        inputs = self._inputs(f_m, f_t, flow, fractions)
        obs = self._observe(state, inputs, t, None, None, fractions[..., BITUMEN].sum(-1, keepdim=True))
        # no hour run yet: empty integrals; the window RRs start at eq 4.13, the rest at the state
        zero = torch.zeros_like(obs["measurement", "interface"])
        rr = obs["measurement", "recovery_rate"]
        obs.update(
            {
                ("measurement", "bitumen_in"): zero,
                ("measurement", "bitumen_froth"): zero.clone(),
                ("measurement", "froth_water_solids"): zero.clone(),
                ("measurement", "bitumen_held_change"): zero.clone(),
                ("measurement", "froth_bitumen_change"): zero.clone(),
                ("measurement", "recovery_rate_window"): rr.clone(),
                ("measurement", "recovery_rate_corrected"): rr.clone(),
                ("measurement", "tailings_density_max"): obs["measurement", "tailings_density"].clone(),
                ("measurement", "interface_min"): obs["measurement", "interface"].clone(),
                ("measurement", "interface_max"): obs["measurement", "interface"].clone(),
                ("measurement", "flow_cut"): zero.clone(),
            }
        )
        # a fresh row's PI memory is its present error (no kick on its first move)
        fresh_density_error = obs["measurement", "tailings_density"] - self.density_setpoint
        density_error = torch.where(mask.unsqueeze(-1), fresh_density_error, density_error)
        if keep_old:  # kept rows: every observed value exactly as it was
            keep = ~mask.unsqueeze(-1)
            for key in obs:
                obs[key] = torch.where(keep, tensordict[key], obs[key])
        out = {
            **self._plant_entries(state, f_m, f_t),
            **obs,
            ("controller", "density_error"): density_error,
            "time_step": t,
            "done": torch.zeros(*shape, 1, dtype=torch.bool, device=dev),
            "terminated": torch.zeros(*shape, 1, dtype=torch.bool, device=dev),
        }
        return TensorDict(out, batch_size=shape, device=dev)

    def _inputs(self, f_m: torch.Tensor, f_t: torch.Tensor, ore_flow: torch.Tensor, ore: torch.Tensor) -> PSVInputs:
        flood = torch.full_like(ore_flow, self.plant.flood_flow)
        return PSVInputs(f_m.squeeze(-1), f_t.squeeze(-1), ore_flow, flood, ore)

    def _bitumen_held(self, state: PSVState) -> tuple[torch.Tensor, torch.Tensor]:
        """Bitumen volumes (m^3, ``[*B, 1]``) held in the froth, and in the whole plant.

        The whole plant is froth, middlings, tailings and the feed mixer: with the step's
        outflows it closes the bitumen balance. The froth's holdup is what the inventory-corrected
        RR corrects for (docs/psv_model.md, "Recovery over a window").
        """
        c = self._coeffs
        froth = state.froth_volume * state.froth[..., BITUMEN].sum(-1)
        plant = (
            froth
            + state.middlings_volume * state.middlings[..., BITUMEN].sum(-1)
            + c.tailings_volume * state.tailings[..., BITUMEN].sum(-1)
            + c.mixer_volume * state.mixer[..., BITUMEN].sum(-1)
        )
        return froth.unsqueeze(-1), plant.unsqueeze(-1)

    def _cut_to_feed(
        self, f_m: torch.Tensor, f_t: torch.Tensor, feed: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Effective (F_m, F_t) with F_f = F_fd - F_m - F_t >= 0 (§4.2.5), and the flow cut (m^3/s).

        The vessel cannot deliver more than its feed: F_t (the sanding loop, §4.4.4) is kept
        first, F_m gives way. ``feed`` is the least feed flow of the coming hour, so the cut
        holds for every minute of it (the plant's own starving never acts then).
        """
        f_t_eff = torch.minimum(f_t, feed)
        f_m_eff = torch.minimum(f_m, feed - f_t_eff)
        return f_m_eff, f_t_eff, (f_m - f_m_eff) + (f_t - f_t_eff)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = self._state_of(tensordict)
        t = tensordict.get("time_step")
        action = tensordict.get("action").clamp(-1.0, 1.0)
        f_m = (tensordict["plant", "F_m"] + action * self.action_flow).clamp(*self.middlings_bounds)  # eqs 4.32-4.33

        density = tensordict["measurement", "tailings_density"]
        density_error = density - self.density_setpoint
        f_t = tensordict["plant", "F_t"]
        if self.density_control == "pi":
            zero = torch.zeros_like(density)
            started = torch.ones(density.shape, dtype=torch.bool, device=self.device)
            memory = PSVPIState(zero, zero, tensordict["controller", "density_error"], started)
            setpoint = torch.full_like(density, self.density_setpoint)
            _, f_t, _ = self._density_pi(memory, zero, zero, density, setpoint, f_m, f_t)  # only its F_t is used

        # the hour's ore, drawn in minute order (the same stream as drawing it minute by minute)
        ore = [self._ore_at(t, minute) for minute in range(self.steps_per_hour)]
        least_feed = torch.stack([flow for _, flow in ore]).amin(0).unsqueeze(-1) + self.plant.flood_flow
        f_m, f_t, flow_cut = self._cut_to_feed(f_m, f_t, least_feed)

        c = self._coeffs
        froth_before, held_before = self._bitumen_held(state)
        ore_bitumen = torch.zeros_like(f_m)
        bitumen_in = torch.zeros_like(f_m)
        bitumen_froth = torch.zeros_like(f_m)
        froth_out = torch.zeros_like(f_m)
        excess_t = c.species_excess[..., 0, :]
        rho_t_max = tensordict["measurement", "tailings_density"]
        level_min = level_max = tensordict["measurement", "interface"]
        for fractions, flow in ore:
            inputs = self._inputs(f_m, f_t, flow, fractions)
            ore_bitumen = ore_bitumen + fractions[..., BITUMEN].sum(-1, keepdim=True)
            state, flows = step_from_coefficients(state, inputs, c, self.plant_dt, self.substeps)
            bitumen_in = bitumen_in + flows.ore_in[..., BITUMEN].sum(-1, keepdim=True)
            bitumen_froth = bitumen_froth + flows.froth_out[..., BITUMEN].sum(-1, keepdim=True)
            froth_out = froth_out + flows.froth_volume_out.unsqueeze(-1)
            rho_t = c.rho_water.unsqueeze(-1) + (state.tailings * excess_t).sum(-1, keepdim=True)  # eq 4.6
            level = self._thesis_level(state.froth_volume.unsqueeze(-1))
            rho_t_max = torch.maximum(rho_t_max, rho_t)
            level_min, level_max = torch.minimum(level_min, level), torch.maximum(level_max, level)
        self._hours_stepped += 1
        froth_after, held_after = self._bitumen_held(state)
        froth_change, held_change = froth_after - froth_before, held_after - held_before

        t_next = t + 1
        obs = self._observe(
            state,
            inputs,
            t_next,
            tensordict["measurement", "interface"],
            tensordict["setpoint", "interface_error"],
            ore_bitumen / self.steps_per_hour,
        )
        # RR over the 2 h supervisory step (§4.3.6 lab sample): this hour and the previous one
        window_in = bitumen_in + tensordict["measurement", "bitumen_in"]
        window_froth = bitumen_froth + tensordict["measurement", "bitumen_froth"]
        window_froth_change = froth_change + tensordict["measurement", "froth_bitumen_change"]
        obs.update(
            {
                ("measurement", "bitumen_in"): bitumen_in,
                ("measurement", "bitumen_froth"): bitumen_froth,
                ("measurement", "froth_water_solids"): froth_out - bitumen_froth,
                ("measurement", "bitumen_held_change"): held_change,
                ("measurement", "froth_bitumen_change"): froth_change,
                ("measurement", "recovery_rate_window"): window_froth / window_in,
                ("measurement", "recovery_rate_corrected"): (window_froth + window_froth_change) / window_in,
                ("measurement", "tailings_density_max"): rho_t_max,
                ("measurement", "interface_min"): level_min,
                ("measurement", "interface_max"): level_max,
                ("measurement", "flow_cut"): flow_cut,
            }
        )
        # eq 4.37 with the setpoint this hour was run for
        tracking = (obs["measurement", "interface"] - tensordict["setpoint", "interface"]).abs()
        reward = -(tracking + self.reward_lambda * action.abs())
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        out = {
            **self._plant_entries(state, f_m, f_t),
            **obs,
            ("controller", "density_error"): density_error,
            "time_step": t_next,
            "reward": reward,
            "done": done,
            "terminated": done.clone(),
        }
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))
        if self._noise is not None:
            self._noise.generator.manual_seed(self._noise_seed(seed))
