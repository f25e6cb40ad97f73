"""``python -m psvrl.record``: evaluation episodes to a Rerun recording (``.rrd``), headless.

Examples:
    python -m psvrl.record policy=pretrained compare=pi out=episode.rrd
    python -m psvrl.record policy=outputs/2026-12-13/10-00-00/best.pt task.setpoints=random episodes=3 out=ep.rrd
    rerun episode.rrd        # opens with the blueprint laid out like the thesis's figure 3.7
    python -m psvrl.record task=psv_interface policy=pi task.episode_hours=400 out=psv.rrd
        # the PSV (figures 4.8-4.12): interface, tailings density, recovery rate, F_m, F_t, vessel

What goes into the file is described per task by a :class:`RecordingSpec` (looked up by
``task.name`` in :data:`RECORDING_SPECS`): which rollout keys become which time series,
the constraint lines, the plots of the blueprint and an optional drawing of the plant. A
new task registers its own spec with :func:`register_recording_spec`.

Entity layout (one recording; each controller under its own root, ``k`` the episode):

* ``/{agent}/episode_{k}/...``: the series of the spec (for the quadruple tank
  ``level/h1..h4`` [cm], ``pump/v1, v2`` [V], ``action/dv1, dv2`` [V per step], ``reward``,
  ``return``) and the drawing (``tanks/...``); ``agent`` is ``policy`` and, with
  ``compare=pi``, ``pi`` (the PI baseline on the same schedule and start).
* ``/schedule/episode_{k}/...``: what both controllers share (the setpoints).
* ``/constraints/...``: constant limits (pump range, tank height) as two-point lines over
  the episode, styled once as static data.
* ``/summary``: a Markdown table of the episode metrics (as ``psvrl.evaluate`` computes them).

Timelines: ``time`` (simulated time, a duration in seconds) and ``step`` (sample index),
with ``time = step * dt`` everywhere: states (levels, voltages) have ``T + 1`` samples
(the initial state and the state after each step), actions and setpoints ``T`` samples at
the step they were taken for (``0 .. T-1``), rewards ``T`` samples at the step they result
in (``1 .. T``). Whole series are logged with ``send_columns`` (one chunk per series).

The file is written to a temporary name beside ``out`` and renamed, so ``out`` is either
the previous file or the complete new one. Bad input exits with status 2 and a message
naming the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import sys
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

from psvrl.config import register_configs
from psvrl.files import atomic_path, check_output_path

register_configs()

__all__ = [
    "PSV_RECORDING",
    "RECORDING_SPECS",
    "Constraint",
    "Drawing",
    "Plot",
    "Recording",
    "RecordingError",
    "RecordingSpec",
    "Series",
    "get_recording_spec",
    "read_recording",
    "record",
    "record_episodes",
    "register_recording_spec",
]

AGENT_COLORS = {"policy": (31, 119, 180), "pi": (255, 127, 14)}  # matplotlib C0 / C1
FALLBACK_COLORS = [(44, 160, 44), (148, 103, 189), (140, 86, 75), (227, 119, 194)]
SHARED_COLOR = (40, 40, 40)
CONSTRAINT_COLOR = (214, 39, 40)
SHARED_ROOT = "schedule"


class RecordingError(ValueError):
    """A recording that is missing, unreadable or not one written by psvrl."""


# ---------------------------------------------------------------------- the per-task spec
@dataclass(frozen=True)
class Series:
    """One scalar time series taken from a rollout.

    Attributes:
        path: entity path under ``/{agent}/episode_{k}/`` (or ``/schedule/episode_{k}/``).
        key: the rollout key, without ``"next"``.
        column: index into the key's last dimension.
        timing: ``"state"`` (``T + 1`` samples: ``key`` at step 0, then ``("next", *key)``),
            ``"input"`` (``T`` samples of ``key`` at steps ``0..T-1``) or ``"outcome"``
            (``T`` samples of ``("next", *key)`` at steps ``1..T``).
        name: legend label; the agent's label is appended.
        shared: the same for every controller on a schedule (logged once, under ``/schedule``).
        step_after: draw as a staircase (values hold until the next sample).
        shade: 0 or 1, to tell two series of one agent apart in one plot.
    """

    path: str
    key: tuple[str, ...]
    column: int
    timing: str
    name: str
    shared: bool = False
    step_after: bool = False
    shade: int = 0

    def __post_init__(self) -> None:
        if self.timing not in ("state", "input", "outcome"):
            raise ValueError(f"Series {self.path!r}: timing={self.timing!r}; allowed: state, input, outcome")


@dataclass(frozen=True)
class Constraint:
    """A constant limit drawn as a line across the episode, ``value(task) -> float``."""

    path: str
    name: str
    value: Callable[[Mapping[str, Any]], float]


@dataclass(frozen=True)
class Plot:
    """One time-series view of the blueprint: series paths (of :class:`Series`) and constraints."""

    name: str
    series: tuple[str, ...]
    constraints: tuple[str, ...] = ()


@dataclass(frozen=True)
class Drawing:
    """A picture of the plant over time, logged under ``/{agent}/episode_{k}/{path}``.

    ``log(rec, entity, episode, task, indexes)`` logs it (``episode`` a ``[T]`` rollout,
    ``indexes`` the state-timing time columns); ``view(entity, name, task)`` returns its view.
    """

    path: str
    log: Callable[..., None]
    view: Callable[[str, str, Mapping[str, Any]], Any]


@dataclass(frozen=True)
class RecordingSpec:
    """What a recording of a task holds and how its blueprint lays it out.

    Attributes:
        task: the task name it serves.
        series: every series logged per episode.
        constraints: limit lines under ``/constraints``.
        columns: the blueprint's plot columns, left to right, each top to bottom.
        drawing: an optional drawing of the plant, shown in a last column.
        summary: ``summary(rollout) -> dict`` of metrics per agent for ``/summary``.
        markdown: ``markdown(metrics, labels) -> str``, the ``/summary`` table of those
            metrics (default: :func:`summary_markdown`, the quadruple tank's).
        dt: ``dt(task) -> float``, simulated seconds per env step (default ``task["dt"]``).
        episode_steps: ``episode_steps(task) -> int``; when given, :func:`record` runs the
            deterministic rollout itself and scores it with ``summary`` (default: the
            quadruple tank's ``psvrl.experiment.evaluate_policy``).
    """

    task: str
    series: tuple[Series, ...]
    constraints: tuple[Constraint, ...]
    columns: tuple[tuple[Plot, ...], ...]
    drawing: Drawing | None = None
    summary: Callable[[Any], dict] | None = None
    markdown: Callable[[Mapping[str, Mapping], Mapping[str, str]], str] | None = None
    dt: Callable[[Mapping[str, Any]], float] | None = None
    episode_steps: Callable[[Mapping[str, Any]], int] | None = None

    def __post_init__(self) -> None:
        paths = [s.path for s in self.series]
        if len(set(paths)) != len(paths):
            raise ValueError(f"RecordingSpec {self.task!r}: duplicate series paths {paths}")
        known, limits = set(paths), {c.path for c in self.constraints}
        for column in self.columns:
            for plot in column:
                missing = (set(plot.series) - known) | (set(plot.constraints) - limits)
                if missing:
                    raise ValueError(f"RecordingSpec {self.task!r}: plot {plot.name!r} names unknown {sorted(missing)}")


RECORDING_SPECS: dict[str, RecordingSpec] = {}


def register_recording_spec(spec: RecordingSpec) -> None:
    if spec.task in RECORDING_SPECS:
        raise KeyError(f"a recording spec for task {spec.task!r} is already registered")
    RECORDING_SPECS[spec.task] = spec


def get_recording_spec(task_name: str) -> RecordingSpec:
    if task_name not in RECORDING_SPECS:
        raise ValueError(f"task {task_name!r} has no recording spec; tasks with one: {sorted(RECORDING_SPECS)}")
    return RECORDING_SPECS[task_name]


# ---------------------------------------------------------------------- quadruple tank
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
    import rerun as rr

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
    levels = _state_values(episode, ("plant", "h"))  # [T + 1, 4]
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
    import rerun.blueprint as rrb

    height = float(_qt_plant(task)["tank_height"])
    width = 2 * QT_TANK_WIDTH + QT_GAP
    return rrb.Spatial2DView(
        origin=entity,
        name=name,
        visual_bounds=rrb.VisualBounds2D(x_range=[-3.0, width + 3.0], y_range=[-2.0, 2 * height + QT_ROW_GAP + 5.0]),
    )


def _qt_summary(rollout: Any) -> dict:
    from psvrl.metrics import tracking_metrics

    return tracking_metrics(rollout)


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
    summary=_qt_summary,
)
register_recording_spec(QT_RECORDING)


# ---------------------------------------------------------------------- primary separation vessel
PSV_SANDING_THRESHOLD = 1480.0  # kg/m^3, §4.4.4: tailings denser than this sand the vessel
PSV_SECONDS_PER_STEP = 3600.0  # one env step is the 1 h control step of §4.3.5
# the interface limits of §4.3.5 drawn in the recording (18.8 / 28.2 m, the default setpoint range)
PSV_ENVELOPE = {"interface_low": 18.8, "interface_high": 28.2}


def _psv_params(task: Mapping[str, Any]) -> Any:
    from psvrl.envs.psv_factory import psv_plant_params

    return psv_plant_params(task)


def _psv_middlings_flow(task: Mapping[str, Any]) -> float:
    """F_m-bar (m^3/s), the centre of eq 4.33's bounds."""
    from psvrl.envs.plants.psv import nominal_inputs

    return float(nominal_inputs(_psv_params(task))[1].middlings_flow)


def _psv_tailings_bound() -> float:
    from psvrl.controllers.psv_pi import PSVPIGains

    return float(PSVPIGains().bound)  # eq 4.49 (make_psv_env runs the env with the default gains)


def _psv_summary(rollout: Any) -> dict:
    """Per agent, mean over episodes: interface tracking, sanding, recovery, time outside the envelope."""
    from psvrl.psv_metrics import psv_metrics

    interface = rollout["next", "measurement", "interface"][..., 0].double()
    setpoint = rollout["setpoint", "interface"][..., 0].double()
    density = rollout["next", "measurement", "tailings_density"][..., 0].double()
    low = float(PSV_ENVELOPE["interface_low"])
    high = float(PSV_ENVELOPE["interface_high"])
    outside_level = (interface < low) | (interface > high)
    sanding = density > PSV_SANDING_THRESHOLD
    return {
        "interface_mae": float((interface - setpoint).abs().mean()),
        "max_tailings_density": float(density.amax(-1).mean()),
        # bitumen out over bitumen in over the episode (psv_metrics.rr_mean), not the mean of the
        # hourly eq 4.13 ratios, which a noisy ore biases upward (0.781 against 0.758 seen)
        "mean_recovery_rate": float(psv_metrics(rollout)["rr_mean"]),
        "hours_outside_interface_limits": float(outside_level.double().sum(-1).mean()),
        "hours_over_sanding_threshold": float(sanding.double().sum(-1).mean()),
        "hours_outside_envelope": float((outside_level | sanding).double().sum(-1).mean()),
        "episode_return": float(rollout["next", "reward"].double().sum(dim=(-2, -1)).mean()),
        "hours": int(interface.shape[-1]),
    }



def _psv_markdown(metrics: Mapping[str, Mapping], labels: Mapping[str, str]) -> str:
    """The ``/summary`` table of :func:`_psv_summary` results, one row per agent."""
    lines = [
        "| controller | mean abs interface error [m] | max tailings density [kg/m³] | mean recovery rate | "
        f"h outside {PSV_ENVELOPE['interface_low']:g}–{PSV_ENVELOPE['interface_high']:g} m | "
        f"h over {PSV_SANDING_THRESHOLD:g} kg/m³ | h outside envelope | return |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for agent, m in metrics.items():
        lines.append(
            f"| {labels[agent]} | {m['interface_mae']:.3f} | {m['max_tailings_density']:.1f} | "
            f"{m['mean_recovery_rate']:.4f} | {m['hours_outside_interface_limits']:.0f} | "
            f"{m['hours_over_sanding_threshold']:.0f} | {m['hours_outside_envelope']:.0f} of {m['hours']} | "
            f"{m['episode_return']:.1f} |"
        )
    return "\n".join(lines)


PSV_VESSEL_WIDTH = 12.0  # drawing units: metres of height are drawn 1:1, the width is schematic


def _psv_layers(task: Mapping[str, Any]) -> tuple[float, float, float]:
    """(area m^2, settling height m, tailings height m) of the vessel drawing."""
    p = _psv_params(task)
    return float(p.area), float(p.settling_height), float(p.tailings_volume / p.area)


def _density_colors(density: np.ndarray) -> np.ndarray:
    """Tailings colour per sample: sand-yellow at the density setpoint's side, red at the 1480 threshold."""
    t = np.clip((density - 1400.0) / (PSV_SANDING_THRESHOLD - 1400.0), 0.0, 1.0)[:, None]
    light, dark = np.array([230.0, 200.0, 120.0]), np.array([200.0, 30.0, 30.0])
    return np.round(light + (dark - light) * t).astype(np.uint8)


def _psv_log_vessel(rec: Any, entity: str, episode: Any, task: Mapping[str, Any], indexes: list) -> None:
    """Froth over middlings in the settling zone, tailings below coloured by their density; y grows down."""
    import rerun as rr

    area, height, tail = _psv_layers(task)
    w = PSV_VESSEL_WIDTH
    rec.log(
        f"{entity}/walls",
        rr.Boxes2D(
            centers=[(w / 2, height / 2), (w / 2, height + tail / 2)],
            half_sizes=[(w / 2, height / 2), (w / 2, tail / 2)],
            colors=[(120, 120, 120)],
            labels=["settling zone", "tailings"],
        ),
        static=True,
    )
    froth = np.clip(_state_values(episode, ("plant", "froth_volume"))[:, 0] / area, 0.0, height)
    density = _state_values(episode, ("measurement", "tailings_density"))[:, 0]
    steps = froth.shape[0]
    inner = w / 2 - 0.3
    centers = np.empty((steps, 3, 2))
    half = np.empty((steps, 3, 2))
    centers[:, :, 0], half[:, :, 0] = w / 2, inner
    centers[:, 0, 1], half[:, 0, 1] = froth / 2, np.maximum(froth / 2, 1e-3)  # froth on top
    centers[:, 1, 1], half[:, 1, 1] = (froth + height) / 2, np.maximum((height - froth) / 2, 1e-3)  # middlings
    centers[:, 2, 1], half[:, 2, 1] = height + tail / 2, tail / 2 - 0.15  # tailings
    colors = np.empty((steps, 3, 4), dtype=np.uint8)
    colors[:, 0] = (60, 40, 20, 255)  # bitumen froth
    colors[:, 1] = (150, 130, 100, 255)  # middlings
    colors[:, 2, :3], colors[:, 2, 3] = _density_colors(density), 255
    rec.send_columns(
        f"{entity}/layers",
        indexes=indexes,
        columns=rr.Boxes2D.columns(
            centers=centers.reshape(-1, 2), half_sizes=half.reshape(-1, 2), colors=colors.reshape(-1, 4)
        ).partition([3] * steps),
    )
    # the interface setpoint, mapped from the thesis scale onto the drawn froth thickness
    p = _psv_params(task)
    sp = episode["setpoint", "interface"].reshape(-1).numpy().astype(np.float64)
    sp = np.concatenate([sp, sp[-1:]])  # the last state keeps the last setpoint
    y = np.clip(p.froth_thickness + (sp - p.thesis_level_nominal) / p.thesis_level_per_metre, 0.0, height)
    strips = np.empty((steps, 2, 2))
    strips[:, 0, 0], strips[:, 1, 0], strips[:, :, 1] = -1.0, w + 1.0, y[:, None]
    rec.log(f"{entity}/setpoint", rr.LineStrips2D.from_fields(colors=[SHARED_COLOR], radii=[0.08]), static=True)
    rec.send_columns(
        f"{entity}/setpoint", indexes=indexes, columns=rr.LineStrips2D.columns(strips=list(strips)).partition([1] * steps)
    )


def _psv_vessel_view(entity: str, name: str, task: Mapping[str, Any]) -> Any:
    import rerun.blueprint as rrb

    _, height, tail = _psv_layers(task)
    return rrb.Spatial2DView(
        origin=entity,
        name=name,
        visual_bounds=rrb.VisualBounds2D(x_range=[-2.0, PSV_VESSEL_WIDTH + 2.0], y_range=[-1.0, height + tail + 1.0]),
    )


PSV_RECORDING = RecordingSpec(
    task="psv_interface",
    series=(
        Series("interface", ("measurement", "interface"), 0, "state", "interface"),
        Series("tailings_density", ("measurement", "tailings_density"), 0, "state", "tailings density"),
        Series("recovery_rate", ("measurement", "recovery_rate"), 0, "state", "recovery rate"),
        Series("flow/F_m", ("plant", "F_m"), 0, "state", "F_m"),
        Series("flow/F_t", ("plant", "F_t"), 0, "state", "F_t"),
        Series("action", ("action",), 0, "input", "ΔF_m (normalised)", step_after=True),
        Series("reward", ("reward",), 0, "outcome", "reward"),
        Series(
            "setpoint/interface", ("setpoint", "interface"), 0, "input", "interface setpoint",
            shared=True, step_after=True,
        ),  # fmt: skip
        Series(
            "setpoint/tailings_density", ("setpoint", "tailings_density"), 0, "input", "density setpoint",
            shared=True, step_after=True,
        ),  # fmt: skip
        Series("ore/bitumen", ("measurement", "ore_bitumen"), 0, "state", "ore bitumen fraction", shared=True),
    ),
    constraints=(
        Constraint("interface_low", "interface low limit", lambda task: PSV_ENVELOPE["interface_low"]),
        Constraint("interface_high", "interface high limit", lambda task: PSV_ENVELOPE["interface_high"]),
        Constraint("sanding", "sanding threshold", lambda task: PSV_SANDING_THRESHOLD),
        Constraint(
            "F_m_min", "F_m −20 % (eq 4.33)", lambda task: (1 - float(task["middlings_bound"])) * _psv_middlings_flow(task)
        ),
        Constraint(
            "F_m_max", "F_m +20 % (eq 4.33)", lambda task: (1 + float(task["middlings_bound"])) * _psv_middlings_flow(task)
        ),
        Constraint(
            "F_t_min", "F_t −20 % (eq 4.49)", lambda task: (1 - _psv_tailings_bound()) * _psv_params(task).tailings_flow
        ),
        Constraint(
            "F_t_max", "F_t +20 % (eq 4.49)", lambda task: (1 + _psv_tailings_bound()) * _psv_params(task).tailings_flow
        ),
    ),
    columns=(
        (  # figures 4.9-4.12: interface against its setpoint, tailings density, recovery rate
            Plot("interface against setpoint [m]", ("setpoint/interface", "interface"), ("interface_low", "interface_high")),
            Plot("tailings density [kg/m³]", ("setpoint/tailings_density", "tailings_density"), ("sanding",)),
            Plot("recovery rate (eq 4.13)", ("recovery_rate",)),
            Plot("ore bitumen (volume fraction)", ("ore/bitumen",)),
        ),
        (
            Plot("F_m, middlings [m³/s]", ("flow/F_m",), ("F_m_min", "F_m_max")),
            Plot("F_t, tailings [m³/s]", ("flow/F_t",), ("F_t_min", "F_t_max")),
            Plot("move ΔF_m (normalised action)", ("action",)),
            Plot("reward per hour (eq 4.37)", ("reward",)),
        ),
    ),
    drawing=Drawing("vessel", _psv_log_vessel, _psv_vessel_view),
    summary=_psv_summary,
    markdown=_psv_markdown,
    dt=lambda task: PSV_SECONDS_PER_STEP,
    episode_steps=lambda task: int(task["episode_hours"]),
)
register_recording_spec(PSV_RECORDING)


# ---------------------------------------------------------------------- writing
def _state_values(episode: Any, key: tuple[str, ...]) -> np.ndarray:
    first = episode[key][:1]
    rest = episode[("next", *key)]
    return np.concatenate([first.numpy(), rest.numpy()], 0).astype(np.float64)


def _series_values(episode: Any, series: Series) -> tuple[np.ndarray, int]:
    """``(values, first_step)`` of ``series`` in a ``[T]`` rollout."""
    if series.timing == "state":
        values, first = _state_values(episode, series.key), 0
    elif series.timing == "input":
        values, first = episode[series.key].numpy().astype(np.float64), 0
    else:
        values, first = episode[("next", *series.key)].numpy().astype(np.float64), 1
    return values.reshape(values.shape[0], -1)[:, series.column], first


def _indexes(first: int, count: int, dt: float) -> list:
    import rerun as rr

    steps = np.arange(first, first + count, dtype=np.int64)
    return [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("time", duration=steps * dt)]


def _color(agent: str, agents: Sequence[str], shade: int = 0) -> tuple[int, int, int]:
    base = AGENT_COLORS.get(agent) or FALLBACK_COLORS[list(agents).index(agent) % len(FALLBACK_COLORS)]
    if shade:
        return tuple(int(c + (255 - c) * 0.45) for c in base)  # a lighter tone of the agent's colour
    return base


def _episodes(rollout: Any) -> list:
    """A ``[T]`` or ``[N, T]`` rollout as a list of ``[T]`` episodes."""
    if rollout.ndim == 1:
        return [rollout]
    if rollout.ndim == 2:
        return [rollout[i] for i in range(rollout.shape[0])]
    raise ValueError(f"a rollout of shape {tuple(rollout.shape)} is not [T] or [N, T]")


def build_blueprint(spec: RecordingSpec, agents: Mapping[str, str], episodes: int, task: Mapping[str, Any]) -> Any:
    """The blueprint of a recording of ``episodes`` episodes of ``agents`` (entity root -> label)."""
    import rerun.blueprint as rrb

    # the whole episode on the x axis, as in the thesis's figures (the viewer's default
    # follows the time cursor with a window of a few seconds)
    everything = rrb.TimeRangeBoundary.infinite()
    whole_episode = rrb.TimeAxis(view_range=rrb.TimeRange(start=everything, end=everything))

    def layout(k: int) -> Any:
        suffix = f" · episode {k}" if episodes > 1 else ""
        columns = []
        for column in spec.columns:
            views = []
            for plot in column:
                contents = []
                for path in plot.series:
                    series = next(s for s in spec.series if s.path == path)
                    if series.shared:
                        contents.append(f"/{SHARED_ROOT}/episode_{k}/{path}")
                    else:
                        contents += [f"/{agent}/episode_{k}/{path}" for agent in agents]
                contents += [f"/constraints/{c}" for c in plot.constraints]
                views.append(
                    rrb.TimeSeriesView(origin="/", contents=contents, name=plot.name + suffix, axis_x=whole_episode)
                )
            columns.append(rrb.Vertical(*views))
        side = []
        if spec.drawing is not None:
            side += [
                spec.drawing.view(
                    f"/{agent}/episode_{k}/{spec.drawing.path}", f"{spec.drawing.path} ({label}){suffix}", task
                )
                for agent, label in agents.items()
            ]
        if spec.summary is not None:
            side.append(rrb.TextDocumentView(origin="/summary", name="metrics"))
        if side:
            columns.append(rrb.Vertical(*side))
        shares = [2.0] * len(spec.columns) + ([1.0] if side else [])
        return rrb.Horizontal(*columns, column_shares=shares, name=f"episode {k}")

    body = layout(0) if episodes == 1 else rrb.Tabs(*[layout(k) for k in range(episodes)])
    return rrb.Blueprint(
        body,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="time", state="collapsed"),
    )


def summary_markdown(metrics: Mapping[str, Mapping], labels: Mapping[str, str]) -> str:
    """A Markdown table of :func:`psvrl.metrics.tracking_metrics` results, one row per agent."""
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


def record_episodes(
    rollouts: Mapping[str, Any],
    task: Mapping[str, Any],
    path: str | Path,
    *,
    labels: Mapping[str, str] | None = None,
    drawing: bool = True,
    recording_name: str | None = None,
) -> Path:
    """Write the episodes of ``rollouts`` (agent -> ``[T]`` or ``[N, T]`` rollout) to ``path``.

    Every agent must hold the same number of episodes of the same length, on the same
    schedule (the shared series are logged once and checked to agree). The file is
    written to a temporary file in ``path``'s folder and renamed onto ``path``.

    Args:
        rollouts: e.g. ``{"policy": rollout, "pi": pi_rollout}``; the keys become entity roots.
        task: the task config (``name``, ``dt`` and what the spec's constraints read).
        path: the ``.rrd`` file to write.
        labels: legend label per agent (default: the agent name).
        drawing: also log the spec's drawing of the plant.
        recording_name: shown in the viewer's recording list.

    Returns:
        ``path``.
    """
    if not rollouts:
        raise ValueError("record_episodes needs at least one rollout")
    for agent in rollouts:
        if agent in (SHARED_ROOT, "constraints", "summary") or not agent.isidentifier():
            raise ValueError(f"agent name {agent!r} cannot be an entity root; use a plain name such as 'policy'")
    spec = get_recording_spec(str(task["name"]))
    labels = {agent: (labels or {}).get(agent, agent) for agent in rollouts}
    dt = float(spec.dt(task)) if spec.dt is not None else float(task["dt"])
    per_agent = {agent: _episodes(r) for agent, r in rollouts.items()}
    counts = {agent: (len(eps), int(eps[0].shape[0])) for agent, eps in per_agent.items()}
    if len(set(counts.values())) != 1:
        raise ValueError(f"every agent needs the same episodes (count, length); got {counts}")
    summary = {agent: spec.summary(r) for agent, r in rollouts.items()} if spec.summary is not None else None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)  # the CLI checked out= before any episode ran
    with atomic_path(path) as tmp:
        _write_recording(tmp, spec, per_agent, labels, task, dt, summary, drawing=drawing, recording_name=recording_name)
    return path


def _write_recording(
    tmp: Path,
    spec: RecordingSpec,
    per_agent: Mapping[str, list],
    labels: Mapping[str, str],
    task: Mapping[str, Any],
    dt: float,
    summary: Mapping[str, dict] | None,
    *,
    drawing: bool,
    recording_name: str | None,
) -> None:
    """Log every agent's episodes (already checked to agree in count and length) into ``tmp``."""
    import rerun as rr

    agents = list(per_agent)
    n_episodes, steps = len(per_agent[agents[0]]), int(per_agent[agents[0]][0].shape[0])
    rec = rr.RecordingStream(f"psvrl_{spec.task}", recording_id=str(uuid.uuid4()), send_properties=False)
    rec.save(tmp)
    rec.send_blueprint(build_blueprint(spec, labels, n_episodes, task), make_active=True, make_default=True)
    if recording_name:
        rec.send_recording_name(recording_name)
    limits = [rr.TimeColumn("step", sequence=[0, steps]), rr.TimeColumn("time", duration=[0.0, steps * dt])]
    for constraint in spec.constraints:
        entity = f"/constraints/{constraint.path}"
        value = float(constraint.value(task))
        rec.log(
            entity,
            rr.SeriesLines(colors=[CONSTRAINT_COLOR], widths=[1.0], names=[f"{constraint.name} ({value:g})"]),
            static=True,
        )
        rec.send_columns(entity, indexes=limits, columns=rr.Scalars.columns(scalars=[value, value]))
    for k in range(n_episodes):
        for series in spec.series:
            owners = agents[:1] if series.shared else agents
            reference = None
            for agent in agents:
                values, first = _series_values(per_agent[agent][k], series)
                if series.shared:
                    if reference is None:
                        reference = values
                    elif not np.allclose(values, reference):
                        raise ValueError(
                            f"{series.path!r} differs between {agents[0]!r} and {agent!r} in episode {k}: "
                            "record controllers on the same schedule"
                        )
                if agent not in owners:
                    continue
                root = SHARED_ROOT if series.shared else agent
                entity = f"/{root}/episode_{k}/{series.path}"
                style = rr.SeriesLines(
                    colors=[SHARED_COLOR if series.shared else _color(agent, agents, series.shade)],
                    widths=[1.0 if series.shared else 1.5],
                    names=[series.name if series.shared else f"{series.name} ({labels[agent]})"],
                    interpolation_mode="StepAfter" if series.step_after else "Linear",
                )
                rec.log(entity, style, static=True)
                rec.send_columns(
                    entity, indexes=_indexes(first, len(values), dt), columns=rr.Scalars.columns(scalars=values)
                )
        if drawing and spec.drawing is not None:
            for agent in agents:
                entity = f"/{agent}/episode_{k}/{spec.drawing.path}"
                spec.drawing.log(rec, entity, per_agent[agent][k], task, _indexes(0, steps + 1, dt))
    if summary is not None:
        metrics = summary
        title = f"Episode metrics ({n_episodes} episode{'s' if n_episodes > 1 else ''}, mean)\n\n"
        rec.log(
            "/summary",
            rr.TextDocument(title + (spec.markdown or summary_markdown)(metrics, labels), media_type="text/markdown"),
            static=True,
        )
    rec.flush(timeout_sec=60.0)
    rec.disconnect()
    del rec


# ---------------------------------------------------------------------- reading
@dataclass
class ScalarSeries:
    """One scalar entity read back: ``step`` and ``time`` (s) indexes and ``values``."""

    step: np.ndarray
    time: np.ndarray
    values: np.ndarray


@dataclass
class Recording:
    """What :func:`read_recording` returns."""

    application_id: str
    recording_id: str
    entities: set[str] = field(default_factory=set)
    timelines: set[str] = field(default_factory=set)
    scalars: dict[str, ScalarSeries] = field(default_factory=dict)
    rows: dict[str, int] = field(default_factory=dict)  # temporal rows per entity (any archetype)
    static: dict[str, list[str]] = field(default_factory=dict)  # static components per entity
    has_blueprint: bool = False
    views: dict[str, tuple[str, list[str]]] = field(default_factory=dict)  # blueprint view name -> (kind, contents)


def read_recording(path: str | Path) -> Recording:
    """Read a recording written by :func:`record_episodes` (raises :class:`RecordingError`)."""
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"recording {str(path)!r}: no such file")
    try:
        reader = RrdReader(path)
        stores = reader.recordings()
        blueprints = reader.blueprints()
    except Exception as exc:  # noqa: BLE001 - the reader raises RuntimeError for any bad byte
        raise RecordingError(f"recording {str(path)!r} cannot be read as a Rerun .rrd file ({exc})") from None
    apps = [s for s in stores if str(s.application_id).startswith("psvrl_")]
    if not apps:
        raise RecordingError(f"recording {str(path)!r} holds no psvrl recording (found {stores})")
    store = apps[0]
    out = Recording(str(store.application_id), str(store.recording_id), has_blueprint=bool(blueprints))
    parts: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    try:
        for chunk in reader.stream(store=store):
            entity = chunk.entity_path
            out.entities.add(entity)
            batch = chunk.to_record_batch()
            names = batch.schema.names
            timelines = set(chunk.timeline_names)
            out.timelines |= timelines
            if not timelines:
                out.static.setdefault(entity, []).extend(n for n in names if ":" in n)
                continue
            out.rows[entity] = out.rows.get(entity, 0) + batch.num_rows
            if "Scalars:scalars" not in names:
                continue
            scalars = batch.column("Scalars:scalars").to_pylist()
            values = np.array([v[0] if v else np.nan for v in scalars], dtype=np.float64)
            step = np.asarray(batch.column("step").to_numpy(zero_copy_only=False), dtype=np.int64)
            time = batch.column("time").cast("int64").to_numpy(zero_copy_only=False).astype(np.float64) / 1e9
            parts.setdefault(entity, []).append((step, time, values))
    except Exception as exc:  # noqa: BLE001
        raise RecordingError(f"recording {str(path)!r} is damaged ({exc})") from None
    for entity, chunks in parts.items():
        step, time, values = (np.concatenate(c) for c in zip(*chunks))
        order = np.argsort(step, kind="stable")
        out.scalars[entity] = ScalarSeries(step[order], time[order], values[order])
    if blueprints:
        out.views = _blueprint_views(reader, blueprints[-1], path)
    return out


def _blueprint_views(reader: Any, store: Any, path: Path) -> dict[str, tuple[str, list[str]]]:
    """View name -> (view class, content queries) of a blueprint store."""
    kinds: dict[str, tuple[str, str]] = {}
    queries: dict[str, list[str]] = {}
    try:
        for chunk in reader.stream(store=store):
            entity = chunk.entity_path
            batch = chunk.to_record_batch()
            names = batch.schema.names
            if "ViewBlueprint:class_identifier" in names:
                kind = batch.column("ViewBlueprint:class_identifier").to_pylist()[-1][0]
                label = batch.column("ViewBlueprint:display_name").to_pylist()[-1]
                kinds[entity] = (kind, label[0] if label else entity)
            elif "ViewContents:query" in names:
                queries[entity.rsplit("/", 1)[0]] = list(batch.column("ViewContents:query").to_pylist()[-1])
    except Exception as exc:  # noqa: BLE001
        raise RecordingError(f"recording {str(path)!r}: the blueprint is damaged ({exc})") from None
    return {label: (kind, queries.get(entity, [])) for entity, (kind, label) in kinds.items()}


# ---------------------------------------------------------------------- the command
def record(cfg: DictConfig | Mapping[str, Any]) -> dict:
    """Run the episodes that ``cfg`` (a ``RecordConfig``) describes and write them to ``cfg.out``.

    Returns ``{"path", "metrics", "labels", "rollouts"}``: the file written, and per agent the
    metrics (mean over episodes), the legend label and the rollout recorded.
    """
    from psvrl.policies import checkpoint_task_overrides, make_policy
    from psvrl.rollouts import evaluate_policy
    from psvrl.tasks import get_task

    cfg = OmegaConf.create(cfg) if not OmegaConf.is_config(cfg) else cfg
    out = str(cfg.out)
    if not out or Path(out).suffix != ".rrd":
        raise ValueError(f"out={out!r}: allowed is the path of a .rrd file, e.g. out=episode.rrd")
    check_output_path(out)  # before any episode is run
    episodes = int(cfg.episodes)
    if episodes < 1:
        raise ValueError(f"episodes={episodes!r}: allowed is an integer >= 1")
    compare = str(cfg.compare)
    if compare not in ("", "pi"):
        raise ValueError(f"compare={compare!r}: allowed are '' (the policy alone) or 'pi' (its PI baseline)")
    if compare == "pi" and str(cfg.policy) == "pi":
        raise ValueError("compare=pi with policy=pi would record the PI twice; use compare='' or another policy")
    task = OmegaConf.to_container(cfg.task, resolve=True)
    recording_spec = get_recording_spec(task["name"])  # fail before simulating
    _check_controllers(task["name"], str(cfg.policy), compare)
    task.update(checkpoint_task_overrides(str(cfg.policy), task["name"]))
    make_env = get_task(task["name"]).make_env
    num_envs = episodes if episodes > 1 else 0
    rollouts, labels, metrics = {}, {}, {}
    for agent, spec in (("policy", str(cfg.policy)), ("pi", compare)):
        if not spec:
            continue
        env = make_env(task, num_envs=num_envs, seed=int(cfg.seed), setpoints=task["setpoints"])
        env, policy, _ = make_policy(spec, task, env, mpc=cfg.get("mpc"))
        if recording_spec.episode_steps is None:
            metrics[agent], rollouts[agent] = evaluate_policy(env, policy)
        else:
            rollouts[agent] = _deterministic_rollout(env, policy, int(recording_spec.episode_steps(task)))
            metrics[agent] = recording_spec.summary(rollouts[agent]) if recording_spec.summary else {}
        labels[agent] = "PI" if spec == "pi" else ("pretrained" if spec == "pretrained" else Path(spec).stem)
    name = " vs ".join(labels.values()) + f" on {task['setpoints']}"
    path = record_episodes(rollouts, task, out, labels=labels, drawing=bool(cfg.drawing), recording_name=name)
    return {"path": path, "metrics": metrics, "labels": labels, "rollouts": rollouts}


def _check_controllers(task_name: str, policy: str, compare: str) -> None:
    """Refuse ``policy=pretrained`` (and a checkpoint of another task) before simulating."""
    from psvrl.checkpoint import load_checkpoint
    from psvrl.tasks import get_task

    if compare and compare != "pi":
        return  # record() names the allowed compare values
    if policy == "pretrained" and get_task(task_name).pretrained is None:
        raise ValueError(
            f"policy='pretrained': task {task_name!r} ships no pretrained policy; allowed for it are 'pi' "
            f"(its conventional controller) or the path of a checkpoint file trained on {task_name!r}"
        )
    if policy not in ("pi", "pretrained") and Path(policy).is_file():
        trained_on = (load_checkpoint(Path(policy)).get("task") or {}).get("name", task_name)
        if trained_on != task_name:
            raise ValueError(
                f"policy={policy!r} was trained on task {trained_on!r}, not {task_name!r}; allowed are "
                f"'pi' or the path of a checkpoint file trained on {task_name!r}"
            )


def _deterministic_rollout(env: Any, policy: Any, steps: int) -> Any:
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return env.rollout(steps, policy, break_when_any_done=False)


@hydra.main(version_base="1.3", config_path="../conf", config_name="record")
def main(cfg: DictConfig) -> None:
    from psvrl.checkpoint import CheckpointError
    from psvrl.envs.schedules import ScheduleError

    try:
        result = record(cfg)
    except (ValueError, ScheduleError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    path = result["path"]
    markdown = get_recording_spec(str(cfg.task.name)).markdown or summary_markdown
    print(markdown(result["metrics"], result["labels"]))
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB); open it with: rerun {path}")


if __name__ == "__main__":
    main()
