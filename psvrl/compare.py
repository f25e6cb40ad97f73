"""``python -m psvrl.compare``: policies side by side on the standard and held-out schedules.

Prints the Markdown table the README quotes: level MSE, IAE and VC (Tables 3.3-3.4) of each
policy on the standard schedule and averaged over ``--heldout`` random schedules from the
held-out seed (never used in training or checkpoint selection), beside the thesis's numbers.

With ``mpc`` among the policies (the nonlinear MPC of :mod:`psvrl.controllers.mpc`, no
setpoint preview unless ``--mpc preview=true``), a third table sets every policy's MSE beside
the MPC's on the same schedules and gives the share of the PI -> MPC gap each closes,
``(MSE_PI - MSE) / (MSE_PI - MSE_MPC)`` per tank and for the sum of both. ``--shift`` (default
``gamma1=0.40,gamma2=0.30``, the valve ratios of Table 3.1 moved by +-0.05) adds a
process-shift set: the held-out schedules again, on a plant whose parameters the policies
were not given (the MPC's model and the PI's gains keep ``task.plant``), and each policy's
loss against the nominal held-out set.

Example:
    python -m psvrl.compare --policies pretrained pi mpc --heldout 16 --json compare.json
    python -m psvrl.compare --policies pi mpc --mpc estimator=offset_free --shift gamma1=0.30,gamma2=0.40
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from psvrl.experiment import HELDOUT_SEED, evaluate_policy
from psvrl.files import atomic_write, check_output_path
from psvrl.policies import checkpoint_task_overrides, make_policy
from psvrl.tasks import get_task
from psvrl.tasks.qt_servo import LEVELS, THESIS_TRACKING, transient_split
from psvrl.tasks.qt_servo_schema import QTTaskConfig

# The quadruple tank's facts are its task's (psvrl.tasks.qt_servo); this command compares
# policies of that task only (Tables 3.3-3.4).
THESIS = THESIS_TRACKING


DEFAULT_SHIFT = {"gamma1": 0.40, "gamma2": 0.30}  # Table 3.1's 0.35, 0.35 moved by +-0.05


def compare(
    policies: list[str],
    heldout: int,
    task: dict | None = None,
    window: int = 150,
    mpc: dict | None = None,
    shift: dict | None = None,
) -> dict:
    """Metrics of each policy on the standard schedule and on ``heldout`` random ones.

    Each set's metrics also carry ``"split"``: the level MSE within ``window`` steps of a
    setpoint change and outside them (:func:`psvrl.tasks.qt_servo.transient_split`). ``mpc`` holds
    the options of the ``mpc`` policy; its sets carry the solver counts under ``"mpc"``.
    With ``shift`` (plant parameters, e.g. :data:`DEFAULT_SHIFT`), a set ``"shift"``: the
    same held-out schedules on the shifted plant, the policies built for ``task.plant``.
    """
    results = {}
    if task is not None and task.get("name") != QTTaskConfig.name:
        raise ValueError(f"psvrl.compare compares quadruple-tank policies; task {task.get('name')!r} is not {QTTaskConfig.name!r}")
    for spec in policies:
        t = dict(task or vars(QTTaskConfig()))
        t["plant"] = dict(vars(t["plant"])) if not isinstance(t["plant"], dict) else t["plant"]
        t.update(checkpoint_task_overrides(spec, t["name"]))
        make_env = get_task(t["name"]).make_env
        sets = [
            ("standard", t, {"num_envs": 0, "setpoints": "standard"}),
            ("heldout", t, {"num_envs": heldout, "setpoints": "random"}),
        ]
        if shift:
            sets.append(("shift", {**t, "plant": {**t["plant"], **shift}}, {"num_envs": heldout, "setpoints": "random"}))
        row = {}
        for label, env_task, kwargs in sets:
            env = make_env(env_task, seed=HELDOUT_SEED, **kwargs)
            if label == "shift":
                # the nominal held-out schedules (the shifted plant would draw others: the
                # draws keep only setpoints its steady state can reach)
                env.base_env._fixed_schedule = _heldout_schedules(make_env, t, heldout)
            env, policy, info = make_policy(spec, t, env, mpc=mpc)
            metrics, rollout = evaluate_policy(env, policy)
            row[label] = {**metrics, "split": transient_split(rollout, window)}
            if "mpc" in info:
                row[label]["mpc"] = dict(info["mpc"])
        results[spec] = row
    return results


def _heldout_schedules(make_env, task: dict, heldout: int) -> torch.Tensor:
    env = make_env(task, num_envs=heldout, seed=HELDOUT_SEED, setpoints="random")
    env.reset()
    return env.base_env.schedule.clone()


def gap_to_oracle(results: dict, oracle: str = "mpc", baseline: str = "pi") -> dict:
    """Each policy's MSE beside the oracle's and the share of the baseline -> oracle gap it closes.

    ``{spec: {set: {"h1", "h2", "sum": {"mse", "oracle_mse", "ratio", "gap_closed"}}}}``, with
    ``ratio = MSE / MSE_oracle`` and ``gap_closed = (MSE_baseline - MSE) / (MSE_baseline - MSE_oracle)``
    (1: as good as the oracle, 0: as the baseline; ``None`` where the oracle is not better than
    the baseline, so there is no gap to close). Empty without both rows in ``results``.
    """
    if oracle not in results or baseline not in results:
        return {}
    out: dict = {}
    for spec, row in results.items():
        out[spec] = {}
        for label, metrics in row.items():
            if label not in results[oracle] or label not in results[baseline]:
                continue
            entry = {}
            for part in (*LEVELS, "sum"):
                def mse(m: dict) -> float:
                    return sum(m[level]["mse"] for level in LEVELS) if part == "sum" else m[part]["mse"]

                own, best, base = mse(metrics), mse(results[oracle][label]), mse(results[baseline][label])
                gap = base - best
                entry[part] = {
                    "mse": own,
                    "oracle_mse": best,
                    "ratio": own / best if best > 0 else None,
                    "gap_closed": (base - own) / gap if gap > 0 else None,
                }
            out[spec][label] = entry
    return out


def gap_markdown(results: dict, heldout: int, oracle: str = "mpc") -> str:
    """The third table: MSE beside the oracle's, the gap closed, and the loss under the shift."""
    gaps = gap_to_oracle(results, oracle)
    if not gaps:
        return ""
    names = {"standard": "standard", "heldout": f"{heldout} held-out (mean)", "shift": f"{heldout} held-out, shifted plant"}

    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.0f} %"

    lines = [
        "| policy | schedule | h1 MSE [cm²] | h2 MSE [cm²] | sum | sum / MPC's | gap closed h1 | gap closed h2 | "
        "gap closed, sum | loss against nominal (sum) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for spec, row in gaps.items():
        for label, e in row.items():
            loss = "-"
            if label == "shift" and "heldout" in row:
                nominal = row["heldout"]["sum"]["mse"]
                loss = f"{100 * (e['sum']['mse'] - nominal) / nominal:+.0f} %"
            ratio = e["sum"]["ratio"]
            lines.append(
                f"| {spec} | {names.get(label, label)} | {e['h1']['mse']:.4f} | {e['h2']['mse']:.4f} | "
                f"{e['sum']['mse']:.4f} | {'-' if ratio is None else f'{ratio:.2f}'} | {pct(e['h1']['gap_closed'])} | "
                f"{pct(e['h2']['gap_closed'])} | {pct(e['sum']['gap_closed'])} | {loss} |"
            )
    lines.append(
        "\nGap closed: (MSE_PI - MSE) / (MSE_PI - MSE_MPC) on the same schedules (100 %: the MPC's, 0 %: "
        "the PI's; - where the MPC is not better than the PI). The MPC sees no setpoint preview."
    )
    return "\n".join(lines)


def to_markdown(results: dict, heldout: int) -> str:
    lines = [
        "| policy | schedule | h1 MSE [cm²] | h2 MSE [cm²] | h1 IAE | h2 IAE | VC (h1↔v2) | VC (h2↔v1) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for spec, row in results.items():
        for label in ("standard", "heldout", "shift"):
            if label not in row:
                continue
            m = row[label]
            name = {"standard": "standard", "heldout": f"{heldout} held-out (mean)"}.get(label, f"{heldout} held-out, shifted plant")
            lines.append(
                f"| {spec} | {name} | {m['h1']['mse']:.4f} | {m['h2']['mse']:.4f} | {m['h1']['iae']:.0f} | "
                f"{m['h2']['iae']:.0f} | {m['h1']['vc']:.3f} | {m['h2']['vc']:.3f} |"
            )
    t = THESIS
    lines.append(
        f"| thesis A3C, 1 worker (Tables 3.3-3.4) | the thesis's own | {t['h1']['mse']:.4f} | {t['h2']['mse']:.4f} | "
        f"{t['h1']['iae']:.0f} | {t['h2']['iae']:.0f} | {t['h1']['vc']:.3f} | {t['h2']['vc']:.3f} |"
    )
    return "\n".join(lines)


def split_markdown(results: dict, heldout: int, window: int) -> str:
    """Where the MSE comes from: within ``window`` steps of a setpoint change, and the rest."""
    minutes = window * 5 / 60
    lines = [
        f"| policy | schedule | h1 MSE, {window} steps after a change [cm²] | h2 MSE, after a change | "
        "h1 MSE, the rest | h2 MSE, the rest |",
        "|---|---|---|---|---|---|",
    ]
    for spec, row in results.items():
        for label in ("standard", "heldout"):
            m = row[label]["split"]
            name = "standard" if label == "standard" else f"{heldout} held-out (mean)"
            lines.append(
                f"| {spec} | {name} | {m['h1']['transient']:.4f} | {m['h2']['transient']:.4f} | "
                f"{m['h1']['steady']:.2e} | {m['h2']['steady']:.2e} |"
            )
    lines.append(f"\n({window} steps = {minutes:.1f} min of 5 s samples.)")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", nargs="+", default=["pretrained", "pi"], help="pretrained | pi | PATH ...")
    parser.add_argument("--heldout", type=int, default=16, help="number of held-out random schedules")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here (atomically)")
    parser.add_argument(
        "--window", type=int, default=150, help="steps after a setpoint change counted as transient (second table)"
    )
    parser.add_argument("--mpc", nargs="*", default=[], metavar="KEY=VALUE", help="options of policy mpc (docs/mpc.md)")
    parser.add_argument(
        "--shift",
        default=",".join(f"{k}={v}" for k, v in DEFAULT_SHIFT.items()),
        help="plant parameters of the process-shift set, KEY=VALUE,... ('none': no shift set)",
    )
    args = parser.parse_args()
    if args.json is not None:
        try:
            check_output_path(args.json, what="--json")
        except ValueError as exc:
            parser.exit(2, f"error: {exc}\n")
    if args.heldout < 1:
        parser.error(f"--heldout={args.heldout} must be >= 1")
    if args.window < 1:
        parser.error(f"--window={args.window} must be >= 1 step")
    torch.manual_seed(0)
    try:
        mpc = _key_values(args.mpc, "--mpc")
        if mpc:
            from psvrl.controllers.mpc import check_options

            check_options(mpc)  # a bad option fails before any policy runs
        shift = {} if args.shift == "none" else {k: float(v) for k, v in _key_values(args.shift.split(","), "--shift").items()}
        results = compare(args.policies, args.heldout, window=args.window, mpc=mpc, shift=shift)
    except (ValueError, RuntimeError) as exc:
        parser.exit(2, f"error: {exc}\n")
    print(to_markdown(results, args.heldout))
    print()
    print(split_markdown(results, args.heldout, args.window))
    gaps = gap_markdown(results, args.heldout)
    if gaps:
        print()
        print(gaps)
    if args.json:
        atomic_write(args.json, json.dumps(results, indent=2))


def _key_values(items: list[str], option: str) -> dict:
    """``["k=v", ...]`` -> ``{k: v}`` with YAML-typed values (``true``, ``80``, ``0.1``)."""
    import yaml

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{option} {item!r}: allowed is KEY=VALUE")
        out[key.strip()] = yaml.safe_load(value)
    return out


if __name__ == "__main__":
    main()
