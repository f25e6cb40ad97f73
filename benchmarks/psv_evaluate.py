"""Wall time of one PSV evaluation episode, and the batch-() env's float step against torch's.

``python -m benchmarks.psv_evaluate`` prints two Markdown tables:

* (a) the wall time of ``python -m psvrl.evaluate task=psv_interface policy=pi out=F.json``
  (one 4000 h episode on the standard schedule, start-up included: a fresh interpreter, the
  imports, building the env, the episode, the JSON), with the task's constant ore and with
  ``task.ore=FILE.csv``, an hourly ore profile of 4000 h (the benchmark writes it: ±30 % of the
  nominal bitumen mass fraction, uniform, seeded), against the issue's target of 20 s;
* (b) in one process, agent-hours per second of the batch-() task env under the interface PI
  (``env.rollout``, no autograd) with the plant's float step (``PSVPlantEnv.scalar``, the
  default at batch size ``()``) and with torch's batched step (``scalar=False``, what every
  batch-() env ran before), for the same ores, and their ratio: the baseline measured in the
  same run.

Times vary by 30-40 % between runs on a shared 2-core machine: compare the ratio. Targets are
printed, never asserted.

Examples:
    python -m benchmarks.psv_evaluate
    python -m benchmarks.psv_evaluate --quick --json psv_evaluate.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

TARGET_S = 20.0  # the target for one 4000 h episode, start-up included


def write_ore_profile(path: Path, hours: int, seed: int = 0) -> Path:
    """An hourly ore profile ``time_h,bitumen_fraction`` of ``hours`` rows, ±30 % of the nominal grade."""
    from psvrl.envs.plants.psv import PSVParams

    nominal = PSVParams().ore_bitumen_mass
    gen = torch.Generator().manual_seed(seed)
    grades = nominal * (1.0 + 0.3 * (2.0 * torch.rand(hours, generator=gen, dtype=torch.float64) - 1.0))
    rows = [f"{h},{float(g):.6f}" for h, g in enumerate(grades)]
    path.write_text("time_h,bitumen_fraction\n" + "\n".join(rows) + "\n")
    return path


def time_evaluate(overrides: list[str], out: Path) -> dict:
    """Wall seconds of one ``python -m psvrl.evaluate`` in a fresh interpreter."""
    cmd = [sys.executable, "-m", "psvrl.evaluate", "task=psv_interface", "policy=pi", f"out={out}", *overrides]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
    metrics = json.loads(out.read_text())
    return {"wall_s": wall, "episode_return": metrics.get("episode_return")}


def bench_env(ore: str, hours: int, scalar: bool) -> dict:
    """Agent-hours per second of the batch-() task env under the interface PI (one rollout)."""
    from psvrl.controllers.psv_pi import PSVInterfacePIPolicy
    from psvrl.envs.psv_factory import PSVTaskConfig, make_psv_env

    task = PSVTaskConfig(episode_hours=hours + 1, ore=ore, setpoints="standard")
    env = make_psv_env(task, num_envs=0, seed=0, scalar=scalar)
    policy = PSVInterfacePIPolicy()
    with torch.no_grad():
        env.rollout(2, policy, break_when_any_done=False)  # warm-up
        t0 = time.perf_counter()
        td = env.rollout(hours, policy, break_when_any_done=False)
        wall = time.perf_counter() - t0
    finite = bool(torch.isfinite(td["next", "measurement", "interface"]).all())
    return {"agent_hours_per_s": hours / wall, "finite": finite}


def run(quick: bool = False, env_hours: int = 100) -> dict:
    hours = 200 if quick else 4000
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        profile = write_ore_profile(tmp / "ore.csv", hours)
        extra = [f"task.episode_hours={hours}"] if quick else []
        evaluate = {
            "constant ore": time_evaluate(extra, tmp / "a.json"),
            "ore CSV": time_evaluate([*extra, f"task.ore={profile}"], tmp / "b.json"),
        }
        env_hours = 5 if quick else env_hours
        env = {}
        for name, ore in (("constant ore", "constant"), ("ore CSV", str(profile)), ("noise", "noise")):
            floats, torch_step = bench_env(ore, env_hours, True), bench_env(ore, env_hours, False)
            env[name] = {
                "floats": floats,
                "torch": torch_step,
                "ratio": floats["agent_hours_per_s"] / torch_step["agent_hours_per_s"],
            }
    return {
        "settings": {"quick": quick, "episode_hours": hours, "env_hours": env_hours},
        "evaluate": evaluate,
        "env": env,
    }


def format_tables(results: dict) -> str:
    hours = results["settings"]["episode_hours"]
    lines = [
        f"| `psvrl.evaluate task=psv_interface policy=pi`, one {hours} h episode | wall s | target |",
        "|---|---:|---:|",
    ]
    for name, row in results["evaluate"].items():
        target = f"≤ {TARGET_S:g} s" if hours == 4000 else "(quick: not the target's size)"
        lines.append(f"| {name} | {row['wall_s']:.1f} | {target} |")
    lines += [
        "",
        "| batch-() task env under the PI | float step: agent-h/s | torch step: agent-h/s | × torch |",
        "|---|---:|---:|---:|",
    ]
    for name, row in results["env"].items():
        lines.append(
            f"| {name} | {row['floats']['agent_hours_per_s']:.0f} | {row['torch']['agent_hours_per_s']:.1f} "
            f"| {row['ratio']:.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.psv_evaluate", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a 200 h episode and 5 h env rollouts (a smoke run)")
    ap.add_argument("--env-hours", type=int, default=100, help="hours of each in-process env rollout (b)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    results = run(args.quick, args.env_hours)
    print(format_tables(results))
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
