"""``python -m psvrl.dagger``: imitate the MPC oracle on the states the learner itself visits.

DAgger (Ross et al. 2011) with the nonlinear MPC of :mod:`psvrl.controllers.mpc` as the
expert: iteration 0 rolls the MPC out on random *training* schedules (never the validation
or held-out seeds) and records its moves; each later iteration rolls the current actor out,
lets the MPC label every state the actor visits (its move there, the actor's move applied),
adds the labels to the data set and refits the actor to all of it
(:func:`psvrl.objectives.bc.pretrain_actor`). The actor sees the task's observation (the
shipped policy's: levels, setpoints, voltages, error and its integral; no preview), so it
needs no model at run time.

The MPC's labels are the costly part and are cached: ``OUT/labels_<i>.pt`` holds iteration
``i``'s states and labels, and a rerun with the same settings loads them instead of solving
again (the actor of each iteration is deterministic given the seed, so the states are the
same). ``OUT/best.pt`` is a checkpoint like a training run's (``policy=OUT/best.pt``), chosen
by the validation MSE (seed ``VALIDATION_SEED``), and ``OUT/dagger.json`` logs every
iteration: labels, MPC solve time and failures, fit error and validation MSE.

Example:
    python -m psvrl.dagger --out runs/qt_dagger --iterations 4 --envs 4
    # the shipped policy: the MPC's disturbance estimate observed, labels on spread plants
    python -m psvrl.dagger --out runs/qt_dagger_obs --iterations 8 --envs 4 --set observation=voltages_integral_disturbance param_spread=0.15
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from psvrl.checkpoint import load_checkpoint, save_checkpoint
from psvrl.cli import reporting_bugs
from psvrl.config import ModelConfig
from psvrl.controllers.mpc import check_options
from psvrl.experiment import VALIDATION_SEED, evaluate_policy
from psvrl.files import check_output_dir
from psvrl.limits import check_size
from psvrl.modules import make_actor
from psvrl.objectives.bc import pretrain_actor
from psvrl.policies import controller_model, make_policy
from psvrl.tables import metric_at
from psvrl.tasks import TASKS, get_task
from psvrl.tasks.qt_servo_schema import QTTaskConfig

__all__ = ["dagger"]

TRAIN_SEED = 31_337  # seeds the training schedules: not the validation or the held-out seed
# the actor when none is given: a 2 x 128 tanh MLP whose mean is the move (`--model KEY=VALUE` changes it)
DEFAULT_MODEL = ModelConfig(actor_hidden=[128, 128], actor_activation="tanh", head="move", init_std=0.05)


class _Labelled(nn.Module):
    """Acts with ``actor`` (or the expert) and records the expert's move as ``"expert_action"``."""

    def __init__(self, actor: nn.Module | None, expert: nn.Module) -> None:
        super().__init__()
        self.actor, self.expert = actor, expert

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        label = self.expert(td.clone(False))["action"]
        if self.actor is None:
            td.set("action", label)
        else:
            self.actor(td)
        td.set("expert_action", label)
        return td


def _label(
    make_env, task: dict, actor: nn.Module | None, keep: list, envs: int, seed: int, mpc: dict | None
) -> tuple[TensorDictBase, dict]:
    """The MPC's moves on the states ``actor`` (None: the MPC itself) visits; ``keep``: what the actor reads."""
    env = make_env(num_envs=envs, seed=seed, setpoints="random")
    env, expert, info = make_policy("mpc", task, env, mpc=mpc)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(int(task["episode_steps"]), _Labelled(actor, expert), break_when_any_done=False)
    data = rollout.select(*keep, "expert_action").reshape(-1)
    data = data.set("action", data.get("expert_action")).exclude("expert_action")
    return data, dict(info["mpc"])


def _validate(make_env, actor: nn.Module, outputs: tuple) -> dict:
    """The validation MSE of each tracked output of the task (``TaskSpec.comparison.outputs``) and their sum."""
    env = make_env(num_envs=16, seed=VALIDATION_SEED, setpoints="random")
    metrics, _ = evaluate_policy(env, actor)
    mse = {output.name: metric_at(metrics, output.mse) for output in outputs}
    return {**mse, "sum": sum(mse.values())}


def dagger(
    out: Path,
    *,
    task: dict | None = None,
    model: ModelConfig | None = None,
    iterations: int = 4,
    envs: int = 4,
    epochs: int = 200,
    seed: int = 0,
    mpc: dict | None = None,
    log=print,
) -> dict:
    """Run DAgger into ``out``; returns the log written to ``out/dagger.json``."""
    if iterations < 1 or envs < 1 or epochs < 1:
        raise ValueError(f"iterations={iterations}, envs={envs}, epochs={epochs}: each must be >= 1")
    check_size("episodes", envs, option="--envs")
    torch.manual_seed(seed)
    task = dict(task or dataclasses.asdict(QTTaskConfig()))
    model = model or DEFAULT_MODEL
    spec = get_task(task["name"])
    task.update(controller_model(spec, task))  # resolved, so saved with the policy
    if "mpc" not in spec.baselines or spec.comparison is None:
        raise ValueError(
            f"psvrl.dagger imitates the task's MPC; task {task['name']!r} has none (its baselines: {sorted(spec.baselines)}); "
            f"no MPC to imitate there: tasks with one (policy=mpc): {sorted(n for n, t in TASKS.items() if 'mpc' in t.baselines)}"
        )

    def make_env(**kwargs):
        return spec.make_env(task, **kwargs)

    probe = make_env(num_envs=1, seed=seed)
    obs_dim = probe.observation_spec["observation"].shape[-1]
    actor = make_actor(model, obs_dim, probe.action_spec_unbatched, **spec.actor_kwargs(probe))
    keep = list(dict.fromkeys(actor.in_keys))  # the states' keys the actor reads
    check_output_dir(out, what="--out")
    out.mkdir(exist_ok=True)
    # the MPC's options as resolved (defaults included), so that labels cached under other
    # defaults are solved again rather than reused
    resolved_mpc = dataclasses.asdict(check_options(mpc))
    settings = {
        "task": task,
        "model": dataclasses.asdict(model),
        "envs": envs,
        "seed": seed,
        "mpc": resolved_mpc,
        "epochs": epochs,
    }
    datasets, rows, best = [], [], None
    for it in range(iterations):
        start = time.perf_counter()
        cache = out / f"labels_{it}.pt"
        cached = _load_labels(cache, settings)
        if cached is not None:
            data, stats = cached
            label_s = 0.0
        else:
            data, stats = _label(make_env, task, actor if it else None, keep, envs, TRAIN_SEED + seed + it, mpc)
            label_s = time.perf_counter() - start
            save_checkpoint(
                cache, {"settings": json.dumps(settings), "data": data.to_dict(), "stats": json.dumps(stats)}
            )
        datasets.append(data)
        fit_start = time.perf_counter()
        fit = pretrain_actor(actor, torch.cat(datasets), epochs=epochs, batch_size=1024, lr=1e-3, seed=seed + it)
        fit_s = time.perf_counter() - fit_start
        val = _validate(make_env, actor, spec.comparison.outputs)
        row = {"iteration": it, "labels": int(data.numel()), "cached": cached is not None, "label_s": label_s,
               "fit_s": fit_s, "fit_action_mse": fit, "validation_mse": val,
               "mpc_solve_ms_mean": stats.get("solve_ms_mean"), "mpc_failed_solves": stats.get("failed_solves")}  # fmt: skip
        rows.append(row)
        log(json.dumps(row))
        if best is None or val["sum"] < best:
            best = val["sum"]
            save_checkpoint(out / "best.pt", {
                "actor": actor.state_dict(), "model": dataclasses.asdict(model), "task": task, "obs_dim": int(obs_dim),
                "frames": int(sum(d.numel() for d in datasets)), "batches": it, "validation": val,
            })  # fmt: skip
    summary = {"settings": settings, "iterations": rows, "best_validation_mse": best}
    tmp = out / ".dagger.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, out / "dagger.json")
    return summary


def _load_labels(path: Path, settings: dict) -> tuple[TensorDictBase, dict] | None:
    if not path.is_file():
        return None
    stored = load_checkpoint(path, policy=False)  # labels, not a policy
    if json.loads(stored["settings"]) != json.loads(json.dumps(settings)):
        return None  # labels of other settings: solve again (the file is replaced)
    data = TensorDict(stored["data"]).auto_batch_size_(1)
    return data, json.loads(stored["stats"])


@reporting_bugs
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m psvrl.dagger", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--out", type=Path, required=True, help="folder for labels, best.pt and dagger.json")
    parser.add_argument("--task", default="qt_servo",
                        help="the registered task to imitate its MPC on (one with policy=mpc; default qt_servo)")  # fmt: skip
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--envs", type=int, default=4, help="env copies (1800-step episodes) labelled per iteration")
    parser.add_argument("--epochs", type=int, default=200, help="passes over the aggregated data per refit")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mpc", nargs="*", default=[], metavar="KEY=VALUE",
                        help="options of the expert MPC (docs/mpc.md), e.g. tank_weights=[8,1]")  # fmt: skip
    parser.add_argument("--model", nargs="*", default=[], metavar="KEY=VALUE",
                        help="fields of the actor's model (default: a 2 x 128 tanh MLP whose mean is the move), "
                        "e.g. head=scheduled_pi (a PI whose gains the network schedules: integral action kept)")  # fmt: skip
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="fields of the task, e.g. param_spread=0.15 (qt_servo: per-copy plants to label on)")  # fmt: skip
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        check_output_dir(args.out, what="--out")  # before any label is solved
        from psvrl.compare import _key_values
        from psvrl.controllers.mpc import check_options

        mpc = _key_values(args.mpc, "--mpc")
        if mpc:
            check_options(mpc)  # a bad option fails before any solve

        def fields(items: list[str], option: str, what: str, known) -> dict:
            values = _key_values(items, option)
            unknown = sorted(set(values) - set(known))
            if unknown:
                raise ValueError(f"{option}: unknown {what} field(s) {unknown}; allowed: {sorted(known)}")
            return values

        from psvrl.compare import task_config

        if args.task not in TASKS:
            raise ValueError(f"--task {args.task!r}; allowed: {sorted(TASKS)}")
        # typed and range-checked
        task = task_config(args.task, args.set) or dataclasses.asdict(get_task(args.task).schema())
        model = dataclasses.replace(
            DEFAULT_MODEL, **fields(args.model, "--model", "model", dataclasses.asdict(DEFAULT_MODEL))
        )
        dagger(args.out, task=task, model=model, iterations=args.iterations, envs=args.envs, epochs=args.epochs,
               seed=args.seed, mpc=mpc or None)  # fmt: skip
    except ValueError as exc:
        parser.exit(2, f"error: {exc}\n")


if __name__ == "__main__":
    main()
