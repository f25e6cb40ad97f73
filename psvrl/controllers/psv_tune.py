"""Tune the PSV interface PI on training schedules: ``python -m psvrl.controllers.psv_tune``.

The procedure (docs/psv_model.md, "Tuning the interface PI"):

1. Draw training setpoint schedules exactly as training draws them (the env's random
   schedules: moves uniform in ±1.2 m, eq 4.41, mirrored at 18.8 / 28.2 m; random start in the
   range), from training seeds only, with a move every ``period`` hours instead of 400 so that
   a short run holds many moves.
2. Run every candidate (Kp, Ti, beta) of a grid on all of them at once, batched, with the plant,
   the sanding loop and the flow cut exactly as in :func:`psvrl.envs.psv_factory.make_psv_env`
   (one move per hour, 60 one-minute iterations, the move clipped like the agent's action).
3. Keep the candidates whose interface never passes the setpoint it is moving to by more than
   ``tolerance`` thesis m at any minute (an overshoot at the end of the range is an excursion
   outside 18.8-28.2 m), and of those take the one with the least IAE.

The chosen gains are the defaults of :class:`psvrl.controllers.psv_pi.PSVPIGains`; the tests
check them on moves that end exactly at both limits, which the search never saw.

``--plant-floor`` searches the plant-floor layering's PI (``task.low_level_minutes`` < 60, with
or without the analyser's feedforward, ``--minutes``, ``--analyser``, ``--feedforward``) in the
task env itself (:func:`search_plant_floor`: per-copy gains in one batched env, the nominal ore,
the ore noise and mine blocks); its choices are ``PLANT_FLOOR_GAINS`` of
:mod:`psvrl.envs.psv_factory` (docs/psv_model.md, "The plant-floor layering").
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import sys
import time
from pathlib import Path

import torch

from psvrl.controllers.psv_pi import PSVPIController, PSVPIGains, PSVPIState, interface_move
from psvrl.envs.plants.psv import (
    PSVInputs,
    PSVParams,
    PSVState,
    nominal_inputs,
    ore_fractions,
    plant_coefficients,
    step_from_coefficients,
)
from psvrl.envs.plants.psv_disturbances import WhiteNoiseOre

__all__ = ["TRAINING_SEEDS", "main", "search", "simulate", "training_schedules"]

TRAINING_SEEDS = tuple(range(8))  # the tuner's schedules; evaluation seeds (700001, ...) are never used


def training_schedules(params: PSVParams, seeds, hours: int, period: int) -> torch.Tensor:
    """``[len(seeds), hours]`` setpoints (thesis m) drawn by the env's own random schedule."""
    from psvrl.envs.psv import PSVPlantEnv

    rows = []
    for seed in seeds:
        env = PSVPlantEnv(params, episode_hours=hours, setpoint_period_hours=period, initial="random", seed=seed)
        env.reset()
        rows.append(env.schedule.clone())
    return torch.stack(rows).to(torch.float64)


def simulate(
    params: PSVParams,
    schedules: torch.Tensor,
    gains: list[PSVPIGains],
    ore: torch.Tensor | None = None,
    action_scale: float = 0.2,
    density_setpoint: float = 1460.0,
) -> dict[str, torch.Tensor]:
    """Every candidate on every schedule (batch ``[C, S]``), as the env runs the PI policy.

    Args:
        schedules: ``[S, H]`` interface setpoints, thesis m; each copy starts at its first one.
        gains: C candidates (their density-loop fields are used as well).
        ore: ``[S, H, 6]`` ore volume fractions per hour (default: the nominal ore).

    Returns:
        ``[C, S, H]`` tensors: ``level`` (thesis m at the end of each hour), ``level_min``,
        ``level_max`` (any minute), ``setpoint``, ``tailings_density_max``, ``middlings_flow``.
    """
    c_n, (s_n, hours) = len(gains), schedules.shape
    shape = (c_n, s_n)
    f64 = torch.float64
    nominal_state, nominal = nominal_inputs(params)
    f_bar = float(nominal.middlings_flow)
    coeffs = plant_coefficients(params.to_tensordict(shape))
    per_metre = params.thesis_level_per_metre

    def per_candidate(name: str) -> torch.Tensor:
        return torch.tensor([getattr(g, name) for g in gains], dtype=f64).reshape(c_n, 1)

    kp, ti, beta = (per_candidate(n) for n in ("interface_kp", "interface_ti", "interface_setpoint_weight"))
    density_pi = PSVPIController(f_bar, params.tailings_flow, gains[0], dt_hours=1.0)
    setpoint = schedules.expand(c_n, s_n, hours)
    start = (params.froth_thickness + (setpoint[..., 0] - params.thesis_level_nominal) / per_metre) * params.area
    state = PSVState(*(x.expand(*shape, *x.shape).clone() for x in nominal_state))
    state = state._replace(froth_volume=start.clone(), middlings_volume=params.settling_volume - start)
    if ore is None:
        ore = ore_fractions(params, dtype=f64).expand(s_n, hours, 6)
    f_m = torch.full(shape, f_bar, dtype=f64)
    f_t = torch.full(shape, params.tailings_flow, dtype=f64)
    low, high = (1 - gains[0].bound) * f_bar, (1 + gains[0].bound) * f_bar
    feed = params.ore_flow + params.flood_flow
    excess_t = coeffs.species_excess[..., 0, :]

    def thesis(s: PSVState) -> torch.Tensor:
        return params.thesis_level_nominal + (s.froth_volume / params.area - params.froth_thickness) * per_metre

    def tailings_density(s: PSVState) -> torch.Tensor:
        return coeffs.rho_water + (s.tailings * excess_t).sum(-1)

    level, rho = thesis(state), tailings_density(state)
    prev_level, prev_sp = level.clone(), setpoint[..., 0]
    density_error = rho - density_setpoint
    out = {k: [] for k in ("level", "level_min", "level_max", "setpoint", "tailings_density_max", "middlings_flow")}
    started = torch.ones(shape, dtype=torch.bool)
    zero = torch.zeros(shape, dtype=f64)
    for k in range(hours):
        sp = setpoint[..., k]
        move = interface_move(
            kp, ti, beta, level / per_metre, prev_level / per_metre, sp / per_metre, prev_sp / per_metre
        )
        f_m = (f_m + (move / (action_scale * f_bar)).clamp(-1, 1) * action_scale * f_bar).clamp(low, high)
        memory = PSVPIState(zero, zero, density_error, started)
        _, f_t, _ = density_pi(memory, zero, zero, rho, torch.full_like(rho, density_setpoint), f_m, f_t)
        density_error = rho - density_setpoint
        f_t = torch.minimum(f_t, torch.full_like(f_t, feed))  # flows cut to the feed, as the env does
        f_m = torch.minimum(f_m, feed - f_t)
        inputs = PSVInputs(
            f_m, f_t, torch.full(shape, params.ore_flow, dtype=f64), torch.full(shape, params.flood_flow, dtype=f64),
            ore[:, k].expand(*shape, 6),
        )  # fmt: skip
        lo, hi, rho_max = level.clone(), level.clone(), rho.clone()
        for _ in range(60):
            state, _ = step_from_coefficients(state, inputs, coeffs, 60.0)
            now = thesis(state)
            lo, hi = torch.minimum(lo, now), torch.maximum(hi, now)
            rho_max = torch.maximum(rho_max, tailings_density(state))
        prev_level, prev_sp = level, sp
        level, rho = thesis(state), tailings_density(state)
        for name, value in (("level", level), ("level_min", lo), ("level_max", hi), ("setpoint", sp),
                            ("tailings_density_max", rho_max), ("middlings_flow", f_m)):  # fmt: skip
            out[name].append(value)
    return {k: torch.stack(v, dim=-1) for k, v in out.items()}


def training_ore(params: PSVParams, seeds, hours: int, hold: str = "hour", amplitude: float = 0.3) -> torch.Tensor:
    """``[len(seeds), hours, 6]``: the task's ±30 % ore noise (held per ``hold``), from training seeds."""
    if hold == "minute":
        raise ValueError("the tuner applies the ore once per hour: ore_hold 'minute' is not supported here")
    noise = WhiteNoiseOre(params, amplitude, seed=10_007 + int(seeds[0]), hold=hold, batch_shape=(len(seeds),))
    return torch.stack([noise(k, 0)[0] for k in range(hours)], dim=1)


def overshoot(run: dict[str, torch.Tensor]) -> torch.Tensor:
    """``[C]``: the furthest any minute passed the setpoint being approached (thesis m, >= 0).

    The direction is that of the last setpoint change; hours before the first change count
    neither way.
    """
    sp = run["setpoint"]
    change = torch.zeros_like(sp)
    change[..., 1:] = sp[..., 1:] - sp[..., :-1]
    direction = torch.sign(change)
    # carry the last non-zero direction forward
    idx = torch.where(direction != 0, torch.arange(sp.shape[-1]).expand_as(sp), torch.zeros_like(sp, dtype=torch.long))
    last = idx.cummax(-1).values
    direction = torch.gather(direction, -1, last)
    past = torch.where(direction > 0, run["level_max"] - sp, torch.where(direction < 0, sp - run["level_min"], 0.0))
    return past.clamp_min(0.0).amax(dim=(-2, -1))


def search(
    params: PSVParams,
    kps,
    tis,
    betas,
    seeds=TRAINING_SEEDS,
    hours: int = 96,
    period: int = 12,
    tolerance: float = 1e-4,
    gain_margin: float = 1.25,
    ore_hold: str | None = "hour",
) -> dict:
    """Grid search (steps 2-3 of the module's procedure); returns every candidate and the choice.

    The objective is the IAE per schedule with the nominal ore plus the IAE on the same
    schedules under the task's ±30 % ore noise held per ``ore_hold`` (``None``: setpoint moves
    only): a loop that cancels one hour's grade at once amplifies the next, independent one.
    A candidate is feasible if it does not overshoot (beyond ``tolerance`` thesis m) with its
    Kp, nor with Kp divided or multiplied by ``gain_margin``: the loop gain is Kp times the
    plant's 3600/A, so this keeps the choice off the edge of the feasible region (a 25 % error
    in the integrator gain, or in the froth area a flow moves, still does not overshoot).
    """
    schedules = training_schedules(params, seeds, hours, period)
    factors = (1.0, 1.0 / gain_margin, gain_margin)
    triples = list(itertools.product(kps, tis, betas))
    grid = [
        dataclasses.replace(PSVPIGains(), interface_kp=kp * f, interface_ti=ti, interface_setpoint_weight=b)
        for f in factors
        for kp, ti, b in triples
    ]
    s_n = schedules.shape[0]
    nominal = ore_fractions(params, dtype=torch.float64).expand(s_n, hours, 6)
    ores = [nominal] if ore_hold is None else [nominal, training_ore(params, seeds, hours, ore_hold)]
    run = simulate(params, schedules.repeat(len(ores), 1), grid, ore=torch.cat(ores))
    error = (run["level"] - run["setpoint"]).abs().sum(-1)  # [C, S x ores], thesis m h
    iae_moves = error[:, :s_n].mean(-1).reshape(len(factors), -1)
    iae_ore = error[:, s_n:].mean(-1).reshape(len(factors), -1) if ore_hold is not None else torch.zeros_like(iae_moves)
    clean = {k: v[:, :s_n] for k, v in run.items()}  # overshoot is a property of the setpoint response
    over = overshoot(clean).reshape(len(factors), -1)
    rows = [
        {
            "kp": kp, "ti": ti, "beta": b, "iae": float(iae_moves[0, i] + iae_ore[0, i]),
            "iae_moves": float(iae_moves[0, i]), "iae_ore": float(iae_ore[0, i]),
            "overshoot": float(over[0, i]), "overshoot_gain_margin": float(over[1:, i].max()),
        }
        for i, (kp, ti, b) in enumerate(triples)
    ]  # fmt: skip
    feasible = [r for r in rows if max(r["overshoot"], r["overshoot_gain_margin"]) <= tolerance]
    best = min(feasible, key=lambda r: r["iae"]) if feasible else None
    return {
        "seeds": list(seeds), "hours": hours, "period": period, "tolerance": tolerance,
        "gain_margin": gain_margin, "ore_hold": ore_hold, "candidates": rows, "best": best,
    }  # fmt: skip


class _SharedOre:
    """An ore generator of ``S`` copies, repeated for ``C`` candidates (copy ``c S + j`` sees copy
    ``j``'s ore): every candidate of the plant-floor search meets the same ore on a schedule."""

    def __init__(self, ore, candidates: int) -> None:
        self.ore, self.candidates = ore, int(candidates)

    def __call__(self, period: int, minute: int):
        fractions, extra = self.ore(period, minute)
        return fractions.repeat(self.candidates, *([1] * (fractions.dim() - 1))), extra


def plant_floor_run(
    task: dict, gains: list[tuple[float, float, float, float]], schedules: torch.Tensor, ore: str, seed: int
):
    """Every candidate ``(kp, ti, beta, feedforward)`` on every schedule ``[S, H]`` in the task env
    (``task.low_level_minutes``, the analyser where ``task.ore_analyser`` has one), all in one
    batched env: the env's own PI (:class:`PSVInterfaceExpert`) with per-copy gains, its own
    sanding loop and flow cut. ``ore``: ``constant``, ``noise`` or ``blocks`` (the task's
    ``ore_noise`` and ``ore_hold``; the same draws for every candidate, from ``seed``).

    Returns ``[C, S, T]`` tensors over the control steps: ``level`` (thesis m at the step's
    end), ``level_min``, ``level_max`` (any minute), ``setpoint``, ``tailings_density_max``.
    """
    from types import SimpleNamespace

    from psvrl.controllers.psv_pi import PSVInterfacePIPolicy
    from psvrl.envs.plants.psv_disturbances import BlockOre
    from psvrl.envs.psv_factory import make_psv_env, psv_expert

    c_n, (s_n, hours) = len(gains), schedules.shape
    n = c_n * s_n
    first = {"pi_kp": gains[0][0], "pi_ti": gains[0][1]}  # the env's own PI, its gains replaced per copy below
    env = make_psv_env(
        {**task, **first, "episode_hours": hours, "ore": "constant", "setpoints": "constant"}, num_envs=n, seed=seed
    )
    base = env.base_env
    base._fixed_schedule = schedules.to(base.dtype_).repeat(c_n, 1)
    if ore != "constant":
        params, amplitude = base.plant, float(task.get("ore_noise", 0.3))
        source = (
            WhiteNoiseOre(params, amplitude, seed=10_007 + seed, hold=task.get("ore_hold", "hour"), batch_shape=(s_n,))
            if ore == "noise"
            else BlockOre(params, amplitude, seed=10_007 + seed, batch_shape=(s_n,))
        )
        base._noise = _SharedOre(source, c_n)
    expert = psv_expert(env)

    def column(i: int) -> torch.Tensor:
        return torch.tensor([g[i] for g in gains], dtype=base.dtype_).repeat_interleave(s_n).reshape(n, 1)

    expert.gains = SimpleNamespace(
        interface_kp=column(0), interface_ti=column(1), interface_setpoint_weight=column(2),
        interface_feedforward=column(3),
    )  # fmt: skip
    r = env.rollout(base.episode_steps, PSVInterfacePIPolicy(), break_when_any_done=False)
    m = r["next", "measurement"]

    def shaped(x: torch.Tensor) -> torch.Tensor:
        return x[..., 0].double().reshape(c_n, s_n, -1)

    return {
        "level": shaped(m["interface"]),
        "level_min": shaped(m["interface_min"]),
        "level_max": shaped(m["interface_max"]),
        "setpoint": shaped(r["setpoint", "interface"]),
        "tailings_density_max": shaped(m["tailings_density_max"]),
    }


def search_plant_floor(
    task: dict,
    kps,
    tis,
    feedforwards,
    betas=(0.5,),
    seeds=TRAINING_SEEDS[:4],
    hours: int = 96,
    period: int = 12,
    tolerance: float = 1e-4,
    gain_margin: float = 1.25,
    limits: tuple[float, float] = (18.8, 28.2),
) -> dict:
    """The plant-floor layering's PI (``task.low_level_minutes`` < 60), searched like :func:`search`
    but in the task env itself (its period, its analyser). Objective: the IAE per schedule
    (m h) over setpoint moves with the nominal ore, plus the same schedules under the task's
    ore noise and under mine blocks (both ``task.ore_noise``), training seeds only. Feasible: no
    overshoot of a move beyond ``tolerance`` with Kp, Kp / ``gain_margin`` and Kp x it (the
    setpoint response: nominal ore, a noiseless analyser). Reported beside: how far the ore
    moved the interface from where the same loop put it on the same schedule under the nominal
    ore (``ore_effect_*``, m, any minute's extremes of a step): the margin that a setpoint range
    inside the interface's range needs; and how far any minute left ``limits`` (``outside_*``,
    m) on these schedules (docs/psv_model.md, "The plant-floor layering")."""
    params = PSVParams()
    schedules = training_schedules(params, seeds, hours, period)
    dt = int(task.get("low_level_minutes", 60)) / 60
    triples = list(itertools.product(kps, tis, betas, feedforwards))
    factors = (1.0, 1.0 / gain_margin, gain_margin)
    quiet = {**task, "analyser_noise": 0.0}
    moves = plant_floor_run(
        quiet, [(kp * f, ti, b, ff) for f in factors for kp, ti, b, ff in triples], schedules, "constant", seeds[0]
    )
    over = overshoot(moves).reshape(len(factors), -1)
    clean = {k: v[: len(triples)] for k, v in moves.items()}  # the candidates' own Kp
    iae_moves = ((moves["level"] - moves["setpoint"]).abs().sum(-1) * dt).mean(-1).reshape(len(factors), -1)[0]
    rows = [
        {"kp": kp, "ti": ti, "beta": b, "feedforward": ff, "iae_moves": float(iae_moves[i]),
         "overshoot": float(over[0, i]), "overshoot_gain_margin": float(over[1:, i].max())}
        for i, (kp, ti, b, ff) in enumerate(triples)
    ]  # fmt: skip
    low, high = limits
    for ore in ("noise", "blocks"):
        run = plant_floor_run(task, list(triples), schedules, ore, seeds[0])
        iae = ((run["level"] - run["setpoint"]).abs().sum(-1) * dt).mean(-1)
        outside = ((low - run["level_min"]).clamp_min(0) + (run["level_max"] - high).clamp_min(0)).amax(dim=(-2, -1))
        effect = torch.maximum(
            (run["level_max"] - clean["level_max"]).abs(), (run["level_min"] - clean["level_min"]).abs()
        ).amax(dim=(-2, -1))
        for i, row in enumerate(rows):
            row[f"iae_{ore}"], row[f"outside_{ore}"], row[f"ore_effect_{ore}"] = (
                float(iae[i]),
                float(outside[i]),
                float(effect[i]),
            )
    for row in rows:
        row["iae"] = row["iae_moves"] + row["iae_noise"] + row["iae_blocks"]
        row["feasible"] = max(row["overshoot"], row["overshoot_gain_margin"]) <= tolerance
    feasible = [r for r in rows if r["feasible"]]
    best = min(feasible, key=lambda r: r["iae"]) if feasible else None
    without = [r for r in feasible if r["feedforward"] == 0]
    return {
        "task": {k: task[k] for k in ("low_level_minutes", "ore_analyser", "analyser_noise", "analyser_delay_minutes",
                                      "ore_noise", "ore_hold") if k in task},
        "seeds": list(seeds), "hours": hours, "period": period, "tolerance": tolerance, "gain_margin": gain_margin,
        "candidates": rows, "best": best, "best_without_feedforward": min(without, key=lambda r: r["iae"]) if without else None,
    }  # fmt: skip


def _write_json(out: str, result: dict) -> None:
    """``result`` as JSON at ``out``, atomically (a temporary file beside it, then renamed)."""
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, path)


def _floats(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers") from None
    if not values:
        raise argparse.ArgumentTypeError("an empty list")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m psvrl.controllers.psv_tune", description=__doc__.split("\n")[0])
    parser.add_argument("--kp", type=_floats, default=[0.06, 0.08, 0.1, 0.12, 0.14, 0.16], help="(m^3/s) per model m")
    parser.add_argument("--ti", type=_floats, default=[1.0, 1.5, 2.0, 2.5, 3.0, 4.0], help="hours")
    parser.add_argument("--beta", type=_floats, default=[0.0, 0.25, 0.5, 1.0], help="setpoint weights in [0, 1]")
    parser.add_argument("--hours", type=int, default=96)
    parser.add_argument("--period", type=int, default=12, help="hours between setpoint moves")
    parser.add_argument("--tolerance", type=float, default=1e-4, help="allowed overshoot, thesis m")
    parser.add_argument("--gain-margin", type=float, default=1.25, help="Kp is also tried x and ÷ this")
    parser.add_argument(
        "--ore-hold", default="hour", choices=["hour", "2h", "none"], help="training ore noise in the objective"
    )
    parser.add_argument("--rows", type=int, default=20, help="print the best this many candidates")
    parser.add_argument(
        "--plant-floor", action="store_true",
        help="search the plant-floor layering's PI in the task env (--minutes, --analyser, --feedforward)",
    )  # fmt: skip
    parser.add_argument(
        "--minutes", type=int, default=5, help="--plant-floor: the loop's period (task.low_level_minutes)"
    )
    parser.add_argument("--analyser", default="nir", choices=["nir", "none"], help="--plant-floor: task.ore_analyser")
    parser.add_argument(
        "--feedforward", type=_floats, default=[0.0, -0.25, -0.5, -0.75, -1.0],
        help="--plant-floor: feedforward gains, (m^3/s) per unit of bitumen volume fraction",
    )  # fmt: skip
    parser.add_argument("--out", default="", help="write the search as JSON here (atomically)")
    args = parser.parse_args(argv)
    try:
        for b in args.beta:
            PSVPIGains(interface_setpoint_weight=b)
        for kp, ti in itertools.product(args.kp, args.ti):
            PSVPIGains(interface_kp=kp, interface_ti=ti)
        if not (args.tolerance >= 0 and args.gain_margin >= 1):
            raise ValueError(f"--tolerance={args.tolerance} must be >= 0 and --gain-margin={args.gain_margin} >= 1")
        if args.hours < 2 * args.period or args.period < 1:
            raise ValueError(f"--hours={args.hours} must hold at least two moves of --period={args.period} (>= 1)")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    if args.plant_floor:
        return _plant_floor_main(args, t0)
    result = search(
        PSVParams(), args.kp, args.ti, args.beta, hours=args.hours, period=args.period,
        tolerance=args.tolerance, gain_margin=args.gain_margin,
        ore_hold=None if args.ore_hold == "none" else args.ore_hold,
    )  # fmt: skip
    print(
        "| Kp ((m^3/s)/m) | Ti (h) | beta | IAE per schedule (m h) | of which moves | of which ore noise"
        " | overshoot (m) | overshoot, Kp x/÷ margin (m) |\n|---:|---:|---:|---:|---:|---:|---:|---:|"
    )
    for r in sorted(result["candidates"], key=lambda r: r["iae"])[: args.rows]:
        print(
            f"| {r['kp']:g} | {r['ti']:g} | {r['beta']:g} | {r['iae']:.2f} | {r['iae_moves']:.2f} | {r['iae_ore']:.2f}"
            f" | {r['overshoot']:.3f}"
            f" | {r['overshoot_gain_margin']:.3f} |"
        )
    print(
        f"\nbest (no overshoot beyond {result['tolerance']} m, also with Kp x/÷ {result['gain_margin']}):"
        f" {result['best']}  ({time.perf_counter() - t0:.0f} s)"
    )
    if args.out:
        _write_json(args.out, result)
    return 0 if result["best"] is not None else 1


def _plant_floor_main(args, t0: float) -> int:
    from psvrl.envs.psv import CONTROL_MINUTES

    if args.minutes not in CONTROL_MINUTES:
        print(f"error: --minutes={args.minutes} is not allowed; allowed: {list(CONTROL_MINUTES)}", file=sys.stderr)
        return 2
    task = {"low_level_minutes": args.minutes, "ore_analyser": args.analyser}
    feedforwards = args.feedforward if args.analyser == "nir" else [0.0]
    result = search_plant_floor(
        task, args.kp, args.ti, feedforwards, betas=args.beta, hours=args.hours, period=args.period,
        tolerance=args.tolerance, gain_margin=args.gain_margin,
    )  # fmt: skip
    print(
        "| Kp ((m^3/s)/m) | Ti (h) | beta | K_ff | IAE per schedule (m h) | moves | ore noise | mine blocks"
        " | overshoot (m) | overshoot, Kp x/÷ margin (m) | ore's effect, noise / blocks (m) |"
        "\n|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    )
    for r in sorted(result["candidates"], key=lambda r: r["iae"])[: args.rows]:
        print(
            f"| {r['kp']:g} | {r['ti']:g} | {r['beta']:g} | {r['feedforward']:g} | {r['iae']:.2f} | {r['iae_moves']:.2f}"
            f" | {r['iae_noise']:.2f} | {r['iae_blocks']:.2f} | {r['overshoot']:.3f} | {r['overshoot_gain_margin']:.3f}"
            f" | {r['ore_effect_noise']:.2f} / {r['ore_effect_blocks']:.2f} |"
        )
    print(f"\nbest: {result['best']}\nbest without feedforward: {result['best_without_feedforward']}")
    print(f"({time.perf_counter() - t0:.0f} s)")
    if args.out:
        _write_json(args.out, result)
    return 0 if result["best"] is not None else 1


if __name__ == "__main__":
    sys.exit(main())
