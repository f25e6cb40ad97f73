"""``python -m psvrl.evaluate``: one deterministic episode of a policy, scored as in Tables 3.3-3.4.

Examples:
    python -m psvrl.evaluate policy=pretrained out=eval.json
    python -m psvrl.evaluate policy=pi task.setpoints=my_schedule.csv
    python -m psvrl.evaluate policy=outputs/2026-12-13/10-00-00/best.pt task.setpoints=random seed=3
    python -m psvrl.evaluate task=psv_interface policy=pi task.ore=ore.csv out=psv.json
    python -m psvrl.evaluate policy=pi task.setpoints=random episodes=16   # a run's heldout_random_16

Writes the task's metrics (``psvrl.tasks.TaskSpec.metrics``) to ``out`` (atomically) and prints
them as the task's table (``TaskSpec.format_table``): for the quadruple tank the level
tracking figures of Tables 3.3-3.4 (:func:`psvrl.tasks.qt_servo.tracking_metrics`), for
``task=psv_interface`` those of :func:`psvrl.psv_metrics.psv_metrics`. ``policy`` is
``pretrained``, a baseline of the task (``TaskSpec.baselines``) or a checkpoint. Bad input
(unknown policy, unreadable checkpoint, malformed schedule) exits with status 2 and a message
naming the value; an existing ``out`` is left untouched.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from psvrl.cli import refusing, with_override_check
from psvrl.config import register_configs
from psvrl.files import atomic_write, check_output_path, metrics_json
from psvrl.limits import check_size
from psvrl.policies import checkpoint_task_overrides, make_policy
from psvrl.rollouts import evaluate_policy
from psvrl.tasks import get_task

register_configs()


def format_table(result: dict, task: str) -> str:
    """The result as the task's table (``psvrl.tasks.TaskSpec.format_table``)."""
    return get_task(task).format_table(result)


def evaluate(cfg: DictConfig) -> dict:
    """Run the evaluation described by ``cfg`` (an ``EvaluateConfig``) and return the result."""
    if cfg.out:
        check_output_path(str(cfg.out))  # before the episode, not after it
    task = OmegaConf.to_container(cfg.task, resolve=True)
    task.update(checkpoint_task_overrides(cfg.policy, task["name"], task))
    spec = get_task(task["name"])
    episodes = cfg.get("episodes", 1)
    if not (isinstance(episodes, int) and not isinstance(episodes, bool) and episodes >= 1):
        raise ValueError(f"episodes={episodes!r} must be an integer >= 1 (episodes batched in one env)")
    check_size("episodes", episodes)
    env = spec.make_env(task, num_envs=episodes if episodes > 1 else 0, seed=int(cfg.seed), setpoints=task["setpoints"])
    env, policy, info = make_policy(cfg.policy, task, env, mpc=cfg.get("mpc"))
    metrics, _ = evaluate_policy(env, policy, metrics=spec.metrics, progress=f"evaluate {cfg.policy}")
    layout = {"observation": task["observation"]} if "observation" in task else {}
    batched = {"episodes": episodes} if episodes > 1 else {}
    return {**metrics, **info, "schedule": task["setpoints"], **layout, **batched}


@with_override_check
@hydra.main(version_base="1.3", config_path="conf", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    result = refusing(evaluate, cfg)
    print(format_table(result, cfg.task.name))
    if cfg.out:
        print(f"wrote {atomic_write(cfg.out, metrics_json(result))}")


if __name__ == "__main__":
    main()
