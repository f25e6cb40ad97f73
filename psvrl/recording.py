"""Recording framework: evaluation episodes to a Rerun recording (``.rrd``), headless, and back.

What goes into a file is described per task by a :class:`RecordingSpec` (the task's
``TaskSpec.recording``, defined beside the task in ``psvrl/tasks/``): which rollout keys
become which time series, the constraint lines, the plots of the blueprint and an optional
drawing of the plant. This module knows no plant; ``python -m psvrl.record`` is the command
(:mod:`psvrl.record`).

Entity layout (one recording; each controller under its own root, ``k`` the episode):

* ``/{agent}/episode_{k}/...``: the series of the spec and the drawing; ``agent`` is
  ``policy`` and, with ``compare=pi``, ``pi`` (the task's PI baseline on the same schedule).
* ``/schedule/episode_{k}/...``: what both controllers share (the setpoints).
* ``/constraints/...``: constant limits as two-point lines over the episode, styled once as
  static data.
* ``/summary``: a Markdown table of the episode metrics (the spec's ``summary``).

Timelines: ``time`` (simulated time, a duration in seconds) and ``step`` (sample index),
with ``time = step * dt`` everywhere: states have ``T + 1`` samples (the initial state and
the state after each step), actions and setpoints ``T`` samples at the step they were taken
for (``0 .. T-1``), rewards ``T`` samples at the step they result in (``1 .. T``). Whole
series are logged with ``send_columns`` (one chunk per series). A file is written to a
temporary name beside its destination and renamed (:func:`psvrl.files.atomic_path`).
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from psvrl.files import atomic_path
from psvrl.tasks import task_part

__all__ = [
    "SHARED_COLOR",
    "SHARED_ROOT",
    "Constraint",
    "Drawing",
    "Plot",
    "Recording",
    "RecordingError",
    "RecordingSpec",
    "ScalarSeries",
    "Series",
    "build_blueprint",
    "get_recording_spec",
    "read_recording",
    "record_episodes",
    "series_values",
    "state_values",
    "table_markdown",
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
        optional: logged only where the rollouts hold ``key`` (an agent group a task has in
            some settings only, e.g. the PSV's sanding agent); its plots are left out otherwise.
    """

    path: str
    key: tuple[str, ...]
    column: int
    timing: str
    name: str
    shared: bool = False
    step_after: bool = False
    shade: int = 0
    optional: bool = False

    def present(self, episode: Any) -> bool:
        """Whether ``episode`` (a rollout) holds this series' key."""
        key = ("next", *self.key) if self.timing == "outcome" else self.key
        return key in episode.keys(include_nested=True)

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
            metrics (default: :func:`table_markdown`, one column per number).
        dt: ``dt(task) -> float``, simulated seconds per env step (default ``task["dt"]``).
        episode_steps: ``episode_steps(task) -> int``, the length of a recorded episode
            (default: the env's ``episode_steps``).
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


def get_recording_spec(task_name: str) -> RecordingSpec:
    """The recording spec of task ``task_name`` (its ``TaskSpec.recording``)."""
    return task_part(task_name, "recording", "recording spec")


def table_markdown(metrics: Mapping[str, Mapping], labels: Mapping[str, str]) -> str:
    """A Markdown table of per-agent metrics, one column per number (nested keys joined by a space)."""

    def flat(m: Mapping, prefix: str = "") -> dict:
        out = {}
        for key, value in m.items():
            if isinstance(value, Mapping):
                out.update(flat(value, f"{prefix}{key} "))
            elif isinstance(value, (int, float)):
                out[f"{prefix}{key}"] = value
        return out

    rows = {agent: flat(m) for agent, m in metrics.items()}
    columns = list(next(iter(rows.values()), {}))
    lines = ["| controller | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for agent, row in rows.items():
        lines.append(f"| {labels[agent]} | " + " | ".join(f"{row.get(c, float('nan')):.4g}" for c in columns) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------- writing
def state_values(episode: Any, key: tuple[str, ...]) -> np.ndarray:
    first = episode[key][:1]
    rest = episode[("next", *key)]
    return np.concatenate([first.numpy(), rest.numpy()], 0).astype(np.float64)


def series_values(episode: Any, series: Series) -> tuple[np.ndarray, int]:
    """``(values, first_step)`` of ``series`` in a ``[T]`` rollout: float64, as recorded (``psvrl.report`` reads run episodes by it)."""
    if series.timing == "state":
        values, first = state_values(episode, series.key), 0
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


def build_blueprint(
    spec: RecordingSpec,
    agents: Mapping[str, str],
    episodes: int,
    task: Mapping[str, Any],
    absent: frozenset = frozenset(),
) -> Any:
    """The blueprint of a recording of ``episodes`` episodes of ``agents`` (entity root -> label);
    ``absent``: the paths of optional series the rollouts lack (a plot of none of its series is left out)."""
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
                if all(path in absent for path in plot.series):
                    continue
                contents = []
                for path in plot.series:
                    if path in absent:
                        continue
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
        _write_recording(
            tmp, spec, per_agent, labels, task, dt, summary, drawing=drawing, recording_name=recording_name
        )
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
    first = per_agent[agents[0]][0]
    absent = frozenset(s.path for s in spec.series if s.optional and not s.present(first))
    rec.send_blueprint(build_blueprint(spec, labels, n_episodes, task, absent), make_active=True, make_default=True)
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
            if series.path in absent:
                continue
            owners = agents[:1] if series.shared else agents
            reference = None
            for agent in agents:
                values, first = series_values(per_agent[agent][k], series)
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
            rr.TextDocument(title + (spec.markdown or table_markdown)(metrics, labels), media_type="text/markdown"),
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
