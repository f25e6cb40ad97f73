"""Tune the decentralised PI of :mod:`psvrl.controllers.pi` by grid search.

``python -m psvrl.controllers.tune`` (``--task qt_servo``, the default) evaluates every gain combination on the same set of
random training schedules (seeded, never the README's standard schedule nor the held-out
evaluation schedules), all in one batched rollout, and prints the gains with the lowest
sum of the two levels' MSE among those that keep the task's budget there: no step with a tank
at its brim (``qt_servo``'s ``overflow`` cost, budget 0; docs/design.md "Costs and budgets").

``--task NAME`` tunes another task's baseline PI by that task's procedure (:data:`TUNERS`):
``psv_interface`` runs :mod:`psvrl.controllers.psv_tune` with the remaining arguments (e.g.
``--task psv_interface --plant-floor --minutes 5``); a task whose PI is set by a rule rather than
a search (``cstr_servo``: Skogestad's SIMC rules from the plant's step response) prints its
gains and says so.
"""

from __future__ import annotations

import argparse
import itertools

import torch

from psvrl.controllers.pi import PIGains, PIPolicy
from psvrl.envs.qt_factory import make_qt_env, plant_params
from psvrl.envs.schedules import ReachableRegion, random_schedules
from psvrl.tasks.qt_servo_schema import QTTaskConfig

__all__ = ["evaluate_gains", "tune_pi"]


@torch.no_grad()
def evaluate_gains(
    task: QTTaskConfig, gains: list[PIGains], schedules: torch.Tensor, overflow: bool = False
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """MSE ``[len(gains), 2]`` of each gain set, averaged over ``schedules [K, steps, 2]``; with
    ``overflow``, also each set's hours per schedule with a tank at its brim ``[len(gains)]``
    (the ``overflow`` cost of :data:`psvrl.tasks.qt_servo.QT_COSTS`, counted as the env does)."""
    from psvrl.envs.qt_factory import QT_BRIM_TOLERANCE

    g, k = len(gains), schedules.shape[0]
    env = make_qt_env(task, num_envs=g * k, setpoints="standard")
    base = env.base_env
    base._fixed_schedule = schedules.repeat(g, 1, 1).to(base.device)
    policy = PIPolicy(gains[0], dt=base.dt, dv_max=base.dv_max)
    policy.kp = torch.tensor([[x.kp1, x.kp2] for x in gains]).repeat_interleave(k, 0)
    policy.ki = torch.tensor([[x.kp1 * base.dt / x.ti1, x.kp2 * base.dt / x.ti2] for x in gains]).repeat_interleave(
        k, 0
    )
    policy.crossed = torch.tensor([[x.crossed] for x in gains]).repeat_interleave(k, 0)
    td = base.reset()
    previous = td["setpoint", "h"] - td["measurement", "h"][..., :2]
    sq = torch.zeros(g * k, 2)
    at_brim = torch.zeros(g * k)
    brim = plant_params(task).tank_height - QT_BRIM_TOLERANCE
    for _ in range(base.episode_steps):
        td.set(("controller", "error"), previous)
        policy(td)
        previous = td["next", "controller", "error"]
        del td["next"]
        out = base._step(td)
        sq += (td["setpoint", "h"] - out["plant", "h"][..., :2]) ** 2
        at_brim += (out["plant", "h"] >= brim).any(-1).float()
        td = out.exclude("reward", "done", "terminated")
    mse = (sq / base.episode_steps).reshape(g, k, 2).mean(1)
    if not overflow:
        return mse
    return mse, (at_brim * base.dt / 3600.0).reshape(g, k).mean(1)


def tune_pi(task: QTTaskConfig | None = None, n_schedules: int = 8, seed: int = 12345) -> tuple[PIGains, torch.Tensor]:
    """Grid-search Kp and Ti of both loops; returns the best gains and their MSE ``[2]``: the
    lowest summed MSE among the gain sets that never fill a tank to its brim on the training
    schedules (comparisons at equal violations), of all of them where every set does."""
    task = task or QTTaskConfig()
    params = plant_params(task)
    gen = torch.Generator().manual_seed(seed)
    schedules = random_schedules(
        n_schedules, task.episode_steps, params.to_tensordict((n_schedules,)), ReachableRegion(), gen
    )
    crossed = not params.minimum_phase
    kps = [0.05, 0.1, 0.2, 0.3, 0.5, 0.8, 1.2, 2.0, 3.0, 5.0]
    tis = [15.0, 20.0, 30.0, 45.0, 60.0, 80.0, 100.0, 150.0, 250.0, 400.0]
    loop = list(itertools.product(kps, tis))
    grid = [PIGains(a, b, c, d, crossed) for (a, b), (c, d) in itertools.product(loop, loop)]
    parts = [evaluate_gains(task, grid[i : i + 300], schedules, overflow=True) for i in range(0, len(grid), 300)]
    mse = torch.cat([m for m, _ in parts])
    spills = torch.cat([o for _, o in parts])
    kept = spills <= 0.0  # the overflow budget is 0
    score = mse.sum(-1).masked_fill(~kept, float("inf")) if bool(kept.any()) else mse.sum(-1)
    best = int(score.argmin())
    return grid[best], mse[best]


def _cstr_rule(argv: list[str]) -> int:
    """The CSTR's PI: SIMC gains from the plant's step response (no search to run)."""
    import dataclasses

    from psvrl.tasks import get_task
    from psvrl.tasks.cstr_servo import simc_gains

    if argv:
        raise SystemExit(f"error: --task cstr_servo takes no further arguments, got {argv}")
    spec = get_task("cstr_servo")
    base = spec.make_env(dataclasses.asdict(spec.schema()), num_envs=0, seed=0).base_env  # what policy=pi builds
    kc, ti = simc_gains(base.plant, dt=base.dt)
    print(f"cstr_servo: the PI follows Skogestad's SIMC rules from the plant's step response (no search): "
          f"Kc={kc:.3f} K L/mol, Ti={ti:.1f} s (psvrl.tasks.cstr_servo.simc_gains)")  # fmt: skip
    return 0


def _is_declared(name: str) -> bool:
    from psvrl.tasks import TASKS
    from psvrl.tasks.servo import declared

    if name not in TASKS:
        return False
    try:
        declared(name)
    except ValueError:
        return False
    return True


def _psv_interface(argv: list[str]) -> int:
    from psvrl.controllers.psv_tune import main as psv_main

    return psv_main(argv)


def _declared_servo(name: str, argv: list[str]) -> int:
    """A declared servo task's PI (psvrl.tasks.servo.tune_loops): its loops' Kp and Ti on a grid around the declared ones."""
    import json

    from psvrl.files import atomic_write, check_output_path
    from psvrl.tasks.servo import TUNE_SEED, tune_loops

    parser = argparse.ArgumentParser(prog=f"python -m psvrl.controllers.tune --task {name}")
    parser.add_argument("--schedules", type=int, default=4, help="random training schedules per gain set")
    parser.add_argument("--seed", type=int, default=TUNE_SEED)
    parser.add_argument("--json", default="", help="write the result here (atomically)")
    args = parser.parse_args(argv)
    if args.schedules < 1:
        parser.error(f"--schedules {args.schedules}: allowed is an integer >= 1")
    if args.json:
        check_output_path(args.json, what="--json")
    result = tune_loops(name, schedules=args.schedules, seed=args.seed)
    print(f"{name}: {result['candidates']} (Kp, Ti) per loop and round, {result['rounds']} rounds, "
          f"{args.schedules} training schedules (seed {args.seed}); score: sum of MSE / error_scale^2")  # fmt: skip
    print("| gains | loop | Kp | Ti [s] | score | " + " | ".join(f"{k} MSE" for k in result["best"]["mse"]) + " |")
    print("|---|---|---|---|---|" + "---|" * len(result["best"]["mse"]))
    for label in ("declared", "best"):
        row = result[label]
        for i, g in enumerate(row["gains"]):
            blank = " |" * len(row["mse"])
            tail = f" {row['score']:.4g} | " + " | ".join(f"{v:.4g}" for v in row["mse"].values()) if i == 0 else blank
            print(
                f"| {label if i == 0 else ''} | {g['output']}<-{g['input']} | {g['kp']:.4g} | {g['ti']:.4g} |{tail} |"
            )
    if args.json:
        atomic_write(args.json, json.dumps(result, indent=2))
    return 0


# task -> its tuning procedure (the remaining command-line arguments go to it); a declared servo
# task (psvrl.tasks.servo) is tuned by the generic grid search of its loops
TUNERS = {"psv_interface": _psv_interface, "cstr_servo": _cstr_rule}


def main(argv: list[str] | None = None) -> int:
    first = argparse.ArgumentParser(add_help=False)  # --task first: another task's tuner takes the rest, --help too
    first.add_argument("--task", default="qt_servo")
    chosen, rest = first.parse_known_args(argv)
    if chosen.task in TUNERS:
        return TUNERS[chosen.task](rest)
    if chosen.task != "qt_servo" and _is_declared(chosen.task):
        return _declared_servo(chosen.task, rest)
    parser = argparse.ArgumentParser(prog="python -m psvrl.controllers.tune", description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="qt_servo", help=f"qt_servo (default), {', '.join(sorted(TUNERS))}")
    parser.add_argument("--schedules", type=int, default=8)
    parser.add_argument("--seed", type=int, default=12345)
    args = parser.parse_args(argv)
    if args.task != "qt_servo":
        from psvrl.tasks import TASKS

        known = "a registered task without a tuning procedure" if args.task in TASKS else "not a registered task"
        parser.error(
            f"--task {args.task!r} is {known}; allowed: {['qt_servo', *sorted(TUNERS)]} or a declared servo task"
        )
    torch.manual_seed(0)
    gains, mse = tune_pi(n_schedules=args.schedules, seed=args.seed)
    print(f"best gains: {gains}")
    print(f"training-schedule MSE: h1 {float(mse[0]):.4f} cm^2, h2 {float(mse[1]):.4f} cm^2")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
