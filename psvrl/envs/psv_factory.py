"""The PSV interface-level task (thesis §4.3.5): its config schema and its env factory.

:func:`make_psv_env` builds the plant env at its own rate (:class:`~psvrl.envs.psv.PSVPlantEnv`,
one step = one 1-minute iteration), the transforms that make its hour
(:func:`psv_hour_transforms`: the hold of the hour's flows with the hour's aggregates, the
agent's incremental F_m move, the sanding PI and the expert's move as controllers in the
loop, the flow cut, the hour's balances) and the transforms the task needs (step counting
with truncation at the episode length, the flat actor input, a fixed normalisation, reward
sums), as :func:`psvrl.envs.qt_factory.make_qt_env` does for the quadruple tank.
:func:`make_psv_hour_env` is the hour alone (the env's keyword arguments, for scripts and
tests). The task's typed schema is
:class:`psvrl.tasks.psv_interface_schema.PSVTaskConfig`. The layout is drawn in
``docs/psv_model.md`` ("The task env: an hour of transforms").
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torchrl.data import Bounded, Unbounded
from torchrl.envs import CatTensors, Compose, ObservationNorm, RewardSum, StepCounter, Transform, TransformedEnv

from psvrl.config import as_dict, check_choice, check_spread
from psvrl.controllers.psv_pi import (
    SANDING_EXPERT_KEY,
    PSVDensityExpert,
    PSVDensityLoop,
    PSVDensityLoopInit,
    PSVInterfaceExpert,
    PSVPIGains,
)
from psvrl.envs.plants.psv import BITUMEN, PSV_VARIANTS, PSVParams, nominal_inputs, ore_fractions, psv_variant
from psvrl.envs.psv import (
    CONTROL_MINUTES,
    PSV_STANDARD_SCHEDULE,
    SPREAD_FIELDS,
    FeedCut,
    PSVPlantEnv,
    RecoveryWindow,
    read_level_schedule_csv,
)
from psvrl.envs.transforms import (
    AbsErrorReward,
    ActionPenalty,
    Aggregate,
    CoercedAction,
    ControllerInLoop,
    IncrementalAction,
    LimitingAction,
    MultiRateHold,
    StepChange,
    ThresholdPenalty,
    TrackingError,
)
from psvrl.psv_metrics import (
    PSV_SANDING_THRESHOLD,
    interface_excess_minute,
    interface_outside_minute,
    sanding_excess_minute,
    sanding_minute,
)
from psvrl.tasks import controller_plant
from psvrl.tasks.psv_interface_schema import PSVCoerceConfig, PSVSandingConfig, PSVTaskConfig

__all__ = [
    "COMPILE_AUTO_COPIES",
    "DENSITY_CONTROLS",
    "INTERFACE_CONTROLS",
    "PSV_CRITIC_OBSERVATIONS",
    "PSV_ENV_ROLES",
    "PSV_OBSERVATIONS",
    "SANDING_OBSERVATIONS",
    "flat_normalised",
    "make_psv_env",
    "make_psv_hour_env",
    "make_psv_train_env",
    "make_psv_validation_env",
    "psv_compile_core",
    "psv_expert",
    "psv_hour_transforms",
    "psv_observation_norm",
    "psv_pi_gains",
    "psv_plant_params",
    "psv_spread_params",
]

PSV_ENV_ROLES = ("evaluate", "validate", "train")  # make_psv_env(role=...)
# who moves F_t (task.density_control) and F_m (task.interface_control)
DENSITY_CONTROLS = ("pi", "agent", "off")
INTERFACE_CONTROLS = ("agent", "pi")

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
# The sanding agent's flat input ("sanding", "observation"), task.sanding.observation.
SANDING_OBSERVATIONS: dict[str, list] = {
    "thesis": [("measurement", "tailings_density"), ("setpoint", "tailings_density")],  # eq 4.45
    # eq 4.45 + the held F_t and the last hour's density change: the action moves F_t, so, as
    # for the interface agent, [rho_t, rho_tSP] alone does not fix the next density
    "markov": [
        ("measurement", "tailings_density"),
        ("setpoint", "tailings_density"),
        ("plant", "F_t"),
        ("measurement", "tailings_density_change"),
    ],
}
# The critic's input: the actor's, or eq 4.34's [dI] alone (written as "critic_observation").
PSV_CRITIC_OBSERVATIONS: dict[str, list | None] = {
    "actor": None,
    "thesis": [("setpoint", "interface_error")],  # eq 4.34-4.35
}


def psv_plant_params(task: Mapping) -> PSVParams:
    """The plant of ``task["plant"]`` (all or some PSVParams fields), validated by PSVParams.

    A ``variant`` entry (``thesis`` | ``extended``, :data:`~psvrl.envs.plants.psv.PSV_VARIANTS`)
    starts from that configuration; the other entries that differ from PSVParams' defaults
    are applied over it (``task.plant.variant=extended task.plant.carryover_length=0.5``).
    """
    plant = task.get("plant") or {}
    plant = as_dict(plant) if not isinstance(plant, Mapping) else dict(plant)
    variant = plant.pop("variant", None)
    known = {f.name for f in dataclasses.fields(PSVParams)}
    unknown = sorted(set(plant) - known)
    if unknown:
        raise ValueError(f"task.plant: unknown PSVParams field(s) {unknown}")
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in plant.items()}
    if variant is None:
        return PSVParams(**fields)
    if variant not in PSV_VARIANTS:
        raise ValueError(f"task.plant.variant={variant!r}; allowed: {sorted(PSV_VARIANTS)}")
    defaults = PSVParams()
    return psv_variant(variant, **{k: v for k, v in fields.items() if v != getattr(defaults, k)})


def psv_spread_params(base: PSVParams, n: int, spread: float, seed: int, depth_spread: float = 0.0) -> list[PSVParams]:
    """``n`` plants whose settling parameters (:data:`~psvrl.envs.psv.SPREAD_FIELDS`: each
    particle diameter and the viscosity) are ``base``'s times ``1 + spread U(-1, 1)``,
    independently, from a generator of their own (``seed``); with ``depth_spread``, the middlings
    nozzle's depth times ``1 + depth_spread U(-1, 1)`` too, from a generator of its own (so that
    the settling parameters' draws do not change with it)."""
    gen = torch.Generator().manual_seed(int(seed) + 7919)
    depth_gen = torch.Generator().manual_seed(int(seed) + 104_723)
    plants = []
    for _ in range(n):
        changes = {}
        if depth_spread > 0:
            u = 2.0 * float(torch.rand((), generator=depth_gen, dtype=torch.float64)) - 1.0
            changes["nozzle_depth"] = base.nozzle_depth * (1.0 + depth_spread * u)
        for name in SPREAD_FIELDS:
            value = getattr(base, name)
            if isinstance(value, tuple):
                f = 1.0 + spread * (2.0 * torch.rand(len(value), generator=gen, dtype=torch.float64) - 1.0)
                changes[name] = tuple(v * float(x) for v, x in zip(value, f))
            else:
                changes[name] = value * (
                    1.0 + spread * (2.0 * float(torch.rand((), generator=gen, dtype=torch.float64)) - 1.0)
                )
        plants.append(base.replace(**changes))
    return plants


def _resolve_setpoints(spec: str, low: float, high: float) -> str | tuple:
    if spec in ("random", "constant", "held"):  # held: a supervisor sets it (psvrl.envs.hierarchy)
        return spec
    if spec == "standard":
        return PSV_STANDARD_SCHEDULE
    path = Path(spec).expanduser()
    if path.suffix.lower() != ".csv" and not path.exists():
        raise ValueError(
            f"setpoints={spec!r}: allowed are 'random', 'constant', 'standard', 'held' or the path of a CSV file"
        )
    rows = tuple(read_level_schedule_csv(path))
    for time_h, level in rows:  # a user's file within the task's range (the env checks the vessel for any schedule)
        if not low - 1e-9 <= level <= high + 1e-9:
            raise ValueError(
                f"interface setpoint schedule {str(path)!r}, time_h={time_h:g}: setpoint {level:g} m is outside the "
                f"task's setpoint range {low:g}-{high:g} m (task.setpoint_low, task.setpoint_high; §4.3.6)"
            )
    return rows


SANDING_DENSITY_SCALE = 20.0  # kg/m^3 of density per unit of the sanding agent's normalised input


@dataclasses.dataclass(frozen=True)
class PSVControllerModel:
    """What the PSV's controllers compute from their model of the plant (``task.model_plant``
    over ``task.plant``), apart from the plant the env steps: eq 4.33's F_m-bar (the move's
    flow per unit of action and the F_m normalisation), the nominal F_t (the sanding move's,
    the density PI's rest flow and the F_t normalisation) and eq 4.28's metres of thesis
    level per metre of froth (the expert PI's)."""

    middlings_flow: float  # m^3/s, F_m-bar
    tailings_flow: float  # m^3/s
    level_per_metre: float
    ore_grade: float = 0.0  # the nominal ore's bitumen volume fraction (the analyser's normalisation)

    @classmethod
    def of(cls, params: PSVParams, nominal_middlings_flow: float | None = None) -> PSVControllerModel:
        """The model of plant ``params`` (``nominal_middlings_flow``: its F_m-bar where already solved)."""
        if nominal_middlings_flow is None:
            nominal_middlings_flow = float(nominal_inputs(params)[1].middlings_flow)
        grade = float(ore_fractions(params, dtype=torch.float64)[BITUMEN].sum())
        return cls(
            float(nominal_middlings_flow), float(params.tailings_flow), float(params.thesis_level_per_metre), grade
        )

    @classmethod
    def of_env(cls, base: PSVPlantEnv) -> PSVControllerModel:
        """The model that is the env's own plant (the default: no ``task.model_plant`` field set)."""
        return cls.of(base.plant, base.nominal_middlings_flow)


def psv_controller_model(task: Mapping, base: PSVPlantEnv) -> PSVControllerModel:
    """The controllers' model of ``task`` (``task.model_plant`` over ``task.plant``) for the env ``base``."""
    try:
        params = psv_plant_params({"plant": controller_plant(task)})
    except ValueError as exc:  # a value given deliberately (task.model_plant.KEY=X): name the node
        raise ValueError(f"task.model_plant (the controllers' own model): {exc}") from None
    if params == base.plant:
        return PSVControllerModel.of_env(base)
    return PSVControllerModel.of(params)


def psv_observation_norm(keys: list, task: Mapping, model: PSVControllerModel) -> tuple[torch.Tensor, torch.Tensor]:
    """Fixed loc/scale from the physical ranges: the setpoint range and the eq 4.33 F_m range map to
    ±2 (F_m-bar and the nominal F_t of the controllers' ``model``)."""
    nominal_middlings_flow = model.middlings_flow
    low, high = float(task["setpoint_low"]), float(task["setpoint_high"])
    half = (high - low) / 4
    # a control step's changes as rates per hour (the plant-floor layering's steps are shorter)
    step_hours = low_level_minutes(task) / 60
    loc, scale = [], []
    for key in keys:
        if key == ("plant", "F_m"):
            bound = float(task["middlings_bound"])  # eq 4.33
            loc.append(nominal_middlings_flow)
            scale.append(2 * bound * nominal_middlings_flow / 4)
        elif key == ("plant", "F_t"):  # eq 4.49's ±20 % range -> ±2
            loc.append(model.tailings_flow)
            scale.append(2 * float(PSVPIGains().bound) * model.tailings_flow / 4)
        elif key[-1] == "tailings_density":  # density and its setpoint: 20 kg/m^3 (the setpoint's margin) -> 1
            loc.append(float(task["density_setpoint"]))
            scale.append(SANDING_DENSITY_SCALE)
        elif key[-1] == "tailings_density_change":
            loc.append(0.0)
            scale.append(SANDING_DENSITY_SCALE * step_hours)
        elif key[-1] == "interface_change":
            loc.append(0.0)
            scale.append(half * step_hours)  # a quarter of the range an hour -> 1
        elif key[-1] == "interface_error":
            loc.append(0.0)
            scale.append(half)  # a quarter of the range -> 1
        elif key == GRADE:  # the analyser: the ore noise's ±30 % -> ±2
            loc.append(model.ore_grade)
            scale.append(0.15 * model.ore_grade)
        else:
            loc.append((low + high) / 2)
            scale.append(half)
    return torch.tensor(loc), torch.tensor(scale)


def flat_normalised(keys: list, out_key, loc: torch.Tensor, scale: torch.Tensor, device) -> list[Transform]:
    """``out_key`` = the named ``keys`` concatenated, then ``(x - loc) / scale``: an agent's flat input."""
    return [
        CatTensors(in_keys=keys, out_key=out_key, del_keys=False, sort=False),
        ObservationNorm(loc=loc.to(device), scale=scale.to(device), in_keys=[out_key], standard_normal=True),
    ]


def make_psv_env(
    task: Any,
    *,
    num_envs: int = 0,
    seed: int = 0,
    setpoints: str | None = None,
    device: str | torch.device = "cpu",
    role: str = "evaluate",
    dtype: torch.dtype = torch.float32,
    scalar: bool | None = None,
) -> TransformedEnv:
    """The PSV interface-level env of ``task`` (a :class:`PSVTaskConfig`, DictConfig or mapping) with its transforms.

    The arguments are those of every task's env factory (:attr:`psvrl.tasks.TaskSpec.make_env`);
    ``seed`` seeds the setpoint draws, the random starts and the ore noise.
    ``role`` is ``"evaluate"`` (``task.episode_hours`` long episodes, never coerced),
    ``"validate"`` (``task.train_episode_hours`` long, never coerced) or ``"train"``
    (``task.train_episode_hours`` long, and its :class:`~psvrl.envs.transforms.CoercedAction`
    coerces for ``task.coerce.hours`` hours); every role has the same keys and specs.
    ``dtype``: of every floating tensor (float32; float64 for precision studies, e.g. the
    gymnasium single env, :mod:`psvrl.gym_psv`). ``scalar``: the plant's float step
    (:class:`~psvrl.envs.psv.PSVPlantEnv`'s ``scalar``; None: at batch size ``()``, which is
    what makes a single evaluation episode fast; False: torch's batched step everywhere).

    Example:
        >>> env = make_psv_env(PSVTaskConfig(episode_hours=10), num_envs=2)
        >>> env.rollout(3)["next", "observation"].shape
        torch.Size([2, 3, 4])
    """
    task = {**as_dict(PSVTaskConfig()), **as_dict(task)}
    if role not in PSV_ENV_ROLES:
        raise ValueError(f"make_psv_env: role={role!r}; allowed: {list(PSV_ENV_ROLES)}")
    hours = int(task["episode_hours"])
    if role != "evaluate" and task["train_episode_hours"] is not None:
        hours = int(task["train_episode_hours"])
    if hours < 1:
        raise ValueError(f"task.episode_hours / task.train_episode_hours={hours!r} must be >= 1")
    check_choice(task, "observation", PSV_OBSERVATIONS)
    check_choice(task, "critic_observation", PSV_CRITIC_OBSERVATIONS)
    check_choice(task, "density_control", DENSITY_CONTROLS)
    check_choice(task, "interface_control", INTERFACE_CONTROLS)
    sanding = psv_sanding_config(task)
    params = psv_plant_params(task)
    spread = check_spread(task)
    depth_spread = float(task.get("nozzle_depth_spread", 0.0) or 0.0)
    if not 0.0 <= depth_spread < 1.0:
        raise ValueError(f"task.nozzle_depth_spread={depth_spread!r} must lie in [0, 1)")
    spread_any = (spread > 0 or depth_spread > 0) and num_envs
    copies = psv_spread_params(params, num_envs, spread, seed, depth_spread) if spread_any else None
    base = PSVPlantEnv(
        params,
        batch_size=(num_envs,) if num_envs else (),
        episode_hours=hours,
        steps_per_hour=int(task["steps_per_hour"]),
        substeps=int(task["substeps"]),
        schedule=_resolve_setpoints(
            setpoints or task["setpoints"], float(task["setpoint_low"]), float(task["setpoint_high"])
        ),
        setpoint_period_hours=int(task["setpoint_period_hours"]),
        setpoint_range=(float(task["setpoint_low"]), float(task["setpoint_high"])),
        setpoint_move_max=None if task["setpoint_move_max"] is None else float(task["setpoint_move_max"]),
        initial=task["initial"],
        ore=task["ore"],
        ore_noise=float(task["ore_noise"]),
        ore_hold=task["ore_hold"],
        density_setpoint=float(task["density_setpoint"]),
        middlings_bound=float(task["middlings_bound"]),
        seed=seed,
        device=device,
        dtype=dtype,
        plant_copies=copies,
        scalar=scalar,
        control_minutes=low_level_minutes(task),
        analyser=psv_analyser(task),
        compile_core=psv_compile_core(task, num_envs),
    )
    model = psv_controller_model(task, base)
    analyser = base.analyser is not None
    hour = psv_hour_transforms(
        base,
        model=model,
        pi_gains=psv_task_pi_gains(task),
        feedforward=analyser,
        density_control=task["density_control"],
        action_scale=float(task["action_scale"]),
        reward_lambda=float(task["reward_lambda"]),
        # the interface PI in the interface's place (interface_control=pi) is never coerced
        coerce=as_dict(task.get("coerce") or {}) if task["interface_control"] == "agent" else {"hours": 0},
        training=role == "train",
        sanding_scale=float(sanding["action_scale"]),
        sanding_threshold_penalty=float(sanding["threshold_penalty"]),
    )
    keys = PSV_OBSERVATIONS[task["observation"]] + ([GRADE] if analyser else [])
    loc, scale = (x.to(dtype) for x in psv_observation_norm(keys, task, model))
    transforms = [
        *hour,
        StepCounter(max_steps=base.episode_steps),  # truncation at 4000 h (§4.4.2)
        *flat_normalised(keys, "observation", loc, scale, device),
    ]
    critic_keys = PSV_CRITIC_OBSERVATIONS[task["critic_observation"]]
    if critic_keys is not None:
        c_loc, c_scale = (x.to(dtype) for x in psv_observation_norm(critic_keys, task, model))
        transforms += flat_normalised(critic_keys, "critic_observation", c_loc, c_scale, device)
    if task["density_control"] != "agent":
        transforms.append(RewardSum())
        return _with_controls(TransformedEnv(base, Compose(*transforms)), task)
    # the sanding agent group's input and its own episode return (docs/psv_model.md, "The sanding agent")
    s_keys = SANDING_OBSERVATIONS[sanding["observation"]]
    s_loc, s_scale = (x.to(dtype) for x in psv_observation_norm(s_keys, task, model))
    transforms += [
        *flat_normalised(s_keys, SANDING_OBSERVATION, s_loc, s_scale, device),
        RewardSum(in_keys=["reward"], out_keys=["episode_reward"]),
        RewardSum(in_keys=[SANDING_REWARD], out_keys=[("sanding", "episode_reward")]),
    ]
    return _with_controls(TransformedEnv(base, Compose(*transforms)), task)


GRADE = ("measurement", "ore_grade")  # the on-line analyser's reading (task.ore_analyser=nir)
ORE_ANALYSERS = ("none", "nir")
# The interface PI of each layering, chosen by `python -m psvrl.controllers.psv_tune --plant-floor
# --minutes M` on training schedules and training ore (docs/psv_model.md, "The plant-floor
# layering"): (Kp (m^3/s) per model m, Ti h, beta, the feedforward gain on the analyser's grade in
# (m^3/s) per unit of bitumen volume fraction). 60: the thesis's hourly PI (PSVPIGains' defaults).
PLANT_FLOOR_GAINS: dict[int, tuple[float, float, float, float]] = {
    60: (PSVPIGains().interface_kp, PSVPIGains().interface_ti, PSVPIGains().interface_setpoint_weight, 0.0),
    5: (2.0, 0.25, 0.0, -0.125),
}


# ``task.compile_core=null``: batched envs of this many copies or more step the compiled plant minute,
# where its one-off compilation (5-15 s on a 2-core CPU) is repaid within the first batches
# (docs/results/benchmarks.md, "PSV training at scale"); smaller ones, the default training's 64
# copies included, step the eager one and keep its numbers to the bit.
COMPILE_AUTO_COPIES = 256


def psv_compile_core(task: Mapping, num_envs: int) -> bool:
    """Whether the env of ``num_envs`` copies steps the compiled plant (``task.compile_core``, checked)."""
    value = task.get("compile_core")
    if value is not None and not isinstance(value, bool):
        raise ValueError(f"task.compile_core={value!r} is not allowed; allowed: true, false, null (auto)")
    if num_envs == 0:  # batch size (): the float step is faster than any torch step there
        return False
    return num_envs >= COMPILE_AUTO_COPIES if value is None else value


def low_level_minutes(task: Mapping) -> int:
    """``task.low_level_minutes``, checked: the low-level loops' period (60, the thesis; 1-30 on a plant floor)."""
    minutes = task.get("low_level_minutes", 60)
    if isinstance(minutes, bool) or minutes not in CONTROL_MINUTES:
        raise ValueError(
            f"task.low_level_minutes={minutes!r} is not allowed; allowed: {list(CONTROL_MINUTES)} (60: the thesis's"
            " hourly loops, §4.3.5; 1-30: a plant-floor layering, divisors of the hour)"
        )
    return int(minutes)


def psv_analyser(task: Mapping) -> tuple[float, int] | None:
    """``(noise, delay in plant steps)`` of ``task.ore_analyser=nir``, or None (``none``)."""
    kind = task.get("ore_analyser", "none")
    if kind not in ORE_ANALYSERS:
        raise ValueError(f"task.ore_analyser={kind!r} is not allowed; allowed: {list(ORE_ANALYSERS)}")
    if kind == "none":
        return None
    noise, delay = task.get("analyser_noise", 0.015), task.get("analyser_delay_minutes", 1)
    if not (_is_number(noise) and 0 <= noise < 0.5):
        raise ValueError(f"task.analyser_noise={noise!r} must be a number in [0, 0.5) (relative, 0.015: ±1.5 %)")
    per_minute = int(task.get("steps_per_hour", 60)) / 60
    if not (
        isinstance(delay, int)
        and not isinstance(delay, bool)
        and delay >= 0
        and delay * per_minute == int(delay * per_minute)
    ):
        raise ValueError(
            f"task.analyser_delay_minutes={delay!r} must be an integer >= 0 (a whole number of plant steps)"
        )
    return float(noise), int(delay * per_minute)


def psv_task_pi_gains(task: Mapping) -> PSVPIGains:
    """The PI loops' gains of ``task``: the interface PI of its layering (:data:`PLANT_FLOOR_GAINS`
    by ``task.low_level_minutes``), ``task.pi_kp`` / ``pi_ti`` / ``pi_feedforward`` over it where
    set; the feedforward only with an analyser (``task.ore_analyser``). The density loop's are
    :class:`PSVPIGains`' in every layering."""
    minutes = low_level_minutes(task)
    given = {key: task.get(key) for key in ("pi_kp", "pi_ti", "pi_feedforward")}
    for key, value in given.items():
        if value is not None and not (_is_number(value) and math.isfinite(value)):
            raise ValueError(f"task.{key}={value!r} must be a finite number or null (the layering's tuned value)")
    tuned = PLANT_FLOOR_GAINS.get(minutes)
    if tuned is None and (given["pi_kp"] is None or given["pi_ti"] is None):
        raise ValueError(
            f"task.low_level_minutes={minutes}: no interface PI is tuned for this period (tuned: "
            f"{sorted(PLANT_FLOOR_GAINS)} min); give task.pi_kp and task.pi_ti, e.g. from `python -m "
            f"psvrl.controllers.psv_tune --plant-floor --minutes {minutes}`"
        )
    kp, ti, beta, feedforward = tuned or (given["pi_kp"], given["pi_ti"], 0.5, 0.0)
    kp = kp if given["pi_kp"] is None else given["pi_kp"]
    ti = ti if given["pi_ti"] is None else given["pi_ti"]
    feedforward = feedforward if given["pi_feedforward"] is None else given["pi_feedforward"]
    if task.get("ore_analyser", "none") == "none":
        feedforward = 0.0
    gains = PSVPIGains()
    if (kp, ti, beta, feedforward) == (gains.interface_kp, gains.interface_ti, gains.interface_setpoint_weight, 0.0):
        return gains
    return dataclasses.replace(
        gains, interface_kp=float(kp), interface_ti=float(ti), interface_setpoint_weight=float(beta),
        interface_feedforward=float(feedforward),
    )  # fmt: skip


def _with_controls(env: TransformedEnv, task: Mapping) -> TransformedEnv:
    """``env.psv_controls``: who moves F_m and F_t (``task.interface_control``, ``task.density_control``),
    which the task's agent groups are read from (:func:`psvrl.tasks.psv_interface.psv_groups`)."""
    env.psv_controls = {"interface": task["interface_control"], "density": task["density_control"]}
    return env


SANDING_OBSERVATION = ("sanding", "observation")
SANDING_REWARD = ("sanding", "reward")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def psv_sanding_config(task: Mapping) -> dict:
    """``task["sanding"]`` filled from :class:`PSVSandingConfig` and checked."""
    c = {**as_dict(PSVSandingConfig()), **as_dict(task.get("sanding") or {})}
    allowed = [f.name for f in dataclasses.fields(PSVSandingConfig)]
    unknown = sorted(set(c) - set(allowed))
    if unknown:
        raise ValueError(f"task.sanding: unknown key(s) {unknown}; allowed: {allowed}")
    check_choice(c, "observation", SANDING_OBSERVATIONS, where="task.sanding")
    scale, penalty = c["action_scale"], c["threshold_penalty"]
    if not (_is_number(scale) and 0 < scale <= 0.4):
        raise ValueError(f"task.sanding.action_scale={scale!r} must be a number in (0, 0.4] (of F_t-bar per hour)")
    if not (_is_number(penalty) and math.isfinite(penalty) and penalty >= 0):
        raise ValueError(f"task.sanding.threshold_penalty={penalty!r} must be a finite number >= 0")
    return c


def make_psv_train_env(task: Any, **kwargs: Any) -> TransformedEnv:
    """:func:`make_psv_env` for the collector (``TaskSpec.train_env``): episodes of
    ``task.train_episode_hours``, coerced for ``task.coerce.hours`` hours of each env copy."""
    return make_psv_env(task, role="train", **kwargs)


def make_psv_validation_env(task: Any, **kwargs: Any) -> TransformedEnv:
    """:func:`make_psv_env` for a run's validations (``TaskSpec.validation_env``): episodes of
    ``task.train_episode_hours``, never coerced."""
    return make_psv_env(task, role="validate", **kwargs)


# The hour's aggregates of the plant's 1-minute outputs (what the hourly observation says
# about the 60 minutes under it): the in/out volumes summed, the ore grade averaged, the
# extremes of the tailings density and the interface over every minute, the start included.
PSV_HOUR_AGGREGATES = {
    ("measurement", "bitumen_in"): "sum",
    ("measurement", "bitumen_froth"): "sum",
    ("measurement", "froth_volume_out"): "sum",
    ("measurement", "ore_bitumen"): "mean",
    ("measurement", "tailings_density_max"): Aggregate("max", ("measurement", "tailings_density"), include_start=True),
    ("measurement", "interface_min"): Aggregate("min", ("measurement", "interface"), include_start=True),
    ("measurement", "interface_max"): Aggregate("max", ("measurement", "interface"), include_start=True),
    # the hour's costs (psvrl.psv_metrics; the task's CostSpecs): means over its minutes
    ("costs", "interface_outside"): Aggregate("mean", ("measurement", "interface"), map=interface_outside_minute),
    ("costs", "interface_excess"): Aggregate("mean", ("measurement", "interface"), map=interface_excess_minute),
    ("costs", "sanding"): Aggregate("mean", ("measurement", "tailings_density"), map=sanding_minute),
    ("costs", "sanding_excess"): Aggregate("mean", ("measurement", "tailings_density"), map=sanding_excess_minute),
}
PSV_COST_KEYS = [key for key in PSV_HOUR_AGGREGATES if key[0] == "costs"]


@dataclasses.dataclass(frozen=True)
class _InHours:
    """A cost's per-minute map times a control step's hours: the step's mean over its minutes,
    so scaled, is its cost in hours (or units x h) whatever the step's length."""

    map: Any
    hours: float

    def __call__(self, x):
        return self.map(x) * self.hours


def psv_step_aggregates(step_hours: float) -> dict:
    """:data:`PSV_HOUR_AGGREGATES` for a control step of ``step_hours`` (the costs in hours)."""
    if step_hours == 1.0:
        return PSV_HOUR_AGGREGATES
    return {
        key: dataclasses.replace(how, map=_InHours(how.map, step_hours)) if key[0] == "costs" else how
        for key, how in PSV_HOUR_AGGREGATES.items()
    }


def psv_hour_transforms(
    base: PSVPlantEnv,
    *,
    density_control: str = "pi",
    pi_gains: PSVPIGains | None = None,
    action_scale: float = 0.2,
    reward_lambda: float = 0.0,
    coerce: Mapping | None = None,
    training: bool = False,
    sanding_scale: float = 0.1,
    sanding_threshold_penalty: float = 0.0,
    model: PSVControllerModel | None = None,
    feedforward: bool = False,
) -> list[Transform]:
    """The transforms that make one control step (1 h, §4.3.5) of the plant env ``base``.

    ``model``: what the controllers compute from their model of the plant (the flows per unit
    of action, the expert's level scale, the density PI's rest flow); None: ``base``'s plant.

    In Compose order (the inverse transforms, which act on the step's input, run from the
    last to the first):

    1. :class:`~psvrl.envs.transforms.MultiRateHold`: ``base.steps_per_hour`` plant steps with
       the flows held, :data:`PSV_HOUR_AGGREGATES`; the hourly reward is the last minute's
       eq 4.37.
    2. :class:`~psvrl.envs.psv.FeedCut`: the held flows cut to the hour's least feed (§4.2.5).
    3. The sanding loop (:class:`~psvrl.controllers.psv_pi.PSVDensityLoop`) in a
       :class:`~psvrl.envs.transforms.ControllerInLoop` before the hour: the F_t command from
       the density at the hour's start (``density_control="off"``: F_t held), its previous
       error carried as ``("controller", "density_error")``. With ``density_control="agent"``
       the sanding agent's move instead (:class:`~psvrl.envs.transforms.LimitingAction` on
       ``("sanding", "action")``, eqs 4.47-4.49, applied only while the density is above its
       setpoint, §4.4.4), and after the step its density change, error ``("sanding",
       "density_error")`` (eq 4.51's Δρ_t), reward ``("sanding", "reward")`` (eq 4.51) and the
       density PI's move ``("sanding", "expert", "action")``
       (:class:`~psvrl.controllers.psv_pi.PSVDensityExpert`).
    4. :class:`~psvrl.envs.transforms.IncrementalAction`: the agent's ``"action"`` moves F_m
       (eqs 4.31-4.33: ``F_m <- clip(F_m + a action_scale F_m_bar, (1 ± bound) F_m_bar)``).
    5. :class:`~psvrl.envs.transforms.StepChange` (the hour's interface change) and
       :class:`~psvrl.envs.psv.RecoveryWindow` (the holdup changes, the froth's load, the 2 h
       window recovery).
    6. :class:`~psvrl.envs.transforms.TrackingError`: ``("setpoint", "interface_error")`` =
       I - I_SP (eq 4.35).
    7. The expert (:class:`~psvrl.controllers.psv_pi.PSVInterfaceExpert`) after each step and
       reset: ``("expert", "action")``, and its errors in the PI heads' form,
       ``("expert", "error")``, ``("expert", "error_previous")``.
    8. With ``reward_lambda > 0``, :class:`~psvrl.envs.transforms.ActionPenalty`:
       ``- reward_lambda |a|`` (§4.4.2's smoother policy).
    9. :class:`~psvrl.envs.transforms.CoercedAction` (coerced learning, eqs 4.52-4.53) on
       ``"action"`` and ``("expert", "action")``: its inverse runs first, so the incremental
       action moves F_m by the demultiplexed action; it replaces the reward outside the band.
       Active for ``coerce["hours"]`` steps where ``training``, else never.

    Args:
        base: the plant env.
        density_control: ``"pi"`` (the sanding PI on F_t), ``"agent"`` (the sanding agent's
            move, step 3) or ``"off"`` (F_t held at F_t_bar).
        pi_gains: gains of both PI loops (the density loop and the expert's interface loop).
        action_scale: |dF_m| per hour at |a| = 1, as a fraction of F_m_bar (the thesis does
            not state it; 0.2 lets one move cross half the eq 4.33 range).
        reward_lambda: weight of the move penalty (0: eq 4.37 as printed).
        coerce: the ``task.coerce`` settings (:class:`~psvrl.tasks.psv_interface_schema.PSVCoerceConfig`).
        training: whether the coercion is active for its ``hours`` (only training envs).
        sanding_scale: |dF_t| per hour at |a| = 1 of the sanding agent, fraction of F_t_bar.
        sanding_threshold_penalty: weight of the sanding reward's penalty per kg/m^3 by which
            the hour's highest tailings density passed 1480 (0: eq 4.51 as printed).
    """
    for name, value, ok in (
        ("density_control", density_control, density_control in DENSITY_CONTROLS),
        ("sanding_scale", sanding_scale, sanding_scale > 0),
        ("action_scale", action_scale, action_scale > 0),
        ("reward_lambda", reward_lambda, reward_lambda >= 0),
    ):
        if not ok:
            raise ValueError(f"PSV hour: {name}={value!r} is not allowed")
    gains = pi_gains or PSVPIGains()
    steps, dt_hours = base.steps_per_control, base.control_hours
    model = model or PSVControllerModel.of_env(base)
    action_flow = float(action_scale) * model.middlings_flow  # m^3/s at |a| = 1
    shape, dtype, device = (*base.batch_size, 1), base.dtype_, base.device
    m = "measurement"
    sanding_flow = float(sanding_scale) * model.tailings_flow  # m^3/s at |a| = 1
    if density_control == "agent":  # the sanding agent, eqs 4.47-4.49, active above its setpoint (§4.4.4)
        density_loop: Transform = LimitingAction(
            ("sanding", "action"), ("command", "F_t"), ("plant", "F_t"),
            scale=sanding_flow, low=base.tailings_bounds[0], high=base.tailings_bounds[1],
            measured_key=(m, "tailings_density"), limit_key=("setpoint", "tailings_density"),
            rest=model.tailings_flow, active_key=("sanding", "active"),
        )  # fmt: skip
    else:
        density_loop = ControllerInLoop(
            PSVDensityLoop(model.tailings_flow, gains, active=density_control == "pi", dt_hours=dt_hours),
            when="before_step",
            memory=[("controller", "density_error")],
            init=PSVDensityLoopInit(),
            specs={("controller", "density_error"): Unbounded(shape=shape, dtype=dtype, device=device)},
        )
    transforms: list[Transform] = [
        MultiRateHold(steps, psv_step_aggregates(dt_hours)),
        CatTensors(in_keys=PSV_COST_KEYS, out_key="cost", del_keys=False, sort=False),  # the cost vector
        FeedCut(steps),
        density_loop,
        IncrementalAction(
            "action",
            ("command", "F_m"),
            ("plant", "F_m"),
            scale=action_flow,
            low=base.middlings_bounds[0],
            high=base.middlings_bounds[1],
        ),
        StepChange([(m, "interface")], [(m, "interface_change")]),
        RecoveryWindow(),
        TrackingError(
            ("setpoint", "interface"),
            (m, "interface"),
            ("setpoint", "interface_error"),
            components=None,
            measured_minus_setpoint=True,
        ),
        ControllerInLoop(
            PSVInterfaceExpert(gains, model.level_per_metre, action_flow, dt_hours=dt_hours, feedforward=feedforward),
            when="after_step",
            previous=[(m, "interface"), ("setpoint", "interface"), *([GRADE] if feedforward else [])],
            specs={
                ("expert", "action"): Bounded(-1.0, 1.0, shape=shape, dtype=dtype, device=device),
                ("expert", "error"): Unbounded(shape=shape, dtype=dtype, device=device),
                ("expert", "error_previous"): Unbounded(shape=shape, dtype=dtype, device=device),
            },
        ),
    ]
    if density_control == "agent":
        transforms += [
            StepChange([(m, "tailings_density")], [(m, "tailings_density_change")]),
            TrackingError(
                ("setpoint", "tailings_density"),
                (m, "tailings_density"),
                ("sanding", "density_error"),
                components=None,
                measured_minus_setpoint=True,
            ),
            AbsErrorReward(("sanding", "density_error"), ("sanding", "reward")),  # eq 4.51
            ThresholdPenalty(
                (m, "tailings_density_max"), PSV_SANDING_THRESHOLD, sanding_threshold_penalty, ("sanding", "reward")
            ),
            ControllerInLoop(
                PSVDensityExpert(model.tailings_flow, gains, sanding_flow, dt_hours=dt_hours),
                when="after_step",
                previous=[(m, "tailings_density"), ("setpoint", "tailings_density")],
                specs={SANDING_EXPERT_KEY: Bounded(-1.0, 1.0, shape=shape, dtype=dtype, device=device)},
            ),
        ]
    if reward_lambda > 0:
        transforms.append(ActionPenalty(reward_lambda))
    transforms.append(psv_coercion(coerce, training, steps_per_hour=60 // base.control_minutes))
    return transforms


def psv_coercion(coerce: Mapping | None, training: bool, steps_per_hour: int = 1) -> CoercedAction:
    """The :class:`~psvrl.envs.transforms.CoercedAction` of ``task.coerce`` (inactive unless ``training``)."""
    c = {**as_dict(PSVCoerceConfig()), **dict(coerce or {})}
    unknown = sorted(set(c) - {f.name for f in dataclasses.fields(PSVCoerceConfig)})
    if unknown:
        allowed = [f.name for f in dataclasses.fields(PSVCoerceConfig)]
        raise ValueError(f"task.coerce: unknown key(s) {unknown}; allowed: {allowed}")
    hours = c["hours"]
    if not (isinstance(hours, int) and not isinstance(hours, bool) and hours >= 0):
        raise ValueError(f"task.coerce.hours={hours!r} must be an integer >= 0")
    return CoercedAction(
        hours * steps_per_hour if training else 0,  # its hours in control steps
        fraction=float(c["fraction"]),
        cc=float(c["cc"]),
        band=str(c["band"]),
        outside=str(c["outside"]),
    )


def make_psv_hour_env(
    params: PSVParams | None = None,
    *,
    density_control: str = "pi",
    pi_gains: PSVPIGains | None = None,
    action_scale: float = 0.2,
    reward_lambda: float = 0.0,
    **plant_env: Any,
) -> TransformedEnv:
    """The plant env with its hour (:func:`psv_hour_transforms`) and nothing of the task's.

    ``plant_env``: the keyword arguments of :class:`~psvrl.envs.psv.PSVPlantEnv`. One step is
    one control step (1 h); the keys are those of the task env without its flat observation,
    step count and reward sum.
    """
    base = PSVPlantEnv(params, **plant_env)
    hour = psv_hour_transforms(
        base, density_control=density_control, pi_gains=pi_gains, action_scale=action_scale, reward_lambda=reward_lambda
    )
    return TransformedEnv(base, Compose(*hour))


def psv_expert(env: TransformedEnv) -> PSVInterfaceExpert:
    """The interface expert (the conventional interface PI) that runs in ``env``."""
    for t in env.transform:
        if isinstance(t, ControllerInLoop) and isinstance(t.module, PSVInterfaceExpert):
            return t.module
    raise ValueError("the env has no PSV interface expert (is it a PSV task env?)")


def psv_pi_gains(env: TransformedEnv) -> PSVPIGains:
    """The gains of the PI loops that run in ``env`` (its expert's)."""
    return psv_expert(env).gains
