"""``python -m psvrl.record``: evaluation episodes of a task's policy to a Rerun recording (``.rrd``), headless.

Examples:
    python -m psvrl.record policy=pretrained compare=pi out=episode.rrd
    python -m psvrl.record policy=outputs/2026-12-13/10-00-00/best.pt task.setpoints=random episodes=3 out=ep.rrd
    rerun episode.rrd        # opens with the blueprint laid out like the thesis's figure 3.7
    python -m psvrl.record task=psv_interface policy=pi task.episode_hours=400 out=psv.rrd
        # the PSV (figures 4.8-4.12): interface, tailings density, recovery rate, F_m, F_t, vessel

What goes into the file is the task's recording spec (``TaskSpec.recording``, beside the
task in ``psvrl/tasks/``); the framework that writes and reads it is :mod:`psvrl.recording`,
whose docstring gives the entity layout and timelines. For the quadruple tank the series are
``level/h1..h4`` [cm], ``pump/v1, v2`` [V], ``action/dv1, dv2`` [V per step], ``reward`` and
``return``, and the drawing is ``tanks/...``.

The file is written to a temporary name beside ``out`` and renamed, so ``out`` is either
the previous file or the complete new one. Bad input exits with status 2 and a message
naming the value and what is allowed.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

from psvrl.checkpoint import load_checkpoint
from psvrl.cli import refusing, with_override_check
from psvrl.config import register_configs
from psvrl.files import check_output_path
from psvrl.limits import check_size
from psvrl.policies import checkpoint_task_overrides, make_policy
from psvrl.recording import get_recording_spec, record_episodes, table_markdown
from psvrl.rollouts import deterministic_rollout
from psvrl.tasks import get_task

register_configs()

__all__ = ["main", "record"]


def record(cfg: DictConfig | Mapping[str, Any]) -> dict:
    """Run the episodes that ``cfg`` (a ``RecordConfig``) describes and write them to ``cfg.out``.

    Returns ``{"path", "metrics", "labels", "rollouts"}``: the file written, and per agent the
    metrics (mean over episodes), the legend label and the rollout recorded.
    """
    cfg = OmegaConf.create(cfg) if not OmegaConf.is_config(cfg) else cfg
    out = str(cfg.out)
    if not out or Path(out).suffix != ".rrd":
        raise ValueError(f"out={out!r}: allowed is the path of a .rrd file, e.g. out=episode.rrd")
    check_output_path(out)  # before any episode is run
    episodes = int(cfg.episodes)
    if episodes < 1:
        raise ValueError(f"episodes={episodes!r}: allowed is an integer >= 1")
    check_size("episodes", episodes)
    compare = str(cfg.compare)
    if compare not in ("", "pi"):
        raise ValueError(f"compare={compare!r}: allowed are '' (the policy alone) or 'pi' (its PI baseline)")
    if compare == "pi" and str(cfg.policy) == "pi":
        raise ValueError("compare=pi with policy=pi would record the PI twice; use compare='' or another policy")
    task = OmegaConf.to_container(cfg.task, resolve=True)
    recording_spec = get_recording_spec(task["name"])  # fail before simulating
    _check_controllers(task["name"], str(cfg.policy), compare)
    task.update(checkpoint_task_overrides(str(cfg.policy), task["name"], task))
    make_env = get_task(task["name"]).make_env
    steps = recording_spec.episode_steps(task) if recording_spec.episode_steps is not None else None
    num_envs = episodes if episodes > 1 else 0
    rollouts, labels, metrics = {}, {}, {}
    for agent, spec in (("policy", str(cfg.policy)), ("pi", compare)):
        if not spec:
            continue
        env = make_env(task, num_envs=num_envs, seed=int(cfg.seed), setpoints=task["setpoints"])
        env, policy, _ = make_policy(spec, task, env, mpc=cfg.get("mpc"))
        rollouts[agent] = deterministic_rollout(env, policy, int(steps or env.base_env.episode_steps), f"record {spec}")
        metrics[agent] = recording_spec.summary(rollouts[agent]) if recording_spec.summary else {}
        # a checkpoint by its file's name, a baseline by its own (fixed:25.5 keeps its decimals)
        named = spec == "pretrained" or not (Path(spec).suffix == ".pt" or Path(spec).exists())
        labels[agent] = "PI" if spec == "pi" else (spec if named else Path(spec).stem)
    name = " vs ".join(labels.values()) + f" on {task['setpoints']}"
    path = record_episodes(rollouts, task, out, labels=labels, drawing=bool(cfg.drawing), recording_name=name)
    return {"path": path, "metrics": metrics, "labels": labels, "rollouts": rollouts}


def _check_controllers(task_name: str, policy: str, compare: str) -> None:
    """Refuse ``policy=pretrained`` (and a checkpoint of another task) before simulating."""
    if compare and compare != "pi":
        return  # record() names the allowed compare values
    if policy == "pretrained" and get_task(task_name).pretrained is None:
        raise ValueError(
            f"policy='pretrained': task {task_name!r} ships no pretrained policy; allowed for it are 'pi' "
            f"(its conventional controller) or the path of a checkpoint file trained on {task_name!r}"
        )
    if policy not in ("pi", "pretrained") and Path(policy).is_file():
        trained_on = (load_checkpoint(Path(policy)).get("task") or {}).get("name", task_name)
        if trained_on != task_name:
            raise ValueError(
                f"policy={policy!r} was trained on task {trained_on!r}, not {task_name!r}; allowed are "
                f"'pi' or the path of a checkpoint file trained on {task_name!r}"
            )


@with_override_check
@hydra.main(version_base="1.3", config_path="conf", config_name="record")
def main(cfg: DictConfig) -> None:
    result = refusing(record, cfg)
    path = result["path"]
    markdown = get_recording_spec(str(cfg.task.name)).markdown or table_markdown
    print(markdown(result["metrics"], result["labels"]))
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB); open it with: rerun {path}")


if __name__ == "__main__":
    main()
