"""What ``psvrl.compare`` and ``psvrl.report`` show of the ``psv_interface`` task (its ``TaskSpec.comparison``, ``.report``).

Columns of :func:`psvrl.psv_metrics.psv_metrics` (Tables 4.2-4.3's interface MSE, IAE and
variance of control, §4.4.4's sanding and recovery); no published numbers beside them (the
thesis's are on its own schedules and plant), no default process shift. The report's figure
is the recording's first column (interface against its setpoint, tailings density,
recovery rate, ore grade, figures 4.9-4.12) on an hour axis; its episodes are measured by
``psv_metrics`` from a run directory's rollouts (a recording holds hourly samples only, too
few for the minute-wise figures, so recordings of this task are not reported).
"""

from __future__ import annotations

from psvrl.tables import Column, ComparisonSpec, CostColumn, ReportSpec, TrackedOutput

__all__ = ["PSV_COMPARISON", "PSV_REPORT", "psv_cost_columns"]

PSV_COLUMNS = (
    Column("interface MSE [m²]", ("interface", "mse"), ".4g"),  # constant ore: 1e-3 and less
    Column("interface IAE [m h]", ("interface", "iae"), ".2f"),
    Column("VC, var F_m [(m³/s)²]", ("interface", "vc"), ".3e"),
    Column("max tailings density [kg/m³]", ("rho_t_max",), ".1f"),
    Column("RR over the episode", ("rr_mean",), ".4f"),
    Column("h over the sanding threshold", ("violations", "sanding"), "g"),
    Column("return", ("episode_return",), ".1f"),
)


def psv_cost_columns() -> tuple:
    """``psvrl.compare``'s columns of the PSV's costs (``psvrl.psv_metrics.psv_costs``): each
    episode total beside its budget, so that no row wins by spending more of a limit."""
    return (
        CostColumn("h outside 18.8-28.2 m / budget", ("costs", "interface_outside"), ".4g"),
        CostColumn("m h outside / budget", ("costs", "interface_excess"), ".4g"),
        CostColumn("h over 1480 kg/m³ / budget", ("costs", "sanding"), ".4g"),
    )


PSV_COMPARISON = ComparisonSpec(
    columns=(*PSV_COLUMNS, *psv_cost_columns()),
    outputs=(TrackedOutput("interface", ("interface", "mse"), "m²", ".4g"),),
)
PSV_REPORT = ReportSpec(
    columns=PSV_COLUMNS,
    title="Interface tracking: {name} (cf. thesis figs 4.9-4.12)",
    time_unit=("h", 3600.0),
)
