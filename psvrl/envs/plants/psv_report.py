"""Tables of the PSV model for ``docs/psv_model.md``: ``python -m psvrl.envs.plants.psv_report``.

Prints Markdown tables (matplotlib is not a dependency; every number of the model page comes
from here):

1. the nominal steady state (compositions by volume and mass, densities, flows, RR, losses);
2. integration error of the 60 s schemes against scipy ``solve_ivp`` (Radau, rtol 1e-10);
3. steady-state RR against interface level, thesis-faithful and ``stratified_draw``;
4. the RR transient after interface setpoint moves (thesis-faithful), per-minute RR;
5. step responses: interface to F_m, tailings density to F_t;
6. a 4000 h episode under the two PI loops with ±30 % white ore noise (``--hours``).

Examples:
    python -m psvrl.envs.plants.psv_report
    python -m psvrl.envs.plants.psv_report --quick     # 400 h episode instead of 4000 h
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from psvrl.controllers.psv_pi import PSVPIController, closed_loop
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
    steady_state,
    step_from_coefficients,
    to_thesis_level,
)
from psvrl.envs.plants.psv_disturbances import WhiteNoiseOre

__all__ = ["envelope_episode", "integration_errors", "main", "rr_transient", "solve_reference"]


def _flat(s: PSVState) -> np.ndarray:
    return torch.cat([s.froth_volume[None], s.middlings_volume[None], s.froth, s.middlings, s.tailings, s.mixer]).numpy()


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
            sol = solve_ivp(lambda _t, y, u=u: _flat(derivatives(_unflat(y), u, c)), (0.0, 3600.0), y, method="Radau", rtol=rtol, atol=atol)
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
        (2, inp._replace(middlings_flow=torch.tensor(1.03 * fm, dtype=torch.float64), tailings_flow=torch.tensor(1.25, dtype=torch.float64))),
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
        schemes = {f"implicit, {k} sub-step(s)": (lambda s, u, k=k: step_from_coefficients(s, u, c, 60.0, k)[0]) for k in (1, 2, 4)}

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
                    "interface_err_m": float(np.abs(tr[:, 0] - ref[:, 0]).max() / params.area) if finite else float("nan"),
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


def envelope_episode(params: PSVParams, hours: int, dt: float = 60.0, seed: int = 0, hold: str = "step"):
    """The two PI loops at the nominal setpoint under ±30 % white ore noise."""
    st, inp = nominal_inputs(params)
    sp = torch.full((hours,), params.froth_thickness, dtype=torch.float64)
    ore = WhiteNoiseOre(params, 0.3, seed=seed, hold=hold)
    return closed_loop(params, st, inp, sp, ore=ore, dt=dt)


def _mass_percent(x: torch.Tensor, p: PSVParams) -> tuple[float, float, float]:
    b, s = float(x[BITUMEN].sum()), float(x[SOLIDS].sum())
    w = 1.0 - b - s
    m = np.array([b * p.rho_bitumen, s * p.rho_solids, w * p.rho_water])
    return tuple(100 * m / m.sum())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=int, default=4000, help="length of the noisy PI episode (h)")
    ap.add_argument("--quick", action="store_true", help="400 h episode")
    args = ap.parse_args(argv)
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
        print(f"| {r['scenario']} | {r['scheme']} | {r['interface_err_m']:.2e} | {r['fraction_err']:.2e} | {r['finite']} |")

    print("\n## 3. Steady-state RR against interface level\n")
    levels = torch.tensor([0.5, 0.75, 1.0, 1.25, 1.5], dtype=torch.float64)
    print("| froth thickness (m) | thesis scale (m) | RR thesis-faithful | RR stratified_draw | F_m stratified (m^3/s) |")
    print("|---:|---:|---:|---:|---:|")
    rr = {}
    for strat in (False, True):
        q = p.replace(stratified_draw=strat)
        s_, i_ = steady_state(q, froth_thickness=levels)
        cq = plant_coefficients(q.to_tensordict(levels.shape))
        rr[strat] = (outputs(s_, i_, cq).recovery_rate, i_.middlings_flow)
    for k, lv in enumerate(levels.tolist()):
        print(f"| {lv:.2f} | {float(to_thesis_level(lv, p)):.1f} | {float(rr[False][0][k]):.4f} | {float(rr[True][0][k]):.4f} | {float(rr[True][1][k]):.4f} |")

    print("\n## 4. RR transient after interface setpoint moves (thesis-faithful, PI on F_m, move at hour 2)\n")
    print("| move (thesis m) | RR before | max hourly RR | max per-minute RR | hours with RR > 1 (per-minute) | RR at hour 24 | mean RR over 24 h |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for a, b in ((23.5, 22.3), (28.2, 18.8), (18.8, 28.2)):
        tr = rr_transient(p, a, b)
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
    s = st
    u = inp._replace(middlings_flow=torch.tensor(1.05 * fm, dtype=torch.float64))
    for minute in range(0, 121):
        if minute % 20 == 0:
            level = float(s.froth_volume) / p.area
            print(f"| {minute} | {level:.4f} | {float(to_thesis_level(level, p)):.2f} |")
        s, _ = step_from_coefficients(s, u, c, 60.0)
    print("\nF_t step +5 % at hour 0 with the interface PI holding 1.0 m (density loop off):\n")
    sp = torch.full((12,), 1.0, dtype=torch.float64)
    tr = closed_loop(p, st, inp._replace(tailings_flow=torch.tensor(1.05 * p.tailings_flow, dtype=torch.float64)), sp, density_loop=False)
    print("| hour | tailings density (kg/m^3) | interface (m) | F_m (m^3/s) |\n|---:|---:|---:|---:|")
    for k in range(0, 13, 2):
        print(f"| {k} | {float(tr.tailings_density[k]):.1f} | {float(tr.interface_level[k]):.3f} | {float(tr.middlings_flow[k]):.3f} |")

    hours = 400 if args.quick else args.hours
    print(f"\n## 6. {hours} h under the two PI loops, ±30 % white ore noise (per 1-minute iteration)\n")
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
    print(f"\n(total {time.perf_counter() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
