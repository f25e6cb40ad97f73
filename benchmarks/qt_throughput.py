"""Throughput of the quadruple tank: numpy, batched torch, compiled, the TorchRL env, A2C.

``python -m benchmarks.qt_throughput`` (or ``make bench``) prints one Markdown table of
env-steps/s at N = 1, 64, 1024, 4096 env copies, every row also as a multiple of a plain
numpy implementation stepping one env at a time:

* (a) numpy, one env at a time: eqs 3.8-3.11 written out in this file, Euler at 5 s, levels
  clipped to [0, tank height], the parameters of :class:`QuadrupleTankParams`;
* (b) :func:`~psvrl.envs.plants.quadruple_tank.euler_step` on ``[N, 4]`` tensors, eager;
* (c) the same under :func:`torch.compile` (the first call, which compiles, is timed
  separately and left out of the rate);
* (d) ``env.step_and_maybe_reset`` of :func:`~psvrl.envs.qt_factory.make_qt_env` (the plant env
  and the task's transforms) with a zero action; then the plant env alone, the plant env
  with ``compile_core=True``, and, as the ceiling, TorchRL's own bookkeeping with a
  ``_step`` that returns a ready TensorDict;

then A2C training frames/s of the default training config (``python -m psvrl.train`` in a
subprocess, ``collector.total_frames=200000 eval_every=0 algo.critic_warmup_batches=0
progress=false``, plus any ``--train-override``; without the warm-up every batch updates actor
and critic, as after the default's first 25 batches) and that subprocess's peak resident memory.

Timings on a shared 2-core machine vary by 30-40 % between runs: compare the ratios of one
run. The rates exclude resets (each timed repeat starts from a fresh ``reset``); the cost
of a full reset is printed below the table. Torch runs with one intra-op thread unless
``--threads`` says otherwise: with other jobs on the cores, two threads made the eager
plant step many times slower.

Examples:
    python -m benchmarks.qt_throughput
    python -m benchmarks.qt_throughput --quick --json qt_bench.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase

from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams, euler_step
from psvrl.envs.qt_factory import make_qt_env
from psvrl.envs.quadruple_tank import QuadrupleTankEnv
from psvrl.tasks.qt_servo_schema import QTTaskConfig

__all__ = [
    "ROWS",
    "bench_env",
    "bench_euler",
    "bench_numpy",
    "bench_training",
    "format_table",
    "main",
    "numpy_qt_step",
    "run_benchmarks",
]

SIZES = (1, 64, 1024, 4096)
QUICK_SIZES = (1, 64)
TARGET_ENV_STEPS_PER_S = 20e6  # the goal for the TorchRL env at N = 4096
TARGET_SIZE = 4096

# Row keys in table order, with their labels.
ROWS: dict[str, str] = {
    "numpy": "(a) numpy, one env at a time",
    "euler_eager": "(b) `euler_step`, eager",
    "euler_compiled": "(c) `euler_step`, `torch.compile`",
    "env_task": "(d) `make_qt_env(...).step_and_maybe_reset`",
    "env_plant": "(d) plant env alone (`QuadrupleTankEnv`)",
    "env_plant_compiled": "(d) plant env, `compile_core=True`",
    "env_bookkeeping": "(ref) EnvBase bookkeeping only (ready-made `_step`)",
}


# ------------------------------------------------------------------ (a) numpy, one env
def numpy_qt_step(h: np.ndarray, v: np.ndarray, params: QuadrupleTankParams, dt: float = 5.0) -> np.ndarray:
    """One explicit Euler step of eqs 3.8-3.11 for one env: ``h`` (4,) cm, ``v`` (2,) V."""
    p = params
    out = np.array([p.a1, p.a2, p.a3, p.a4]) * np.sqrt(2.0 * p.g * np.maximum(h, 0.0))  # cm^3/s
    inflow = np.array(
        [
            out[2] + p.gamma1 * p.k1 * v[0],  # eq 3.8
            out[3] + p.gamma2 * p.k2 * v[1],  # eq 3.9
            (1.0 - p.gamma2) * p.k2 * v[1],  # eq 3.10
            (1.0 - p.gamma1) * p.k1 * v[0],  # eq 3.11
        ]
    )
    dh = (inflow - out) / np.array([p.A1, p.A2, p.A3, p.A4])
    return np.minimum(np.maximum(h + dt * dh, 0.0), p.tank_height)


def _initial_levels(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Levels near the nominal operating point and voltages 2-4 V, seeded."""
    rng = np.random.default_rng(0)
    h = np.array([10.5, 15.9, 4.6, 6.5]) + rng.uniform(-2.0, 2.0, size=(n, 4))
    v = rng.uniform(2.0, 4.0, size=(n, 2))
    return h, v


def bench_numpy(n: int, env_steps: int = 20_000, repeats: int = 5) -> float:
    """Env-steps/s of :func:`numpy_qt_step` stepping ``n`` envs one after another."""
    params = QuadrupleTankParams()
    h, v = _initial_levels(n)
    sweeps = max(1, env_steps // n)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(sweeps):
            for i in range(n):
                h[i] = numpy_qt_step(h[i], v[i], params)
        times.append(time.perf_counter() - start)
    return sweeps * n / statistics.median(times)


# ------------------------------------------------------------------ (b), (c) batched plant
def bench_euler(n: int, steps: int, repeats: int = 5, compiled: bool = False) -> tuple[float, float | None]:
    """Env-steps/s of :func:`euler_step` on ``[n, 4]`` levels, and the compiling call's seconds."""
    params = QuadrupleTankParams().to_tensordict((n,))
    h_np, v_np = _initial_levels(n)
    h0 = torch.as_tensor(h_np, dtype=torch.float32)
    v = torch.as_tensor(v_np, dtype=torch.float32)
    step = euler_step
    first_call = None
    if compiled:
        torch._dynamo.reset()  # each size compiles on its own, so the compile times compare
        step = torch.compile(euler_step, dynamic=False)
        start = time.perf_counter()
        step(h0, v, params, 5.0)
        first_call = time.perf_counter() - start
    times = []
    with torch.no_grad():
        for _ in range(repeats):
            h = h0
            for _ in range(3):
                h = step(h, v, params, 5.0)
            start = time.perf_counter()
            for _ in range(steps):
                h = step(h, v, params, 5.0)
            times.append(time.perf_counter() - start)
    return steps * n / statistics.median(times), first_call


# ------------------------------------------------------------------ (d) TorchRL env
class _BookkeepingOnlyEnv(QuadrupleTankEnv):
    """The plant env with a ``_step`` that hands back a ready TensorDict.

    What is left is what TorchRL's ``step_and_maybe_reset`` costs by itself (``step``,
    ``_step_proc_data``, ``step_mdp``, ``maybe_reset``): the ceiling of any env written on
    ``EnvBase`` with these keys.
    """

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        ready = self.__dict__.get("_ready")
        if ready is None:
            ready = self.__dict__["_ready"] = QuadrupleTankEnv._step(self, tensordict)
        return ready.copy()


def default_task() -> dict:
    """The training default's task: ``psvrl/conf/task/qt_servo.yaml`` over the ``QTTaskConfig`` schema."""
    from omegaconf import OmegaConf

    yaml = OmegaConf.load(Path(__file__).resolve().parents[1] / "psvrl" / "conf" / "task" / "qt_servo.yaml")
    yaml.pop("defaults", None)
    return OmegaConf.to_container(OmegaConf.merge(OmegaConf.structured(QTTaskConfig), yaml), resolve=True)


def _make_env(kind: str, n: int):
    if kind == "env_task":
        return make_qt_env(default_task(), num_envs=n, seed=0)
    if kind == "env_plant":
        return QuadrupleTankEnv(batch_size=(n,), seed=0, initial="random")
    if kind == "env_plant_compiled":
        return QuadrupleTankEnv(batch_size=(n,), seed=0, initial="random", compile_core=True)
    if kind == "env_bookkeeping":
        return _BookkeepingOnlyEnv(batch_size=(n,), seed=0, initial="random")
    raise ValueError(f"unknown env benchmark {kind!r}")


def bench_env(kind: str, n: int, steps: int, repeats: int = 5) -> dict:
    """Env-steps/s of ``step_and_maybe_reset`` with a zero action, plus first-step and reset times.

    Each repeat starts from a fresh full reset (timed on its own), so the rate is that of
    stepping; ``steps`` must stay below the episode length (1800) so that no automatic
    reset falls inside the timed loop.
    """
    env = _make_env(kind, n)
    action = torch.zeros(*env.batch_size, 2)
    times, resets = [], []
    first_step = None
    with torch.no_grad():
        env.reset()  # the first reset of an env also fills TorchRL's caches of keys and specs
        for _ in range(repeats):
            start = time.perf_counter()
            td = env.reset()
            resets.append(time.perf_counter() - start)
            td["action"] = action
            start = time.perf_counter()
            _, td = env.step_and_maybe_reset(td)
            if first_step is None:
                first_step = time.perf_counter() - start  # compiles where the env compiles
            for _ in range(2):
                td["action"] = action
                _, td = env.step_and_maybe_reset(td)
            start = time.perf_counter()
            for _ in range(steps):
                td["action"] = action
                _, td = env.step_and_maybe_reset(td)
            times.append(time.perf_counter() - start)
    return {
        "env_steps_per_s": steps * n / statistics.median(times),
        "first_step_s": first_step,
        "reset_ms": 1e3 * statistics.median(resets),
    }


# ------------------------------------------------------------------ A2C training
# Starts the training run and reports its exit status and ru_maxrss. Linux carries the
# peak RSS across exec, and a child forked from this process starts out mapping all of this
# process's memory (hundreds of MB after the N = 4096 rows), so the training run is forked
# from this small fresh interpreter instead; its own peak is then what gets reported.
_LAUNCHER = """
import json, os, subprocess, sys
proc = subprocess.Popen(sys.argv[2:])
_, status, usage = os.wait4(proc.pid, 0)
with open(sys.argv[1], "w") as out:
    json.dump({"returncode": os.waitstatus_to_exitcode(status), "ru_maxrss_kib": usage.ru_maxrss}, out)
"""


def bench_training(total_frames: int = 200_000, overrides: Sequence[str] = (), timeout_s: float = 1800.0) -> dict:
    """A2C training with the default config in a subprocess: frames/s and its peak RSS.

    The peak resident set size is ``ru_maxrss`` of the training process as its parent's
    ``os.wait4`` sees it, so it is the run's own, not this process's (see ``_LAUNCHER``).
    """
    with tempfile.TemporaryDirectory(prefix="qt-bench-train-") as tmp:
        run_dir, usage_path, log_path = Path(tmp) / "run", Path(tmp) / "usage.json", Path(tmp) / "train.log"
        args = [
            f"collector.total_frames={int(total_frames)}",
            "eval_every=0",
            "algo.critic_warmup_batches=0",  # time full A2C updates, not critic-only ones
            "progress=false",
            *overrides,
        ]
        train = [sys.executable, "-m", "psvrl.train", *args, f"hydra.run.dir={run_dir}"]
        start = time.perf_counter()
        with log_path.open("w") as log:
            launcher = subprocess.Popen(
                [sys.executable, "-c", _LAUNCHER, str(usage_path), *train],
                cwd=tmp, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
            )  # fmt: skip
            try:
                launcher.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(launcher.pid, signal.SIGKILL)  # the launcher and the training run
                launcher.wait()
        wall = time.perf_counter() - start
        usage = json.loads(usage_path.read_text()) if usage_path.exists() else {"returncode": launcher.returncode}
        result = {
            "command": "python -m psvrl.train " + " ".join(args),
            "returncode": usage["returncode"],
            "wall_s": round(wall, 1),
            "peak_rss_mb": round(usage["ru_maxrss_kib"] / 1024, 1) if "ru_maxrss_kib" in usage else None,
        }
        eval_path = run_dir / "eval.json"
        if result["returncode"] != 0 or not eval_path.exists():
            result["error"] = log_path.read_text()[-2000:]
            return result
        evaluation = json.loads(eval_path.read_text())
        config = OmegaConf.load(run_dir / "config.yaml")  # the resolved config the run used
        result["config"] = {
            key: OmegaConf.to_container(config[key]) if OmegaConf.is_config(config[key]) else config[key]
            for key in ("collector", "num_threads", "model")
            if key in config
        }
    frames = int(evaluation["frames"])
    train_wall = float(evaluation["train_wall_s"])
    result.update(
        frames=frames,
        train_wall_s=train_wall,
        frames_per_s=frames / train_wall if train_wall > 0 else None,  # the run rounds its wall time
        peak_rss_mb_reported_by_run=evaluation.get("peak_rss_mb"),
    )
    return result


# ------------------------------------------------------------------ orchestration
def steps_for(n: int, budget: int = 1_000_000, lo: int = 50, hi: int = 1000) -> int:
    """Timed steps per repeat: about ``budget`` env-steps, within ``[lo, hi]`` steps."""
    return max(lo, min(hi, budget // n))


def run_benchmarks(
    sizes: Sequence[int] = SIZES,
    *,
    repeats: int = 5,
    step_budget: int = 1_000_000,
    max_steps: int = 1000,
    numpy_env_steps: int = 20_000,
    compile: bool = True,
    train_frames: int | None = 200_000,
    train_overrides: Sequence[str] = (),
    log: Callable[[str], None] | None = None,
) -> dict:
    """Run every row at every size; returns a JSON-ready dict (see :func:`format_table`)."""
    say = log or (lambda _msg: None)
    rates: dict[str, dict[str, float]] = {key: {} for key in ROWS}
    extra: dict[str, dict[str, dict]] = {"compile_s": {}, "env": {}}
    load_before = os.getloadavg()
    for n in sizes:
        steps = steps_for(n, step_budget, hi=max_steps)
        say(f"N={n}: numpy")
        rates["numpy"][str(n)] = bench_numpy(n, numpy_env_steps, repeats)
        say(f"N={n}: euler_step eager")
        rates["euler_eager"][str(n)], _ = bench_euler(n, steps, repeats)
        if compile:
            say(f"N={n}: euler_step compiled")
            rates["euler_compiled"][str(n)], first = bench_euler(n, steps, repeats, compiled=True)
            extra["compile_s"][str(n)] = first
        for kind in ("env_task", "env_plant", "env_plant_compiled", "env_bookkeeping"):
            if kind == "env_plant_compiled" and not compile:
                continue
            say(f"N={n}: {kind}")
            out = bench_env(kind, n, steps, repeats)
            rates[kind][str(n)] = out.pop("env_steps_per_s")
            extra["env"].setdefault(kind, {})[str(n)] = out
    training = None
    if train_frames:
        say(f"A2C training, {train_frames} frames (subprocess)")
        training = bench_training(train_frames, train_overrides)
    baseline = rates["numpy"].get("1") or next(iter(rates["numpy"].values()))
    return {
        "sizes": [int(n) for n in sizes],
        "env_steps_per_s": {k: v for k, v in rates.items() if v},
        "baseline_env_steps_per_s": baseline,
        "compile_first_call_s": extra["compile_s"],
        "env_details": extra["env"],
        "training": training,
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "cpu_count": os.cpu_count(),
            "loadavg_before": [round(x, 2) for x in load_before],
            "loadavg_after": [round(x, 2) for x in os.getloadavg()],
        },
        "settings": {"repeats": repeats, "step_budget": step_budget, "max_steps": max_steps},
    }


def _rate(x: float) -> str:
    for scale, unit in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if x >= scale:
            return f"{x / scale:.3g} {unit}/s"
    return f"{x:.3g} /s"


def format_table(results: dict) -> str:
    """The Markdown table of :func:`run_benchmarks` results, with the notes below it."""
    sizes = [str(n) for n in results["sizes"]]
    base = results["baseline_env_steps_per_s"]
    lines = [
        "| env-steps/s (× numpy one-env) | " + " | ".join(f"N = {n}" for n in sizes) + " |",
        "|---|" + "---:|" * len(sizes),
    ]
    for key, label in ROWS.items():
        row = results["env_steps_per_s"].get(key)
        if not row:
            continue
        cells = [f"{_rate(row[n])} ({row[n] / base:.3g}×)" if n in row else "–" for n in sizes]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    compile_s = results.get("compile_first_call_s") or {}
    if compile_s:
        cells = [f"{compile_s[n]:.1f} s" if n in compile_s else "–" for n in sizes]
        lines.append("| (c) compiling call, not in the rate | " + " | ".join(cells) + " |")
    resets = (results.get("env_details") or {}).get("env_task", {})
    if resets:
        cells = [f"{resets[n]['reset_ms']:.1f} ms" if n in resets else "–" for n in sizes]
        lines.append("| (d) one full reset, not in the rate | " + " | ".join(cells) + " |")
    notes = [""]
    if str(TARGET_SIZE) in results["env_steps_per_s"].get("env_task", {}):
        task = results["env_steps_per_s"]["env_task"][str(TARGET_SIZE)]
        plant = results["env_steps_per_s"]["env_plant"][str(TARGET_SIZE)]
        ceiling = results["env_steps_per_s"]["env_bookkeeping"][str(TARGET_SIZE)]
        notes.append(
            f"Target {_rate(TARGET_ENV_STEPS_PER_S)} through the TorchRL env at N = {TARGET_SIZE}: "
            f"task env {_rate(task)} ({'met' if task >= TARGET_ENV_STEPS_PER_S else 'not met'}), "
            f"plant env {_rate(plant)} ({'met' if plant >= TARGET_ENV_STEPS_PER_S else 'not met'}); "
            f"EnvBase bookkeeping alone allows {_rate(ceiling)}."
        )
    training = results.get("training")
    if training:
        if training.get("returncode") == 0 and training.get("frames_per_s"):
            config = training.get("config", {})
            collector = config.get("collector", {})
            workers, envs = collector.get("num_workers"), collector.get("envs_per_worker")
            setup = (
                f"collector {collector.get('kind')}, {workers} x {envs} envs, "
                f"{collector.get('frames_per_batch')} frames a batch, num_threads={config.get('num_threads')}"
            )
            notes.append(
                f"A2C training (`{training['command']}`; {setup}): {training['frames_per_s']:,.0f} frames/s "
                f"({training['frames']:,} frames in {training['train_wall_s']} s of training loop, "
                f"{training['wall_s']} s in all), peak RSS {training['peak_rss_mb']:,.0f} MB."
            )
        else:
            notes.append(f"A2C training failed (exit {training.get('returncode')}): see the JSON's training.error.")
    machine = results["machine"]
    notes.append(
        f"torch {machine['torch']}, {machine['torch_threads']} intra-op thread(s), {machine['cpu_count']} CPUs, "
        f"load average {machine['loadavg_before'][0]} before / {machine['loadavg_after'][0]} after; "
        f"medians of {results['settings']['repeats']} repeats."
    )
    return "\n".join(lines + notes)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Quadruple-tank throughput benchmark (see the module docstring).")
    parser.add_argument("--quick", action="store_true", help="small sizes and few steps: a smoke run of a minute")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH", help="also write the results here")
    parser.add_argument("--sizes", type=lambda s: [int(x) for x in s.split(",")], default=None, help="e.g. 1,64,1024")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats per cell (median reported)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--train-frames", type=int, default=None, help="A2C frames (default 200000; quick 12800)")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile rows")
    parser.add_argument("--no-train", action="store_true", help="skip the A2C training run")
    parser.add_argument(
        "--train-override", action="append", default=[], metavar="KEY=VALUE",
        help="extra Hydra override for the training run, e.g. num_threads=1 (repeatable)",
    )  # fmt: skip
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    sizes = args.sizes or (QUICK_SIZES if args.quick else SIZES)
    repeats = args.repeats or (2 if args.quick else 5)
    train_frames = None if args.no_train else (args.train_frames or (12_800 if args.quick else 200_000))
    results = run_benchmarks(
        sizes,
        repeats=repeats,
        step_budget=20_000 if args.quick else 1_000_000,
        max_steps=100 if args.quick else 1000,
        numpy_env_steps=2_000 if args.quick else 20_000,
        compile=not args.no_compile,
        train_frames=train_frames,
        train_overrides=args.train_override,
        log=lambda msg: print(f"... {msg}", file=sys.stderr, flush=True),
    )
    results["settings"].update(quick=args.quick, threads=args.threads, train_frames=train_frames)
    print(format_table(results))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1))
    training = results.get("training")
    return 1 if training and training.get("returncode") != 0 else 0


if __name__ == "__main__":
    sys.exit(main())
