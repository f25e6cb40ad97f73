"""``python -m psvrl.evaluate``: one deterministic episode of a policy, scored as in Tables 3.3-3.4.

Examples:
    python -m psvrl.evaluate policy=pretrained out=eval.json
    python -m psvrl.evaluate policy=pi task.setpoints=my_schedule.csv
    python -m psvrl.evaluate policy=outputs/2026-12-13/10-00-00/best.pt task.setpoints=random seed=3

Writes ``{"h1": {"mse", "iae", "vc"}, "h2": {...}, "episode_return", ...}`` to ``out`` (atomically)
and prints it as a table. Bad input (unknown policy, unreadable checkpoint, malformed schedule)
exits with status 2 and a message naming the value; an existing ``out`` is left untouched.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from psvrl.config import register_configs

register_configs()


def format_table(result: dict) -> str:
    lines = ["| level | MSE [cm^2] | IAE [cm] | VC [V^2] |", "|---|---|---|---|"]
    for name in ("h1", "h2"):
        m = result[name]
        lines.append(f"| {name} | {m['mse']:.4f} | {m['iae']:.2f} | {m['vc']:.4f} |")
    lines.append(f"episode return: {result['episode_return']:.2f}")
    return "\n".join(lines)


def evaluate(cfg: DictConfig) -> dict:
    """Run the evaluation described by ``cfg`` (an ``EvaluateConfig``) and return the result."""
    from psvrl.experiment import evaluate_policy
    from psvrl.policies import checkpoint_task_overrides, make_policy
    from psvrl.tasks import get_task

    task = OmegaConf.to_container(cfg.task, resolve=True)
    task.update(checkpoint_task_overrides(cfg.policy, task["name"]))
    env = get_task(task["name"]).make_env(task, num_envs=0, seed=int(cfg.seed), setpoints=task["setpoints"])
    env, policy, info = make_policy(cfg.policy, task, env, mpc=cfg.get("mpc"))
    metrics, _ = evaluate_policy(env, policy)
    return {**metrics, **info, "schedule": task["setpoints"], "observation": task["observation"]}


@hydra.main(version_base="1.3", config_path="../conf", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    from psvrl.checkpoint import CheckpointError
    from psvrl.envs.schedules import ScheduleError

    try:
        result = evaluate(cfg)
    except (ValueError, ScheduleError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    print(format_table(result))
    if cfg.out:
        path = Path(cfg.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(result, indent=2))
        os.replace(tmp, path)
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
