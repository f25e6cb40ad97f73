"""``python -m psvrl.compare``: policies side by side on the standard and held-out schedules.

Prints the Markdown table the README quotes: level MSE, IAE and VC (Tables 3.3-3.4) of each
policy on the standard schedule and averaged over ``--heldout`` random schedules from the
held-out seed (never used in training or checkpoint selection), beside the thesis's numbers.

Example:
    python -m psvrl.compare --policies pretrained pi --heldout 16 --json compare.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from psvrl.config import QTTaskConfig
from psvrl.experiment import HELDOUT_SEED, evaluate_policy
from psvrl.files import atomic_write, check_output_path
from psvrl.metrics import transient_split
from psvrl.policies import checkpoint_task_overrides, make_policy
from psvrl.tasks import get_task

# Tables 3.3-3.4, 1-worker cohort (the thesis's own schedule, not ours).
THESIS = {"h1": {"mse": 0.2133, "iae": 326.4506, "vc": 0.2413}, "h2": {"mse": 0.1485, "iae": 388.8634, "vc": 0.2343}}


def compare(policies: list[str], heldout: int, task: dict | None = None, window: int = 150) -> dict:
    """Metrics of each policy on the standard schedule and on ``heldout`` random ones.

    Each set's metrics also carry ``"split"``: the level MSE within ``window`` steps of a
    setpoint change and outside them (:func:`psvrl.metrics.transient_split`).
    """
    results = {}
    for spec in policies:
        t = dict(task or vars(QTTaskConfig()))
        t["plant"] = dict(vars(t["plant"])) if not isinstance(t["plant"], dict) else t["plant"]
        t.update(checkpoint_task_overrides(spec, t["name"]))
        make_env = get_task(t["name"]).make_env
        row = {}
        for label, kwargs in (
            ("standard", {"num_envs": 0, "setpoints": "standard"}),
            ("heldout", {"num_envs": heldout, "setpoints": "random"}),
        ):
            env = make_env(t, seed=HELDOUT_SEED, **kwargs)
            env, policy, _ = make_policy(spec, t, env)
            metrics, rollout = evaluate_policy(env, policy)
            row[label] = {**metrics, "split": transient_split(rollout, window)}
        results[spec] = row
    return results


def to_markdown(results: dict, heldout: int) -> str:
    lines = [
        "| policy | schedule | h1 MSE [cm²] | h2 MSE [cm²] | h1 IAE | h2 IAE | VC (h1↔v2) | VC (h2↔v1) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for spec, row in results.items():
        for label in ("standard", "heldout"):
            m = row[label]
            name = "standard" if label == "standard" else f"{heldout} held-out (mean)"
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
        results = compare(args.policies, args.heldout, window=args.window)
    except (ValueError, RuntimeError) as exc:
        parser.exit(2, f"error: {exc}\n")
    print(to_markdown(results, args.heldout))
    print()
    print(split_markdown(results, args.heldout, args.window))
    if args.json:
        atomic_write(args.json, json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
