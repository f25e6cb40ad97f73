"""Steady-state economic optimum of the PSV interface: ``python -m psvrl.psv_optimum``.

For each ore grade, the plant of the chosen variant (:data:`psvrl.envs.plants.psv.PSV_VARIANTS`)
is brought to its steady state at held interface levels across the setpoint range (§4.3.5,
18.8-28.2 m thesis scale; :func:`~psvrl.envs.plants.psv.steady_state`), and the supervisor's
objective (:func:`psvrl.psv_metrics.economic_rate`: bitumen value minus froth-treatment cost of
the froth's water and solids, $/h) is evaluated on each; the best setpoint is then refined
with scipy's bounded scalar minimiser. It is the oracle a supervisory agent (§4.4.3) is
compared with.

Examples:
    python -m psvrl.psv_optimum variant=extended grades=0.09,0.11,0.13 out=optimum.json
    python -m psvrl.psv_optimum variant=thesis
    python -m psvrl.psv_optimum variant=extended grades=0.11 points=41 treatment_price=125

Arguments (``key=value``): ``variant`` (thesis | extended, default extended), ``grades`` (ore
bitumen mass fractions, default 0.09,0.11,0.13), ``points`` (curve points, default 21),
``bitumen_price`` and ``treatment_price`` ($/m^3, :class:`~psvrl.psv_metrics.PSVPrices`),
``out`` (JSON file, written atomically). Bad input exits with status 2 and names the value.

Writes ``{"variant", "objective", "prices", "grades": [{"bitumen_fraction", "best_setpoint",
"objective_best", "objective_regulated", "rr_best", "rr_regulated", "curve": [[setpoint,
objective, rr], ...]}]}`` (setpoints in thesis m, objectives in $/h).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import torch

from psvrl.envs.plants.psv import (
    BITUMEN,
    PSV_VARIANTS,
    SECONDS_PER_HOUR,
    PSVParams,
    from_thesis_level,
    plant_coefficients,
    psv_variant,
    steady_state,
    transport,
)
from psvrl.psv_metrics import PSV_INTERFACE_LIMITS, PSVPrices, economic_rate

__all__ = ["main", "optimum", "steady_objective"]

OBJECTIVE = (
    "bitumen_price * bitumen in the froth - treatment_price * (water + solids) in the froth, $/h, at steady state"
)
REGULATED = 23.5  # thesis m: the regulated interface of Table 4.3


def steady_objective(
    params: PSVParams, setpoints: torch.Tensor, prices: PSVPrices
) -> tuple[torch.Tensor, torch.Tensor]:
    """Objective ($/h) and RR (eq 4.13) at the steady states held at ``setpoints`` (thesis m)."""
    thickness = from_thesis_level(setpoints.to(torch.float64), params)
    state, inputs = steady_state(params, froth_thickness=thickness)
    r = transport(state, inputs, plant_coefficients(params.to_tensordict(thickness.shape)))
    froth_bitumen = state.froth[..., BITUMEN].sum(-1)
    bitumen = r.froth_flow * froth_bitumen * SECONDS_PER_HOUR  # m^3/h
    water_solids = r.froth_flow * (1.0 - froth_bitumen) * SECONDS_PER_HOUR
    ore_bitumen = inputs.ore_flow * inputs.ore[..., BITUMEN].sum(-1) * SECONDS_PER_HOUR
    return economic_rate(bitumen, water_solids, prices), bitumen / ore_bitumen


def optimum(variant: str, grade: float, prices: PSVPrices, points: int = 21) -> dict:
    """The curve over the setpoint range and the refined best setpoint for one grade."""
    try:
        from scipy.optimize import minimize_scalar
    except ImportError:
        raise ValueError("python -m psvrl.psv_optimum needs scipy: pip install 'psvrl[psv]'") from None
    params = psv_variant(variant, ore_bitumen_mass=grade)
    low, high = PSV_INTERFACE_LIMITS
    setpoints = torch.linspace(low, high, points, dtype=torch.float64)
    objective, rr = steady_objective(params, setpoints, prices)
    k = int(objective.argmax())
    step = (high - low) / (points - 1)

    def negative(x: float) -> float:
        return -float(steady_objective(params, torch.tensor([x], dtype=torch.float64), prices)[0][0])

    bracket = (max(low, float(setpoints[k]) - step), min(high, float(setpoints[k]) + step))
    refined = minimize_scalar(negative, bounds=bracket, method="bounded", options={"xatol": 1e-3})
    best = float(refined.x) if -refined.fun >= float(objective[k]) else float(setpoints[k])
    best_objective, best_rr = steady_objective(params, torch.tensor([best, REGULATED], dtype=torch.float64), prices)
    return {
        "bitumen_fraction": grade,
        "best_setpoint": best,
        "objective_best": float(best_objective[0]),
        "objective_regulated": float(best_objective[1]),
        "rr_best": float(best_rr[0]),
        "rr_regulated": float(best_rr[1]),
        "curve": [[float(s), float(j), float(q)] for s, j, q in zip(setpoints, objective, rr)],
    }


def _parse(argv: list[str]) -> dict:
    args = {"variant": "extended", "grades": "0.09,0.11,0.13", "points": "21", "out": "",
            "bitumen_price": str(PSVPrices.bitumen), "treatment_price": str(PSVPrices.froth_treatment)}  # fmt: skip
    for token in argv:
        key, sep, value = token.partition("=")
        if not sep or key not in args:
            raise ValueError(f"argument {token!r}: expected key=value with key one of {sorted(args)}")
        args[key] = value
    if args["variant"] not in PSV_VARIANTS:
        raise ValueError(f"variant={args['variant']!r}; allowed: {sorted(PSV_VARIANTS)}")
    try:
        grades = [float(g) for g in args["grades"].split(",") if g.strip()]
    except ValueError:
        raise ValueError(f"grades={args['grades']!r}: expected comma-separated bitumen mass fractions") from None
    if not grades or not all(math.isfinite(g) and 0 < g <= 0.5 for g in grades):
        raise ValueError(f"grades={args['grades']!r}: each must lie in (0, 0.5] (ore bitumen mass fraction)")
    try:
        points = int(args["points"])
        prices = PSVPrices(float(args["bitumen_price"]), float(args["treatment_price"]))
    except ValueError as exc:
        raise ValueError(f"points / prices: {exc}") from None
    if points < 3:
        raise ValueError(f"points={points!r} must be >= 3")
    for g in grades:
        psv_variant(args["variant"], ore_bitumen_mass=g)  # PSVParams checks the grade against connate water
    return {"variant": args["variant"], "grades": grades, "points": points, "prices": prices, "out": args["out"]}


def format_table(result: dict) -> str:
    lines = [
        f"variant={result['variant']}: {result['objective']}",
        "| grade (wt) | best setpoint (m) | objective best ($/h) | objective at 23.5 m ($/h) | gain | RR best | RR at 23.5 m |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for g in result["grades"]:
        gain = g["objective_best"] / g["objective_regulated"] - 1 if g["objective_regulated"] else float("nan")
        lines.append(
            f"| {g['bitumen_fraction']:g} | {g['best_setpoint']:.2f} | {g['objective_best']:.1f} | {g['objective_regulated']:.1f}"
            f" | {100 * gain:+.2f} % | {g['rr_best']:.4f} | {g['rr_regulated']:.4f} |"
        )
    lines += ["", "curve (setpoint m: objective $/h, RR):"]
    for g in result["grades"]:
        pts = "  ".join(f"{s:.1f}: {j:.0f}, {q:.3f}" for s, j, q in g["curve"])
        lines.append(f"grade {g['bitumen_fraction']:g}: {pts}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    try:
        args = _parse(sys.argv[1:] if argv is None else argv)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    prices = args["prices"]
    result = {
        "variant": args["variant"],
        "objective": OBJECTIVE,
        "prices": {"bitumen": prices.bitumen, "froth_treatment": prices.froth_treatment},
        "grades": [optimum(args["variant"], g, prices, args["points"]) for g in args["grades"]],
    }
    print(format_table(result))
    print(f"({time.perf_counter() - t0:.0f} s)")
    if args["out"]:
        path = Path(args["out"])
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(result, indent=2))
        os.replace(tmp, path)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
