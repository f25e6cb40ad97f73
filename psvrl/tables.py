"""What a task's comparison, report and cohort tables show: the specs a task declares.

``psvrl.compare``, ``psvrl.report`` and ``psvrl.cohort`` know no plant: their columns, the
published numbers beside them, the default process shift, the extra per-rollout analyses
and the report's servo figure are the task's (``TaskSpec.comparison``, ``TaskSpec.report``,
``TaskSpec.cohort``), declared with the dataclasses of this module beside the task in
``psvrl/tasks/``. A column reads a number of a task's metrics dict by its key path, so a
task's table is a list of columns, not code.

Example (a task whose metrics are ``{"mse", "iae", "episode_return"}``)::

    ComparisonSpec(
        columns=(Column("MSE", ("mse",), ".3e"), Column("IAE", ("iae",), ".4f")),
        outputs=(TrackedOutput("y", ("mse",), "units²"),),
    )
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "CohortSpec",
    "CohortTable",
    "Column",
    "ComparisonSpec",
    "CostColumn",
    "ReferenceRow",
    "ReportSpec",
    "RolloutAnalysis",
    "TrackedOutput",
    "metric_at",
]


def metric_at(metrics: Mapping[str, Any], path: tuple[str, ...]) -> Any:
    """The value at key ``path`` of a (nested) metrics dict; a KeyError names the path."""
    value: Any = metrics
    for key in path:
        if not isinstance(value, Mapping) or key not in value:
            raise KeyError(f"the metrics have no {'/'.join(path)!r} (keys: {sorted(metrics)})")
        value = value[key]
    return value


@dataclass(frozen=True)
class Column:
    """One number column of a table.

    Attributes:
        header: the column's header cell, units included (``"h1 MSE [cm²]"``).
        path: the keys of its number in a metrics dict (``("h1", "mse")``).
        fmt: its format spec (``".4f"``, ``".3e"``, ``"g"``).
    """

    header: str
    path: tuple[str, ...]
    fmt: str

    def cell(self, metrics: Mapping[str, Any]) -> str:
        return format(metric_at(metrics, self.path), self.fmt)


@dataclass(frozen=True)
class CostColumn(Column):
    """A declared cost's episode total beside its budget (``path``: ``("costs", NAME)`` of the
    metrics, :func:`psvrl.metrics.cost_report`), marked where the budget did not hold, so that no
    row of a table wins by spending more of a limit unseen."""

    def cell(self, metrics: Mapping[str, Any]) -> str:
        if "costs" not in metrics:  # a published row (the thesis's): no costs to show
            return "-"
        cost = metric_at(metrics, self.path)
        over = "" if cost["held"] else " over"
        return f"{format(cost['total'], self.fmt)} / {format(cost['budget'], self.fmt)}{over}"


@dataclass(frozen=True)
class TrackedOutput:
    """A tracked variable of ``psvrl.compare``'s gap-to-oracle table.

    Attributes:
        name: how the table names it (``"h1"``); also its key in :func:`psvrl.compare.gap_to_oracle`'s result.
        mse: the path of its tracking MSE in the task's metrics.
        unit: the MSE's unit (``"cm²"``).
        fmt: the MSE's format spec in the table.
    """

    name: str
    mse: tuple[str, ...]
    unit: str
    fmt: str = ".4f"


@dataclass(frozen=True)
class ReferenceRow:
    """Published numbers printed below ``psvrl.compare``'s first table (e.g. the thesis's).

    ``metrics`` has the layout of the task's metrics, at least the paths of the table's columns.
    """

    policy: str
    schedule: str
    metrics: Mapping[str, Any]


@dataclass(frozen=True)
class RolloutAnalysis:
    """An extra analysis of every evaluated rollout, with a table of its own (``psvrl.compare``).

    Attributes:
        key: the key of its figures in each set's results (and JSON).
        compute: ``compute(rollout, window) -> dict``.
        markdown: ``markdown(results, heldout, window) -> str``, its table over ``psvrl.compare``'s results.
        window: its default ``window`` in steps (``psvrl.compare --window`` overrides it).
    """

    key: str
    compute: Callable[[Any, int], dict]
    markdown: Callable[[Mapping[str, Any], int, int], str]
    window: int


@dataclass(frozen=True)
class ComparisonSpec:
    """What ``psvrl.compare`` (and ``psvrl.report ... heldout=N``) tabulates for a task.

    Attributes:
        columns: the first table's number columns, one row per policy and schedule set.
        outputs: the tracked variables of the gap-to-oracle table (with an ``mpc`` baseline).
        references: rows of published numbers below the first table.
        shift: the default process shift (``--shift``): plant parameters of ``task.plant`` and
            their shifted values; empty: no shift set unless ``--shift`` asks for one.
        pin_schedules: ``pin_schedules(env, nominal_env)`` makes the shifted plant's held-out
            env run the nominal held-out env's schedules, where an env's schedule draws depend
            on its plant; None: the same seed draws the same schedules on any plant.
        analyses: extra per-rollout analyses, each with its own table.
    """

    columns: tuple[Column, ...]
    outputs: tuple[TrackedOutput, ...]
    references: tuple[ReferenceRow, ...] = ()
    shift: Mapping[str, float] = field(default_factory=dict)
    pin_schedules: Callable[[Any, Any], None] | None = None
    analyses: tuple[RolloutAnalysis, ...] = ()


@dataclass(frozen=True)
class ReportSpec:
    """What ``psvrl.report`` draws and tabulates for a task.

    Attributes:
        columns: the metrics table's number columns.
        plots: the panels of the servo figure, :class:`psvrl.recording.Plot` of the task's
            recording spec (its series paths and constraints), laid out row by row; None:
            the recording spec's first column of plots.
        series_metrics: ``series_metrics(series) -> dict``, the metrics from an episode's
            recorded series (``{series path: float64 array}``, the task's recording spec's
            series), so that a recording and a run directory are measured alike; None: a run
            directory's episodes are measured by ``TaskSpec.metrics`` and recordings of the
            task cannot be reported.
        title: the figure's title, ``{name}`` the input's name.
        grid_columns: panels per row.
        time_unit: ``(label, seconds)`` of the time axis.
    """

    columns: tuple[Column, ...]
    plots: tuple[Any, ...] | None = None
    series_metrics: Callable[[Mapping[str, Any]], dict] | None = None
    title: str = "Servo tracking: {name}"
    grid_columns: int = 2
    time_unit: tuple[str, float] = ("s", 1.0)


@dataclass(frozen=True)
class CohortTable:
    """One table per cohort of ``psvrl.cohort``: columns of each job's ``eval.json``, published numbers beside.

    ``reference``: workers -> the published value of each column (a ``thesis`` cell after each).
    """

    title: str
    columns: tuple[Column, ...]
    reference: Mapping[int, tuple[float, ...]] = field(default_factory=dict)


@dataclass(frozen=True)
class CohortSpec:
    """What ``psvrl.cohort`` tabulates for a task's sweep besides the training figures.

    Attributes:
        summary: the summary table's columns of each job's ``eval.json`` (median and range
            over seeds; ``fmt`` sets the digits).
        summary_what: what those columns are, in the summary's caption (``"level MSE"``).
        training_title: the training table's title.
        training_reference: workers -> published (highest reward, convergence episode,
            variance after convergence), the training table's ``thesis`` cells.
        reference_note: what the published numbers are, said above each study's tables.
        tables: further tables of ``eval.json`` figures per cohort.
    """

    summary: tuple[Column, ...] = ()
    summary_what: str = "the evaluation figures"
    training_title: str = "Training"
    training_reference: Mapping[int, tuple[float, float, float]] = field(default_factory=dict)
    reference_note: str = ""
    tables: tuple[CohortTable, ...] = ()
