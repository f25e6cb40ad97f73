"""psvrl's gymnasium envs as gymnasium and Stable-Baselines3 users meet them, against pc-gym.

``python -m benchmarks.gym_clients`` (needs the ``bench`` extra: stable-baselines3, pcgym)
prints, all measured in one run:

* env-steps/s with random actions in [-1, 1] (drawn beforehand, resets included where an
  episode ends) of ``gymnasium.make(id)`` (the wrappers gymnasium adds included) for
  ``psvrl/QuadrupleTank-v0`` and ``psvrl/PSVInterface-v0``, beside pc-gym's ``four_tank``
  (casadi integration; the set-up of pc-gym's own four-tank example: 60 steps over 1000 s,
  setpoints on h3, h4; an episode also ends where its integrator fails, see
  :class:`EndOnIntegratorFailure`), the baseline of every ratio;
* for one copy, the quadruple tank's step alone in Python floats (the single env's path),
  numpy (the vector env's) and one-thread torch (the TorchRL env's ``_step_core``): why the
  single env computes in floats;
* for one copy, the PSV's hour (60 one-minute plant iterations, inputs held) in Python
  floats (:mod:`psvrl.envs.plants.psv_scalar`, the single env's path) and one-thread torch
  (``step_from_coefficients`` at batch size ``()``, the TorchRL env's): why the single env's
  hour runs on floats;
* at batch size ``()``, steps/s of the TorchRL task env's ``step`` (TensorDict bookkeeping
  and transforms) and of its plant env's ``_step`` alone: what a gym step would cost if it
  called the TorchRL env (the PSV single env did until its hour moved to floats);
* env-steps/s of the vector envs (``gymnasium.make_vec(id, num_envs=N,
  vectorization_mode="vector_entry_point")``) at N = 1, 16, 256, 1024, and the seconds of
  their first reset;
* SB3 PPO training frames/s (``model.learn``) on psvrl's vector env through
  :func:`psvrl.sb3.make_sb3_vec_env` beside SB3 PPO on pc-gym's four_tank in SB3's
  ``DummyVecEnv`` with the same number of envs and the same PPO settings.

Timings on a shared machine vary by 30-40 % between runs: compare the ratios of one run.
Torch runs with one thread.

Examples:
    python -m benchmarks.gym_clients
    python -m benchmarks.gym_clients --quick --json gym_bench.json
    python -m benchmarks.gym_clients --ppo-vs-pi 1000000   # docs/gymnasium.md's SB3 example
    python -m benchmarks.gym_clients --psv-compile 1 10     # what limits the PSV single env
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import gymnasium
import numpy as np
import torch

import psvrl.gym  # noqa: F401  (registers the ids)
from psvrl.envs.qt_factory import make_qt_env
from psvrl.envs.quadruple_tank import _step_core
from psvrl.gym_qt import _QTCopies, _QTOne, task_dict
from psvrl.tasks.qt_servo_schema import QTTaskConfig

__all__ = [
    "EndOnIntegratorFailure",
    "bench_one_copy",
    "bench_ppo",
    "bench_single",
    "bench_torchrl_step",
    "bench_vector",
    "format_ppo_vs_pi",
    "format_report",
    "main",
    "pcgym_four_tank",
    "ppo_vs_pi",
    "psv_compiled_minutes",
]

QT, PSV = "psvrl/QuadrupleTank-v0", "psvrl/PSVInterface-v0"
SIZES = (1, 16, 256, 1024)
QUICK_SIZES = (1, 16)


class EndOnIntegratorFailure(gymnasium.Wrapper):
    """Ends pc-gym's episode (truncated, reward 0, the last observation) where casadi's CVODES fails.

    pc-gym's four_tank takes ``sqrt(2 g h)`` of every level without a clip; a policy that
    holds a pump near 0 V empties a tank within a few of its 16.7 s steps and the integrator
    stops with ``CV_REPTD_RHSFUNC_ERR``. Early PPO policies do that, so without this wrapper
    SB3 PPO on four_tank crashes. The failed call is timed with the rest.
    """

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._last = obs
        return obs, info

    def step(self, action):
        try:
            obs, reward, terminated, truncated, info = self.env.step(action)
        except RuntimeError:
            return self._last, 0.0, False, True, {"integrator_failure": True}
        self._last = obs
        return obs, reward, terminated, truncated, info


def pcgym_four_tank() -> gymnasium.Env:
    """pc-gym's ``four_tank`` as its own four-tank example sets it up (casadi, 60 steps of 1000/60 s).

    Wrapped in :class:`EndOnIntegratorFailure`.
    """
    import pcgym

    nsteps, tsim = 60, 1000
    setpoints = {"h3": [0.5] * 30 + [0.1] * 30, "h4": [0.2] * 30 + [0.3] * 30}
    params = {
        "N": nsteps,
        "tsim": tsim,
        "SP": setpoints,
        "o_space": {"low": np.zeros(6), "high": np.full(6, 0.5)},
        "a_space": {"low": np.zeros(2), "high": np.full(2, 10.0)},
        "x0": np.array([0.141, 0.112, 0.072, 0.42, 0.5, 0.2]),
        "model": "four_tank",
        "normalise_a": True,
        "normalise_o": True,
        "noise": True,
        "noise_percentage": 0.001,
        "integration_method": "casadi",
    }
    return EndOnIntegratorFailure(pcgym.make_env(params))


def _rate(step: Callable[[int], None], seconds: float, per_call: int = 1) -> float:
    """Calls of ``step(i)`` per second over about ``seconds`` (after one warm-up call), times ``per_call``."""
    step(0)
    calls, start = 0, time.perf_counter()
    while True:
        for _ in range(64):
            step(calls)
            calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return calls * per_call / elapsed


def bench_single(make: Callable[[], gymnasium.Env], seconds: float) -> float:
    """Env-steps/s of one gymnasium env under random actions, resetting where an episode ends."""
    env = make()
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (4096, *env.action_space.shape)).astype(np.float32)

    def step(i: int) -> None:
        _, _, terminated, truncated, _ = env.step(actions[i % 4096])
        if terminated or truncated:
            env.reset()

    return _rate(step, seconds)


def bench_vector(env_id: str, n: int, seconds: float, **kwargs) -> tuple[float, float]:
    """Env-steps/s of the vector env of ``env_id`` with ``n`` copies, and its first reset's seconds."""
    env = gymnasium.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **kwargs)
    start = time.perf_counter()
    env.reset(seed=0)
    reset_s = time.perf_counter() - start
    actions = np.random.default_rng(0).uniform(-1, 1, (64, *env.action_space.shape)).astype(np.float32)
    return _rate(lambda i: env.step(actions[i % 64]), seconds, per_call=n), reset_s


def bench_one_copy(seconds: float) -> dict[str, float]:
    """Steps/s of the quadruple tank's step alone for one copy: floats, numpy, one-thread torch."""
    task = task_dict(QTTaskConfig(), None)
    one = _QTOne(task, 0)
    one.reset_copy(0, 0)
    copies = _QTCopies(task, 1, 0)
    copies.reset_copies(np.ones(1, bool))
    a = np.zeros((1, 2), np.float32)
    env = make_qt_env(task, num_envs=1, seed=0).base_env
    td = env.reset()
    v_min, v_max, coeffs = env._step_constants()
    args = (
        td["plant", "h"],
        td["plant", "v"],
        td["time_step"],
        td["setpoint", "h"],
        torch.zeros(1, 2),
        env.schedule,
        env._copy_index,
        None,
        v_min,
        v_max,
        coeffs,
        env.dt,
        env.substeps,
        env.dv_max,
        env.reward_lambda,
        0.0,
    )

    def floats(i: int) -> None:
        one.step_one(0.0, 0.0, None)
        one._t = 0  # stay inside the episode

    def numpy_step(i: int) -> None:
        copies.step(a, None)
        copies.t[:] = 0

    return {
        "floats": _rate(floats, seconds),
        "numpy": _rate(numpy_step, seconds),
        "torch": _rate(lambda i: _step_core(*args), seconds),
    }


def _psv_start(dtype: torch.dtype):
    """The PSV plant env of batch size ``()`` at its reset, with the reset's state and inputs."""
    from psvrl.envs.psv_factory import make_psv_env
    from psvrl.tasks.psv_interface_schema import PSVTaskConfig

    base = make_psv_env(PSVTaskConfig(episode_hours=10), num_envs=0, seed=0, dtype=dtype).base_env
    td = base._reset(None)
    fractions, flow = base._ore_at(td["time_step"], 0)
    return base, base._state_of(td), base._inputs(td["plant", "F_m"], td["plant", "F_t"], flow, fractions)


def bench_psv_one_copy(seconds: float) -> dict[str, float]:
    """Hours/s of the PSV's 60 one-minute iterations for one copy: floats against torch at batch ``()``."""
    from psvrl.envs.plants.psv import step_from_coefficients
    from psvrl.envs.plants.psv_scalar import minute, scalar_coefficients, scalar_state

    base, state, inputs = _psv_start(torch.float64)
    c, sc, start = base._coeffs, scalar_coefficients(base._coeffs), scalar_state(state)
    args = (
        float(inputs.middlings_flow),
        float(inputs.tailings_flow),
        float(inputs.ore_flow),
        base._flood_flow,
        inputs.ore.tolist(),
    )

    def floats(i: int) -> None:
        s = start
        for _ in range(60):
            s = minute(s, *args, sc, base.plant_dt)[0]

    def torch_hour(i: int) -> None:
        s = state
        for _ in range(60):
            s = step_from_coefficients(s, inputs, c, base.plant_dt)[0]

    return {"floats": _rate(floats, seconds), "torch": _rate(torch_hour, seconds)}


def bench_torchrl_step(make_env: Callable, seconds: float) -> dict[str, float]:
    """Steps/s at batch size ``()`` of the TorchRL task env (``env.step``, transforms included)
    and of its plant env's ``_step`` alone, per env step (the PSV: 60 plant steps an hour)."""
    env = make_env()
    td = env.reset()
    td["action"] = torch.zeros(env.action_spec.shape)
    base = env.base_env
    plain = base._reset(None)
    # the plant env's own actions: the PSV's are flow commands, held at the flows in force
    for key in base.full_action_spec.keys(True, True):
        held = ("plant", key[-1]) if isinstance(key, tuple) else None
        if held is not None and held in plain.keys(True, True):
            plain.set(key, plain.get(held).clone())
        else:
            plain.set(key, base.full_action_spec[key].zero())
    # plant steps per env step (the PSV's hour is 60 plant-env steps, MultiRateHold): the plant
    # env's rate is reported per env step, so the columns compare the same unit of work
    inner = getattr(base, "steps_per_hour", 1)
    return {
        "torchrl_env_step": _rate(lambda i: env.step(td.clone(False)), seconds),
        "plant_env_step": _rate(lambda i: base._step(plain), seconds) / inner,
    }


def bench_ppo(make_venv: Callable[[], object], frames: int, **ppo_kwargs) -> float:
    """SB3 PPO training frames/s (``learn``, rollouts and updates) on the VecEnv ``make_venv()`` gives."""
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", make_venv(), seed=0, device="cpu", **ppo_kwargs)
    start = time.perf_counter()
    model.learn(frames)
    return frames / (time.perf_counter() - start)


def _pcgym_venv(n: int):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    return VecMonitor(DummyVecEnv([pcgym_four_tank for _ in range(n)]))


def ppo_vs_pi(frames: int, n_envs: int = 64, seed: int = 0) -> dict:
    """docs/gymnasium.md's SB3 example: PPO on the vector env, then psvrl's metrics beside ``policy=pi``.

    Both run one deterministic episode of the standard schedule through the TorchRL task env
    (:func:`psvrl.experiment.evaluate_policy`, Tables 3.3-3.4 metrics).
    """
    import dataclasses

    from stable_baselines3 import PPO

    from psvrl.experiment import evaluate_policy
    from psvrl.policies import make_policy
    from psvrl.sb3 import as_torchrl_policy, make_sb3_vec_env

    venv = make_sb3_vec_env(QT, n_envs=n_envs, seed=seed)
    start = time.perf_counter()
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=1024, seed=seed, device="cpu").learn(frames)
    seconds = time.perf_counter() - start
    task = dataclasses.asdict(QTTaskConfig())
    env = make_qt_env(task, setpoints="standard")
    ppo, _ = evaluate_policy(env, as_torchrl_policy(model, env))
    pi_env, pi, _ = make_policy("pi", task, make_qt_env(task, setpoints="standard"))
    pi_metrics, _ = evaluate_policy(pi_env, pi)
    return {"frames": frames, "n_envs": n_envs, "train_s": seconds, "ppo": ppo, "pi": pi_metrics}


def format_ppo_vs_pi(res: dict) -> str:
    lines = [
        f"SB3 PPO, {res['frames']:,} frames on {res['n_envs']} copies ({res['train_s']:.0f} s), standard schedule:",
        "| policy | MSE h1 | MSE h2 | IAE h1 | IAE h2 | episode return |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name in ("ppo", "pi"):
        m = res[name]
        lines.append(
            f"| {name} | {m['h1']['mse']:.3f} | {m['h2']['mse']:.3f} | {m['h1']['iae']:.0f} | "
            f"{m['h2']['iae']:.0f} | {m['episode_return']:.0f} |"
        )
    return "\n".join(lines)


def psv_compiled_minutes(minutes: int, calls: int = 200) -> dict:
    """What ``torch.compile`` makes of ``minutes`` one-minute PSV plant iterations at batch size ``()``.

    The plant's ``step_from_coefficients`` repeated ``minutes`` times (inputs held), compiled
    whole (``fullgraph=True``): the compile's seconds and the microseconds per iteration after
    it, beside eager. An hour is 60 iterations; 500 hours/s needs about 33 µs an iteration.
    """
    from psvrl.envs.plants.psv import step_from_coefficients

    base, state, inputs = _psv_start(torch.float32)

    def chunk(state, inputs):
        for _ in range(minutes):
            state, _ = step_from_coefficients(state, inputs, base._coeffs, base.plant_dt, base.substeps)
        return state

    def per_iteration_us(fn) -> float:
        start = time.perf_counter()
        for _ in range(calls):
            fn(state, inputs)
        return (time.perf_counter() - start) / calls / minutes * 1e6

    eager = per_iteration_us(chunk)
    compiled = torch.compile(chunk, dynamic=False, fullgraph=True)
    start = time.perf_counter()
    compiled(state, inputs)
    compile_s = time.perf_counter() - start
    return {"minutes": minutes, "compile_s": compile_s, "eager_us": eager, "compiled_us": per_iteration_us(compiled)}


def run(quick: bool = False, seconds: float = 2.0, ppo_envs: int = 16, ppo_frames: int = 8192) -> dict:
    """Every measurement of the report, in one process."""
    from psvrl.sb3 import make_sb3_vec_env

    sizes = QUICK_SIZES if quick else SIZES
    out: dict = {"single": {}, "vector": {}, "ppo": {}}
    out["single"]["pcgym_four_tank"] = bench_single(pcgym_four_tank, seconds)
    out["single"][QT] = bench_single(lambda: gymnasium.make(QT), seconds)
    out["single"][PSV] = bench_single(lambda: gymnasium.make(PSV), seconds)
    out["one_copy"] = bench_one_copy(seconds / 2)
    out["psv_one_copy"] = bench_psv_one_copy(seconds)
    from psvrl.envs.psv_factory import make_psv_env
    from psvrl.tasks.psv_interface_schema import PSVTaskConfig

    out["torchrl"] = {
        QT: bench_torchrl_step(lambda: make_qt_env(QTTaskConfig(), num_envs=0, seed=0), seconds / 2),
        PSV: bench_torchrl_step(lambda: make_psv_env(PSVTaskConfig(), num_envs=0, seed=0), 3 * seconds),
    }
    for env_id in (QT, PSV):
        if gymnasium.spec(env_id).vector_entry_point is None:
            continue
        out["vector"][env_id] = {}
        for n in sizes:
            rate, reset_s = bench_vector(env_id, n, seconds)
            out["vector"][env_id][n] = {"steps_per_s": rate, "reset_s": reset_s}
    n, frames = ppo_envs, ppo_frames
    settings = {"n_steps": max(frames // (4 * n), 8), "batch_size": 256, "n_epochs": 4}
    out["ppo"] = {
        "n_envs": n,
        "frames": frames,
        "settings": settings,
        "pcgym_four_tank": bench_ppo(lambda: _pcgym_venv(n), frames, **settings),
        QT: bench_ppo(lambda: make_sb3_vec_env(QT, n_envs=n, seed=0), frames, **settings),
    }
    out["machine"] = {
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
    }
    return out


def _times(ratio: float) -> str:
    return f"{ratio:,.0f}" if ratio >= 100 else f"{ratio:.1f}" if ratio >= 1 else f"{ratio:.3f}"


def format_report(res: dict) -> str:
    """Markdown tables of :func:`run`'s results, every rate also as a multiple of pc-gym's."""
    base = res["single"]["pcgym_four_tank"]
    lines = ["| env (one copy, `gymnasium.make`) | steps/s | × pc-gym four_tank |", "|---|---:|---:|"]
    for name, rate in res["single"].items():
        lines.append(f"| {name} | {rate:,.0f} | {_times(rate / base)} |")
    one = res["one_copy"]
    lines += ["", "| QT step alone, one copy | steps/s | × torch |", "|---|---:|---:|"]
    for name in ("floats", "numpy", "torch"):
        lines.append(f"| {name} | {one[name]:,.0f} | {one[name] / one['torch']:.1f} |")
    psv = res["psv_one_copy"]
    lines += ["", "| PSV hour alone (60 iterations), one copy | hours/s | × torch |", "|---|---:|---:|"]
    for name in ("floats", "torch"):
        lines.append(f"| {name} | {psv[name]:,.0f} | {psv[name] / psv['torch']:.1f} |")
    lines += [
        "",
        "| batch `()`, one env step | TorchRL `env.step` steps/s | plant env `_step` alone, per env step | gym env steps/s |",
        "|---|---:|---:|---:|",
    ]
    for env_id, row in res["torchrl"].items():
        lines.append(
            f"| {env_id} | {row['torchrl_env_step']:,.0f} | {row['plant_env_step']:,.0f} | "
            f"{res['single'][env_id]:,.0f} |"
        )
    lines += [
        "",
        "| vector env (`make_vec`, vector_entry_point) | N | steps/s | × pc-gym four_tank | first reset s |",
        "|---|---:|---:|---:|---:|",
    ]
    for env_id, rows in res["vector"].items():
        for n, row in rows.items():
            lines.append(
                f"| {env_id} | {n} | {row['steps_per_s']:,.0f} | {_times(row['steps_per_s'] / base)} | "
                f"{row['reset_s']:.3f} |"
            )
    ppo = res["ppo"]
    s = ppo["settings"]
    lines += [
        "",
        (
            f"| SB3 PPO, {ppo['n_envs']} envs, {ppo['frames']} frames (n_steps={s['n_steps']}, "
            f"batch_size={s['batch_size']}, n_epochs={s['n_epochs']}) | frames/s | × pc-gym |"
        ),
        "|---|---:|---:|",
    ]
    for name in ("pcgym_four_tank", QT):
        label = "pc-gym four_tank in `DummyVecEnv`" if name == "pcgym_four_tank" else f"{name} via `psvrl.sb3`"
        lines.append(f"| {label} | {ppo[name]:,.0f} | {ppo[name] / ppo['pcgym_four_tank']:.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="N = 1, 16 only, shorter timings, fewer PPO frames")
    parser.add_argument("--seconds", type=float, default=None, help="seconds per timed row (default 2, quick 0.5)")
    parser.add_argument("--ppo-envs", type=int, default=16)
    parser.add_argument("--ppo-frames", type=int, default=None, help="default 8192 (quick 1024)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    parser.add_argument(
        "--psv-compile",
        type=int,
        nargs="+",
        default=None,
        metavar="MINUTES",
        help="instead: torch.compile of MINUTES PSV plant iterations (compile s, µs per iteration)",
    )
    parser.add_argument(
        "--ppo-vs-pi",
        type=int,
        default=None,
        metavar="FRAMES",
        help="instead: docs/gymnasium.md's SB3 example (PPO for FRAMES frames, then psvrl's metrics beside PI)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", category=FutureWarning)  # pc-gym's imports announce numpy changes
    if args.psv_compile is not None:
        print("| compiled PSV iterations | compile s | eager µs / iteration | compiled µs / iteration |")
        print("|---:|---:|---:|---:|")
        for minutes in args.psv_compile:
            r = psv_compiled_minutes(minutes)
            print(f"| {minutes} | {r['compile_s']:.0f} | {r['eager_us']:.0f} | {r['compiled_us']:.0f} |", flush=True)
        return 0
    if args.ppo_vs_pi is not None:
        print(format_ppo_vs_pi(ppo_vs_pi(args.ppo_vs_pi)))
        return 0
    seconds = args.seconds or (0.5 if args.quick else 2.0)
    frames = args.ppo_frames or (1024 if args.quick else 8192)
    res = run(quick=args.quick, seconds=seconds, ppo_envs=args.ppo_envs, ppo_frames=frames)
    print(format_report(res))
    if args.json is not None:
        tmp = args.json.with_suffix(args.json.suffix + ".tmp")
        tmp.write_text(json.dumps(res, indent=2, default=str))
        os.replace(tmp, args.json)  # atomic: a reader never sees half a file
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
