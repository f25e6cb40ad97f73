"""Evaluation metrics of the PSV interface task (thesis Tables 4.2-4.3, §4.4.4), from a rollout.

:func:`psv_metrics` is the ``metrics`` of the ``psv_interface`` task in :mod:`psvrl.tasks`
(``python -m psvrl.evaluate task=psv_interface`` calls it); :func:`format_psv_table` prints it.
It reads only keys that the task env of :func:`psvrl.envs.psv_factory.make_psv_env` writes every hour.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from psvrl.tasks import CostSpec

__all__ = [
    "PSV_INTERFACE_LIMITS",
    "PSV_LEVEL_RESOLUTION",
    "PSV_SANDING_THRESHOLD",
    "PSVPrices",
    "economic_rate",
    "format_psv_table",
    "psv_metrics",
    "psv_validation_score",
]

PSV_INTERFACE_LIMITS = (18.8, 28.2)  # thesis m, §4.3.5: the interface's operating range
PSV_SANDING_THRESHOLD = 1480.0  # kg/m^3, §4.4.4: tailings denser than this sand the vessel
# thesis m (0.1 mm of froth): an interface this close to a limit counts as inside. No level
# instrument resolves it, and even a steady start drifts by ~1e-4 m/h (docs/psv_model.md).
PSV_LEVEL_RESOLUTION = 1e-3


# The PSV's constraints as costs (a constrained MDP, docs/design.md "Costs and budgets"), each
# a function of one minute's measurement; the hour's mean over its 60 minutes is the hour's
# cost: hours outside and the integral of the distance outside, in units x h.
def interface_outside_minute(level: torch.Tensor | float) -> torch.Tensor | float:
    """1 in a minute whose interface (thesis m) is outside :data:`PSV_INTERFACE_LIMITS` (by more
    than :data:`PSV_LEVEL_RESOLUTION`, as ``violations`` counts), else 0. A tensor or a float
    (the batch-() plant's minutes, :meth:`psvrl.envs.psv.PSVPlantEnv.advance`)."""
    low, high = PSV_INTERFACE_LIMITS
    if not isinstance(level, torch.Tensor):
        return float(level < low - PSV_LEVEL_RESOLUTION or level > high + PSV_LEVEL_RESOLUTION)
    return ((level < low - PSV_LEVEL_RESOLUTION) | (level > high + PSV_LEVEL_RESOLUTION)).to(level.dtype)


def interface_excess_minute(level: torch.Tensor | float) -> torch.Tensor | float:
    """The interface's distance outside :data:`PSV_INTERFACE_LIMITS` (thesis m) in a minute that
    :func:`interface_outside_minute` counts, else 0 (an overshoot of a setpoint on a limit by
    less than the resolution is neither). A tensor or a float."""
    low, high = PSV_INTERFACE_LIMITS
    if not isinstance(level, torch.Tensor):
        return (max(low - level, 0.0) + max(level - high, 0.0)) * interface_outside_minute(level)
    return ((low - level).clamp_min(0.0) + (level - high).clamp_min(0.0)) * interface_outside_minute(level)


def sanding_minute(density: torch.Tensor | float) -> torch.Tensor | float:
    """1 in a minute whose tailings density is above :data:`PSV_SANDING_THRESHOLD`, else 0 (a tensor or a float)."""
    if not isinstance(density, torch.Tensor):
        return float(density > PSV_SANDING_THRESHOLD)
    return (density > PSV_SANDING_THRESHOLD).to(density.dtype)


def sanding_excess_minute(density: torch.Tensor | float) -> torch.Tensor | float:
    """The tailings density's excess over :data:`PSV_SANDING_THRESHOLD` (kg/m^3; 0 below it; a tensor or a float)."""
    if not isinstance(density, torch.Tensor):
        return max(density - PSV_SANDING_THRESHOLD, 0.0)
    return (density - PSV_SANDING_THRESHOLD).clamp_min(0.0)


def psv_costs(
    interface_hours: float = 0.0, interface_mh: float = 0.0, sanding_hours: float = 0.0, sanding_excess: float = 0.0
):
    """The PSV tasks' constraints (``TaskSpec.costs``), the env's ``("next", "cost")`` in this
    order; the arguments are the budgets per 1000 h."""
    return (
        CostSpec(
            "interface_outside", "h", interface_hours / 1000.0, "hours of the interface outside 18.8-28.2 m (§4.3.5)"
        ),
        CostSpec("interface_excess", "m h", interface_mh / 1000.0, "the integral of its distance outside that range"),
        CostSpec("sanding", "h", sanding_hours / 1000.0, "hours of the tailings density above 1480 kg/m^3 (§4.4.4)"),
        CostSpec("sanding_excess", "kg/m^3 h", sanding_excess / 1000.0, "the integral of its excess over 1480 kg/m^3"),
    )


@dataclass(frozen=True)
class PSVPrices:
    """Prices of the supervisor's economic objective (assumptions; docs/psv_model.md).

    ``bitumen``: value of a m^3 of bitumen recovered to the froth, $/m^3 (about 40 $/bbl,
    1 bbl = 0.159 m^3). ``froth_treatment``: cost of a m^3 of water and solids that the froth
    carries to froth treatment, $/m^3 (diluent lost with it, settler / centrifuge capacity,
    froth-treatment tailings), set equal to the bitumen value: of the three sides of the
    trade-off it is the least known, and the docs give the optimum's sensitivity to it.
    """

    bitumen: float = 250.0
    froth_treatment: float = 250.0

    def __post_init__(self) -> None:
        for name in ("bitumen", "froth_treatment"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"PSVPrices.{name}={value!r} must be a finite number >= 0 ($/m^3)")


def economic_rate(bitumen, water_solids, prices: PSVPrices | None = None):
    """Value of the froth: ``p_b * bitumen - c_t * (water + solids)`` (same time unit as the volumes)."""
    prices = prices or PSVPrices()
    return prices.bitumen * bitumen - prices.froth_treatment * water_solids


def _per_episode(x: torch.Tensor) -> torch.Tensor:
    """``[..., T, 1]`` -> sum over the hours ``[...]``."""
    return x[..., 0].double().sum(-1)


def step_hours(rollout: TensorDictBase) -> float:
    """The hours of one step of a PSV rollout (1 in the thesis's layering; a plant-floor
    layering's ``task.low_level_minutes`` / 60), from its ``("clock", "hours")``."""
    clock = rollout.get(("next", "clock", "hours"), None)
    if clock is None:  # a rollout of before the clock's hours (or of another env): hourly steps
        return 1.0
    start = rollout["clock", "hours"]
    return (
        round(float((clock - start).double().mean()) * 3600.0) / 3600.0
    )  # whole seconds: the float32 clock's round-off


def _in_blocks(x: torch.Tensor, steps: int) -> torch.Tensor:
    """``[..., T]`` -> sums over consecutive blocks of ``steps`` ``[..., T // steps]`` (a partial last block dropped)."""
    blocks = x.shape[-1] // steps
    return x[..., : blocks * steps].reshape(*x.shape[:-1], blocks, steps).sum(-1)


def psv_metrics(
    rollout: TensorDictBase,
    interface_limits: tuple[float, float] = PSV_INTERFACE_LIMITS,
    sanding_threshold: float = PSV_SANDING_THRESHOLD,
    resolution: float = PSV_LEVEL_RESOLUTION,
) -> dict:
    """Tracking, recovery and constraint figures of one or more PSV episodes.

    Args:
        rollout: a rollout ``[..., T]`` of the PSV env (one step = one hour; in a plant-floor
            layering a step of ``task.low_level_minutes``, and every figure below is still per
            hour: the IAE and the hours weigh each step by its hours, the MSE and VC are time
            means over the steps, the windows are 2 h of steps).
        interface_limits: (low, high) thesis m; hours with the interface outside count.
        sanding_threshold: kg/m^3; hours whose tailings density exceeds it count.
        resolution: thesis m; the interface must pass a limit by more than this to count.

    Returns:
        A dict; every figure is a mean over leading episodes.

        * ``interface``: ``mse`` (thesis m^2, mean over hours of (I - I_SP)^2 with I at the
          end of the hour and I_SP the setpoint it was run for, as eq 4.37), ``iae`` (thesis
          m h, sum of |I - I_SP| over hours), ``vc`` (variance of the effective F_m over the
          episode, (m^3/s)^2; Table 4.2's "variance of control").
        * ``rho_t_max``: the highest tailings density of any minute (kg/m^3).
        * ``rr_mean``: bitumen out with the froth over bitumen in with the ore, over the
          episode (the windowed RR); ``rr_inventory_corrected``: the same with the change of
          the froth's bitumen holdup added to the froth's output, so that draining froth
          shows as what it is; ``rr_eq413_mean``: the mean of the hourly samples of eq 4.13
          (instantaneous flows, the thesis's RR); ``rr_window``: mean, std, min and max of
          the 2 h windows (the supervisory step, §4.3.6), raw and inventory-corrected.
        * ``economic_mean``: the economic objective per hour, mean over the episode ($/h,
          :func:`economic_rate` with :class:`PSVPrices` on the froth's hourly bitumen and
          water + solids; meaningful on either plant, with a trade-off only on the extended).
        * ``flow_cut_hours``: hours in which the commanded F_m + F_t exceeded the feed and were
          cut so that F_f >= 0.
        * ``violations``: hours with the interface below / above its limits (by more than
          ``resolution``) at any minute, and with the tailings density above the sanding threshold at any minute.
        * ``episode_return``, ``hours``. With the sanding agent (``task.density_control=agent``)
          ``episode_return`` is the sum of both agents' returns (validation picks ``best.pt``
          by it, as the training log's ``return`` sums the groups), and ``sanding`` holds the
          sanding agent's own figures: ``episode_return`` (eq 4.51's rewards summed),
          ``active_hours`` (hours in which its move applied: the density above its setpoint at
          the hour's start), ``mean_abs_density_error`` (kg/m^3, |rho_t - rho_tSP| at the end
          of each hour) and ``ft_max`` (m^3/s, the highest effective F_t); ``interface_return``
          is the interface agent's.
    """
    m, nxt = rollout["next", "measurement"], rollout["next"]
    error = (m["interface"] - rollout["setpoint", "interface"])[..., 0].double()
    f_m = nxt["plant", "F_m"][..., 0].double()
    bitumen_in = _per_episode(m["bitumen_in"])
    froth_out = _per_episode(m["bitumen_froth"])
    froth_change = _per_episode(m["froth_bitumen_change"])
    dt = step_hours(rollout)
    steps = error.shape[-1]
    hours = steps * dt
    if dt == 1.0:
        # 2 h windows: the env's window RR at the end of every second hour covers hours (2k, 2k + 1)
        windows = {
            "raw": m["recovery_rate_window"][..., 1::2, 0].double(),
            "corrected": m["recovery_rate_corrected"][..., 1::2, 0].double(),
        }
    else:  # a plant-floor layering's steps: the 2 h windows from the steps' sums
        per_window = max(round(2.0 / dt), 1)
        window_in = _in_blocks(m["bitumen_in"][..., 0].double(), per_window)
        window_froth = _in_blocks(m["bitumen_froth"][..., 0].double(), per_window)
        window_change = _in_blocks(m["froth_bitumen_change"][..., 0].double(), per_window)
        windows = {"raw": window_froth / window_in, "corrected": (window_froth + window_change) / window_in}
    low, high = interface_limits

    def mean(x: torch.Tensor) -> float:
        return float(x.double().mean())

    def hours_where(mask: torch.Tensor) -> float:
        return mean(mask[..., 0].double().sum(-1)) * dt

    result = {
        "interface": {
            "mse": mean((error**2).mean(-1)),
            "iae": mean(error.abs().sum(-1)) * dt,
            "vc": mean(f_m.var(-1)) if steps > 1 else 0.0,
        },
        "rho_t_max": float(m["tailings_density_max"].double().amax()),
        "rr_mean": mean(froth_out / bitumen_in),
        "rr_inventory_corrected": mean((froth_out + froth_change) / bitumen_in),
        "rr_eq413_mean": mean(m["recovery_rate"][..., 0].mean(-1)),
        "rr_window": {
            name: (
                {
                    "mean": mean(w),
                    "std": float(w.std()) if w.numel() > 1 else 0.0,
                    "min": float(w.min()),
                    "max": float(w.max()),
                }
                if w.numel()
                else None
            )
            for name, w in windows.items()
        },
        # $/h: a step's volumes over its hours
        "economic_mean": mean(economic_rate(m["bitumen_froth"], m["froth_water_solids"])[..., 0].double().mean(-1))
        / dt,
        "flow_cut_hours": hours_where(m["flow_cut"] > 0),
        "violations": {
            "interface_low": hours_where(m["interface_min"] < low - resolution),
            "interface_high": hours_where(m["interface_max"] > high + resolution),
            "sanding": hours_where(m["tailings_density_max"] > sanding_threshold),
        },
        "episode_return": mean(nxt["reward"][..., 0].sum(-1)),
        "hours": round(hours),
    }
    if ("sanding", "reward") in nxt.keys(True):  # the sanding agent group (density_control=agent)
        sanding_return = _per_episode(nxt["sanding", "reward"])
        result["interface_return"] = result["episode_return"]
        result["episode_return"] = mean(nxt["reward"][..., 0].double().sum(-1) + sanding_return)
        result["sanding"] = {
            "episode_return": mean(sanding_return),
            "active_hours": hours_where(rollout["sanding", "active"]),
            "mean_abs_density_error": mean(nxt["sanding", "density_error"][..., 0].abs().mean(-1)),
            "ft_max": float(nxt["plant", "F_t"].double().amax()),
        }
    return result


def format_psv_table(result: dict) -> str:
    """The figures of :func:`psv_metrics` as a Markdown table."""
    i, v = result["interface"], result["violations"]
    economic = result.get("economic_mean")
    rows = [
        ("interface MSE [m^2]", f"{i['mse']:.4f}"),
        ("interface IAE [m h]", f"{i['iae']:.2f}"),
        ("VC, var F_m [(m^3/s)^2]", f"{i['vc']:.3e}"),
        ("max tailings density [kg/m^3]", f"{result['rho_t_max']:.1f}"),
        ("RR over the episode", f"{result['rr_mean']:.4f}"),
        ("RR, froth inventory corrected", f"{result['rr_inventory_corrected']:.4f}"),
        ("RR, mean of hourly eq 4.13", f"{result['rr_eq413_mean']:.4f}"),
        ("economic objective, mean [$/h]", "n/a" if economic is None else f"{economic:.1f}"),
        ("hours with flows cut to the feed", f"{result['flow_cut_hours']:g}"),
        ("hours interface low / high", f"{v['interface_low']:g} / {v['interface_high']:g}"),
        ("hours over the sanding threshold", f"{v['sanding']:g}"),
    ]
    if "sanding" in result:
        sd = result["sanding"]
        rows += [
            ("sanding agent: hours active", f"{sd['active_hours']:g}"),
            ("sanding agent: mean abs density error [kg/m^3]", f"{sd['mean_abs_density_error']:.2f}"),
            ("sanding agent: max F_t [m^3/s]", f"{sd['ft_max']:.4f}"),
            ("sanding agent: return (eq 4.51)", f"{sd['episode_return']:.2f}"),
            ("interface agent: return (eq 4.37)", f"{result['interface_return']:.2f}"),
        ]
    lines = ["| quantity | value |", "|---|---:|", *(f"| {name} | {value} |" for name, value in rows)]
    lines.append(f"episode return: {result['episode_return']:.2f} over {result['hours']} h")
    return "\n".join(lines)


# a sanded vessel stops: an hour over the sanding threshold outweighs any hours of the interface
# outside its limits, and those outweigh any difference of return a validation sees
SANDING_HOUR_WEIGHT = 1.0e6
INTERFACE_HOUR_WEIGHT = 1.0e4


def psv_validation_score(metrics: dict) -> float:
    """What a PSV interface run's validations rank policies by (``TaskSpec.validation_score``):
    the hours with the tailings over the sanding threshold first, then the hours with the
    interface outside its limits, then the episode return (weights :data:`SANDING_HOUR_WEIGHT`,
    :data:`INTERFACE_HOUR_WEIGHT`). A summed return alone picked a sanding policy with more
    hours over 1480 kg/m^3 (docs/psv_model.md, "The sanding agent")."""
    v = metrics.get("violations") or {}
    interface = float(v.get("interface_low", 0.0)) + float(v.get("interface_high", 0.0))
    return (
        float(metrics["episode_return"])
        - SANDING_HOUR_WEIGHT * float(v.get("sanding", 0.0))
        - INTERFACE_HOUR_WEIGHT * interface
    )
