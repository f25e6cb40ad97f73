"""``python -m psvrl.compare``: policies side by side on the standard and held-out schedules.

Prints the Markdown tables docs/results/ quotes: the task's figures (``TaskSpec.comparison``;
for ``qt_servo`` level MSE, IAE and VC, Tables 3.3-3.4) of each policy on the standard
schedule and averaged over ``--heldout`` random schedules from the held-out seed (never used
in training or checkpoint selection), beside the published numbers the task gives (the
thesis's), then the table of each extra analysis of the task (``qt_servo``: the MSE split
into setpoint transients and the rest).

With ``mpc`` among the policies (a task's MPC baseline, e.g. the nonlinear MPC of
:mod:`psvrl.controllers.mpc` for ``qt_servo``, no setpoint preview unless ``--mpc
preview=true``), a third table sets every policy's MSE beside the MPC's on the same
schedules and gives the share of the PI -> MPC gap each closes, ``(MSE_PI - MSE) / (MSE_PI -
MSE_MPC)`` per tracked output and for their sum. ``--shift`` (default: the task's process
shift; ``qt_servo``'s moves the valve ratios of Table 3.1 by +-0.05) adds a process-shift
set: the held-out schedules again, on a plant whose parameters the policies were not given
(the MPC's model and the PI's gains keep ``task.plant``), and each policy's loss against the
nominal held-out set.

The task is ``--task NAME``, else the task the checkpoints among the policies were trained
on, else ``qt_servo``; ``--set KEY=VALUE`` overrides its config (e.g. shorter episodes).

Examples (the quadruple tank, then the CSTR and the PSV):
    python -m psvrl.compare --policies pretrained pi mpc --heldout 16 --json compare.json
    python -m psvrl.compare --policies pi mpc --mpc estimator=none --shift gamma1=0.30,gamma2=0.40
    python -m psvrl.compare --task cstr_servo --policies pi --heldout 4
    python -m psvrl.compare --task psv_interface --policies pi --heldout 2 --set episode_hours=400
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from psvrl.cli import reporting_bugs
from psvrl.config import plain
from psvrl.experiment import HELDOUT_SEED, evaluate_policy
from psvrl.files import atomic_write, check_output_path
from psvrl.limits import check_size
from psvrl.policies import checkpoint_task_overrides, make_policy
from psvrl.tables import ComparisonSpec, metric_at
from psvrl.tasks import TASKS, controller_plant, get_task, task_part

DEFAULT_TASK = "qt_servo"  # without --task and without a checkpoint among the policies


def comparison_of(task_name: str) -> ComparisonSpec:
    """The comparison spec of task ``task_name``; a ValueError names the tasks that have one."""
    return task_part(task_name, "comparison", "comparison (TaskSpec.comparison)")


def compare(
    policies: list[str],
    heldout: int,
    task: dict | None = None,
    window: int | None = None,
    mpc: dict | None = None,
    shift: dict | None = None,
    task_name: str | None = None,
    standard: bool = True,
) -> dict:
    """Metrics of each policy on the standard schedule and on ``heldout`` random ones
    (``standard=False``: the held-out ones only).

    The task is ``task`` (its config, a mapping with ``name``), else the default config of
    ``task_name``, else of :data:`DEFAULT_TASK`. Each set's metrics also carry the figures of
    the task's extra analyses under their keys (``qt_servo``: ``"split"``, the level MSE within
    ``window`` steps of a setpoint change and outside them, ``window`` None: the analysis's
    default). ``mpc`` holds the options of the ``mpc`` policy; its sets carry the solver counts
    under ``"mpc"``. With ``shift`` (plant parameters, e.g. the task's
    ``ComparisonSpec.shift``), a set ``"shift"``: the same held-out schedules on the shifted
    plant, the policies built for ``task.plant``.
    """
    name = (task or {}).get("name") or task_name or DEFAULT_TASK
    if task_name is not None and name != task_name:
        raise ValueError(f"task config {name!r} given with task_name={task_name!r}")
    task_spec = get_task(name)
    comparison = comparison_of(name)
    tasks = {}  # each policy's task config: every policy named is checked (its file, its task) before any episode
    for spec in policies:
        t = plain(task or task_spec.schema())  # nested configs (plant, sanding) as dicts too
        t.update(checkpoint_task_overrides(spec, t["name"], t))
        tasks[spec] = t
    results = {}
    for spec in policies:
        t = tasks[spec]
        make_env = task_spec.make_env
        sets = [
            *([("standard", t, {"num_envs": 0, "setpoints": "standard"})] if standard else []),
            ("heldout", t, {"num_envs": heldout, "setpoints": "random"}),
        ]
        if shift:
            unknown = sorted(set(shift) - set(t["plant"]))
            if unknown:
                raise ValueError(
                    f"--shift {unknown}: not plant parameters of task {name!r}; allowed: {sorted(t['plant'])}"
                )
            sets.append(("shift", shifted_task(t, shift), {"num_envs": heldout, "setpoints": "random"}))
        row = {}
        for label, env_task, kwargs in sets:
            env = make_env(env_task, seed=HELDOUT_SEED, **kwargs)
            if label == "shift" and comparison.pin_schedules is not None:
                comparison.pin_schedules(env, make_env(t, num_envs=heldout, seed=HELDOUT_SEED, setpoints="random"))
            env, policy, info = make_policy(spec, t, env, mpc=mpc)
            metrics, rollout = evaluate_policy(env, policy, progress=f"{spec} {label}")
            row[label] = dict(metrics)
            for analysis in comparison.analyses:
                row[label][analysis.key] = analysis.compute(rollout, window or analysis.window)
            if "mpc" in info:
                row[label]["mpc"] = dict(info["mpc"])
        results[spec] = row
    return results


def shifted_task(task: dict, shift: dict) -> dict:
    """``task`` with the plant parameters of ``shift`` moved; where the task has a
    ``model_plant`` (the plant of a controller's own model, e.g. ``qt_servo``'s observation
    normalisation and disturbance observer), its fields left null stay the unshifted plant's:
    the controller is not told."""
    shifted = {**task, "plant": {**task["plant"], **shift}}
    if "model_plant" in task:
        shifted["model_plant"] = controller_plant(task)
    return shifted


def gap_to_oracle(results: dict, oracle: str = "mpc", baseline: str = "pi", task_name: str = DEFAULT_TASK) -> dict:
    """Each policy's MSE beside the oracle's and the share of the baseline -> oracle gap it closes.

    ``{spec: {set: {output, ..., "sum": {"mse", "oracle_mse", "ratio", "gap_closed"}}}}`` over
    the task's tracked outputs (``ComparisonSpec.outputs``), with ``ratio = MSE / MSE_oracle``
    and ``gap_closed = (MSE_baseline - MSE) / (MSE_baseline - MSE_oracle)`` (1: as good as the
    oracle, 0: as the baseline; ``None`` where the oracle is not better than the baseline, so
    there is no gap to close). Empty without both rows in ``results``.
    """
    if oracle not in results or baseline not in results:
        return {}
    outputs = {output.name: output for output in comparison_of(task_name).outputs}
    out: dict = {}
    for spec, row in results.items():
        out[spec] = {}
        for label, metrics in row.items():
            if label not in results[oracle] or label not in results[baseline]:
                continue
            entry = {}
            for part in (*outputs, "sum"):
                paths = [o.mse for o in outputs.values()] if part == "sum" else [outputs[part].mse]
                own, best, base = (
                    sum(metric_at(m, path) for path in paths)
                    for m in (metrics, results[oracle][label], results[baseline][label])
                )
                gap = base - best
                entry[part] = {
                    "mse": own,
                    "oracle_mse": best,
                    "ratio": own / best if best > 0 else None,
                    "gap_closed": (base - own) / gap if gap > 0 else None,
                }
            out[spec][label] = entry
    return out


def gap_markdown(results: dict, heldout: int, oracle: str = "mpc", task_name: str = DEFAULT_TASK) -> str:
    """The third table: MSE beside the oracle's, the gap closed, and the loss under the shift."""
    gaps = gap_to_oracle(results, oracle, task_name=task_name)
    if not gaps:
        return ""
    outputs = comparison_of(task_name).outputs
    names = {
        "standard": "standard",
        "heldout": f"{heldout} held-out (mean)",
        "shift": f"{heldout} held-out, shifted plant",
    }

    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.0f} %"

    lines = [
        "| policy | schedule | "
        + "".join(f"{o.name} MSE [{o.unit}] | " for o in outputs)
        + "sum | sum / MPC's | "
        + "".join(f"gap closed {o.name} | " for o in outputs)
        + "gap closed, sum | loss against nominal (sum) |",
        "|---" * (6 + 2 * len(outputs)) + "|",
    ]
    for spec, row in gaps.items():
        for label, e in row.items():
            loss = "-"
            if label == "shift" and "heldout" in row:
                nominal = row["heldout"]["sum"]["mse"]
                loss = f"{100 * (e['sum']['mse'] - nominal) / nominal:+.0f} %"
            ratio = e["sum"]["ratio"]
            lines.append(
                f"| {spec} | {names.get(label, label)} | "
                + "".join(f"{e[o.name]['mse']:{o.fmt}} | " for o in outputs)
                + f"{e['sum']['mse']:{outputs[0].fmt}} | {'-' if ratio is None else f'{ratio:.2f}'} | "
                + "".join(f"{pct(e[o.name]['gap_closed'])} | " for o in outputs)
                + f"{pct(e['sum']['gap_closed'])} | {loss} |"
            )
    lines.append(
        "\nGap closed: (MSE_PI - MSE) / (MSE_PI - MSE_MPC) on the same schedules (100 %: the MPC's, 0 %: "
        "the PI's; - where the MPC is not better than the PI). The MPC sees no setpoint preview."
    )
    return "\n".join(lines)


def to_markdown(results: dict, heldout: int, task_name: str = DEFAULT_TASK) -> str:
    """The first table: the task's columns per policy and set, then its published rows."""
    comparison = comparison_of(task_name)
    columns = comparison.columns
    lines = [
        "| policy | schedule | " + " | ".join(c.header for c in columns) + " |",
        "|---" * (2 + len(columns)) + "|",
    ]

    def row(policy: str, schedule: str, m: Mapping[str, Any]) -> str:
        return f"| {policy} | {schedule} | " + " | ".join(c.cell(m) for c in columns) + " |"

    for spec, sets in results.items():
        for label in ("standard", "heldout", "shift"):
            if label not in sets:
                continue
            name = {"standard": "standard", "heldout": f"{heldout} held-out (mean)"}.get(
                label, f"{heldout} held-out, shifted plant"
            )
            lines.append(row(spec, name, sets[label]))
    for reference in comparison.references:
        lines.append(row(reference.policy, reference.schedule, reference.metrics))
    return "\n".join(lines)


def analysis_markdown(
    results: dict, heldout: int, window: int | None = None, task_name: str = DEFAULT_TASK
) -> list[str]:
    """The table of each of the task's extra analyses (``window`` None: each analysis's default)."""
    return [a.markdown(results, heldout, window or a.window) for a in comparison_of(task_name).analyses]


def policies_task(policies: Sequence[str], task_name: str | None = None) -> str:
    """The task of a comparison: ``task_name``, else the task the checkpoints among ``policies`` were trained on, else :data:`DEFAULT_TASK`.

    Baselines and ``pretrained`` name no task; checkpoints of several tasks raise.
    """
    if task_name is not None:
        get_task(task_name)  # an unknown name raises, naming the tasks
        return task_name
    from psvrl.checkpoint import load_checkpoint

    names = set()
    for spec in policies:
        if spec == "pretrained" or any(spec in t.baselines for t in TASKS.values()) or not Path(spec).is_file():
            continue  # a missing file fails later, with the policy's message
        names.add(str((load_checkpoint(spec).get("task") or {}).get("name")))
    if len(names) > 1:
        raise ValueError(f"the checkpoints are of tasks {sorted(names)}; compare policies of one task (--task NAME)")
    return names.pop() if names else DEFAULT_TASK


def task_config(task_name: str, overrides: Sequence[str]) -> dict | None:
    """The task's default config with ``overrides`` (``KEY=VALUE``, dotted keys, checked against its schema); None without overrides."""
    if not overrides:
        return None
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    for item in overrides:
        key, sep, _ = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: allowed is KEY=VALUE (a key of psvrl/conf/task/{task_name}.yaml)")
    cfg = OmegaConf.structured(get_task(task_name).schema())
    unknown = sorted({item.partition("=")[0].split(".")[0] for item in overrides} - set(cfg.keys()))
    if unknown:
        raise ValueError(f"--set: unknown task field(s) {unknown}; allowed: {sorted(cfg.keys())}")
    try:
        cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
    except OmegaConfBaseException as exc:
        raise ValueError(f"--set {' '.join(overrides)}: {exc}".splitlines()[0]) from None
    if cfg.name != task_name:
        raise ValueError(f"--set name={cfg.name}: use --task to choose the task")
    task = OmegaConf.to_container(cfg, resolve=True)
    try:  # the env checks every value's range (what psvrl.train does): before any policy runs
        get_task(task_name).make_env(task, num_envs=0, seed=0)
    except ValueError as exc:
        raise ValueError(f"--set {' '.join(overrides)}: {exc}") from None
    return task


@reporting_bugs
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", nargs="+", default=["pretrained", "pi"], help="pretrained | pi | PATH ...")
    parser.add_argument(
        "--task",
        default=None,
        help=f"the task (default: the checkpoints' task, else {DEFAULT_TASK}); tasks: {sorted(TASKS)}",
    )
    parser.add_argument("--heldout", type=int, default=16, help="number of held-out random schedules")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here (atomically)")
    parser.add_argument(
        "--window", type=int, default=None,
        help="steps after a setpoint change counted as transient (the second table; default: the task's analysis's)",
    )  # fmt: skip
    parser.add_argument("--mpc", nargs="*", default=[], metavar="KEY=VALUE", help="options of policy mpc (docs/mpc.md)")
    parser.add_argument(
        "--shift",
        default=None,
        help="plant parameters of the process-shift set, KEY=VALUE,... (default: the task's process shift; "
        "'none': no shift set)",
    )
    parser.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", dest="overrides",
        help="task config overrides (keys of psvrl/conf/task/NAME.yaml, e.g. episode_steps=200, plant.KEY=VALUE)",
    )  # fmt: skip
    args = parser.parse_args()
    if args.json is not None:
        try:
            check_output_path(args.json, what="--json")
        except ValueError as exc:
            parser.exit(2, f"error: {exc}\n")
    if args.heldout < 1:
        parser.error(f"--heldout={args.heldout} must be >= 1")
    try:
        check_size("episodes", args.heldout, option="--heldout")
    except ValueError as exc:
        parser.exit(2, f"error: {exc}\n")
    if args.window is not None and args.window < 1:
        parser.error(f"--window={args.window} must be >= 1 step")
    torch.manual_seed(0)
    try:
        task_name = policies_task(args.policies, args.task)
        comparison = comparison_of(task_name)
        if args.window is not None and not comparison.analyses:
            raise ValueError(f"--window: task {task_name!r} has no analysis with a window (a transient split)")
        task = task_config(task_name, args.overrides)
        mpc = _key_values(args.mpc, "--mpc")
        if mpc:
            from psvrl.controllers.mpc import check_options

            check_options(mpc)  # a bad option fails before any policy runs
        if args.shift is None:
            shift = dict(comparison.shift)
        elif args.shift == "none":
            shift = {}
        else:
            shift = {k: float(v) for k, v in _key_values(args.shift.split(","), "--shift").items()}
        results = compare(
            args.policies, args.heldout, task=task, window=args.window, mpc=mpc, shift=shift, task_name=task_name
        )
    except (ValueError, RuntimeError) as exc:
        parser.exit(2, f"error: {exc}\n")
    print(to_markdown(results, args.heldout, task_name))
    for table in analysis_markdown(results, args.heldout, args.window, task_name):
        print()
        print(table)
    gaps = gap_markdown(results, args.heldout, task_name=task_name)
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
