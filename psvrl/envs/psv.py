"""The PSV as a batched TorchRL env at its own rate, and the PSV-specific parts of its hour.

:class:`PSVPlantEnv` steps the plant one 1-minute iteration at a time (§4.3.5) with the ore
disturbance and the interface setpoint schedule; :class:`FeedCut` and :class:`RecoveryWindow`
are the two hour-level transforms that need the PSV's physics (the feed a withdrawal cannot
exceed, §4.2.5; the recovery over the 2 h supervisory window, §4.3.6). The task env of the
interface agent composes them with the generic transforms of :mod:`psvrl.envs.transforms`
and the controllers in :func:`psvrl.envs.psv_factory.make_psv_env`.
"""

from __future__ import annotations

import bisect
import collections
import csv
import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, Transform

from psvrl.envs.plants.psv import (
    BITUMEN,
    CLASSES,
    SECONDS_PER_HOUR,
    PSVCoefficients,
    PSVInputs,
    PSVParams,
    PSVState,
    nominal_inputs,
    ore_fractions,
    outputs,
    plant_coefficients,
    step_from_coefficients,
    to_thesis_level,
)
from psvrl.envs.plants.psv_disturbances import (
    ORE_HOLDS,
    BlockOre,
    MixedOre,
    OreProfile,
    ProfileOre,
    WhiteNoiseOre,
    load_ore_profile,
)
from psvrl.envs.plants.psv_scalar import minute, scalar_coefficients, scalar_state
from psvrl.envs.transforms import kept_on_partial_reset
from psvrl.files import check_input_file, check_input_size
from psvrl.limits import check_size

__all__ = [
    "CONTROL_MINUTES",
    "PSV_STANDARD_SCHEDULE",
    "SPREAD_FIELDS",
    "FeedCut",
    "PSVPlantEnv",
    "RecoveryWindow",
    "expand_level_schedule",
    "read_level_schedule_csv",
]

N_CLASSES = len(CLASSES)
# The plant parameters that may differ between the copies of one env (task.param_spread): the
# settling physics (eqs 4.4-4.5: particle sizes, viscosity), the least known of the model.
# Geometry, ore and flows stay shared, so F_m-bar, the eq 4.33 bounds and the start are the
# nominal plant's, as an operator's design values are for a plant that is not quite known.
# ores the env draws itself (anything else is a profile: an OreProfile or a CSV path)
GENERATED_ORES = ("constant", "noise", "blocks", "mix")
SPREAD_FIELDS = ("bitumen_diameters", "solids_diameters", "viscosity")
# what may differ between copies of one env: the settling parameters (task.param_spread) and the
# middlings nozzle's depth (task.nozzle_depth_spread); not the operating point
COPY_FIELDS = (*SPREAD_FIELDS, "nozzle_depth")
# the control step's allowed lengths (min): the thesis's hour (§4.3.5) and the plant-floor
# layering's 1-30 min (docs/psv_model.md), divisors of 60 so that the hourly ore draws, the
# setpoint schedule's hours and the supervisor's blocks hold whole control steps
CONTROL_MINUTES = (1, 2, 3, 4, 5, 6, 10, 12, 15, 20, 30, 60)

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
    check_input_file(path, "interface setpoint schedule")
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


def _thesis_level(froth_volume: torch.Tensor, c: PSVCoefficients) -> torch.Tensor:
    """Interface on the thesis scale (m) from V_f (eq 4.28, affine map of docs/psv_model.md)."""
    level = froth_volume / c.area.unsqueeze(-1)
    nominal, per_metre = c.thesis_level_nominal.unsqueeze(-1), c.thesis_level_per_metre.unsqueeze(-1)
    return nominal + (level - c.froth_thickness.unsqueeze(-1)) * per_metre


def _tailings_density(state: PSVState, c: PSVCoefficients, excess_tailings: torch.Tensor) -> torch.Tensor:
    """eq 4.6 for the tailings (kg/m^3, ``[*B, 1]``), as :func:`outputs` gives it, without the rates."""
    return c.rho_water.unsqueeze(-1) + (state.tailings * excess_tailings).sum(-1, keepdim=True)


def plant_minute(
    state: PSVState, inputs: PSVInputs, c: PSVCoefficients, excess_tailings: torch.Tensor, dt: float, substeps: int
) -> tuple[PSVState, tuple[torch.Tensor, ...]]:
    """One plant step of the batched env (:func:`step_from_coefficients`, §4.3.5) and what every
    step measures cheaply, each ``[*B, 1]``: the ore's bitumen fraction, the step's bitumen in and
    out with the froth, its froth volume out, the tailings density (eq 4.6) and the interface on
    the thesis scale (eq 4.28). One function so that ``compile_core=True`` compiles it as one graph."""
    state, flows = step_from_coefficients(state, inputs, c, dt, substeps)
    return state, (
        inputs.ore[..., BITUMEN].sum(-1, keepdim=True),
        flows.ore_in[..., BITUMEN].sum(-1, keepdim=True),
        flows.froth_out[..., BITUMEN].sum(-1, keepdim=True),
        flows.froth_volume_out.unsqueeze(-1),
        _tailings_density(state, c, excess_tailings),
        _thesis_level(state.froth_volume.unsqueeze(-1), c),
    )


@functools.cache
def _compiled_plant_minute() -> Callable[..., tuple[PSVState, tuple[torch.Tensor, ...]]]:
    # Built on first use and shared by all envs, so an env stays picklable. Shapes are static per
    # env (batch_locked): each new batch shape compiles once (about 5-15 s on a 2-core CPU).
    return torch.compile(plant_minute, dynamic=False, fullgraph=True)


def _positive_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def _move_ok(move_max: float | None, width: float) -> bool:
    return move_max is None or 0 < move_max <= width / 2  # mirroring needs a move under half the range


class PSVPlantEnv(EnvBase):
    """The PSV at its own rate: one step is one plant iteration (1 minute, §4.3.5).

    Description:
        The Primary Separation Vessel of :mod:`psvrl.envs.plants.psv` (eqs 4.1-4.13 as
        corrected in ``docs/psv_model.md``) with its exogenous signals: the ore disturbance
        (constant, ±30 % white noise of the bitumen content, §4.4.2, or a CSV profile) and
        the interface setpoint schedule of the interface task (one value per hour). Nothing
        here is a controller: the flows are commands from outside. The task env of
        :func:`psvrl.envs.psv_factory.make_psv_env` holds them for a control step of
        ``control_minutes`` (an hour in the thesis: :class:`~psvrl.envs.transforms.MultiRateHold`
        runs this env's :meth:`advance` 60 times and :meth:`observe` once), moves F_m by the agent's action
        and runs the sanding PI and the expert as transforms (``docs/psv_model.md``, "The
        task env: an hour of transforms").

    Action Space:
        ``("command", "F_m")``, ``("command", "F_t")``: the middlings and tailings withdrawals
        (m^3/s) for the coming step, applied as given (the plant itself starves a withdrawal
        the feed cannot supply, §4.2.5). The spec bounds are eq 4.33's ±``middlings_bound`` and
        eq 4.49's ±``tailings_bound`` around the nominal flows.

    Observation Space (named keys; scalars are ``[..., 1]``):
        ``("plant", ...)``: the plant state (``froth_volume``, ``middlings_volume`` in m^3;
        ``froth``, ``middlings``, ``tailings``, ``mixer`` volume fractions ``[..., 6]``) and the
        flows ``F_m``, ``F_t`` applied in the last step (m^3/s).
        ``("measurement", ...)``: ``interface`` (thesis m, eq 4.28 mapped), ``tailings_density``
        (kg/m^3, eq 4.6), ``recovery_rate`` (eq 4.13), ``froth_flow`` (m^3/s), ``ore_bitumen``
        (the ore's bitumen volume fraction in the last step); over the last step:
        ``bitumen_in`` (m^3 of bitumen in with the ore), ``bitumen_froth`` (out with the
        froth), ``froth_volume_out`` (m^3 of froth overflow); the bitumen holdups
        ``froth_bitumen_holdup`` (froth) and ``bitumen_holdup`` (the whole plant, mixer
        included), m^3. ``("setpoint", ...)``: ``interface`` (thesis m) of the control step
        the coming plant step belongs to, ``tailings_density`` (kg/m^3, the sanding loop's).
        ``"time_step"``: that control step's index; ``("clock", "plant_step")``: plant steps
        since the reset; ``("clock", "hours")``: the same in hours (what the metrics weigh a
        step by). ``("measurement", "ore_grade")`` with an ``analyser`` only.

    Rewards:
        eq 4.37 at the plant rate: ``-|I(k+1) - I_SP(k)|`` in thesis m, the setpoint the step
        was run for. The task env's hourly reward is the last minute's (eq 4.37 as printed).

    Starting State:
        The nominal steady state (``psvrl.envs.plants.psv.nominal_inputs``), F_m = F_m_bar,
        F_t = F_t_bar. ``initial="nominal"``: the interface at 23.5 m; ``"random"``: the froth
        volume moved so the interface is uniform in the setpoint range (the steady
        compositions do not depend on the interface, so F_m_bar still holds it). A reset draws
        no ore noise. The schedules are the env's only per-row memory outside the tensordict:
        a partial reset draws new ones for the reset rows and keeps the others'.

    Episode End:
        Never terminates; the task env's :class:`~torchrl.envs.StepCounter` truncates after
        ``episode_hours`` control steps. Past the schedule's end the last setpoint holds.

    Arguments:
        params: the plant (one for every copy).
        batch_size: ``()`` or ``(N,)``.
        episode_hours: length of a setpoint schedule in control steps (4000 h, §4.4.2);
            ``episode_steps`` is the same number (the task env's steps).
        steps_per_hour: plant iterations per hour (60: the 1-minute iterations of §4.3.5); substeps: plant
            sub-steps per iteration.
        schedule: ``"random"``, ``"constant"`` (the nominal 23.5 m: the regulated-interface
            baseline of Table 4.3), a number (constant level), rows ``(time_h, level)``, a
            tensor ``[episode_hours]`` or ``[*batch_size, episode_hours]`` (thesis m), or
            ``"held"``: the setpoint is an input, each step's ``("setpoint", "interface")``
            held into its output (a supervisor writes it, :mod:`psvrl.envs.hierarchy`), the
            start level at reset.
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
        density_setpoint: the sanding loop's setpoint, kg/m^3 (1460: 20 under the 1480
            threshold of §4.4.4), observed as ``("setpoint", "tailings_density")``.
        middlings_bound: eq 4.33's ±20 % (the F_m bounds); tailings_bound: eq 4.49's ±20 %.
        seed: seeds setpoint draws, random starts and the ore noise.
        dtype: of every floating tensor (float32 by default; the plant conserves species to
            round-off in either).
        plant_copies: one PSVParams per copy (batched envs only), differing from ``params`` in
            :data:`SPREAD_FIELDS` only: each copy settles by its own physics, while F_m-bar, the
            bounds and the start state are ``params``' (robustness studies, ``task.param_spread``).
        control_minutes: the control step (the task env's step, the low-level loops' period) in
            minutes, one of :data:`CONTROL_MINUTES`: 60 (§4.3.5) or a plant-floor loop's 1-30.
            ``episode_hours`` and the setpoint schedule stay in hours (a schedule's hour holds
            for each of its control steps); ``time_step`` counts control steps.
        analyser: an on-line ore-grade analyser (the plant-floor layering): ``(noise, delay)``
            writes ``("measurement", "ore_grade")``, the ore's bitumen volume fraction of the
            plant step ``delay`` steps before the control step's last, times ``1 + noise e``
            (``e`` standard normal, its own stream, one draw per control step). None: no key.
        scalar: step on Python floats (:mod:`psvrl.envs.plants.psv_scalar`, float64 whatever
            ``dtype``) instead of torch's batched step; only at batch size ``()``, where each of
            the torch step's ~150 tensor operations costs its dispatch and an hour of 60 minutes
            took about 30 ms. None (the default): floats at batch size ``()``, torch otherwise.
            The state and the measurements go back into tensors of ``dtype`` at the end of each
            control step (:meth:`sync`, :meth:`observe`), so a float32 env rounds its state to
            float32 once an hour instead of every minute (``tests/envs/test_psv_scalar_env.py``
            holds it to the float64 torch env).
        compile_core: torch's batched step (:func:`plant_minute`) as one ``torch.compile`` graph
            (inductor, static shapes: each batch shape compiles once, at its first step). About
            4x the eager env's rate at 64 copies and more at 1024 (docs/results/benchmarks.md);
            the compiled kernels round differently, so trajectories differ from the eager step's
            by float32 rounding (``tests/envs/test_psv_compiled.py`` holds both to the float64 env).
            Needs ``scalar=False``; None for ``scalar`` then means False.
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
        density_setpoint: float = 1460.0,
        middlings_bound: float = 0.2,
        tailings_bound: float = 0.2,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        plant_copies: Sequence[PSVParams] | None = None,
        scalar: bool | None = None,
        control_minutes: int = 60,
        analyser: tuple[float, int] | None = None,
        compile_core: bool = False,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        if scalar is None:
            scalar = len(self.batch_size) == 0 and torch.device(device).type == "cpu" and not compile_core
        if scalar and len(self.batch_size) != 0:
            raise ValueError(f"PSVPlantEnv: scalar=True needs batch_size=(), not {tuple(self.batch_size)}")
        if not isinstance(compile_core, bool):
            raise TypeError(f"PSVPlantEnv: compile_core={compile_core!r} must be True or False")
        if compile_core and scalar:
            raise ValueError("PSVPlantEnv: compile_core=True compiles torch's batched step; it needs scalar=False")
        self.compile_core = compile_core
        low, high = (float(x) for x in setpoint_range)
        for name, value, ok, allowed in (
            ("episode_hours", episode_hours, _positive_int(episode_hours), "an integer >= 1"),
            ("steps_per_hour", steps_per_hour, _positive_int(steps_per_hour), "an integer >= 1"),
            ("substeps", substeps, _positive_int(substeps), "an integer >= 1"),
            ("setpoint_period_hours", setpoint_period_hours, _positive_int(setpoint_period_hours), "an integer >= 1"),
            ("setpoint_range", setpoint_range, math.isfinite(low) and math.isfinite(high) and low < high,
             "finite (low, high) with low < high"),
            ("setpoint_move_max", setpoint_move_max, _move_ok(setpoint_move_max, high - low),
             "None or in (0, half the setpoint range]"),
            ("initial", initial, initial in ("nominal", "random"), "'nominal', 'random'"),
            ("ore_noise", ore_noise, 0 <= ore_noise < 1, "in [0, 1)"),
            ("ore_hold", ore_hold, ore_hold in ORE_HOLDS, f"{list(ORE_HOLDS)}"),
            ("density_setpoint", density_setpoint, math.isfinite(float(density_setpoint)), "a finite kg/m^3"),
            ("control_minutes", control_minutes, control_minutes in CONTROL_MINUTES
             and (steps_per_hour * control_minutes) % 60 == 0, (f"one of {list(CONTROL_MINUTES)} (a whole number"
             f" of plant steps of {60 / steps_per_hour:g} min each)")),
            ("analyser", analyser, analyser is None or (len(analyser) == 2 and 0 <= float(analyser[0]) < 0.5
             and not isinstance(analyser[1], bool) and isinstance(analyser[1], int) and analyser[1] >= 0),
             "None or (relative noise in [0, 0.5), delay >= 0 plant steps)"),
            ("middlings_bound", middlings_bound, 0 < middlings_bound < 1, "in (0, 1)"),
            ("tailings_bound", tailings_bound, 0 < tailings_bound < 1, "in (0, 1)"),
        ):  # fmt: skip
            if not ok:
                raise ValueError(f"PSVPlantEnv: {name}={value!r} is not allowed; allowed: {allowed}")
        check_size("episode_hours", episode_hours, option="task.episode_hours")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"PSVPlantEnv: dtype={dtype!r}; allowed: torch.float32, torch.float64")
        self.plant = params or PSVParams()
        vessel = sorted(to_thesis_level(x, self.plant) for x in (0.0, self.plant.settling_height))
        self.vessel_levels = (float(vessel[0]), float(vessel[1]))
        if not (vessel[0] <= low and high <= vessel[1]):
            raise ValueError(
                f"PSVPlantEnv: setpoint_range=({low:g}, {high:g}) m leaves the vessel, whose interface spans "
                f"{vessel[0]:.2f}-{vessel[1]:.2f} m on the thesis scale (an empty froth to an empty middlings zone)"
            )
        self.dtype_ = dtype
        self.episode_hours, self.steps_per_hour, self.substeps = episode_hours, steps_per_hour, substeps
        self.plant_dt = SECONDS_PER_HOUR / steps_per_hour
        # the control step (the low-level loops' period): 60 min in the thesis (§4.3.5), shorter
        # in the plant-floor layering (docs/psv_model.md, "The plant-floor layering")
        self.control_minutes = int(control_minutes)
        self.steps_per_control = steps_per_hour * self.control_minutes // 60
        self.control_hours = self.control_minutes / 60.0
        self.setpoint_period_hours = setpoint_period_hours
        self.setpoint_range, self.setpoint_move_max = (low, high), setpoint_move_max
        self.initial = initial
        self.density_setpoint = float(density_setpoint)
        self._ore_flow, self._flood_flow = (
            float(self.plant.ore_flow),
            float(self.plant.flood_flow),
        )  # properties, read every step

        p = self.plant
        if plant_copies is None:
            plant_td = p.to_tensordict(self.batch_size, dtype=dtype)
        else:
            plant_td = self._copies_tensordict(p, plant_copies, dtype)
        self._coeffs = plant_coefficients(plant_td.to(self.device))
        self._excess_tailings = self._coeffs.species_excess[..., 0, :]
        nominal_state, nominal = nominal_inputs(p)  # F_m_bar of eq 4.33 holds the nominal interface
        self.nominal_middlings_flow = float(nominal.middlings_flow)
        self.nominal_tailings_flow = p.tailings_flow
        f_m_bar = self.nominal_middlings_flow
        self.middlings_bounds = ((1 - middlings_bound) * f_m_bar, (1 + middlings_bound) * f_m_bar)  # eq 4.33
        self.tailings_bounds = (
            (1 - tailings_bound) * p.tailings_flow,
            (1 + tailings_bound) * p.tailings_flow,
        )  # eq 4.49
        self._nominal_state = PSVState(*(x.to(self.device, dtype) for x in nominal_state))

        self._generator = torch.Generator()
        self._generator.manual_seed(0 if seed is None else int(seed))
        self.held_setpoint = isinstance(schedule, str) and schedule == "held"
        self._fixed_schedule = None if self.held_setpoint else self._parse_schedule(schedule)
        self.schedule = torch.zeros(*self.batch_size, episode_hours, dtype=dtype, device=self.device)

        # ore disturbance (§4.4.2); the profile is looked up per copy, by each copy's own clock
        self._profile: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None = None
        self._noise: WhiteNoiseOre | BlockOre | MixedOre | None = None
        # plant steps of the env, all copies together: the noise's clock (a list, so that
        # counting is not an EnvBase attribute assignment, which costs microseconds a step)
        self._steps_taken = [0]
        if isinstance(ore, OreProfile) or (isinstance(ore, (str, Path)) and str(ore) not in GENERATED_ORES):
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
        elif ore == "blocks":  # mine blocks, transitions and drift, within the same ±ore_noise envelope
            self._noise = BlockOre(p, ore_noise, seed=self._noise_seed(seed), batch_shape=self.batch_size)
        elif ore == "mix":  # half the copies on each (the supervisor's training mix)
            self._noise = MixedOre(
                p, ore_noise, seed=self._noise_seed(seed), hold=ore_hold, batch_shape=self.batch_size
            )
        self.ore = ore
        nominal_ore = ore_fractions(p, dtype=torch.float64).to(self.device, dtype)
        self._constant_ore = nominal_ore.expand(*self.batch_size, N_CLASSES)
        # the on-line grade analyser (plant-floor layering): the last delay + 1 plant steps' grades
        self.analyser = None if analyser is None else (float(analyser[0]), int(analyser[1]))
        if self.analyser is not None:
            self._nominal_grade = nominal_ore[..., BITUMEN].sum(-1, keepdim=True).expand(*self.batch_size, 1)
            self._grade_history: collections.deque = collections.deque(maxlen=self.analyser[1] + 1)
            self._analyser_generator = torch.Generator()
            self._analyser_generator.manual_seed(self._analyser_seed(seed))
        self.scalar = bool(scalar)
        if self.scalar:  # the float step's constants (one copy)
            self._scalar_coeffs = scalar_coefficients(self._coeffs)
            self._scalar_constant_ore = self._constant_ore.tolist()
            self._scalar_draw: tuple = (None, None, None)  # the noise's last draw: (its tensor, in dtype, as floats)
            self._scalar_stash: tuple | None = None  # sync's tensors and the float state they came from
            self._scalar_profile: dict = {}  # profile row -> (fractions as floats, in dtype, ore flow)
            self._scalar_profile_rows: tuple | None = None  # every profile row's fractions (in dtype, as floats)
            c = self._coeffs
            self._scalar_level_map = tuple(
                float(x) for x in (c.area, c.thesis_level_nominal, c.froth_thickness, c.thesis_level_per_metre)
            )
            if self._profile is not None:
                self._profile_times = self._profile[0].tolist()
            self._scalar_span: tuple = (math.inf, -math.inf, None)  # the last profile row and its [start, end) hours
        self._make_specs()

    def _copies_tensordict(self, base: PSVParams, copies: Sequence[PSVParams], dtype: torch.dtype) -> TensorDict:
        """Per-copy parameters ``[*batch_size]``; copies may differ from ``base`` in COPY_FIELDS only."""
        copies = list(copies)
        if len(copies) != self.batch_size.numel() or not self.batch_size:
            raise ValueError(
                f"PSVPlantEnv: plant_copies has {len(copies)} plants; batch_size={tuple(self.batch_size)} needs one per copy"
            )
        for i, q in enumerate(copies):
            other = {f.name for f in dataclasses.fields(PSVParams) if getattr(q, f.name) != getattr(base, f.name)}
            if other - set(COPY_FIELDS):
                raise ValueError(
                    f"PSVPlantEnv: plant_copies[{i}] differs from params in {sorted(other - set(COPY_FIELDS))};"
                    f" only {list(COPY_FIELDS)} may vary per copy (the operating point is params')"
                )
        return torch.stack([q.to_tensordict(dtype=dtype) for q in copies]).reshape(self.batch_size)

    def _parse_schedule(self, schedule) -> torch.Tensor | None:
        hours = self.episode_hours
        if isinstance(schedule, str):
            if schedule == "random":
                return None
            if schedule != "constant":
                raise ValueError(
                    f"PSVPlantEnv: schedule={schedule!r}; allowed: 'random', 'constant', 'held', a number, rows or a tensor"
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
            raise ValueError("PSVPlantEnv: schedule values must be finite")
        low, high = self.vessel_levels  # a schedule file is held to the task's range (psv_factory)
        room = 1e-6 * max(abs(low), abs(high))  # a float32 schedule's round-off
        outside = ((values < low - room) | (values > high + room)).nonzero()
        if len(outside):
            hour, value = int(outside[0][-1]), float(values[tuple(outside[0])])
            raise ValueError(
                f"interface setpoint {value:g} m (from hour {hour} of the schedule) is outside the vessel, whose "
                f"interface spans {low:.2f}-{high:.2f} m on the thesis scale"
            )
        return values.to(self.device, self.dtype_).expand(*self.batch_size, hours).clone()

    @property
    def episode_steps(self) -> int:
        """Control steps of an episode (hours in the thesis's layering): the task env's steps, the
        name the evaluation reads."""
        return self.episode_hours * 60 // self.control_minutes

    @staticmethod
    def _noise_seed(seed: int | None) -> int:
        return (0 if seed is None else int(seed)) + 104_729  # its own stream, apart from the setpoint draws

    @staticmethod
    def _analyser_seed(seed: int | None) -> int:
        return (0 if seed is None else int(seed)) + 15_485_863  # the analyser's noise: a third stream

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

        def count():
            return Unbounded(shape=(*shape, 1), dtype=torch.int64, device=dev)

        self.observation_spec = Composite(
            plant=Composite(
                froth_volume=scalar(0.0, p.settling_volume),
                middlings_volume=scalar(0.0, p.settling_volume),
                froth=fractions(),
                middlings=fractions(),
                tailings=fractions(),
                mixer=fractions(),
                F_m=scalar(*self.middlings_bounds),
                F_t=scalar(*self.tailings_bounds),
                shape=shape,
            ),
            measurement=Composite(
                **{key: scalar() for key in _MEASUREMENTS},
                **({} if self.analyser is None else {"ore_grade": scalar()}),
                shape=shape,
            ),
            setpoint=Composite(interface=scalar(), tailings_density=scalar(), shape=shape),
            time_step=count(),
            clock=Composite(plant_step=count(), hours=scalar(), shape=shape),
            shape=shape,
        )
        self.action_spec = Composite(
            command=Composite(F_m=scalar(*self.middlings_bounds), F_t=scalar(*self.tailings_bounds), shape=shape),
            shape=shape,
        )
        self.reward_spec = Unbounded(shape=(*shape, 1), dtype=dt, device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=dev),
            shape=shape,
        )

    # ---------------------------------------------------------------- helpers
    def _thesis_level(self, froth_volume: torch.Tensor) -> torch.Tensor:
        """Interface on the thesis scale (m) from V_f (eq 4.28, affine map of docs/psv_model.md)."""
        return _thesis_level(froth_volume, self._coeffs)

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

    def _ore_at(self, time_step: torch.Tensor, minute) -> tuple[torch.Tensor, torch.Tensor]:
        """Ore fractions ``[*B, 6]`` and flow ``[*B]`` at plant step ``minute`` of control step ``time_step``.

        ``minute``: an int or a tensor like ``time_step``. White noise draws from its own
        stream, once per call, on the env's clock (``_steps_taken[0]``), not the copy's.
        """
        shape = self.batch_size
        flow = self._coeffs.area.new_full(shape, self._ore_flow)
        if self._noise is not None:
            fractions, _ = self._noise(self._steps_taken[0] // self.steps_per_hour, 0)
            return fractions.to(self.device, self.dtype_), flow
        if self._profile is None:
            return self._constant_ore, flow
        _, bitumen, flows = self._profile
        idx = self._profile_index(time_step, minute)
        fractions = ore_fractions(self.plant, bitumen[idx], dtype=torch.float64).to(self.dtype_)
        if flows is not None:
            flow = flows[idx]
        return fractions, flow

    def _profile_index(self, time_step: torch.Tensor, minute) -> torch.Tensor:
        shape = self.batch_size
        if isinstance(minute, torch.Tensor):
            minute = minute.reshape(shape).to(torch.float64)
        t = time_step.reshape(shape).to(torch.float64) + minute / self.steps_per_hour
        return torch.searchsorted(self._profile[0], t.reshape(-1), right=True).reshape(shape) - 1  # zero-order hold

    def least_feed(self, tensordict, steps: int) -> torch.Tensor:
        """The least feed flow F_fd = F_ore + F_fl (m^3/s, ``[*B, 1]``) over the coming ``steps`` plant steps.

        Known ahead: the ore flow is constant or a profile's (the noise moves the grade only).
        """
        shape = self.batch_size
        if self._profile is None or self._profile[2] is None:
            least = self._coeffs.area.new_full(shape, self.plant.ore_flow)
        else:
            n = tensordict.get(("clock", "plant_step")).reshape(shape)
            ahead = n.unsqueeze(0) + torch.arange(steps, device=n.device).reshape(steps, *([1] * len(shape)))
            hour, minute = ahead // self.steps_per_hour, ahead % self.steps_per_hour
            t = hour.to(torch.float64) + minute.to(torch.float64) / self.steps_per_hour
            idx = torch.searchsorted(self._profile[0], t.reshape(-1), right=True).reshape(ahead.shape) - 1
            least = self._profile[2][idx].amin(0)
        return least.unsqueeze(-1) + self.plant.flood_flow

    def _inputs(self, f_m: torch.Tensor, f_t: torch.Tensor, ore_flow: torch.Tensor, ore: torch.Tensor) -> PSVInputs:
        flood = torch.full_like(ore_flow, self._flood_flow)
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

    def _tailings_density(self, state: PSVState) -> torch.Tensor:
        """eq 4.6 for the tailings (kg/m^3, ``[*B, 1]``), as :func:`outputs` gives it, without the rates."""
        return _tailings_density(state, self._coeffs, self._excess_tailings)

    def _setpoint_at(self, time_step: torch.Tensor) -> torch.Tensor:
        if self.control_minutes != 60:  # the schedule is hourly: its hour holds for each of its control steps
            time_step = time_step * self.control_minutes // 60
        idx = time_step.clamp_max(self.episode_hours - 1)  # past the schedule's end the last value holds
        return torch.gather(self.schedule, -1, idx)

    @staticmethod
    def _state_of(values) -> PSVState:
        return PSVState(
            values[_PLANT_FROTH_VOLUME].squeeze(-1),
            values[_PLANT_MIDDLINGS_VOLUME].squeeze(-1),
            values[("plant", "froth")],
            values[("plant", "middlings")],
            values[("plant", "tailings")],
            values[("plant", "mixer")],
        )

    @staticmethod
    def _write_state(values: dict, state: PSVState) -> None:
        values[_PLANT_FROTH_VOLUME] = state.froth_volume.unsqueeze(-1)
        values[_PLANT_MIDDLINGS_VOLUME] = state.middlings_volume.unsqueeze(-1)
        values["plant", "froth"] = state.froth
        values["plant", "middlings"] = state.middlings
        values["plant", "tailings"] = state.tailings
        values["plant", "mixer"] = state.mixer

    # ---------------------------------------------------------------- the step, on dicts
    def advance(self, values: dict) -> dict:
        """One plant step from ``values`` (see :class:`~psvrl.envs.transforms.InnerStepper`).

        Writes the state (privately, ``"_state"``), the step's inputs (``"_inputs"``), the
        clock and what every plant step measures cheaply (interface, tailings density, the
        step's bitumen and froth volumes, the ore grade); :meth:`observe` the rest.
        """
        if self.scalar:
            return self._advance_scalar(values)
        state = values.get("_state")
        if state is None:
            state = self._state_of(values)
        clock = values[_CLOCK]
        if self._profile is None:
            fractions, flow = self._ore_at(None, 0)
        else:
            fractions, flow = self._ore_at(clock // self.steps_per_hour, clock % self.steps_per_hour)
        inputs = self._inputs(values[_COMMAND_F_M], values[_COMMAND_F_T], flow, fractions)
        core = _compiled_plant_minute() if self.compile_core else plant_minute
        state, measured = core(state, inputs, self._coeffs, self._excess_tailings, self.plant_dt, self.substeps)
        self._steps_taken[0] += 1
        values["_state"], values["_inputs"] = state, inputs
        values[_CLOCK] = clock + 1
        (
            values["measurement", "ore_bitumen"],
            values["measurement", "bitumen_in"],
            values["measurement", "bitumen_froth"],
            values["measurement", "froth_volume_out"],
            values[_TAILINGS_DENSITY],
            values[_INTERFACE],
        ) = measured
        if self.analyser is not None:
            self._grade_history.append(values["measurement", "ore_bitumen"])
        return values

    def _scalar_ore(self, clock: int) -> tuple[list, torch.Tensor, float]:
        """The ore at plant step ``clock`` as the float step reads it: fractions (floats, and the
        tensor in ``dtype`` that :meth:`_ore_at` gives), and the ore flow (m^3/s)."""
        if self._noise is not None:
            fresh = self._noise(self._steps_taken[0] // self.steps_per_hour, 0)[0]
            if fresh is not self._scalar_draw[0]:  # a new draw (hold="minute": every step)
                as_dtype = fresh.to(self.device, self.dtype_)
                self._scalar_draw = (fresh, as_dtype, as_dtype.tolist())
            return self._scalar_draw[2], self._scalar_draw[1], self._ore_flow
        if self._profile is None:
            return self._scalar_constant_ore, self._constant_ore, self._ore_flow
        hour, minute_ = divmod(clock, self.steps_per_hour)
        # _profile_index on floats: the same float64 time, the same zero-order hold
        time_h = float(hour) + float(minute_) / self.steps_per_hour
        low, high, row = self._scalar_span
        if low <= time_h < high:  # the row of the step before (times[idx] <= t < times[idx + 1])
            return row
        times = self._profile_times
        idx = bisect.bisect_right(times, time_h) - 1
        row = self._scalar_profile.get(idx)
        if row is None:
            _, bitumen, flows = self._profile
            every = self._scalar_profile_rows
            if every is None:  # every row's fractions in one call (elementwise + - * /: each row's own floats)
                fractions = ore_fractions(self.plant, bitumen, dtype=torch.float64).to(self.dtype_)
                every = self._scalar_profile_rows = (fractions, fractions.tolist())
            flow = self._ore_flow if flows is None else float(flows[idx])
            row = self._scalar_profile[idx] = (every[1][idx], every[0][idx].clone(), flow)
        if idx >= 0:
            self._scalar_span = (times[idx], times[idx + 1] if idx + 1 < len(times) else math.inf, row)
        return row

    def _advance_scalar(self, values: dict) -> dict:
        """:meth:`advance` on floats (batch size ``()``): the state and clock kept privately as
        ``"_scalar"``, the cheap measurements written as floats (MultiRateHold folds them as
        such); :meth:`sync` and :meth:`observe` turn them back into tensors."""
        return self._advance_floats(values, 1, None)

    @property
    def series_keys(self) -> tuple:
        """What :meth:`advance_steps` measures at every plant step as a float (the float step's
        cheap measurements; none where the env steps in torch)."""
        return _SCALAR_MEASURED if self.scalar else ()

    def advance_steps(self, values: dict, steps: int) -> tuple[dict, dict]:
        """``steps`` calls of :meth:`advance` from ``values`` in one loop (the inputs held), and
        each of :attr:`series_keys` at every step as a list of ``steps`` floats: what
        :class:`~psvrl.envs.transforms.MultiRateHold` folds. The float step only."""
        if not self.scalar:
            raise RuntimeError("PSVPlantEnv.advance_steps is the float step's (scalar=True)")
        if steps < 1:
            raise ValueError(f"PSVPlantEnv.advance_steps: steps={steps!r} must be >= 1")
        series: dict = {key: [] for key in _SCALAR_MEASURED}
        return self._advance_floats(values, steps, series), series

    def _advance_floats(self, values: dict, steps: int, series: dict | None) -> dict:
        held = values.get("_scalar")
        if held is None:
            stash = self._scalar_stash
            if (
                stash is not None
                and values[_CLOCK] is stash[1]
                and values[_PLANT_FROTH_VOLUME].data_ptr() == stash[0].data_ptr()
            ):
                # the tensors sync wrote (V_f is a view at the start of the stashed tensor; a view's
                # _base is not kept under torch.inference_mode): go on from the floats they came from
                state, clock = stash[2], int(stash[1])
            else:
                state, clock = scalar_state(self._state_of(values)), int(values[_CLOCK])
            self._scalar_stash = None
        else:
            state, clock = held
        f_m, f_t = values[_COMMAND_F_M], values[_COMMAND_F_T]
        commands = values.get("_commands")
        if commands is None or commands[0] is not f_m or commands[1] is not f_t:
            commands = values["_commands"] = (f_m, f_t, float(f_m.detach()), float(f_t.detach()))
        c, f_m, f_t = self._scalar_coeffs, commands[2], commands[3]
        flood, dt, substeps, ore_at, taken = (
            self._flood_flow,
            self.plant_dt,
            self.substeps,
            self._scalar_ore,
            self._steps_taken,
        )
        e0, e1, e2, e3, e4, e5 = c.species_excess
        rho_water = c.rho_water
        area, nominal, thickness, per_metre = self._scalar_level_map  # _scalar_level, inline
        grades = self._grade_history if self.analyser is not None else None
        # each of _SCALAR_MEASURED at every step (a block's series; kept here where none is asked for)
        kept = series if series is not None else {key: [] for key in _SCALAR_MEASURED}
        a_grade, a_in, a_froth, a_volume, a_density, a_level = (kept[key].append for key in _SCALAR_MEASURED)
        for _ in range(steps):
            ore, fractions, flow = ore_at(clock)
            state, ore_in, froth_out, froth_volume_out = minute(state, f_m, f_t, flow, flood, ore, c, dt, substeps)
            taken[0] += 1
            clock += 1
            grade = ore[0] + ore[1] + ore[2]
            if grades is not None:
                grades.append(grade)
            t0, t1, t2, t3, t4, t5 = state[4]
            a_grade(grade)
            a_in(ore_in[0] + ore_in[1] + ore_in[2])
            a_froth(froth_out[0] + froth_out[1] + froth_out[2])
            a_volume(froth_volume_out)
            a_density(rho_water + (t0 * e0 + t1 * e1 + t2 * e2 + t3 * e3 + t4 * e4 + t5 * e5))
            a_level(nominal + (state[0] / area - thickness) * per_metre)  # _scalar_level
        measured = [kept[key][-1] for key in _SCALAR_MEASURED]
        values["_scalar"] = (state, clock)
        values["_scalar_ore"] = (fractions, flow, ore)
        for key, value in zip(_SCALAR_MEASURED, measured):
            values[key] = value
        return values

    def _scalar_level(self, froth_volume: float) -> float:
        """:meth:`_thesis_level` (eq 4.28 on the thesis scale) on a float."""
        area, nominal, thickness, per_metre = self._scalar_level_map
        return nominal + (froth_volume / area - thickness) * per_metre

    def _scalar_to_tensors(self, values: dict, stash: bool = False) -> None:
        """The float step's private state and measurements as the tensors the torch step writes
        (one tensor built from all the floats, then split). ``stash``: keep the float state for
        the step that continues from these tensors (:meth:`sync`, before the block's last step),
        so that it neither reads them back nor starts from their float32 rounding."""
        state, clock = values.pop("_scalar")
        fractions, flow, _ = values.pop("_scalar_ore")
        values.pop("_commands", None)
        measured = _SCALAR_MEASURED if stash else _SCALAR_OBSERVED  # observe: the rates and holdups too
        flat = torch.tensor(
            [state[0], state[1], *state[2], *state[3], *state[4], *state[5], flow, *(values[k] for k in measured)],
            dtype=self.dtype_,
        )
        n = N_CLASSES
        psv_state = PSVState(flat[0], flat[1], *(flat[2 + i * n : 2 + (i + 1) * n] for i in range(4)))
        values["_state"] = psv_state
        values["_inputs"] = self._inputs(values[_COMMAND_F_M], values[_COMMAND_F_T], flat[2 + 4 * n], fractions)
        values[_CLOCK] = torch.tensor([clock], dtype=torch.int64, device=self.device)
        start = 3 + 4 * n
        for i, key in enumerate(measured):
            values[key] = flat[start + i : start + i + 1]
        self._scalar_stash = (flat, values[_CLOCK], state) if stash else None

    def sync(self, values: dict) -> dict:
        """The state :meth:`advance` keeps privately, written into the plant keys ``_step`` reads."""
        if self.scalar:
            self._scalar_to_tensors(values, stash=True)
        self._write_state(values, values.pop("_state"))
        del values["_inputs"]
        return values

    def observe(self, values: dict) -> dict:
        """The rest of the observation after :meth:`advance`: rates, holdups, setpoints, reward."""
        if self.scalar:  # the rates and holdups on floats too (_scalar_outputs), then all as tensors
            self._scalar_outputs(values)
            self._scalar_to_tensors(values)
        state, inputs = values.pop("_state"), values.pop("_inputs")
        self._write_state(values, state)
        values["plant", "F_m"] = values[_COMMAND_F_M]
        values["plant", "F_t"] = values[_COMMAND_F_T]
        time_step = values[_CLOCK] // self.steps_per_control
        # eq 4.37 with the setpoint the step was run for (the input's)
        values["reward"] = -(values[_INTERFACE] - values[_SETPOINT]).abs()
        if not self.scalar:
            self._measure_outputs(values, state, inputs)
        self._measure_setpoints(values, time_step, setpoint_held=self.held_setpoint)
        if self.analyser is not None:
            self._measure_grade(values)
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        values["done"], values["terminated"] = done, done.clone()
        return values

    def _measure(
        self, values: dict, state: PSVState, inputs: PSVInputs, time_step: torch.Tensor, setpoint_held: bool = False
    ) -> None:
        self._measure_outputs(values, state, inputs)
        self._measure_setpoints(values, time_step, setpoint_held)

    def _measure_outputs(self, values: dict, state: PSVState, inputs: PSVInputs) -> None:
        o = outputs(state, inputs, self._coeffs)
        values["measurement", "recovery_rate"] = o.recovery_rate.unsqueeze(-1)
        values["measurement", "froth_flow"] = o.froth_flow.unsqueeze(-1)
        froth, plant = self._bitumen_held(state)
        values["measurement", "froth_bitumen_holdup"], values["measurement", "bitumen_holdup"] = froth, plant

    def _scalar_outputs(self, values: dict) -> None:
        """:meth:`_measure_outputs` on the float step's state: eq 4.13's recovery rate and the froth
        flow (the flows starved to the feed, §4.2.5, as :func:`~psvrl.envs.plants.psv.transport`
        gives them) and the bitumen holdups of :meth:`_bitumen_held`, as floats."""
        (vf, vm, froth, middlings, tailings, mixer), _ = values["_scalar"]
        _, flow, ore = values["_scalar_ore"]
        _, _, f_m, f_t = values["_commands"]
        feed = flow + self._flood_flow
        tailings_flow = min(max(f_t, 0.0), feed)
        froth_flow = max(feed - min(max(f_m, 0.0), feed - tailings_flow) - tailings_flow, 0.0)
        froth_bitumen = froth[0] + froth[1] + froth[2]
        values["measurement", "recovery_rate"] = froth_bitumen * froth_flow / (flow * (ore[0] + ore[1] + ore[2]))
        values["measurement", "froth_flow"] = froth_flow
        c = self._scalar_coeffs
        held = vf * froth_bitumen
        values["measurement", "froth_bitumen_holdup"] = held
        values["measurement", "bitumen_holdup"] = (
            held
            + vm * (middlings[0] + middlings[1] + middlings[2])
            + c.tailings_volume * (tailings[0] + tailings[1] + tailings[2])
            + c.mixer_volume * (mixer[0] + mixer[1] + mixer[2])
        )

    def _measure_grade(self, values: dict) -> None:
        """The analyser's reading (``("measurement", "ore_grade")``): the grade ``delay`` plant
        steps before the last, with its relative noise (one draw per control step)."""
        noise, _ = self.analyser
        grade = self._grade_history[0]
        if not isinstance(grade, torch.Tensor):  # the float step's
            grade = torch.tensor([grade], dtype=torch.float64, device=self.device)
        if noise > 0:
            e = torch.randn(*self.batch_size, 1, generator=self._analyser_generator, dtype=torch.float64)
            grade = grade.to(torch.float64) * (1.0 + noise * e.to(self.device))
        values["measurement", "ore_grade"] = grade.to(self.dtype_)

    def _measure_setpoints(self, values: dict, time_step: torch.Tensor, setpoint_held: bool = False) -> None:
        values["time_step"] = time_step
        values["clock", "hours"] = values[_CLOCK].to(self.dtype_) / self.steps_per_hour  # plant time since the reset
        if not setpoint_held:  # held: the step's input setpoint stays (schedule="held")
            values[_SETPOINT] = self._setpoint_at(time_step)
        values["setpoint", "tailings_density"] = torch.full_like(values[_INTERFACE], self.density_setpoint)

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

        # reset rows: nominal steady state, the froth volume at the start level. Every other row
        # comes back nominal too: TorchRL's reset keeps their observations (the env keeps none)
        nominal_level = torch.full((n,), self.plant.thesis_level_nominal, dtype=torch.float64)
        if self.initial == "random":
            low, high = self.setpoint_range
            start_level = low + (high - low) * torch.rand(n, generator=self._generator, dtype=torch.float64)
        else:
            start_level = nominal_level
        if self.held_setpoint:  # the start level, until a step's input moves it
            new_schedule = start_level.to(dev, dt).unsqueeze(-1).expand(n, self.episode_hours)
        elif self._fixed_schedule is not None:
            new_schedule = self._fixed_schedule.reshape(numel, -1)[flat_mask]
        else:
            new_schedule = self._random_schedules(start_level)
        p = self.plant
        froth_thickness = p.froth_thickness + (start_level - p.thesis_level_nominal) / p.thesis_level_per_metre
        froth_volume = self._nominal_state.froth_volume.expand(numel).clone()
        froth_volume[flat_mask] = (froth_thickness * self.plant.area).to(dev, dt)
        state = PSVState(
            froth_volume,
            self._nominal_state.middlings_volume + self._nominal_state.froth_volume - froth_volume,
            *(x.expand(numel, N_CLASSES).clone() for x in self._nominal_state[2:]),
        )
        # the schedules live here, not in the tensordict: a partial reset keeps the other rows'
        schedule = self.schedule.reshape(numel, -1).clone()
        schedule[flat_mask] = new_schedule
        self.schedule = schedule.reshape(*shape, self.episode_hours)
        state = PSVState(*(x.reshape(torch.Size([*shape, *x.shape[1:]])) for x in state))
        f_m = torch.full((*shape, 1), self.nominal_middlings_flow, dtype=dt, device=dev)
        f_t = torch.full((*shape, 1), self.nominal_tailings_flow, dtype=dt, device=dev)
        clock = torch.zeros(*shape, 1, dtype=torch.int64, device=dev)

        if self._noise is None:
            fractions, flow = self._ore_at(clock, 0)
        else:  # the nominal grade: a reset draws no noise, so kept rows see the same noise stream
            fractions, flow = self._constant_ore, self._coeffs.area.new_full(shape, self.plant.ore_flow)
        inputs = self._inputs(f_m, f_t, flow, fractions)
        zero = torch.zeros(*shape, 1, dtype=dt, device=dev)
        values = {
            _CLOCK: clock,
            ("plant", "F_m"): f_m,
            ("plant", "F_t"): f_t,
            ("measurement", "ore_bitumen"): fractions[..., BITUMEN].sum(-1, keepdim=True),
            # no step run yet: nothing in or out
            ("measurement", "bitumen_in"): zero,
            ("measurement", "bitumen_froth"): zero.clone(),
            ("measurement", "froth_volume_out"): zero.clone(),
            _TAILINGS_DENSITY: self._tailings_density(state),
            _INTERFACE: self._thesis_level(state.froth_volume.unsqueeze(-1)),
        }
        self._write_state(values, state)
        self._measure(values, state, inputs, clock // self.steps_per_control)
        if self.analyser is not None:  # the reset rows' analyser has seen the nominal ore (a reset draws none)
            nominal, depth = self._nominal_grade, self.analyser[1] + 1
            if len(self._grade_history) < depth or bool(mask.all()) or self.scalar:
                kept = [nominal] * depth
            else:
                rows = mask.reshape(*shape, 1)
                kept = [torch.where(rows, nominal, torch.as_tensor(g, dtype=dt)) for g in self._grade_history]
            self._grade_history.clear()
            self._grade_history.extend(kept)
            self._measure_grade(values)
        values["done"] = torch.zeros(*shape, 1, dtype=torch.bool, device=dev)
        values["terminated"] = values["done"].clone()
        return TensorDict(_nested(values), batch_size=shape, device=dev)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        values = {k: tensordict.get(k) for k in _STEP_INPUTS}
        values = self.observe(self.advance(values))
        del values[_COMMAND_F_M], values[_COMMAND_F_T]  # inputs, not observations
        return TensorDict(_nested(values), batch_size=self.batch_size, device=self.device)

    def resume_state(self) -> dict:
        """What :mod:`psvrl.resume` saves beside the env's tensors and generators: the ore
        noise's clock and the draw it holds (a draw held 12 h spans checkpoints)."""
        noise = None
        if self._noise is not None:
            value = self._noise._value
            noise = {"last_period": self._noise._last_period, "value": None if value is None else value.clone()}
            if isinstance(self._noise, BlockOre):
                noise["blocks"] = self._noise.state_dict()
            elif isinstance(self._noise, MixedOre):
                noise["mix"] = self._noise.state_dict()
        state = {"steps_taken": int(self._steps_taken[0]), "noise": noise}
        if self.analyser is not None:  # the analyser's delay line (its generator is saved with the env's)
            state["grade_history"] = [
                g.clone() if isinstance(g, torch.Tensor) else float(g) for g in self._grade_history
            ]
        return state

    def load_resume_state(self, state: dict) -> None:
        self._steps_taken[0] = int(state["steps_taken"])
        if self.analyser is not None and state.get("grade_history") is not None:
            self._grade_history.clear()
            self._grade_history.extend(state["grade_history"])
        if self._noise is not None and state.get("noise") is not None:
            self._noise._last_period = state["noise"]["last_period"]
            value = state["noise"]["value"]
            self._noise._value = None if value is None else value.clone()
            if isinstance(self._noise, BlockOre) and "blocks" in state["noise"]:
                self._noise.load_state_dict(state["noise"]["blocks"])
            elif isinstance(self._noise, MixedOre) and "mix" in state["noise"]:
                self._noise.load_state_dict(state["noise"]["mix"])

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))
        if self.analyser is not None:
            self._analyser_generator.manual_seed(self._analyser_seed(seed))
        if self._noise is not None:
            self._noise.generator.manual_seed(self._noise_seed(seed))
            # the noise's clock restarts too, so that a reseeded env draws the same ore at the
            # same hours (a run's validations, every one on the same ore)
            self._steps_taken[0] = 0
            self._noise._last_period = None


def _nested(values: dict) -> dict:
    """``{("a", "b"): x}`` -> ``{"a": {"b": x}}`` (TensorDict builds faster from nested dicts)."""
    out: dict = {}
    for key, value in values.items():
        if isinstance(key, tuple):
            node = out
            for part in key[:-1]:
                node = node.setdefault(part, {})
            node[key[-1]] = value
        else:
            out[key] = value
    return out


_PLANT_FROTH_VOLUME = ("plant", "froth_volume")
_PLANT_MIDDLINGS_VOLUME = ("plant", "middlings_volume")
_COMMAND_F_M, _COMMAND_F_T = ("command", "F_m"), ("command", "F_t")
_CLOCK = ("clock", "plant_step")
_INTERFACE = ("measurement", "interface")
_TAILINGS_DENSITY = ("measurement", "tailings_density")
_SETPOINT = ("setpoint", "interface")
_MEASUREMENTS = (
    "interface",
    "tailings_density",
    "recovery_rate",
    "froth_flow",
    "ore_bitumen",
    "bitumen_in",
    "bitumen_froth",
    "froth_volume_out",
    "froth_bitumen_holdup",
    "bitumen_holdup",
)
# what the float step (PSVPlantEnv.scalar) measures as floats every plant step
_SCALAR_MEASURED = (
    ("measurement", "ore_bitumen"),
    ("measurement", "bitumen_in"),
    ("measurement", "bitumen_froth"),
    ("measurement", "froth_volume_out"),
    _TAILINGS_DENSITY,
    _INTERFACE,
)
# and what it computes as floats once a control step, for the observation (PSVPlantEnv._scalar_outputs)
_SCALAR_OBSERVED = (
    *_SCALAR_MEASURED,
    ("measurement", "recovery_rate"),
    ("measurement", "froth_flow"),
    ("measurement", "froth_bitumen_holdup"),
    ("measurement", "bitumen_holdup"),
)
# what a step reads: the state, the clock, the commands and the setpoint it runs for
_STEP_INPUTS = (
    _PLANT_FROTH_VOLUME,
    _PLANT_MIDDLINGS_VOLUME,
    ("plant", "froth"),
    ("plant", "middlings"),
    ("plant", "tailings"),
    ("plant", "mixer"),
    _CLOCK,
    _COMMAND_F_M,
    _COMMAND_F_T,
    _SETPOINT,
)


# ----------------------------------------------------------------------------- the hour's PSV parts
class FeedCut(Transform):
    """Cuts the held F_m and F_t commands so that F_f = F_fd - F_m - F_t >= 0 over a whole block (§4.2.5).

    The vessel cannot deliver more than its feed: F_t (the sanding loop, §4.4.4) is kept
    first, F_m gives way. The feed is the least of the coming ``steps`` plant steps
    (:meth:`PSVPlantEnv.least_feed`), so the cut flows hold for the whole block (the plant's
    own starving never acts then) and the effective flows are what the env applies and
    observes (and what the next move starts from). The cut is ``("measurement", "flow_cut")``
    (m^3/s, 0 at reset). Place it after the transforms that write the commands' producers
    (an incremental action, the sanding PI) in the Compose, i.e. nearer the plant.
    """

    def __init__(self, steps: int, commands=(_COMMAND_F_M, _COMMAND_F_T), out_key=("measurement", "flow_cut")) -> None:
        super().__init__(in_keys=[], out_keys=[out_key])
        self.steps, self.commands, self.out_key = int(steps), tuple(commands), out_key

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        feed = self.parent.base_env.least_feed(tensordict, self.steps)
        f_m, f_t = (tensordict.get(k) for k in self.commands)
        f_t_eff = torch.minimum(f_t, feed)
        f_m_eff = torch.minimum(f_m, feed - f_t_eff)
        tensordict.set(self.commands[0], f_m_eff)
        tensordict.set(self.commands[1], f_t_eff)
        tensordict.set("_flow_cut", (f_m - f_m_eff) + (f_t - f_t_eff))  # read back in _step
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.out_key, tensordict.get("_flow_cut"))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        fresh = torch.zeros_like(tensordict_reset.get(_INTERFACE))
        tensordict_reset.set(self.out_key, kept_on_partial_reset(tensordict, self.out_key, fresh))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        observation_spec[self.out_key] = observation_spec[_INTERFACE].clone()
        return observation_spec


class RecoveryWindow(Transform):
    """The bitumen balance of a control step: holdup changes, the froth's load, the 2 h window recovery.

    ``froth_bitumen_change`` and ``bitumen_held_change``: the change of the froth's and the
    whole plant's bitumen holdup (m^3) from the step's input state to its output (the input's
    holdups are computed from its plant state, so a state set by hand counts as it is);
    ``froth_water_solids``: m^3 of water and solids out with the froth over the step (the
    froth-treatment load of the economic objective). Over the 2 h supervisory step (§4.3.6 lab
    sample), this control step and the previous one, from the hour's sums of
    :class:`~psvrl.envs.transforms.MultiRateHold`: ``recovery_rate_window`` = bitumen out with
    the froth / bitumen in with the ore, and ``recovery_rate_corrected`` = the same with the
    froth holdup change added to the froth's output, so a drawdown shows as what it is; after
    a reset the first hour only, and eq 4.13 at the reset itself (the changes and the load 0).
    """

    _M = "measurement"

    def __init__(self) -> None:
        m = self._M
        super().__init__(
            in_keys=[(m, "bitumen_in"), (m, "bitumen_froth"), (m, "froth_volume_out"), (m, "froth_bitumen_holdup")],
            out_keys=[
                (m, "froth_bitumen_change"),
                (m, "bitumen_held_change"),
                (m, "froth_water_solids"),
                (m, "recovery_rate_window"),
                (m, "recovery_rate_corrected"),
            ],
        )

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        m = self._M
        base = self.parent.base_env
        froth_before, held_before = base._bitumen_held(base._state_of(tensordict))
        froth_change = next_tensordict[m, "froth_bitumen_holdup"] - froth_before
        next_tensordict.set((m, "froth_bitumen_change"), froth_change)
        next_tensordict.set((m, "bitumen_held_change"), next_tensordict[m, "bitumen_holdup"] - held_before)
        bitumen_froth = next_tensordict[m, "bitumen_froth"]
        window_in = next_tensordict[m, "bitumen_in"] + tensordict[m, "bitumen_in"]
        window_froth = bitumen_froth + tensordict[m, "bitumen_froth"]
        window_froth_change = froth_change + tensordict[m, "froth_bitumen_change"]
        next_tensordict.set((m, "froth_water_solids"), next_tensordict[m, "froth_volume_out"] - bitumen_froth)
        next_tensordict.set((m, "recovery_rate_window"), window_froth / window_in)
        next_tensordict.set((m, "recovery_rate_corrected"), (window_froth + window_froth_change) / window_in)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        m = self._M
        rr = tensordict_reset[m, "recovery_rate"]
        fresh = {
            (m, "froth_bitumen_change"): torch.zeros_like(rr),
            (m, "bitumen_held_change"): torch.zeros_like(rr),
            (m, "froth_water_solids"): torch.zeros_like(rr),
            (m, "recovery_rate_window"): rr.clone(),
            (m, "recovery_rate_corrected"): rr.clone(),
        }
        for key, value in fresh.items():
            tensordict_reset.set(key, kept_on_partial_reset(tensordict, key, value))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        like = observation_spec[_INTERFACE]
        for key in self.out_keys:
            observation_spec[key] = like.clone()
        return observation_spec
