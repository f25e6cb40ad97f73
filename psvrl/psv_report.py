"""Tables and figures of the PSV model for ``docs/psv_model.md``: ``python -m psvrl.psv_report``.

A docs script, not physics: it lives beside the other commands, not in the plants package.

Prints Markdown tables and writes PNG figures from the same data (every number and figure of
the model page comes from here):

1. the nominal steady state (compositions by volume and mass, densities, flows, RR, losses);
2. integration error of the 60 s schemes against scipy ``solve_ivp`` (Radau, rtol 1e-10);
3. steady-state RR against interface level, thesis-faithful and ``stratified_draw``;
4. the RR transient after interface setpoint moves (thesis-faithful), per-minute RR;
5. step responses: interface to F_m, tailings density to F_t;
6. a 4000 h episode under the two PI loops with ±30 % white ore noise (``--hours``);
7. recovery over 2 h windows, raw and froth-inventory corrected, after a 28.2 -> 18.8 m move
   (the env, :func:`psvrl.envs.psv_factory.make_psv_hour_env`, under its PI policy);
8. the ore noise's hold time (minute, hour, 2 h lab sample) and what the PI loops make of it;
9. 12 h ore steps (the hierarchy's default ore) under hourly interface PIs of several gains:
   how far the interface moves in the first hour of a step, before an hourly controller's
   first move, and the hours outside 18.8-28.2 m at the regulated and the economic setpoint
   (``--ore-steps-only`` prints this section alone).

Figures (matplotlib, Agg backend, into ``--figures DIR``, default ``docs/img`` relative to the
working directory; each PNG is written to a temporary file in DIR and renamed into place):
``psv_rr_vs_interface.png`` (table 3), ``psv_rr_transient.png`` (table 4),
``psv_step_responses.png`` (table 5), ``psv_closed_loop_4000h.png`` (table 6; the name keeps
``4000h`` whatever ``--hours`` is, the title gives the length).

Examples:
    python -m psvrl.psv_report             # run from the repository root
    python -m psvrl.psv_report --quick     # 400 h episode instead of 4000 h
    python -m psvrl.psv_report --figures /tmp/psv_img
    python -m psvrl.psv_report --no-figures
    python -m psvrl.psv_report --ore-steps-only   # section 9 alone (a few minutes)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from psvrl.cli import reporting_bugs
from psvrl.controllers.psv_pi import ClosedLoopTrace, PSVPIController, closed_loop
from psvrl.envs.plants.psv import (
    BITUMEN,
    SOLIDS,
    PSVParams,
    PSVState,
    derivatives,
    from_thesis_level,
    nominal_inputs,
    outputs,
    plant_coefficients,
    psv_variant,
    steady_state,
    step_from_coefficients,
    to_thesis_level,
)
from psvrl.envs.plants.psv_disturbances import WhiteNoiseOre
from psvrl.files import atomic_path, check_output_dir

__all__ = [
    "FIGURE_NAMES",
    "FigureData",
    "FigureDirError",
    "envelope_episode",
    "figure_dir",
    "fm_step_response",
    "ft_step_response",
    "integration_errors",
    "main",
    "ore_hold_episodes",
    "rr_transient",
    "solve_reference",
    "steady_rr",
    "window_rr_drawdown",
    "write_figures",
]

FIGURE_NAMES = (
    "psv_rr_vs_interface.png",
    "psv_rr_transient.png",
    "psv_step_responses.png",
    "psv_closed_loop_4000h.png",
)
ENVELOPE_THESIS_M = (18.8, 28.2)  # §4.3.5 setpoint range
SANDING_THRESHOLD = 1480.0  # kg/m^3, §4.4.4
DENSITY_SETPOINT = 1460.0  # kg/m^3, closed_loop's default


def _flat(s: PSVState) -> np.ndarray:
    return torch.cat(
        [s.froth_volume[None], s.middlings_volume[None], s.froth, s.middlings, s.tailings, s.mixer]
    ).numpy()


def _unflat(y) -> PSVState:
    y = torch.as_tensor(y)
    return PSVState(y[0], y[1], y[2:8], y[8:14], y[14:20], y[20:26])


def solve_reference(state, segments, c, rtol=1e-10, atol=1e-12) -> np.ndarray:
    """Hourly states ``[hours + 1, 26]`` of the continuous model (scipy Radau), zero-order hold inputs."""
    from scipy.integrate import solve_ivp

    y = _flat(state)
    out = [y]
    for hours, u in segments:
        for _ in range(hours):
            sol = solve_ivp(
                lambda _t, y, u=u: _flat(derivatives(_unflat(y), u, c)),
                (0.0, 3600.0),
                y,
                method="Radau",
                rtol=rtol,
                atol=atol,
            )
            if not sol.success:
                raise RuntimeError(sol.message)
            y = sol.y[:, -1]
            out.append(y)
    return np.stack(out)


def _run(state, segments, advance) -> np.ndarray:
    out = [_flat(state)]
    for hours, u in segments:
        for _ in range(hours):
            for _ in range(60):
                state = advance(state, u)
            out.append(_flat(state))
    return np.stack(out)


def _scenarios(params: PSVParams):
    st, inp = nominal_inputs(params)
    fm = float(inp.middlings_flow)
    moves = [
        (1, inp._replace(middlings_flow=torch.tensor(0.95 * fm, dtype=torch.float64))),
        (
            2,
            inp._replace(
                middlings_flow=torch.tensor(1.03 * fm, dtype=torch.float64),
                tailings_flow=torch.tensor(1.25, dtype=torch.float64),
            ),
        ),
    ]
    thin = 0.1 * params.area
    stiff = st._replace(
        froth_volume=torch.tensor(thin, dtype=torch.float64),
        middlings_volume=torch.tensor(params.settling_volume - thin, dtype=torch.float64),
        froth=torch.tensor([0.1, 0.1, 0.1, 0.02, 0.05, 0.05], dtype=torch.float64),
    )
    return {"flow moves from steady state (3 h)": (st, moves), "thin unpacked froth, 0.1 m (2 h)": (stiff, [(2, inp)])}


def integration_errors(params: PSVParams) -> list[dict]:
    """Max errors (interface m, fractions) of each scheme at a 60 s iteration, per scenario."""
    c = plant_coefficients(params.to_tensordict())
    rows = []
    for name, (st, segs) in _scenarios(params).items():
        ref = solve_reference(st, segs, c)
        schemes = {
            f"implicit, {k} sub-step(s)": (lambda s, u, k=k: step_from_coefficients(s, u, c, 60.0, k)[0])
            for k in (1, 2, 4)
        }

        def euler(s, u, k):
            h = 60.0 / k
            for _ in range(k):
                d = derivatives(s, u, c)
                s = PSVState(*(a + h * b for a, b in zip(s, d)))
            return s

        schemes["explicit Euler, 60 s"] = lambda s, u: euler(s, u, 1)
        schemes["explicit Euler, 6 x 10 s"] = lambda s, u: euler(s, u, 6)
        for label, fn in schemes.items():
            with np.errstate(all="ignore"):
                tr = _run(st, segs, fn)
            finite = bool(np.isfinite(tr).all())
            rows.append(
                {
                    "scenario": name,
                    "scheme": label,
                    "interface_err_m": float(np.abs(tr[:, 0] - ref[:, 0]).max() / params.area)
                    if finite
                    else float("nan"),
                    "fraction_err": float(np.abs(tr[:, 2:] - ref[:, 2:]).max()) if finite else float("nan"),
                    "finite": finite,
                }
            )
    return rows


def rr_transient(params: PSVParams, start_thesis: float, end_thesis: float, hours: int = 24, move_at: int = 2):
    """Regulated interface, setpoint moved from ``start_thesis`` to ``end_thesis`` (thesis m)."""
    _, nominal = nominal_inputs(params)
    start = float(from_thesis_level(start_thesis, params))
    st, inp = steady_state(params, froth_thickness=start)
    sp = torch.full((hours,), start, dtype=torch.float64)
    sp[move_at:] = float(from_thesis_level(end_thesis, params))
    ctrl = PSVPIController(float(nominal.middlings_flow), params.tailings_flow)
    return closed_loop(params, st, inp, sp, controller=ctrl, record_minutes=True)


def envelope_episode(params: PSVParams, hours: int, dt: float = 60.0, seed: int = 0, hold: str = "minute"):
    """The two PI loops at the nominal setpoint under ±30 % white ore noise."""
    st, inp = nominal_inputs(params)
    sp = torch.full((hours,), params.froth_thickness, dtype=torch.float64)
    ore = WhiteNoiseOre(params, 0.3, seed=seed, hold=hold)
    return closed_loop(params, st, inp, sp, ore=ore, dt=dt)


def window_rr_drawdown(params: PSVParams, hours: int = 40, move_at: int = 4, start: float = 28.2, end: float = 18.8):
    """The env under its PI policy (float64), setpoint ``start`` -> ``end`` thesis m at ``move_at``."""
    from psvrl.controllers.psv_pi import PSVInterfacePIPolicy
    from psvrl.envs.psv_factory import make_psv_hour_env

    schedule = torch.full((hours,), start, dtype=torch.float64)
    schedule[move_at:] = end
    env = make_psv_hour_env(params, episode_hours=hours, schedule=schedule, dtype=torch.float64)
    td = env.reset()
    # start in the steady state at ``start`` (the env's own start is the nominal 23.5 m)
    state, held = steady_state(params, froth_thickness=float(from_thesis_level(start, params)))
    for name, value in state._asdict().items():
        td["plant", name] = value.reshape(td["plant", name].shape)
    td["plant", "F_m"] = held.middlings_flow.reshape(1)
    td["measurement", "interface"] = torch.full((1,), start, dtype=torch.float64)
    td["setpoint", "interface_error"] = torch.zeros(1, dtype=torch.float64)
    td["expert", "action"] = torch.zeros(1, dtype=torch.float64)  # no move at the steady start
    return env.rollout(hours, PSVInterfacePIPolicy(), tensordict=td, auto_reset=False, break_when_any_done=False)


def ore_hold_episodes(params: PSVParams, hours: int = 400, copies: int = 4, seed: int = 0) -> dict[str, dict]:
    """The env's PI policy at the nominal 23.5 m under ±30 % ore noise held per minute / hour / 2 h."""
    from psvrl.controllers.psv_pi import PSVInterfacePIPolicy
    from psvrl.envs.psv_factory import make_psv_hour_env
    from psvrl.psv_metrics import psv_metrics

    out = {}
    for hold in ("minute", "hour", "2h"):
        env = make_psv_hour_env(
            params,
            batch_size=(copies,),
            episode_hours=hours,
            schedule="constant",
            ore="noise",
            ore_hold=hold,
            seed=seed,
        )
        rollout = env.rollout(hours, PSVInterfacePIPolicy(), break_when_any_done=False)
        m = rollout["next", "measurement"]
        out[hold] = {
            **psv_metrics(rollout),
            "interface_low_m": float(m["interface_min"].min()),
            "interface_high_m": float(m["interface_max"].max()),
        }
    return out


# Section 9's interface PI gains (Kp per model m, Ti in h, setpoint weight): the shipped
# tuning first. The interface integrates F_m at 3600 / A = 7.3 model m per m^3/s per hour, so an
# hourly P move is deadbeat at Kp = A / 3600 (about 0.137) and unstable above twice that.
ORE_STEP_GAINS = ((0.1, 6.0, 0.5), (0.137, 6.0, 0.5), (0.2, 6.0, 0.5), (0.2, 3.0, 0.5), (0.3, 6.0, 0.5))


def ore_step_episodes(
    params: PSVParams,
    setpoint: float,
    gains=None,
    hours: int = 600,
    copies: int = 16,
    seed: int = 700001,
    hold: str = "12h",
) -> dict:
    """The interface PI (and the density PI) at a fixed ``setpoint`` (thesis m) under ±30 % ore
    steps held ``hold`` (``"12h"``, the hierarchy's default; ``"hour"``: the interface task's
    varying ore), ``copies`` x ``hours``.

    Returns the hours outside 18.8-28.2 m per 100 h (an hour counts where the interface left
    the range at any minute), the interface MSE, and the interface's largest rise and fall
    within the first hour of each ore step, measured from the hour's start (quantiles over all
    steps): what happens before an hourly controller's first move.
    """
    from psvrl.controllers.psv_pi import PSVInterfacePIPolicy, PSVPIGains
    from psvrl.envs.psv_factory import make_psv_hour_env

    kp, ti, beta = gains or ORE_STEP_GAINS[0]
    env = make_psv_hour_env(
        params,
        pi_gains=PSVPIGains(interface_kp=kp, interface_ti=ti, interface_setpoint_weight=beta),
        batch_size=(copies,),
        episode_hours=hours,
        schedule=float(setpoint),
        ore="noise",
        ore_hold=hold,
        seed=seed,
    )
    with torch.inference_mode():
        roll = env.rollout(hours, PSVInterfacePIPolicy(), break_when_any_done=False)
    m = roll["next", "measurement"]
    start = roll["measurement", "interface"]
    outside = (m["interface_max"] > 28.2) | (m["interface_min"] < 18.8)
    period = {"12h": 12, "hour": 1}[hold]
    first = slice(period, None, period)  # the first hour of every ore step after the first draw
    rise = (m["interface_max"] - start)[:, first].flatten()
    fall = (start - m["interface_min"])[:, first].flatten()
    error = m["interface"] - roll["next", "setpoint", "interface"]

    def q(x: torch.Tensor, p: float) -> float:
        return float(torch.quantile(x.double(), p))

    return {
        "setpoint": float(setpoint),
        "gains": (kp, ti, beta),
        "hours_outside_per_100h": 100.0 * float(outside.sum()) / outside.numel(),
        "first_hour_share": float(outside[:, first].sum()) / max(float(outside.sum()), 1.0),
        "mse": float((error**2).mean()),
        "rise_max": float(rise.max()),
        "rise_q95": q(rise, 0.95),
        "fall_max": float(fall.max()),
        "fall_q95": q(fall, 0.95),
        "steps": int(rise.numel()),
    }


def print_ore_steps(params: PSVParams) -> None:
    """Section 9 (see the module's docstring)."""
    print(
        "\n## 9. ±30 % ore steps under hourly interface PIs (extended plant, density PI, 16 copies x 600 h, seed 700001; held 12 h unless said)\n"
    )
    print(
        "| Kp, Ti (h), beta | setpoint (m) | hours outside 18.8-28.2 per 100 h | of them in a step's first hour"
        " | interface MSE | first-hour rise max / q95 (m) | first-hour fall max / q95 (m) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    rows = [(gains, setpoint, "12h") for gains in ORE_STEP_GAINS for setpoint in (23.5, 24.8, 25.5)]
    rows += [(gains, 23.5, "hour") for gains in ORE_STEP_GAINS[:4]]
    for gains, setpoint, hold in rows:
        r = ore_step_episodes(params, setpoint, gains, hold=hold)
        if hold == "hour" and gains == ORE_STEP_GAINS[0]:
            print("| *ore held 1 h (every hour a step)* | | | | | | |")
        print(
            f"| {gains[0]:g}, {gains[1]:g}, {gains[2]:g} | {setpoint} | {r['hours_outside_per_100h']:.2f}"
            f" | {100 * r['first_hour_share']:.0f} % | {r['mse']:.2f} | {r['rise_max']:.2f} / {r['rise_q95']:.2f}"
            f" | {r['fall_max']:.2f} / {r['fall_q95']:.2f} |"
        )


def steady_rr(params: PSVParams, levels: torch.Tensor) -> dict[bool, tuple[torch.Tensor, torch.Tensor]]:
    """Steady-state RR (eq 4.13) and holding F_m at held froth thicknesses ``levels`` (m).

    Returns ``{stratified_draw: (rr, middlings_flow)}`` for the thesis-faithful (False) and the
    ``stratified_draw`` (True) configurations, each ``[len(levels)]``.
    """
    out = {}
    for strat in (False, True):
        q = params.replace(stratified_draw=strat)
        s_, i_ = steady_state(q, froth_thickness=levels)
        cq = plant_coefficients(q.to_tensordict(levels.shape))
        out[strat] = (outputs(s_, i_, cq).recovery_rate, i_.middlings_flow)
    return out


def fm_step_response(params: PSVParams, minutes: int = 120, factor: float = 1.05) -> np.ndarray:
    """Open-loop interface (froth thickness, m) after F_m x ``factor`` at t = 0, per minute ``[minutes + 1]``."""
    c = plant_coefficients(params.to_tensordict())
    s, inp = nominal_inputs(params)
    u = inp._replace(middlings_flow=torch.tensor(factor * float(inp.middlings_flow), dtype=torch.float64))
    levels = [float(s.froth_volume) / params.area]
    for _ in range(minutes):
        s, _ = step_from_coefficients(s, u, c, 60.0)
        levels.append(float(s.froth_volume) / params.area)
    return np.asarray(levels)


def ft_step_response(params: PSVParams, hours: int = 12, factor: float = 1.05) -> ClosedLoopTrace:
    """F_t x ``factor`` at hour 0, the interface PI holding the nominal level, density loop off."""
    st, inp = nominal_inputs(params)
    sp = torch.full((hours,), params.froth_thickness, dtype=torch.float64)
    u = inp._replace(tailings_flow=torch.tensor(factor * params.tailings_flow, dtype=torch.float64))
    return closed_loop(params, st, u, sp, density_loop=False)


# ----------------------------------------------------------------------------------------------
# figures


class FigureDirError(ValueError):
    """``--figures`` names something that cannot hold the figures."""


def figure_dir(path: str | os.PathLike, *, create: bool = True) -> Path:
    """Check ``path`` can hold the figures (an existing writable folder, or a new one in an existing
    folder: psvrl does not create the folders above it); with ``create``, make it; returns it.

    Raises :class:`FigureDirError` if it is an existing non-directory, cannot be created or is not
    writable, so that a bad path fails before the report's minutes of simulation (the command line
    checks with ``create=False`` first, so that a refused run leaves no folder behind).
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise FigureDirError(f"--figures {str(out)!r} exists and is not a directory; give a directory")
    try:
        check_output_dir(out, what="--figures")
    except ValueError as exc:
        raise FigureDirError(f"{exc}; cannot create the directory there") from None
    if create:
        out.mkdir(exist_ok=True)
    return out


@dataclass
class FigureData:
    """What the figures plot: the data tables 3–6 are printed from.

    levels: held froth thicknesses (m) of table 3; ``rr`` its :func:`steady_rr` result.
    transients: ``{(from, to) thesis m: trace}`` of table 4 (``record_minutes=True``), the move at
    hour ``move_at``. fm_step: :func:`fm_step_response` per minute; ft_step: :func:`ft_step_response`.
    episode: :func:`envelope_episode` with ore noise ``noise`` (fraction).
    """

    params: PSVParams
    levels: torch.Tensor
    rr: dict[bool, tuple[torch.Tensor, torch.Tensor]]
    transients: dict[tuple[float, float], ClosedLoopTrace]
    move_at: int
    fm_step: np.ndarray
    fm_factor: float
    ft_step: ClosedLoopTrace
    ft_factor: float
    episode: ClosedLoopTrace
    noise: float = 0.3


def _atomic_savefig(fig, path: Path, dpi: int = 100) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)


def _thesis(level, p: PSVParams) -> np.ndarray:
    return np.asarray(to_thesis_level(torch.as_tensor(level, dtype=torch.float64), p), dtype=np.float64)


def _plot_rr_vs_interface(d: FigureData, plt) -> object:
    p = d.params
    x = _thesis(d.levels, p)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.plot(x, d.rr[False][0].numpy(), "o-", color="C0", ms=3, label="thesis-faithful (perfectly mixed layers)")
    ax.plot(x, d.rr[True][0].numpy(), "s-", color="C3", ms=3, label="stratified_draw (froth drawn into the F_m nozzle)")
    for b in ENVELOPE_THESIS_M:
        ax.axvline(b, color="0.5", lw=0.8, ls=":")
    ax.axvline(float(_thesis(p.froth_thickness, p)), color="0.5", lw=0.8, ls="--", label="nominal interface")
    ax.set_xlabel("interface level, thesis scale (m)  [eq 4.28, 23.5 + 9.4 (I - 1 m)]")
    ax.set_ylabel("steady-state RR (eq 4.13) (-)")
    ax.set_title("Steady-state recovery rate (eq 4.13) against interface level (table 3)", fontsize=11)
    top = ax.secondary_xaxis("top", functions=(lambda t: (t - 23.5) / 9.4 + 1.0, lambda i: 23.5 + 9.4 * (i - 1.0)))
    top.set_xlabel("froth thickness I = V_f / A (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    return fig


def _plot_rr_transient(d: FigureData, plt) -> object:
    p = d.params
    fig, (ax_rr, ax_i) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for n, ((a, b), tr) in enumerate(d.transients.items()):
        color = f"C{n}"
        minutes = tr.recovery_rate_minutes.numpy()
        t_min = np.arange(1, minutes.size + 1) / 60.0
        main_move = (a, b) == (28.2, 18.8)
        lw = 1.6 if main_move else 1.0
        ax_rr.plot(t_min, minutes, color=color, lw=lw, label=f"{a} -> {b} m")
        if main_move:
            ax_rr.fill_between(
                t_min, 1.0, minutes, where=minutes > 1.0, color=color, alpha=0.25, label="RR > 1 (froth draining)"
            )
        hours = np.arange(tr.thesis_interface_level.numel())
        ax_i.plot(hours, tr.thesis_interface_level.numpy(), "o-", color=color, lw=lw, ms=3)
        # sample k is the end of hour k - 1 and carries that hour's setpoint
        ax_i.step(hours, _thesis(tr.interface_setpoint, p), where="pre", color=color, lw=0.9, ls="--")
    ax_rr.axhline(1.0, color="k", lw=0.8, ls=":")
    ax_rr.set_ylabel("RR (eq 4.13), per minute (-)")
    ax_rr.set_title(
        f"RR after interface setpoint moves at hour {d.move_at}, thesis-faithful, PI on F_m (table 4, cf. fig 4.11)",
        fontsize=10,
    )
    ax_rr.grid(alpha=0.3)
    ax_rr.legend(fontsize=8, ncol=2)
    for b in ENVELOPE_THESIS_M:
        ax_i.axhline(b, color="0.5", lw=0.8, ls=":")
    ax_i.set_ylabel("interface, thesis scale (m)")
    ax_i.set_xlabel("time (h)")
    ax_i.set_title(
        "interface level (eq 4.28), hourly samples, colours as above; dashed: setpoint; dotted: 18.8-28.2 m",
        fontsize=10,
    )
    ax_i.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def _plot_step_responses(d: FigureData, plt) -> object:
    p = d.params
    fig, (ax_i, ax_d) = plt.subplots(1, 2, figsize=(10, 4))
    t = np.arange(d.fm_step.size)
    ax_i.plot(t, _thesis(d.fm_step, p), color="C0")
    ax_i.set_xlabel("time after the step (min)")
    ax_i.set_ylabel("interface, thesis scale (m)")
    ax_i.set_title(f"interface (eq 4.28) after F_m x {d.fm_factor:g}, open loop", fontsize=10)
    right = ax_i.secondary_yaxis(
        "right", functions=(lambda t: (t - 23.5) / 9.4 + 1.0, lambda i: 23.5 + 9.4 * (i - 1.0))
    )
    right.set_ylabel("froth thickness (m)")
    ax_i.grid(alpha=0.3)
    tr = d.ft_step
    hours = np.arange(tr.tailings_density.numel())
    ax_d.plot(hours, tr.tailings_density.numpy(), "o-", color="C1", ms=3)
    ax_d.set_xlabel("time after the step (h)")
    ax_d.set_ylabel("tailings density (kg/m^3)")
    ax_d.set_title(
        f"tailings density (eq 4.6) after F_t x {d.ft_factor:g}\n(interface PI on, density loop off)", fontsize=10
    )
    ax_d.grid(alpha=0.3)
    fig.suptitle(
        "Step responses from the nominal steady state (table 5): I rises with F_m, density falls with F_t", fontsize=10
    )
    fig.tight_layout()
    return fig


def _plot_closed_loop(d: FigureData, plt) -> object:
    tr = d.episode
    hours = np.arange(tr.thesis_interface_level.numel())
    fig, (ax_i, ax_d) = plt.subplots(2, 1, figsize=(8.5, 5), sharex=True)
    ax_i.plot(hours, tr.thesis_interface_level.numpy(), color="C0", lw=0.6, label="interface")
    ax_i.axhline(
        float(_thesis(d.params.froth_thickness, d.params)), color="k", lw=0.8, ls="--", label="setpoint 23.5 m"
    )
    lo, hi = ENVELOPE_THESIS_M
    ax_i.axhspan(lo, hi, color="C2", alpha=0.08)
    for b in ENVELOPE_THESIS_M:
        ax_i.axhline(b, color="C2", lw=1.0, ls=":")
    ax_i.set_ylim(lo - 1.0, hi + 2.5)
    ax_i.set_ylabel("interface, thesis scale (m)")
    ax_i.set_title(f"interface (eq 4.28) under the PI on F_m (eq 4.54), envelope {lo}-{hi} m (dotted)", fontsize=10)
    ax_i.grid(alpha=0.3)
    ax_i.legend(fontsize=8, loc="upper center", ncol=2)
    ax_d.plot(hours, tr.tailings_density.numpy(), color="C1", lw=0.6, label="tailings density")
    ax_d.axhline(SANDING_THRESHOLD, color="C3", lw=1.0, ls=":", label=f"sanding threshold {SANDING_THRESHOLD:g}")
    ax_d.axhline(
        DENSITY_SETPOINT, color="k", lw=0.8, ls="--", label=f"density PI setpoint {DENSITY_SETPOINT:g} (limit mode)"
    )
    d_min = float(tr.tailings_density.min())
    ax_d.set_ylim(min(d_min, DENSITY_SETPOINT) - 5.0, SANDING_THRESHOLD + 12.0)
    ax_d.set_ylabel("tailings density (kg/m^3)")
    ax_d.set_xlabel("time (h)")
    ax_d.set_title("tailings density (eq 4.6) under the sanding-prevention PI on F_t (§4.4.4)", fontsize=10)
    ax_d.grid(alpha=0.3)
    ax_d.legend(fontsize=8, loc="upper center", ncol=3)
    fig.suptitle(
        f"{hours[-1]} h closed loop, ±{100 * d.noise:g} % white ore noise per 1-minute iteration (§4.4.2; table 6), hourly samples",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def write_figures(data: FigureData, out_dir: str | os.PathLike) -> list[Path]:
    """Write the four PNGs of :data:`FIGURE_NAMES` into ``out_dir`` (Agg backend, atomic); returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = figure_dir(out_dir)
    plots = (_plot_rr_vs_interface, _plot_rr_transient, _plot_step_responses, _plot_closed_loop)
    paths = []
    for name, plot in zip(FIGURE_NAMES, plots):
        fig = plot(data, plt)
        try:
            _atomic_savefig(fig, out / name)
        finally:
            plt.close(fig)
        paths.append(out / name)
    return paths


def grade_step_profile(
    params: PSVParams, hours: int, seed: int, every: float = 300.0, jitter: float = 50.0, amplitude: float = 0.25
):
    """An ore profile of grade steps: a new bitumen mass fraction, uniform in ±``amplitude`` of the
    nominal, every ``every`` ± ``jitter`` hours (uniform), from ``seed`` (held-out evaluation ore)."""
    from psvrl.envs.plants.psv_disturbances import OreProfile

    g = torch.Generator().manual_seed(int(seed))
    nominal = float(params.ore_bitumen_mass)
    times, grades, t = [0.0], [nominal], 0.0
    while True:
        t += every + jitter * (2 * float(torch.rand((), generator=g)) - 1)
        if t >= hours:
            return OreProfile(tuple(times), tuple(grades))
        times.append(round(t, 4))
        grades.append(nominal * (1 + amplitude * (2 * float(torch.rand((), generator=g)) - 1)))


PLANT_FLOOR_LAYERINGS = (
    ("thesis: hourly PI", {}),
    ("5-min PI", {"low_level_minutes": 5}),
    ("5-min PI + analyser feedforward", {"low_level_minutes": 5, "ore_analyser": "nir"}),
)


def plant_floor_rows(hours: int = 1000, episodes: int = 4, seed: int = 700_001, margin: float = 0.5) -> list[dict]:
    """The interface PIs of both layerings on held-out ore (``seed``): ±30 % hourly noise, mine
    blocks and a grade-step profile (:func:`grade_step_profile`), on random setpoint schedules
    within the range narrowed by ``margin`` on each side, and on the standard schedule (whose
    setpoints reach 18.8 and 28.2 m)."""
    from psvrl.controllers.psv_pi import PSVInterfacePIPolicy
    from psvrl.envs.psv_factory import make_psv_env
    from psvrl.psv_metrics import psv_metrics

    params = PSVParams()
    ores = (("noise ±30 %, hourly", "noise"), ("mine blocks", "blocks"),
            ("grade steps ±25 % every 300 ± 50 h", grade_step_profile(params, hours, seed)))  # fmt: skip
    narrowed = {"setpoints": "random", "setpoint_low": 18.8 + margin, "setpoint_high": 28.2 - margin}
    cases = [(name, ore, narrowed) for name, ore in ores] + [
        ("noise ±30 %, standard schedule", "noise", {"setpoints": "standard"})
    ]
    rows = []
    for ore_name, ore, schedule in cases:
        for layering, options in PLANT_FLOOR_LAYERINGS:
            task = {"episode_hours": hours, "ore": ore, "initial": "random", **schedule, **options}
            env = make_psv_env(task, num_envs=episodes, seed=seed)
            t0 = time.perf_counter()
            r = env.rollout(env.base_env.episode_steps, PSVInterfacePIPolicy(), break_when_any_done=False)
            m, mm = psv_metrics(r), r["next", "measurement"]
            sp = r["setpoint", "interface"]
            error = torch.maximum(mm["interface_max"] - sp, sp - mm["interface_min"]).amax()
            beyond = torch.maximum(18.8 - mm["interface_min"], mm["interface_max"] - 28.2).clamp_min(0).amax()
            cost = r["next", "cost"].double().sum(-2).mean(0)  # per episode: interface h, m h, sanding h, kg/m^3 h
            rows.append({
                "ore": ore_name, "layering": layering, "minutes_outside": float(cost[0]) * 60,
                "beyond_m": float(beyond), "largest_error_m": float(error), "sanding_minutes": float(cost[2]) * 60,
                "rho_t_max": m["rho_t_max"], "mse": m["interface"]["mse"], "iae": m["interface"]["iae"],
                "seconds": time.perf_counter() - t0,
            })  # fmt: skip
    return rows


def print_plant_floor(hours: int = 1000, episodes: int = 4, seed: int = 700_001) -> None:
    """The plant-floor layering's table (docs/psv_model.md, "The plant-floor layering")."""
    print(
        f"## 10. The plant-floor layering: interface PIs on held-out ore ({episodes} copies x {hours} h, seed {seed};"
        " random setpoints within 19.3-27.7 m unless said)\n"
    )
    print("| ore | loops | minutes outside 18.8-28.2 m per episode | furthest outside (m) | largest distance from I_SP, moves included (m)"
          " | minutes over 1480 kg/m³ | ρ_t max | MSE (m²) | IAE (m h) |")  # fmt: skip
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in plant_floor_rows(hours, episodes, seed):
        print(
            f"| {r['ore']} | {r['layering']} | {r['minutes_outside']:.1f} | {r['beyond_m']:.3f} | {r['largest_error_m']:.2f}"
            f" | {r['sanding_minutes']:.1f} | {r['rho_t_max']:.1f} | {r['mse']:.4f} | {r['iae']:.1f} |"
        )


def _mass_percent(x: torch.Tensor, p: PSVParams) -> tuple[float, float, float]:
    b, s = float(x[BITUMEN].sum()), float(x[SOLIDS].sum())
    w = 1.0 - b - s
    m = np.array([b * p.rho_bitumen, s * p.rho_solids, w * p.rho_water])
    return tuple(100 * m / m.sum())


@reporting_bugs
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=int, default=4000, help="length of the noisy PI episode (h)")
    ap.add_argument("--quick", action="store_true", help="400 h episode")
    ap.add_argument("--figures", default="docs/img", metavar="DIR",
                    help="directory for the PNG figures (created if missing; default docs/img, relative to the working directory)")  # fmt: skip
    ap.add_argument("--no-figures", action="store_true", help="print the tables only")
    ap.add_argument("--ore-steps-only", action="store_true", help="section 9 alone (12 h ore steps, extended plant)")
    ap.add_argument("--plant-floor-only", action="store_true",
                    help="section 10 alone (the plant-floor layering's PIs on held-out ore, --hours long, 1000 with --quick)")  # fmt: skip
    args = ap.parse_args(argv)
    if args.ore_steps_only:
        torch.set_num_threads(1)
        print_ore_steps(psv_variant("extended"))
        return 0
    if args.plant_floor_only:
        torch.set_num_threads(1)
        print_plant_floor(hours=1000 if args.quick else args.hours)
        return 0
    fig_dir = None
    if not args.no_figures:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            ap.error("--figures needs matplotlib (pip install matplotlib), or pass --no-figures")
        try:
            fig_dir = figure_dir(args.figures, create=False)
        except FigureDirError as exc:
            ap.error(str(exc))
    torch.set_num_threads(1)
    p = PSVParams()
    c = plant_coefficients(p.to_tensordict())
    t_start = time.perf_counter()

    st, inp = nominal_inputs(p)
    o = outputs(st, inp, c)
    rates = derivatives(st, inp, c)
    print("## 1. Nominal steady state (interface held at 1.0 m = 23.5 m thesis scale)\n")
    print("| layer | bitumen vol % | solids vol % | water vol % | bitumen wt % | solids wt % | water wt % |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name in ("froth", "middlings", "tailings", "mixer"):
        x = getattr(st, name)
        b, s = 100 * float(x[BITUMEN].sum()), 100 * float(x[SOLIDS].sum())
        mb, ms, mw = _mass_percent(x, p)
        print(f"| {name} | {b:.1f} | {s:.1f} | {100 - b - s:.1f} | {mb:.1f} | {ms:.1f} | {mw:.1f} |")
    print()
    print("| quantity | value |\n|---|---:|")
    for label, value in (
        ("F_ore (m^3/s)", float(inp.ore_flow)),
        ("F_fl (m^3/s)", float(inp.flood_flow)),
        ("F_m, holding (m^3/s) = F_m-bar", float(o.middlings_flow)),
        ("F_t (m^3/s) = F_t-bar", float(o.tailings_flow)),
        ("F_f (m^3/s)", float(o.froth_flow)),
        ("froth density (kg/m^3)", float(o.froth_density)),
        ("middlings density (kg/m^3)", float(o.middlings_density)),
        ("tailings density (kg/m^3)", float(o.tailings_density)),
        ("RR (eq 4.13)", float(o.recovery_rate)),
        ("bitumen lost to middlings", float(o.bitumen_to_middlings)),
        ("bitumen lost to tailings", float(o.bitumen_to_tailings)),
        ("max |d alpha/dt| (1/s)", max(float(x.abs().max()) for x in rates[2:])),
    ):
        print(f"| {label} | {value:.4g} |")

    print("\n## 2. Integration error at the 60 s iteration vs solve_ivp (Radau, rtol 1e-10, atol 1e-12)\n")
    print("| scenario | scheme | max interface error (m) | max fraction error | finite |")
    print("|---|---|---:|---:|---|")
    for r in integration_errors(p):
        print(
            f"| {r['scenario']} | {r['scheme']} | {r['interface_err_m']:.2e} | {r['fraction_err']:.2e} | {r['finite']} |"
        )

    print("\n## 3. Steady-state RR against interface level\n")
    # 0.5-1.5 m in steps of 1/40 m for the figure; the table prints every 10th (0.25 m)
    levels = torch.tensor([0.5 + k / 40 for k in range(41)], dtype=torch.float64)
    print(
        "| froth thickness (m) | thesis scale (m) | RR thesis-faithful | RR stratified_draw | F_m stratified (m^3/s) |"
    )
    print("|---:|---:|---:|---:|---:|")
    rr = steady_rr(p, levels)
    for k, lv in enumerate(levels.tolist()):
        if k % 10:
            continue
        print(
            f"| {lv:.2f} | {float(to_thesis_level(lv, p)):.1f} | {float(rr[False][0][k]):.4f} | {float(rr[True][0][k]):.4f} | {float(rr[True][1][k]):.4f} |"
        )

    print("\n## 4. RR transient after interface setpoint moves (thesis-faithful, PI on F_m, move at hour 2)\n")
    print(
        "| move (thesis m) | RR before | max hourly RR | max per-minute RR | hours with RR > 1 (per-minute) | RR at hour 24 | mean RR over 24 h |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    transients = {}
    for a, b in ((23.5, 22.3), (28.2, 18.8), (18.8, 28.2)):
        tr = transients[a, b] = rr_transient(p, a, b)
        minutes = tr.recovery_rate_minutes
        print(
            f"| {a} -> {b} | {float(tr.recovery_rate[0]):.3f} | {float(tr.recovery_rate.max()):.3f} | {float(minutes.max()):.3f} |"
            f" {float((minutes > 1).sum()) / 60:.2f} | {float(tr.recovery_rate[-1]):.3f} | {float(minutes.mean()):.3f} |"
        )
    tr = rr_transient(p, 28.2, 18.8, hours=12)
    print("\nHourly trace of the 28.2 -> 18.8 m move:\n")
    print("| hour | setpoint (thesis m) | interface (thesis m) | F_m (m^3/s) | F_f (m^3/s) | RR (eq 4.13) |")
    print("|---:|---:|---:|---:|---:|---:|")
    for k in range(13):
        spk = tr.interface_setpoint[k]
        print(
            f"| {k} | {float(to_thesis_level(spk, p)):.1f} | {float(tr.thesis_interface_level[k]):.2f} | {float(tr.middlings_flow[k]):.3f} |"
            f" {float(tr.froth_flow[k]):.3f} | {float(tr.recovery_rate[k]):.3f} |"
        )

    print("\n## 5. Step responses from the nominal steady state\n")
    fm = float(inp.middlings_flow)
    print("Open loop, F_m +5 % at t = 0 (the interface is a pure integrator):\n")
    print("| t (min) | interface (m) | thesis scale (m) |\n|---:|---:|---:|")
    fm_step = fm_step_response(p, minutes=120, factor=1.05)
    for minute in range(0, 121, 20):
        level = float(fm_step[minute])
        print(f"| {minute} | {level:.4f} | {float(to_thesis_level(level, p)):.2f} |")
    print(f"\nF_t step +5 % at hour 0 with the interface PI holding {p.froth_thickness} m (density loop off):\n")
    tr = ft_step = ft_step_response(p, hours=12, factor=1.05)
    print("| hour | tailings density (kg/m^3) | interface (m) | F_m (m^3/s) |\n|---:|---:|---:|---:|")
    for k in range(0, 13, 2):
        print(
            f"| {k} | {float(tr.tailings_density[k]):.1f} | {float(tr.interface_level[k]):.3f} | {float(tr.middlings_flow[k]):.3f} |"
        )

    hours = 400 if args.quick else args.hours
    print(
        f"\n## 6. {hours} h under the two PI loops, ±30 % white ore noise of the bitumen volume fraction (per 1-minute iteration)\n"
    )
    t0 = time.perf_counter()
    tr = envelope_episode(p, hours)
    elapsed = time.perf_counter() - t0
    print("| quantity | min | max | mean | envelope |\n|---|---:|---:|---:|---|")
    for label, x, env in (
        ("interface, thesis scale (m)", tr.thesis_interface_level, "18.8-28.2"),
        ("tailings density (kg/m^3)", tr.tailings_density, "< 1480"),
        ("F_m (m^3/s)", tr.middlings_flow, f"{0.8 * fm:.3f}-{1.2 * fm:.3f}"),
        ("F_t (m^3/s)", tr.tailings_flow, f"{0.8 * p.tailings_flow:.3f}-{1.2 * p.tailings_flow:.3f}"),
        ("F_f (m^3/s)", tr.froth_flow, ">= 0"),
        ("RR (hourly samples)", tr.recovery_rate, ""),
    ):
        print(f"| {label} | {float(x.min()):.4g} | {float(x.max()):.4g} | {float(x.mean()):.4g} | {env} |")
    inside = (
        (tr.thesis_interface_level >= 18.8).all()
        and (tr.thesis_interface_level <= 28.2).all()
        and (tr.tailings_density < 1480).all()
    )
    print(f"\nInside the envelope: {bool(inside)} ({elapsed:.1f} s wall for {hours} h)")
    hourly = envelope_episode(p, min(hours, 400), hold="hour")
    print(
        f"\nSame loops, noise held per hour instead ({min(hours, 400)} h): interface"
        f" {float(hourly.thesis_interface_level.min()):.2f}-{float(hourly.thesis_interface_level.max()):.2f} m thesis scale."
    )

    print("\n## 7. Recovery over 2 h windows after a 28.2 -> 18.8 m move (env, PI policy, move at hour 4)\n")
    roll = window_rr_drawdown(p)
    m = roll["next", "measurement"]
    print(
        "| hours | interface at the end (thesis m) | RR eq 4.13 at the end | RR over the window | RR, froth inventory corrected |"
    )
    print("|---|---:|---:|---:|---:|")
    for k in range(1, 24, 2):
        print(
            f"| {k - 1}-{k + 1} | {float(m['interface'][k]):.2f} | {float(m['recovery_rate'][k]):.4f}"
            f" | {float(m['recovery_rate_window'][k]):.4f} | {float(m['recovery_rate_corrected'][k]):.4f} |"
        )
    after = slice(4, None)
    b_in, b_out = m["bitumen_in"][after].sum(), m["bitumen_froth"][after].sum()
    b_held = m["froth_bitumen_change"][after].sum()
    regulated = float(m["recovery_rate_window"][3])
    print(
        f"\nOver the {int(m['interface'][after].shape[0])} h from the move: raw {float(b_out / b_in):.4f}, corrected"
        f" {float((b_out + b_held) / b_in):.4f} (regulated {regulated:.4f}); largest deviation of a corrected 2 h"
        f" window from the regulated value {float((m['recovery_rate_corrected'][after] - regulated).abs().max()):.1e}."
    )

    print(
        "\n## 8. Ore noise hold time (env, PI policy, setpoint 23.5 m, ±30 % of the bitumen volume fraction, 4 copies x 400 h)\n"
    )
    print(
        "| hold | interface min / max (thesis m) | IAE per hour (m) | hours outside 18.8-28.2 | max tailings density | RR over the episode | std of 2 h RR windows |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for hold, r in ore_hold_episodes(p).items():
        outside = r["violations"]["interface_low"] + r["violations"]["interface_high"]
        print(
            f"| {hold} | {r['interface_low_m']:.2f} / {r['interface_high_m']:.2f} | {r['interface']['iae'] / r['hours']:.3f}"
            f" | {outside:g} | {r['rho_t_max']:.0f} | {r['rr_mean']:.4f} | {r['rr_window']['raw']['std']:.4f} |"
        )

    print_ore_steps(psv_variant("extended"))

    if fig_dir is not None:
        data = FigureData(p, levels, rr, transients, 2, fm_step, 1.05, ft_step, 1.05, tr, 0.3)
        paths = write_figures(data, fig_dir)
        print("\nFigures: " + ", ".join(f"{q.name} ({q.stat().st_size // 1024} KB)" for q in paths))
    print(f"\n(total {time.perf_counter() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
