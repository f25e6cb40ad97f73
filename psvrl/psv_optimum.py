"""Steady-state economic optimum of the PSV interface: ``python -m psvrl.psv_optimum``.

For each ore grade, the plant of the chosen variant (:data:`psvrl.envs.plants.psv.PSV_VARIANTS`)
is brought to its steady state at held interface levels across the setpoint range (§4.3.5,
18.8-28.2 m thesis scale; :func:`~psvrl.envs.plants.psv.steady_state`), and the supervisor's
objective (:func:`psvrl.psv_metrics.economic_rate`: bitumen value minus froth-treatment cost of
the froth's water and solids, $/h) is evaluated on each; the best setpoint is then refined
with scipy's bounded scalar minimiser. It is the oracle a supervisory agent (§4.4.3) is
compared with. :func:`oracle_table` solves a whole grid of ores at once (batched, no scipy)
into an :class:`OracleTable` that the oracle policy interpolates (``table.setpoint(ore)``).

Examples:
    python -m psvrl.psv_optimum variant=extended grades=0.09,0.11,0.13 out=optimum.json
    python -m psvrl.psv_optimum variant=thesis
    python -m psvrl.psv_optimum variant=extended grades=0.11 points=41 treatment_price=125
    python -m psvrl.psv_optimum table=1 variant=extended out=oracle.json
    python -m psvrl.psv_optimum grades=0.11 plant.nozzle_depth=3.025   # the middlings nozzle 10 % deeper

Arguments (``key=value``): ``variant`` (thesis | extended, default extended), ``grades`` (ore
bitumen mass fractions, default 0.09,0.11,0.13), ``points`` (curve points, default 21),
``bitumen_price`` and ``treatment_price`` ($/m^3, :class:`~psvrl.psv_metrics.PSVPrices`),
``basis`` (env | params, :data:`ORE_BASES`; default params per grade, env for the table),
``table=1`` (the oracle's table instead of the per-grade curves) with ``grid=LOW:HIGH:N``
(ore bitumen volume fractions, multiples of the nominal; default 0.6:1.4:17), ``out`` (JSON
file, written atomically), and in the per-grade mode ``plant.FIELD=VALUE`` (a number of
:class:`~psvrl.envs.plants.psv.PSVParams` over the variant, e.g. ``plant.nozzle_depth=2.475``:
the optimum's sensitivity to a parameter, ``docs/psv_model.md``). Bad input exits with status
2 and names the value.

Writes ``{"variant", "objective", "prices", "basis", "seconds", "grades": [{"bitumen_fraction",
"basis", "best_setpoint", "objective_best", "objective_regulated", "rr_best", "rr_regulated",
"curve": [[setpoint, objective, rr], ...]}]}`` (setpoints in thesis m, objectives in $/h), or
with ``table=1`` ``"table": [{"bitumen_volume", "bitumen_mass", "best_setpoint",
"objective_best", "objective_regulated", "rr_best", "rr_regulated", "tailings_density_best",
"middlings_flow_best"}, ...]`` instead of ``"grades"``.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from psvrl.cli import reporting_bugs
from psvrl.envs.plants.psv import (
    BITUMEN,
    PSV_VARIANTS,
    SECONDS_PER_HOUR,
    PSVParams,
    derivatives,
    from_thesis_level,
    ore_fractions,
    ore_fractions_by_volume,
    outputs,
    plant_coefficients,
    psv_variant,
    steady_state,
)
from psvrl.files import atomic_write, check_output_path
from psvrl.limits import check_size
from psvrl.psv_metrics import PSV_INTERFACE_LIMITS, PSVPrices, economic_rate

__all__ = [
    "ORE_BASES",
    "OracleTable",
    "main",
    "optimum",
    "oracle_table",
    "ore_bitumen_mass",
    "ore_bitumen_volume",
    "steady_objective",
]

OBJECTIVE = (
    "bitumen_price * bitumen in the froth - treatment_price * (water + solids) in the froth, $/h, at steady state"
)
REGULATED = 23.5  # thesis m: the regulated interface of Table 4.3
# steady_state's step here. Its default (1800 s) lands, for a lean ore (<= 0.75 x the nominal
# bitumen volume fraction) under a thin froth (18.8-19.3 m) of the extended plant, on a state
# that is not steady (composition rates ~2e-4 1/s after 5000 h, froth at maximum packing and a
# froth flow 4x the ore's bitumen); at 900 s (and at 600 s or 1200 s) every grade of 0.55-1.45 x
# the nominal converges on both ore bases, over the whole setpoint range.
STEADY_DT = 900.0  # s
STEADY_RATE = 1e-7  # 1/s: a composition rate above this at the end is not a steady state (an error)
# How an ore is defined by its bitumen volume fraction (what the env measures as
# ("measurement", "ore_bitumen")). "env": as the env's ore noise makes it (WhiteNoiseOre,
# ore_fractions_by_volume: connate water's volume fraction held, solids the rest) at the
# nominal plant's volumetric ore and flood flows, which the env holds whatever the grade.
# "params": PSVParams(ore_bitumen_mass=m) of the grade whose volume fraction it is (connate
# water's mass fraction held; ore tonnage and feed density held, so the ore and flood flows
# move with the grade), what optimum() and the per-grade CLI solve.
ORE_BASES = ("env", "params")


def _check_basis(basis: str) -> None:
    if basis not in ORE_BASES:
        raise ValueError(f"basis={basis!r}; allowed: {list(ORE_BASES)}")


def ore_bitumen_volume(params: PSVParams, bitumen_mass: float | torch.Tensor) -> torch.Tensor:
    """Bitumen volume fraction of the ore of bitumen mass fraction ``bitumen_mass`` (any shape).

    The ore of :class:`PSVParams` (``ore_water_mass`` held, solids the rest): equal to
    ``params.replace(ore_bitumen_mass=m).ore_volume_fractions[0]``.
    """
    return ore_fractions(params, bitumen_mass)[..., BITUMEN].sum(-1)


def ore_bitumen_mass(params: PSVParams, bitumen_volume: float | torch.Tensor, basis: str = "params") -> torch.Tensor:
    """Bitumen mass fraction of the ore of bitumen volume fraction ``bitumen_volume`` (any shape).

    ``basis="params"``: the exact inverse of :func:`ore_bitumen_volume` (connate water's mass
    fraction ``w`` held): from ``v = (m/rho_b) / (m/rho_b + w/rho_w + (1-m-w)/rho_s)``,
    ``m = v (w/rho_w + (1-w)/rho_s) / ((1-v)/rho_b + v/rho_s)``. ``basis="env"``: the mass
    fraction of the env's ore of that volume fraction (:func:`ore_fractions_by_volume`, connate
    water's *volume* fraction ``w_v`` held): ``m = v rho_b / (v rho_b + w_v rho_w + (1-v-w_v) rho_s)``.
    """
    _check_basis(basis)
    v = torch.as_tensor(bitumen_volume, dtype=torch.float64)
    rb, rw, rs = params.rho_bitumen, params.rho_water, params.rho_solids
    if basis == "params":
        w = params.ore_water_mass
        return v * (w / rw + (1.0 - w) / rs) / ((1.0 - v) / rb + v / rs)
    w_v = params.ore_volume_fractions[1]
    return v * rb / (v * rb + w_v * rw + (1.0 - v - w_v) * rs)


def _ore_conditions(params: PSVParams, bitumen_volume: tuple[float, ...], basis: str) -> dict:
    """``steady_state`` keyword arguments for a batch of ores ``[G]``, shaped to broadcast as ``[G, 1]``."""
    v = torch.tensor(bitumen_volume, dtype=torch.float64)
    if basis == "env":
        return {"ore": ore_fractions_by_volume(params, v).unsqueeze(-2)}
    grades = [params.replace(ore_bitumen_mass=float(m)) for m in ore_bitumen_mass(params, v, "params")]  # validated
    return {
        "ore": torch.stack([ore_fractions(q) for q in grades]).unsqueeze(-2),
        "ore_flow": torch.tensor([q.ore_flow for q in grades], dtype=torch.float64).unsqueeze(-1),
        "flood_flow": torch.tensor([q.flood_flow for q in grades], dtype=torch.float64).unsqueeze(-1),
    }


def _steady(params: PSVParams, setpoints: torch.Tensor, prices: PSVPrices, **conditions) -> dict[str, torch.Tensor]:
    """Objective, RR, tailings density and F_m at the steady states held at ``setpoints`` (thesis m).

    ``conditions``: ``ore``, ``ore_flow``, ``flood_flow`` of :func:`steady_state`, broadcasting
    against ``setpoints``. Raises ``RuntimeError`` where the solve did not reach a steady state.
    """
    setpoints = setpoints.to(torch.float64)
    thickness = from_thesis_level(setpoints, params)
    state, inputs = steady_state(params, froth_thickness=thickness, dt=STEADY_DT, **conditions)
    c = plant_coefficients(params.to_tensordict(thickness.shape))
    rate = torch.stack([x.abs().amax(-1) for x in derivatives(state, inputs, c)[2:]]).amax(0)
    if bool((rate > STEADY_RATE).any()):
        k = int(rate.reshape(-1).argmax())
        raise RuntimeError(
            f"psv_optimum: no steady state at setpoint {float(setpoints.reshape(-1)[k]):.3f} m (composition rate"
            f" {float(rate.reshape(-1)[k]):.2e} 1/s > {STEADY_RATE:g} after steady_state)"
        )
    out = outputs(state, inputs, c)
    froth_bitumen = state.froth[..., BITUMEN].sum(-1)
    bitumen = out.froth_flow * froth_bitumen * SECONDS_PER_HOUR  # m^3/h
    water_solids = out.froth_flow * (1.0 - froth_bitumen) * SECONDS_PER_HOUR
    ore_bitumen = inputs.ore_flow * inputs.ore[..., BITUMEN].sum(-1) * SECONDS_PER_HOUR
    return {
        "objective": economic_rate(bitumen, water_solids, prices),
        "rr": bitumen / ore_bitumen,
        "tailings_density": out.tailings_density,
        "middlings_flow": out.middlings_flow,
    }


def steady_objective(
    params: PSVParams, setpoints: torch.Tensor, prices: PSVPrices, **conditions
) -> tuple[torch.Tensor, torch.Tensor]:
    """Objective ($/h) and RR (eq 4.13) at the steady states held at ``setpoints`` (thesis m).

    ``conditions``: optional ``ore`` / ``ore_flow`` / ``flood_flow`` of :func:`steady_state`
    (tensors broadcasting against ``setpoints``: a batch of ores at once).
    """
    r = _steady(params, setpoints, prices, **conditions)
    return r["objective"], r["rr"]


def optimum(
    variant: str, grade: float, prices: PSVPrices, points: int = 21, basis: str = "params", plant: dict | None = None
) -> dict:
    """The curve over the setpoint range and the refined best setpoint for one grade.

    ``grade``: the ore's bitumen mass fraction (connate water 5 wt %). ``basis="params"``
    solves ``psv_variant(variant, ore_bitumen_mass=grade)``; ``basis="env"`` the env's ore of
    the same bitumen volume fraction (:data:`ORE_BASES`). ``plant``: field changes over the variant.
    """
    try:
        from scipy.optimize import minimize_scalar
    except ImportError:
        raise ValueError("python -m psvrl.psv_optimum needs scipy: pip install 'psvrl[psv]'") from None
    _check_basis(basis)
    plant = dict(plant or {})
    if basis == "params":
        params, conditions = psv_variant(variant, **plant, ore_bitumen_mass=grade), {}
    else:
        params = psv_variant(variant, **plant)
        volume = float(ore_bitumen_volume(params, grade))
        conditions = {k: x[0] for k, x in _ore_conditions(params, (volume,), "env").items()}
    low, high = PSV_INTERFACE_LIMITS
    setpoints = torch.linspace(low, high, points, dtype=torch.float64)
    objective, rr = steady_objective(params, setpoints, prices, **conditions)
    k = int(objective.argmax())
    step = (high - low) / (points - 1)

    def negative(x: float) -> float:
        return -float(steady_objective(params, torch.tensor([x], dtype=torch.float64), prices, **conditions)[0][0])

    bracket = (max(low, float(setpoints[k]) - step), min(high, float(setpoints[k]) + step))
    refined = minimize_scalar(negative, bounds=bracket, method="bounded", options={"xatol": 1e-3})
    best = float(refined.x) if -refined.fun >= float(objective[k]) else float(setpoints[k])
    best_objective, best_rr = steady_objective(
        params, torch.tensor([best, REGULATED], dtype=torch.float64), prices, **conditions
    )
    return {
        "bitumen_fraction": grade,
        "basis": basis,
        "best_setpoint": best,
        "objective_best": float(best_objective[0]),
        "objective_regulated": float(best_objective[1]),
        "rr_best": float(best_rr[0]),
        "rr_regulated": float(best_rr[1]),
        "curve": [[float(s), float(j), float(q)] for s, j, q in zip(setpoints, objective, rr)],
    }


DEFAULT_GRID = (0.6, 1.4, 17)  # ore bitumen volume fractions: 0.6-1.4 x the nominal, 17 points (step 0.05 x)
LOCAL_POINTS = 5  # the refinement's grid over +-1 coarse step around the coarse argmax


@dataclasses.dataclass(frozen=True)
class OracleTable:
    """The steady-state optimum on a grid of ores, keyed by the ore's bitumen volume fraction.

    Built by :func:`oracle_table`. Every row field is a tuple over the grid ``bitumen_volume``
    (strictly increasing): ``bitumen_mass`` (the mass fraction of the ore solved, per
    ``basis``), ``best_setpoint`` (thesis m, within :data:`PSV_INTERFACE_LIMITS`),
    ``objective_best`` / ``objective_regulated`` ($/h at the best and at the regulated 23.5 m),
    ``rr_best`` / ``rr_regulated`` (eq 4.13), ``tailings_density_best`` (kg/m^3) and
    ``middlings_flow_best`` (the F_m that holds the best, m^3/s), all at F_t nominal.
    For the thesis-faithful plant the curve is flat (objective within 0.07 % over the range):
    ``best_setpoint`` is then the refined argmax of that flat curve (18.8 m, the range's thin
    end, at every grade of the default grid) and means nothing: any setpoint is as good.
    """

    variant: str
    basis: str
    prices: PSVPrices
    bitumen_volume: tuple[float, ...]
    bitumen_mass: tuple[float, ...]
    best_setpoint: tuple[float, ...]
    objective_best: tuple[float, ...]
    objective_regulated: tuple[float, ...]
    rr_best: tuple[float, ...]
    rr_regulated: tuple[float, ...]
    tailings_density_best: tuple[float, ...]
    middlings_flow_best: tuple[float, ...]

    ROWS = ("bitumen_mass", "best_setpoint", "objective_best", "objective_regulated", "rr_best", "rr_regulated",
            "tailings_density_best", "middlings_flow_best")  # fmt: skip

    def interpolate(self, field: str, bitumen_volume: torch.Tensor) -> torch.Tensor:
        """``field`` at ore bitumen volume fractions of any shape: linear, held at the grid's ends.

        The result has the input's shape, dtype (float64 for an integer input) and device.
        """
        if field not in self.ROWS:
            raise ValueError(f"field={field!r}; allowed: {list(self.ROWS)}")
        x = torch.as_tensor(bitumen_volume)
        dtype = x.dtype if x.is_floating_point() else torch.float64
        grid = torch.tensor(self.bitumen_volume, dtype=torch.float64, device=x.device)
        y = torch.tensor(getattr(self, field), dtype=torch.float64, device=x.device)
        xf = x.to(torch.float64).clamp(self.bitumen_volume[0], self.bitumen_volume[-1])
        i = (torch.searchsorted(grid, xf.contiguous(), right=True) - 1).clamp(0, len(grid) - 2)
        w = (xf - grid[i]) / (grid[i + 1] - grid[i])
        return (y[i] + w * (y[i + 1] - y[i])).to(dtype)

    def setpoint(self, bitumen_volume: torch.Tensor) -> torch.Tensor:
        """The best held interface setpoint (thesis m) for ore bitumen volume fractions of any shape."""
        return self.interpolate("best_setpoint", bitumen_volume)

    def to_dict(self) -> dict:
        """JSON-ready: the variant, basis, prices and one dict per grid row."""
        rows = [
            {"bitumen_volume": v, **{f: getattr(self, f)[k] for f in self.ROWS}}
            for k, v in enumerate(self.bitumen_volume)
        ]
        prices = {"bitumen": self.prices.bitumen, "froth_treatment": self.prices.froth_treatment}
        return {"variant": self.variant, "basis": self.basis, "prices": prices, "rows": rows}


def oracle_table(
    variant: str,
    prices: PSVPrices | None = None,
    grades: Sequence[float] | torch.Tensor | None = None,
    points: int = 21,
    basis: str = "env",
) -> OracleTable:
    """The steady-state optimum of ``variant`` on a grid of ores (memoised in-process).

    Args:
        variant: ``"thesis"`` or ``"extended"`` (:data:`PSV_VARIANTS`).
        prices: the objective's prices (default :class:`PSVPrices`).
        grades: the grid, ore bitumen *volume* fractions, strictly increasing, at least 2
            (default: 0.6-1.4 x the nominal in 17 points, which covers the env's ±30 % noise).
        points: setpoints of the coarse curve over 18.8-28.2 m (>= 3).
        basis: how an ore follows from its volume fraction (:data:`ORE_BASES`): ``"env"`` (the
            default: the env's noisy ore at the env's flows) or ``"params"`` (as :func:`optimum`).

    Method: the steady states of all grades at ``points`` setpoints are solved in one batch;
    around each grade's best, :data:`LOCAL_POINTS` setpoints over ±1 coarse step are solved in
    a second batch (with 23.5 m), a parabola through the best three gives the vertex, and a
    third batch evaluates it (kept only where it beats the grid).
    """
    params = psv_variant(variant)
    prices = prices or PSVPrices()
    _check_basis(basis)
    if grades is None:
        low, high, n = DEFAULT_GRID
        nominal = params.ore_volume_fractions[0]
        grades = torch.linspace(low * nominal, high * nominal, n, dtype=torch.float64).tolist()
    try:
        grades = tuple(float(g) for g in grades)
    except (TypeError, ValueError):
        raise ValueError(f"grades={grades!r}: expected ore bitumen volume fractions") from None
    top = 1.0 - params.ore_volume_fractions[1]  # the env's ore leaves room for its connate water
    if len(grades) < 2 or not all(math.isfinite(g) and 0 < g < top for g in grades):
        raise ValueError(f"grades={grades!r}: need >= 2 bitumen volume fractions, each in (0, {top:.4f})")
    if any(b <= a for a, b in itertools.pairwise(grades)):
        raise ValueError(f"grades={grades!r}: must be strictly increasing")
    if isinstance(points, bool) or not isinstance(points, int) or points < 3:
        raise ValueError(f"points={points!r} must be an int >= 3")
    return _oracle_table(variant, prices, grades, points, basis)


@functools.lru_cache(maxsize=16)
def _oracle_table(variant: str, prices: PSVPrices, grades: tuple[float, ...], points: int, basis: str) -> OracleTable:
    params = psv_variant(variant)
    conditions = _ore_conditions(params, grades, basis)
    n = len(grades)
    low, high = PSV_INTERFACE_LIMITS
    coarse = torch.linspace(low, high, points, dtype=torch.float64).expand(n, points)
    objective = steady_objective(params, coarse, prices, **conditions)[0]
    centre = coarse.gather(1, objective.argmax(1, keepdim=True))
    step = (high - low) / (points - 1)
    a, b = (centre - step).clamp_min(low), (centre + step).clamp_max(high)
    local = a + (b - a) * torch.linspace(0.0, 1.0, LOCAL_POINTS, dtype=torch.float64)
    fine = _steady(
        params, torch.cat([local, torch.full((n, 1), REGULATED, dtype=torch.float64)], 1), prices, **conditions
    )
    j = fine["objective"][:, :LOCAL_POINTS]
    k = j.argmax(1, keepdim=True)
    km, kp = (k - 1).clamp_min(0), (k + 1).clamp_max(LOCAL_POINTS - 1)
    jm, j0, jp = j.gather(1, km), j.gather(1, k), j.gather(1, kp)
    curvature = jm - 2 * j0 + jp
    interior = (km < k) & (kp > k) & (curvature < 0)
    delta = (b - a) / (LOCAL_POINTS - 1)
    shift = torch.where(interior, 0.5 * (jm - jp) / torch.where(interior, curvature, -1.0), 0.0).clamp(-1.0, 1.0)
    vertex = local.gather(1, k) + delta * shift
    best = _steady(params, vertex, prices, **conditions)
    better = best["objective"] >= j0  # the vertex, unless the curve is not parabolic enough there
    pick = {name: torch.where(better, best[name], fine[name].gather(1, k))[:, 0] for name in best}
    setpoint = torch.where(better, vertex, local.gather(1, k))[:, 0]

    def row(x: torch.Tensor) -> tuple[float, ...]:
        return tuple(float(v) for v in x)

    return OracleTable(
        variant=variant,
        basis=basis,
        prices=prices,
        bitumen_volume=grades,
        bitumen_mass=row(ore_bitumen_mass(params, torch.tensor(grades, dtype=torch.float64), basis)),
        best_setpoint=row(setpoint),
        objective_best=row(pick["objective"]),
        objective_regulated=row(fine["objective"][:, LOCAL_POINTS]),
        rr_best=row(pick["rr"]),
        rr_regulated=row(fine["rr"][:, LOCAL_POINTS]),
        tailings_density_best=row(pick["tailings_density"]),
        middlings_flow_best=row(pick["middlings_flow"]),
    )


def _plant_number(key: str, value: str) -> float:
    """The value of ``plant.FIELD=VALUE``: a finite number of a numeric PSVParams field."""
    field_name = key[len("plant.") :]
    fields = {f.name: f for f in dataclasses.fields(PSVParams)}
    numeric = sorted(n for n, f in fields.items() if f.type in ("float", float, "int", int) and n != "ore_bitumen_mass")
    if field_name not in numeric:
        raise ValueError(f"{key}: not a number of PSVParams (grades= sets the ore's); allowed: {', '.join(numeric)}")
    try:
        number = float(value)
    except ValueError:
        raise ValueError(f"{key}={value!r}: expected a number") from None
    if not math.isfinite(number):
        raise ValueError(f"{key}={value!r}: expected a finite number")
    return number


def _parse(argv: list[str]) -> dict:
    args = {"variant": "extended", "grades": "0.09,0.11,0.13", "points": "21", "out": "",
            "bitumen_price": str(PSVPrices.bitumen), "treatment_price": str(PSVPrices.froth_treatment),
            "table": "0", "basis": "", "grid": ":".join(f"{x:g}" for x in DEFAULT_GRID)}  # fmt: skip
    given = set()
    plant: dict[str, float] = {}
    for token in argv:
        key, sep, value = token.partition("=")
        if sep and key.startswith("plant."):
            plant[key[len("plant.") :]] = _plant_number(key, value)
            continue
        if not sep or key not in args:
            raise ValueError(
                f"argument {token!r}: expected key=value with key one of {sorted(args)} or plant.FIELD (a number of"
                " PSVParams)"
            )
        args[key] = value
        given.add(key)
    if args["variant"] not in PSV_VARIANTS:
        raise ValueError(f"variant={args['variant']!r}; allowed: {sorted(PSV_VARIANTS)}")
    if args["table"] not in ("0", "1"):
        raise ValueError(f"table={args['table']!r}; allowed: 0 (optimum per grade), 1 (the oracle's table)")
    table = args["table"] == "1"
    basis = args["basis"] or ("env" if table else "params")
    _check_basis(basis)
    try:
        points = int(args["points"])
        prices = PSVPrices(float(args["bitumen_price"]), float(args["treatment_price"]))
    except ValueError as exc:
        raise ValueError(f"points / prices: {exc}") from None
    if points < 3:
        raise ValueError(f"points={points!r} must be >= 3")
    check_size("points", points)
    if args["out"]:
        check_output_path(args["out"])  # before the minutes of work, not after them
    parsed = {
        "variant": args["variant"],
        "points": points,
        "prices": prices,
        "out": args["out"],
        "table": table,
        "basis": basis,
    }
    if plant:
        if table:
            raise ValueError(f"plant.{next(iter(plant))}=...: plant changes are for the per-grade mode (table=0)")
        try:
            psv_variant(args["variant"], **plant)  # PSVParams checks each value
        except (TypeError, ValueError) as exc:
            raise ValueError(f"plant changes {plant}: {exc}") from None
    parsed["plant"] = plant
    if table:
        if "grades" in given:
            raise ValueError(f"grades={args['grades']!r} is for the per-grade mode; table=1 takes grid=LOW:HIGH:N")
        try:
            low_text, high_text, n_text = args["grid"].split(":")
            low, high, n = float(low_text), float(high_text), int(n_text)
        except ValueError:
            raise ValueError(
                f"grid={args['grid']!r}: expected LOW:HIGH:N (multiples of the nominal bitumen volume fraction)"
            ) from None
        if not (0 < low < high and math.isfinite(high) and n >= 2):
            raise ValueError(f"grid={args['grid']!r}: need 0 < LOW < HIGH and an integer N >= 2")
        check_size("grid", n, option="grid N")
        nominal, water = psv_variant(args["variant"]).ore_volume_fractions[:2]
        if high * nominal >= 1.0 - water:
            raise ValueError(
                f"grid={args['grid']!r}: HIGH x the nominal {nominal:.4f} must stay under {1.0 - water:.4f}"
                " (the ore's connate water takes the rest)"
            )
        parsed["grid"] = tuple(torch.linspace(low * nominal, high * nominal, n, dtype=torch.float64).tolist())
        return parsed
    if "grid" in given:
        raise ValueError(f"grid={args['grid']!r} is for table=1")
    try:
        grades = [float(g) for g in args["grades"].split(",") if g.strip()]
    except ValueError:
        raise ValueError(f"grades={args['grades']!r}: expected comma-separated bitumen mass fractions") from None
    if not grades or not all(math.isfinite(g) and 0 < g <= 0.5 for g in grades):
        raise ValueError(f"grades={args['grades']!r}: each must lie in (0, 0.5] (ore bitumen mass fraction)")
    for g in grades:
        psv_variant(args["variant"], ore_bitumen_mass=g)  # PSVParams checks the grade against connate water
    return {**parsed, "grades": grades}


def format_table(result: dict) -> str:
    lines = [
        f"variant={result['variant']} basis={result.get('basis', 'params')}: {result['objective']}",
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


def format_oracle_table(table: OracleTable) -> str:
    """The oracle's table as markdown (one row per grid grade)."""
    nominal = psv_variant(table.variant).ore_volume_fractions[0]
    lines = [
        f"variant={table.variant} basis={table.basis}: {OBJECTIVE}",
        (
            "| ore bitumen (vol) | x nominal | ore bitumen (wt) | best setpoint (m) | objective best ($/h)"
            " | objective at 23.5 m ($/h) | gain | RR best | rho_t best (kg/m^3) |"
        ),
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for k, v in enumerate(table.bitumen_volume):
        best, regulated = table.objective_best[k], table.objective_regulated[k]
        gain = best / regulated - 1 if regulated else float("nan")
        lines.append(
            f"| {v:.4f} | {v / nominal:.3f} | {table.bitumen_mass[k]:.4f} | {table.best_setpoint[k]:.2f} | {best:.1f}"
            f" | {regulated:.1f} | {100 * gain:+.2f} % | {table.rr_best[k]:.4f} | {table.tailings_density_best[k]:.1f} |"
        )
    return "\n".join(lines)


@reporting_bugs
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
        "basis": args["basis"],
    }
    if args["table"]:
        table = oracle_table(args["variant"], prices, args["grid"], args["points"], args["basis"])
        result["table"] = table.to_dict()["rows"]
        print(format_oracle_table(table))
    else:
        result["plant"] = args["plant"]
        from tqdm import tqdm

        grades = tqdm(args["grades"], desc="psv_optimum", unit="grade", delay=3.0, leave=False)  # after a few s
        result["grades"] = [
            optimum(args["variant"], g, prices, args["points"], args["basis"], args["plant"]) for g in grades
        ]
        print(format_table(result))
    elapsed = time.perf_counter() - t0
    result["seconds"] = round(elapsed, 2)
    print(f"({elapsed:.1f} s)")
    if args["out"]:
        path = Path(args["out"])
        atomic_write(path, json.dumps(result, indent=2))  # out= was checked before any work
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
