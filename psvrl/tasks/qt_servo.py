"""The quadruple-tank servo task ``qt_servo`` (thesis chapter 3): everything task-specific in one place.

* schema: :class:`~psvrl.tasks.qt_servo_schema.QTTaskConfig` (``psvrl/conf/task/qt_servo.yaml``);
* env: :func:`psvrl.envs.qt_factory.make_qt_env`;
* metrics: MSE, IAE and VC per bottom tank (Tables 3.3-3.4), :func:`tracking_metrics`, and
  their table;
* tables: what ``psvrl.compare`` (with the thesis's row, the process shift and
  :func:`transient_split`), ``psvrl.report`` (figure 3.7) and ``psvrl.cohort`` (Tables
  3.2-3.4) show of this task (:data:`QT_COMPARISON`, :data:`QT_REPORT`, :data:`QT_COHORT`);
* baselines: ``pi`` (the tuned decentralised PI, :mod:`psvrl.controllers.pi`) and ``mpc``
  (the nonlinear MPC of :mod:`psvrl.controllers.mpc`);
* actor extras: the pump voltages as the actuator (``model.head=target``) and the PI's gains
  and pairing (``model.head=residual_pi`` / ``scheduled_pi``);
* recording: levels, voltages, moves, rewards and the tank drawing (figure 3.7);
* shipped policy: ``psvrl/pretrained/qt_servo.pt``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from psvrl.controllers.mpc import MPCPolicy
from psvrl.controllers.pi import PIGains, attach_pi
from psvrl.envs.qt_factory import make_qt_env, plant_params
from psvrl.envs.quadruple_tank import QuadrupleTankEnv
from psvrl.modules.models import LoopGains
from psvrl.recording import SHARED_COLOR, Constraint, Drawing, Plot, RecordingSpec, Series, state_values
from psvrl.tables import (
    CohortSpec,
    CohortTable,
    Column,
    ComparisonSpec,
    CostColumn,
    ReferenceRow,
    ReportSpec,
    RolloutAnalysis,
    TrackedOutput,
)
from psvrl.tasks import CostSpec, TaskSpec, controller_plant, model_plant_model, register_task
from psvrl.tasks.qt_servo_schema import QTTaskConfig

__all__ = [
    "ACTUATOR_KEY",
    "LEVELS",
    "LEVELS_KEY",
    "PAIRED_PUMP",
    "QT_COHORT",
    "QT_COMPARISON",
    "QT_PROCESS_SHIFT",
    "QT_RECORDING",
    "QT_REPORT",
    "SETPOINT_KEY",
    "THESIS_COHORT_TRACKING",
    "THESIS_TABLE_3_2",
    "THESIS_TRACKING",
    "env_schedules",
    "format_tracking_table",
    "pi_gains_for",
    "series_metrics",
    "split_markdown",
    "summary_markdown",
    "tracking_metrics",
    "transient_split",
]

# The tracked levels, the keys of every per-level metric.
LEVELS = ("h1", "h2")
# The env's keys: the four levels (cm), the two pump voltages (V, the actuator), the setpoints of h1, h2 (cm).
LEVELS_KEY = ("plant", "h")
ACTUATOR_KEY = ("plant", "v")
SETPOINT_KEY = ("setpoint", "h")
# Tables 3.3-3.4, 1-worker cohort (the thesis's own schedule, not ours).
THESIS_TRACKING = {
    "h1": {"mse": 0.2133, "iae": 326.4506, "vc": 0.2413},
    "h2": {"mse": 0.1485, "iae": 388.8634, "vc": 0.2343},
}
# Tables 3.3 (tank 1) and 3.4 (tank 2) per cohort: level -> (table, tank, {workers: (MSE, IAE, VC)})
# of each cohort's best policy (psvrl.cohort).
THESIS_COHORT_TRACKING = {
    "h1": (
        "3.3",
        1,
        {
            1: (0.2133, 326.4506, 0.2413),
            4: (0.2280, 391.3606, 0.2849),
            8: (0.2091, 389.3436, 0.2207),
            16: (0.2175, 362.5388, 0.2268),
        },
    ),
    "h2": (
        "3.4",
        2,
        {
            1: (0.1485, 388.8634, 0.2343),
            4: (0.1558, 319.5568, 0.2847),
            8: (0.1792, 504.7661, 0.2209),
            16: (0.1435, 351.7604, 0.2160),
        },
    ),
}
# Table 3.2 (A3C, 15,000 episodes a cohort): workers -> highest reward, convergence episode, variance.
THESIS_TABLE_3_2 = {
    1: (-878.9, 5291, 32341),
    4: (-949.9, 5394, 37680),
    8: (-917.8, 8349, 54854),
    16: (-1016.9, 8559, 230400),
}
# psvrl.compare's process shift: Table 3.1's valve ratios 0.35, 0.35 moved by +-0.05
QT_PROCESS_SHIFT = {"gamma1": 0.40, "gamma2": 0.30}


# ---------------------------------------------------------------------- metrics
# Table 3.3/3.4 pairing for VC: tank 1 with pump 2, tank 2 with pump 1 (§3.4.4).
PAIRED_PUMP = {"h1": 1, "h2": 0}


def tracking_metrics(rollout: TensorDictBase) -> dict:
    """MSE, IAE and VC per bottom tank of one or more episodes (Tables 3.3-3.4).

    Args:
        rollout: a TorchRL rollout ``[..., T]`` with ``("setpoint", "h")``,
            ``("next", "plant", "h")``, ``("next", "plant", "v")`` and ``("next", "reward")``.

    Returns:
        ``{"h1": {"mse", "iae", "vc"}, "h2": {...}, "episode_return"}``. MSE is the mean of the
        squared level error per sample (cm^2); IAE the sum of absolute errors over samples
        (cm; the thesis's Table 3.3 scale, ~1800 samples of ~0.2 cm); VC the variance of the
        paired pump's voltage over the episode (V^2). Means are taken over leading episodes.
    """
    error = rollout["setpoint", "h"] - rollout["next", "plant", "h"][..., :2]
    voltage = rollout["next", "plant", "v"]
    out: dict = {}
    for i, name in enumerate(LEVELS):
        e = error[..., i]
        out[name] = {
            "mse": float((e**2).mean()),
            "iae": float(e.abs().sum(-1).mean()),
            "vc": float(voltage[..., PAIRED_PUMP[name]].var(dim=-1).mean()),
        }
    out["episode_return"] = float(rollout["next", "reward"].sum(dim=(-2, -1)).mean())
    return out


def format_tracking_table(result: dict) -> str:
    """The figures of :func:`tracking_metrics` as a Markdown table (Tables 3.3-3.4)."""
    lines = ["| level | MSE [cm^2] | IAE [cm] | VC [V^2] |", "|---|---|---|---|"]
    for name in LEVELS:
        m = result[name]
        lines.append(f"| {name} | {m['mse']:.4f} | {m['iae']:.2f} | {m['vc']:.4f} |")
    lines.append(f"episode return: {result['episode_return']:.2f}")
    return "\n".join(lines)


def transient_split(rollout: TensorDictBase, window: int = 150) -> dict:
    """Level MSE split into the ``window`` steps after each setpoint change and the rest.

    A change is a step whose setpoint differs from the previous step's; the episode's first
    step counts as one. ``{"h1": {"transient", "steady"}, "h2": {...}}`` in cm², means over all
    samples of each part (and over leading episodes). It tells how much of a controller's MSE
    is settling after a move and how much a steady offset.
    """
    if window < 1:
        raise ValueError(f"window={window!r} must be >= 1 step")
    setpoint = rollout["setpoint", "h"]  # [..., T, 2]
    error = setpoint - rollout["next", "plant", "h"][..., :2]
    changed = torch.ones(setpoint.shape[:-1], dtype=torch.bool)
    changed[..., 1:] = (setpoint[..., 1:, :] != setpoint[..., :-1, :]).any(-1)
    steps = torch.arange(changed.shape[-1])
    last_change = torch.where(changed, steps, torch.zeros_like(steps)).cummax(-1).values
    transient = (steps - last_change) < window  # [..., T]
    out: dict = {}
    for i, name in enumerate(LEVELS):
        sq = error[..., i] ** 2
        out[name] = {
            "transient": float(sq[transient].mean()) if transient.any() else float("nan"),
            "steady": float(sq[~transient].mean()) if (~transient).any() else float("nan"),
        }
    return out


def summary_markdown(metrics: Mapping[str, Mapping], labels: Mapping[str, str]) -> str:
    """The ``/summary`` table of a recording: :func:`tracking_metrics` results, one row per agent."""
    lines = [
        "| controller | h1 MSE [cm²] | h2 MSE [cm²] | h1 IAE [cm] | h2 IAE [cm] | VC h1↔v2 [V²] | VC h2↔v1 [V²] | return |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for agent, m in metrics.items():
        lines.append(
            f"| {labels[agent]} | {m['h1']['mse']:.4f} | {m['h2']['mse']:.4f} | {m['h1']['iae']:.1f} | "
            f"{m['h2']['iae']:.1f} | {m['h1']['vc']:.4f} | {m['h2']['vc']:.4f} | {m['episode_return']:.1f} |"
        )
    return "\n".join(lines)


def split_markdown(results: Mapping[str, Mapping], heldout: int, window: int) -> str:
    """``psvrl.compare``'s second table: the MSE within ``window`` steps of a setpoint change, and the rest."""
    minutes = window * 5 / 60
    lines = [
        (
            f"| policy | schedule | h1 MSE, {window} steps after a change [cm²] | h2 MSE, after a change | "
            "h1 MSE, the rest | h2 MSE, the rest |"
        ),
        "|---|---|---|---|---|---|",
    ]
    for spec, row in results.items():
        for label in ("standard", "heldout"):
            m = row[label]["split"]
            name = "standard" if label == "standard" else f"{heldout} held-out (mean)"
            lines.append(
                f"| {spec} | {name} | {m['h1']['transient']:.4f} | {m['h2']['transient']:.4f} | "
                f"{m['h1']['steady']:.2e} | {m['h2']['steady']:.2e} |"
            )
    lines.append(f"\n({window} steps = {minutes:.1f} min of 5 s samples.)")
    return "\n".join(lines)


def series_metrics(series: Mapping[str, np.ndarray]) -> dict:
    """:func:`tracking_metrics` of one episode's recorded series (``psvrl.report``: a run's episode or a recording's).

    ``series``: float64 arrays by the paths of :data:`QT_RECORDING` (levels and voltages ``T + 1``
    states, setpoints and rewards ``T`` steps); VC with ``ddof=1``, as ``torch.var``.
    """
    out: dict = {}
    for i, name in enumerate(LEVELS):
        e = series[f"setpoint/{name}"] - series[f"level/{name}"][1:]
        v = series[f"pump/v{PAIRED_PUMP[name] + 1}"][1:]
        out[name] = {"mse": float(np.mean(e**2)), "iae": float(np.abs(e).sum()), "vc": float(np.var(v, ddof=1))}
    out["episode_return"] = float(series["reward"].sum())
    return out


def env_schedules(env: Any) -> torch.Tensor:
    """The setpoint schedules ``env`` draws on its first reset (``[N, T, 2]`` cm)."""
    env.reset()
    return env.base_env.schedule.clone()


def pin_schedules(env: Any, nominal: Any) -> None:
    """Make ``env`` (a shifted plant's) run ``nominal``'s held-out schedules: the draws keep only
    setpoints a plant's steady state can reach, so a shifted plant would draw others."""
    env.base_env._fixed_schedule = env_schedules(nominal)


# ---------------------------------------------------------------------- baselines and actor extras
def pi_gains_for(env: Any) -> PIGains:
    """The tuned PI's gains with the pairing of ``env``'s plant (crossed for gamma1 + gamma2 < 1, §3.3).

    With per-copy plants the first copy decides; the gains are those tuned for the thesis's
    plant (``psvrl.controllers.tune`` re-tunes them).
    """
    plant = getattr(env.base_env, "plant", None)
    plant = plant[0] if isinstance(plant, (list, tuple)) else plant
    return PIGains(crossed=not plant.minimum_phase) if plant is not None else PIGains()


def _pi(task: Mapping[str, Any], env: Any, options: Any = None) -> tuple:
    gains = pi_gains_for(env)
    env, policy = attach_pi(env, gains)
    return env, policy, {"policy": "pi", "gains": str(gains)}


def _mpc(task: Mapping[str, Any], env: Any, options: Any = None) -> tuple:
    """The NMPC with the controller's model (``task.model_plant`` over ``task.plant``; else the
    env's plant: a BC expert gets no task; ``mpc.model=env``: each env copy's own plant)."""
    base = env.base_env
    if "plant" in task:
        plant = plant_params({"plant": controller_plant(task)})
    else:  # the env's plant, its first copy's where copies differ
        plant = base.plant[0] if isinstance(base.plant, (list, tuple)) else base.plant
    # mpc.model=env: each copy's own plant (base.plant is a list where the copies differ)
    policy = MPCPolicy(plant, options, dt=base.dt, substeps=base.substeps, dv_max=base.dv_max, schedule_source=base,
                       copy_plants=base.plant)  # fmt: skip
    return env, policy, {"policy": "mpc", "mpc": policy.stats}


def loop_gains(gains: PIGains) -> LoopGains:
    """The two-loop PI as the PI heads take it: loop 1 (h1) on pump 2 and loop 2 (h2) on pump 1 when crossed."""
    return LoopGains(
        kp=(gains.kp1, gains.kp2), ti=(gains.ti1, gains.ti2), actuator_of_loop=(1, 0) if gains.crossed else (0, 1)
    )


def actor_kwargs(env: Any) -> dict:
    """:func:`psvrl.modules.make_actor`'s task arguments: the pumps as actuator, the PI's loops, dt."""
    return {
        "actuator_key": ACTUATOR_KEY,
        "actuator_spec": env.observation_spec_unbatched[ACTUATOR_KEY],
        "loop_gains": loop_gains(pi_gains_for(env)),
        "dt": float(env.base_env.dt),
    }


# ---------------------------------------------------------------------- recording
def _qt_plant(task: Mapping[str, Any]) -> Mapping[str, Any]:
    plant = task["plant"]
    return plant if isinstance(plant, Mapping) else dataclasses.asdict(plant)


QT_TANK_WIDTH = 8.0  # drawing units (cm of level are drawn 1:1)
QT_GAP = 4.0
QT_ROW_GAP = 6.0


def _qt_tank_origins(height: float) -> list[tuple[float, float]]:
    """Left edge and bottom (y grows downwards in 2D views) of tanks 1..4: 3 above 1, 4 above 2."""
    lower = 2 * height + QT_ROW_GAP
    right = QT_TANK_WIDTH + QT_GAP
    return [(0.0, lower), (right, lower), (0.0, height), (right, height)]


def _qt_log_tanks(rec: Any, entity: str, episode: Any, task: Mapping[str, Any], indexes: list) -> None:
    import rerun as rr  # here: a recording is rare, and rerun takes ~0.5 s to import

    height = float(_qt_plant(task)["tank_height"])
    origins = _qt_tank_origins(height)
    x_left = np.array([x for x, _ in origins])
    bottom = np.array([y for _, y in origins])
    walls_centers = [(x + QT_TANK_WIDTH / 2, y - height / 2) for x, y in origins]
    rec.log(
        f"{entity}/walls",
        rr.Boxes2D(
            centers=walls_centers,
            half_sizes=[(QT_TANK_WIDTH / 2, height / 2)] * 4,
            colors=[(120, 120, 120)],
            labels=["tank 1", "tank 2", "tank 3", "tank 4"],
        ),
        static=True,
    )
    levels = state_values(episode, ("plant", "h"))  # [T + 1, 4]
    levels = np.clip(levels, 0.0, height)
    steps = levels.shape[0]
    centers = np.stack([np.broadcast_to(x_left + QT_TANK_WIDTH / 2, levels.shape), bottom - levels / 2], -1)
    half = np.stack([np.full(levels.shape, QT_TANK_WIDTH / 2 - 0.3), np.maximum(levels / 2, 1e-3)], -1)
    rec.log(f"{entity}/water", rr.Boxes2D.from_fields(colors=[(30, 110, 220)], radii=[0.25]), static=True)
    rec.send_columns(
        f"{entity}/water",
        indexes=indexes,
        columns=rr.Boxes2D.columns(centers=centers.reshape(-1, 2), half_sizes=half.reshape(-1, 2)).partition(
            [4] * steps
        ),
    )
    # setpoint marks across tanks 1 and 2, at the setpoint in force at each state's time
    sp = episode["setpoint", "h"].reshape(-1, 2).numpy().astype(np.float64)
    sp = np.concatenate([sp, sp[-1:]], 0)  # the last state keeps the last setpoint
    ys = bottom[:2] - sp  # [T + 1, 2]
    strips = np.empty((steps, 2, 2, 2))
    for tank in range(2):
        strips[:, tank, 0, 0] = x_left[tank] - 1.0
        strips[:, tank, 1, 0] = x_left[tank] + QT_TANK_WIDTH + 1.0
        strips[:, tank, :, 1] = ys[:, tank, None]
    rec.log(f"{entity}/setpoint", rr.LineStrips2D.from_fields(colors=[SHARED_COLOR], radii=[0.2]), static=True)
    rec.send_columns(
        f"{entity}/setpoint",
        indexes=indexes,
        columns=rr.LineStrips2D.columns(strips=list(strips.reshape(steps * 2, 2, 2))).partition([2] * steps),
    )


def _qt_tank_view(entity: str, name: str, task: Mapping[str, Any]) -> Any:
    import rerun.blueprint as rrb  # here: a recording is rare, and rerun takes ~0.5 s to import

    height = float(_qt_plant(task)["tank_height"])
    width = 2 * QT_TANK_WIDTH + QT_GAP
    return rrb.Spatial2DView(
        origin=entity,
        name=name,
        visual_bounds=rrb.VisualBounds2D(x_range=[-3.0, width + 3.0], y_range=[-2.0, 2 * height + QT_ROW_GAP + 5.0]),
    )


def _level(i: int, **kw: Any) -> Series:
    return Series(f"level/h{i}", ("plant", "h"), i - 1, "state", f"h{i}", **kw)


QT_RECORDING = RecordingSpec(
    task="qt_servo",
    series=(
        _level(1),
        _level(2),
        _level(3),
        _level(4, shade=1),
        Series("pump/v1", ("plant", "v"), 0, "state", "v1"),
        Series("pump/v2", ("plant", "v"), 1, "state", "v2"),
        Series("action/dv1", ("action",), 0, "input", "Δv1", step_after=True),
        Series("action/dv2", ("action",), 1, "input", "Δv2", step_after=True, shade=1),
        Series("reward", ("reward",), 0, "outcome", "reward"),
        Series("return", ("episode_reward",), 0, "outcome", "accumulated reward"),
        Series("setpoint/h1", ("setpoint", "h"), 0, "input", "h1 setpoint", shared=True, step_after=True),
        Series("setpoint/h2", ("setpoint", "h"), 1, "input", "h2 setpoint", shared=True, step_after=True),
    ),
    constraints=(
        Constraint("pump_min", "pump minimum", lambda task: float(_qt_plant(task)["v_min"])),
        Constraint("pump_max", "pump maximum", lambda task: float(_qt_plant(task)["v_max"])),
        Constraint("tank_height", "tank height", lambda task: float(_qt_plant(task)["tank_height"])),
    ),
    columns=(
        (  # figure 3.7: levels against setpoints, manipulated variables
            Plot("h1 against setpoint [cm]", ("setpoint/h1", "level/h1")),
            Plot("h2 against setpoint [cm]", ("setpoint/h2", "level/h2")),
            Plot("v1, pump 1 [V]", ("pump/v1",), ("pump_min", "pump_max")),
            Plot("v2, pump 2 [V]", ("pump/v2",), ("pump_min", "pump_max")),
        ),
        (
            Plot("upper tanks h3, h4 [cm]", ("level/h3", "level/h4"), ("tank_height",)),
            Plot("moves Δv1, Δv2 [V/step]", ("action/dv1", "action/dv2")),
            Plot("reward per step (eq 3.18)", ("reward",)),
            Plot("accumulated reward", ("return",)),
        ),
    ),
    drawing=Drawing("tanks", _qt_log_tanks, _qt_tank_view),
    summary=tracking_metrics,
    markdown=summary_markdown,
)


# ---------------------------------------------------------------------- costs
# the tank's limit (a constrained MDP's cost, docs/design.md "Costs and budgets"): a tank at its
# brim (20 cm, QuadrupleTankParams.tank_height) spills and the plant clips its level, the failure
# of an untuned learner (SB3's default A2C pins the levels there); no spill is allowed
QT_COSTS = (CostSpec("overflow", "h", 0.0, "hours of the steps with a tank at its brim (the plant clips the level)"),)


# ---------------------------------------------------------------------- tables (compare, report, cohort)
def _per_level(header: str, metric: str, fmt: str) -> tuple[Column, ...]:
    return tuple(
        Column(header.format(level=level, pump=f"v{PAIRED_PUMP[level] + 1}"), (level, metric), fmt) for level in LEVELS
    )


QT_COMPARISON = ComparisonSpec(  # Tables 3.3-3.4 on our schedules, the thesis's 1-worker row beside
    columns=(
        *_per_level("{level} MSE [cm²]", "mse", ".4f"),
        *_per_level("{level} IAE", "iae", ".0f"),
        *_per_level("VC ({level}↔{pump})", "vc", ".3f"),
        CostColumn("h at a tank's brim / budget", ("costs", "overflow"), ".4g"),
    ),
    outputs=tuple(TrackedOutput(level, (level, "mse"), "cm²") for level in LEVELS),
    references=(ReferenceRow("thesis A3C, 1 worker (Tables 3.3-3.4)", "the thesis's own", THESIS_TRACKING),),
    shift=QT_PROCESS_SHIFT,
    pin_schedules=pin_schedules,
    analyses=(RolloutAnalysis("split", transient_split, split_markdown, window=150),),
)

QT_REPORT = ReportSpec(  # figure 3.7: h1, h2 against their setpoints, the manipulated variables v1, v2
    plots=QT_RECORDING.columns[0],  # (the default; named as figure 3.7's panels)
    columns=(
        *_per_level("{level} MSE [cm²]", "mse", ".4f"),
        *_per_level("{level} IAE [cm]", "iae", ".1f"),
        *_per_level("VC {level}↔{pump} [V²]", "vc", ".4f"),
        Column("return", ("episode_return",), ".1f"),
    ),
    series_metrics=series_metrics,
    title="Servo tracking: {name} (cf. thesis fig. 3.7)",
)

QT_COHORT = CohortSpec(  # §3.4.2-3.4.4
    summary=_per_level("{level} MSE [cm²]", "mse", ".2f"),
    summary_what="level MSE",
    training_title="Table 3.2 (training)",
    training_reference=THESIS_TABLE_3_2,
    reference_note="thesis (A3C, 15,000 episodes) beside. ",
    tables=tuple(
        CohortTable(
            f"Table {number} (tank {tank} level, best policy, standard schedule)",
            (
                Column("MSE [cm²]", (level, "mse"), ".4f"),
                Column("IAE", (level, "iae"), ".1f"),
                Column("VC", (level, "vc"), ".4f"),
            ),
            table,
        )
        for level, (number, tank, table) in THESIS_COHORT_TRACKING.items()
    ),
)


register_task(
    TaskSpec(
        name="qt_servo",
        schema=QTTaskConfig,
        make_env=make_qt_env,
        controller_model=model_plant_model,
        costs=QT_COSTS,
        cost_step_hours=lambda env: float(env.base_env.dt) / 3600.0,  # a 5 s step (§3.4)
        metrics=tracking_metrics,
        format_table=format_tracking_table,
        summary_keys=(*LEVELS, "episode_return"),
        baselines={"pi": _pi, "mpc": _mpc},
        actor_kwargs=actor_kwargs,
        recording=QT_RECORDING,
        pretrained="qt_servo.pt",
        base_env_type=QuadrupleTankEnv,
        comparison=QT_COMPARISON,
        report=QT_REPORT,
        cohort=QT_COHORT,
    )
)
