"""What recording an episode to Rerun costs: bytes per episode and wall time against the episode.

``python -m benchmarks.record_cost`` runs the shipped policy (and the PI baseline) on the
standard schedule, 1800 steps, and for each layout (the policy alone or with its PI, with or
without the tank drawing) prints the ``.rrd`` size and the time :func:`psvrl.recording.record_episodes`
takes, as a ratio to the time of simulating the same episode(s) unrecorded in this run
(:func:`psvrl.experiment.evaluate_policy`, deterministic policy). Times are medians of
``--repeats``; on a shared 2-core machine compare the ratios, not the seconds.

Example:
    python -m benchmarks.record_cost --repeats 3 --json record_cost.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

from psvrl.experiment import HELDOUT_SEED, evaluate_policy
from psvrl.policies import checkpoint_task_overrides, make_policy
from psvrl.recording import record_episodes
from psvrl.tasks import get_task
from psvrl.tasks.qt_servo_schema import QTTaskConfig

__all__ = ["format_table", "main", "measure"]


def _episode(task: dict, spec: str):
    env = get_task(task["name"]).make_env(task, num_envs=0, seed=HELDOUT_SEED, setpoints="standard")
    env, policy, _ = make_policy(spec, task, env)
    start = time.perf_counter()
    _, rollout = evaluate_policy(env, policy)
    return rollout, time.perf_counter() - start


def measure(steps: int = 1800, repeats: int = 3) -> list[dict]:
    """One row per (controllers, drawing): bytes, median episode and recording seconds, ratio."""
    task = dataclasses.asdict(QTTaskConfig(episode_steps=steps, setpoints="standard"))
    task.update(checkpoint_task_overrides("pretrained", task["name"]))
    episode_s: dict[str, list[float]] = {"policy": [], "pi": []}
    rollouts = {}
    for _ in range(repeats):
        for agent, spec in (("policy", "pretrained"), ("pi", "pi")):
            rollouts[agent], seconds = _episode(task, spec)
            episode_s[agent].append(seconds)
    rows = []
    with tempfile.TemporaryDirectory(prefix="psvrl-record-cost-") as folder:
        for controllers, agents in (("policy", ["policy"]), ("policy + pi", ["policy", "pi"])):
            sim = sum(statistics.median(episode_s[a]) for a in agents)
            for drawing in (False, True):
                path = Path(folder) / f"{len(agents)}_{int(drawing)}.rrd"
                times = []
                for _ in range(repeats):
                    start = time.perf_counter()
                    record_episodes({a: rollouts[a] for a in agents}, task, path, drawing=drawing)
                    times.append(time.perf_counter() - start)
                rec = statistics.median(times)
                size = path.stat().st_size
                rows.append({
                    "controllers": controllers, "drawing": drawing, "steps": steps, "bytes": size,
                    "bytes_per_step": size / steps, "episode_s": sim, "record_s": rec, "ratio": rec / sim,
                })  # fmt: skip
    return rows


HEADER = (
    "| controllers | tank drawing | steps | .rrd size | bytes/step | episode(s) unrecorded | recording | recording / episode |",
    "|---|---|---:|---:|---:|---:|---:|---:|",
)


def _row(r: dict) -> str:
    return (
        f"| {r['controllers']} | {'yes' if r['drawing'] else 'no'} | {r['steps']} | {r['bytes'] / 1024:.0f} KiB | "
        f"{r['bytes_per_step']:.0f} | {r['episode_s'] * 1000:.0f} ms | {r['record_s'] * 1000:.0f} ms | "
        f"{r['ratio']:.3f} |"
    )


def format_table(rows: list[dict]) -> str:
    return "\n".join([*HEADER, *map(_row, rows)])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.record_cost", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--steps", type=int, default=1800, help="episode length (1800 = 2.5 h, the standard)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        parser.error("--steps and --repeats must be >= 1")
    torch.set_num_threads(1)
    rows = measure(args.steps, args.repeats)
    print(format_table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
