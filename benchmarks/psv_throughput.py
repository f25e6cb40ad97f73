"""Throughput of the PSV plant: simulated plant-hours per wall second, torch batched vs scipy.

``python -m benchmarks.psv_throughput`` prints one Markdown table:

* (a) scipy ``solve_ivp`` (LSODA, rtol 1e-6, atol 1e-9), one env, the continuous model of
  :func:`psvrl.envs.plants.psv.derivatives` called on float64 tensors of one env, integrated
  hour by hour with the inputs held (the control step);
* (b) :func:`psvrl.envs.plants.psv.step_from_coefficients`, the implicit 60 s iteration of the
  thesis (§4.3.5), eager torch, float32, ``N`` copies at once, N = 1, 64, 1024;
* (c) the same step under ``torch.compile`` (``--no-compile`` skips it);
* (d) the task env of :func:`psvrl.envs.psv_factory.make_psv_env` (the plant env at its
  1-minute rate, the hour, the sanding PI and the expert as transforms) stepped by
  ``env.rollout`` with the interface PI policy in the loop, in agent-hours (control steps of
  every copy) per second, at batch size ``()`` (``N = 0``) and ``N`` copies
  (``--env-sizes``); ``--env-only`` prints only these rows (the before/after check of an
  env change, run on both trees in one session);
* (e) with ``--train``: the training loop of ``python -m psvrl.train task=psv_interface`` (its
  default settings: 64 coerced env copies, 100 h rollouts, the actor in the loop, an A2C +
  ``loss_bc`` update per batch), in agent-hours per second over ``--train-batches`` batches
  after a first one, for ``model.head=move`` and the default ``scheduled_pi``; then
  ``collector=psv_scale`` (1024 copies, the compiled plant minute, 25 h rollouts); as a
  fraction of (d) at 64 copies (what the actor and the learning cost), and the projection of
  the thesis's 20,000 episodes of 4000 h (8 x 10^7 agent-hours) at that rate, against the
  target of 11 k agent-hours/s;
* (f) with ``--profile``: where the compiled step's time goes at N = 1024 (``torch.profiler``:
  the compiled graph's kernels against Dynamo's guards and wrappers) and what the graph computes
  (:func:`graph_census`: its tensor operations and elements of arithmetic per copy and step),
  so the kernel's time per element of arithmetic.

Each torch row is also given in plant steps per second and in "equivalent 5 s explicit
sub-steps" per second (the review's explicit-Euler step, 12 per minute), which is the unit of
the issue's target of 10 M/s at N = 1024; and as a multiple of (a). Targets are reported, not
asserted. What limits it: per-operation overhead of eager torch (~80 tensor ops per step)
below N ~ 256; above, and once compiled, the arithmetic itself, most of it the settling law's
square roots and fractional powers (eqs 4.4-4.5, 18 layer-class pairs per copy and step; row f
measures it, docs/results/benchmarks.md). Timings on a shared 2-core machine vary 30-40 %
between runs: compare ratios within one run.

Examples:
    python -m benchmarks.psv_throughput
    python -m benchmarks.psv_throughput --quick --json psv_bench.json
    python -m benchmarks.psv_throughput --sizes 1024 --env-sizes "" --profile
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from psvrl.envs.plants.psv import (
    PSVInputs,
    PSVParams,
    PSVState,
    derivatives,
    nominal_inputs,
    plant_coefficients,
    step_from_coefficients,
)

__all__ = [
    "bench_env",
    "bench_profile",
    "bench_scipy",
    "bench_torch",
    "format_env_table",
    "format_profile",
    "format_table",
    "graph_census",
    "main",
    "run_benchmarks",
]

EXPLICIT_SUBSTEPS_PER_STEP = 12  # 5 s explicit sub-steps in one 60 s iteration


def _batched(params: PSVParams, n: int, dtype: torch.dtype):
    st, inp = nominal_inputs(params)
    state = PSVState(*(t.to(dtype).expand(n, *t.shape).clone() for t in st))
    inputs = PSVInputs(*(t.to(dtype).expand(n, *t.shape).clone() for t in inp))
    # spread the copies over the F_m range so that they do not all compute the same numbers
    spread = torch.linspace(0.9, 1.1, n, dtype=dtype) if n > 1 else torch.ones(1, dtype=dtype)
    inputs = inputs._replace(middlings_flow=inputs.middlings_flow * spread)
    return state, inputs, plant_coefficients(params.to_tensordict((n,), dtype=dtype))


def bench_torch(n: int, hours: float = 2.0, repeats: int = 3, dtype=torch.float32, compiled: bool = False) -> dict:
    """Best-of-``repeats`` rate of the 60 s implicit iteration for ``n`` copies.

    ``compiled``: the step under ``torch.compile`` (inductor, static shapes); the compile time
    of the first call is reported apart and is not in the rate.
    """
    params = PSVParams()
    state, inputs, c = _batched(params, n, dtype)
    steps = max(1, int(hours * 60))

    def plain(s, i, coeffs):
        return step_from_coefficients(s, i, coeffs, 60.0)

    step = torch.compile(plain, dynamic=False) if compiled else plain
    compile_s = 0.0
    with torch.no_grad():
        t0 = time.perf_counter()
        state, _ = step(state, inputs, c)
        compile_s = time.perf_counter() - t0 if compiled else 0.0
        for _ in range(4):
            state, _ = step(state, inputs, c)
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            s = state
            for _ in range(steps):
                s, _ = step(s, inputs, c)
            best = min(best, time.perf_counter() - t0)
    finite = bool(torch.isfinite(s.froth).all())
    steps_per_s = n * steps / best
    return {
        "plant_hours_per_s": steps_per_s / 60.0,
        "steps_per_s": steps_per_s,
        "explicit_substeps_per_s": steps_per_s * EXPLICIT_SUBSTEPS_PER_STEP,
        "finite": finite,
        "compile_s": compile_s,
    }


_VIEWS = {"getitem", "unsqueeze", "squeeze", "expand_as", "unbind", "expand"}


def _census(fn, args: tuple, n: int) -> dict:
    """The FX graph ``torch.compile`` is given for ``fn(*args)``: its tensor operations, and the
    elements they compute per copy (``node.meta["example_value"]``'s numel over ``n``), by
    operation, views left out (nothing to compute once fused)."""
    import collections

    ops, elements = collections.Counter(), collections.Counter()

    def count(gm, _example_inputs):
        for node in gm.graph.nodes:
            if node.op in ("call_function", "call_method"):
                name = str(getattr(node.target, "__name__", node.target))
                ops[name] += 1
                value = node.meta.get("example_value")
                if isinstance(value, torch.Tensor):
                    elements[name] += value.numel() / n
        return gm.forward

    torch._dynamo.reset()
    with torch.no_grad():
        torch.compile(fn, backend=count, dynamic=False)(*args)
    torch._dynamo.reset()
    arithmetic = {k: v for k, v in elements.most_common() if k not in _VIEWS}
    return {"ops": sum(ops.values()), "elements_per_copy": sum(arithmetic.values()), "by_op": arithmetic}


def graph_census(n: int = 1024, dtype=torch.float32) -> dict:
    """:func:`_census` of one plant step of ``n`` copies (:func:`step_from_coefficients`, 60 s):
    the step's arithmetic per copy."""
    state, inputs, c = _batched(PSVParams(), n, dtype)
    return _census(lambda s, i, cc: step_from_coefficients(s, i, cc, 60.0), (state, inputs, c), n)


def _settling_reference(n: int, dtype, repeats: int = 5, calls: int = 200) -> dict:
    """The settling law alone (:func:`~psvrl.envs.plants.psv.settling_velocities`, eqs 4.4-4.6
    for the 3 layers and 6 classes of ``n`` copies), compiled: what inductor makes of a piece
    of the same arithmetic on the same ``[N, 3, 6]`` layout, Dynamo's per-call cost included."""
    from psvrl.envs.plants.psv import settling_velocities

    state, _, c = _batched(PSVParams(), n, dtype)
    layers = torch.stack([state.froth, state.middlings, state.tailings], -2)
    fn = torch.compile(lambda x, cc: settling_velocities(x, cc), dynamic=False)
    with torch.no_grad():
        for _ in range(5):
            fn(layers, c)
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(calls):
                fn(layers, c)
            best = min(best, (time.perf_counter() - t0) / calls)
    census = _census(lambda x, cc: settling_velocities(x, cc), (layers, c), n)
    return {"call_us": best * 1e6, "elements_per_copy": census["elements_per_copy"],
            "ns_per_element": best / n / census["elements_per_copy"] * 1e9}  # fmt: skip


def bench_profile(n: int = 1024, steps: int = 60, dtype=torch.float32) -> dict:
    """Where the compiled step's time goes at ``n`` copies (``torch.profiler``): the compiled
    graph's kernels against Dynamo's guards and the wrappers around them, per step; with
    :func:`graph_census`, the kernel's time per copy and per element of arithmetic; and the
    same measure for a piece of the step compiled alone (:func:`_settling_reference`), what
    inductor reaches on that arithmetic and layout."""
    from torch.profiler import ProfilerActivity, profile

    state, inputs, c = _batched(PSVParams(), n, dtype)
    step = torch.compile(lambda s, i, cc: step_from_coefficients(s, i, cc, 60.0), dynamic=False)
    with torch.no_grad():
        s = state
        for _ in range(10):  # compile and warm
            s, _ = step(s, inputs, c)
        t0 = time.perf_counter()
        for _ in range(steps):
            s, _ = step(s, inputs, c)
        wall = (time.perf_counter() - t0) / steps
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(steps):
                s, _ = step(s, inputs, c)
    total = sum(e.self_cpu_time_total for e in prof.key_averages())
    kernels = sum(e.self_cpu_time_total for e in prof.key_averages() if "CompiledFxGraph" in e.key)
    census = graph_census(n, dtype)
    kernel_s = wall * kernels / max(total, 1e-30)
    reference = _settling_reference(n, dtype)
    return {
        "reference": reference,
        "n": n,
        "step_us": wall * 1e6,
        "kernel_share": kernels / max(total, 1e-30),
        "kernel_ns_per_copy": kernel_s / n * 1e9,
        "ns_per_element": kernel_s / n / census["elements_per_copy"] * 1e9,
        "census": census,
        "threads": torch.get_num_threads(),
    }


def format_profile(row: dict) -> str:
    c, ref = row["census"], row["reference"]
    top = ", ".join(f"{k} {v:.0f}" for k, v in list(c["by_op"].items())[:6])
    return "\n".join(
        [
            f"| compiled step at N = {row['n']} ({row['threads']} thread(s)) | |",
            "|---|---:|",
            f"| wall per step | {row['step_us']:.0f} µs |",
            f"| in the compiled graph's kernels (torch.profiler self CPU) | {100 * row['kernel_share']:.0f} % |",
            f"| Dynamo's guards and the wrappers | {100 * (1 - row['kernel_share']):.0f} % |",
            f"| graph: tensor operations | {c['ops']} |",
            f"| graph: elements of arithmetic per copy and step | {c['elements_per_copy']:.0f} ({top}) |",
            f"| kernel time per copy and step | {row['kernel_ns_per_copy']:.0f} ns |",
            f"| kernel time per element of arithmetic | {row['ns_per_element']:.2f} ns |",
            f"| reference: the settling law alone compiled, elements per copy | {ref['elements_per_copy']:.0f} |",
            f"| reference: its time per element, Dynamo's call included | {ref['ns_per_element']:.3f} ns |",
        ]
    )


def bench_scipy(hours: int = 2) -> dict:
    """One env, scipy LSODA over each hour (inputs held), on the same continuous equations.

    Its right-hand side is torch on one env's tensors: tiny operations, which a second intra-op
    thread only slows, so the baseline always runs with one torch thread (whatever ``--threads``
    gives the torch rows): its best configuration."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _bench_scipy(hours)
    finally:
        torch.set_num_threads(threads)


def _bench_scipy(hours: int) -> dict:
    from scipy.integrate import solve_ivp

    params = PSVParams()
    st, inp = nominal_inputs(params)
    inp = inp._replace(middlings_flow=inp.middlings_flow * 0.97)  # a move, so there is something to integrate
    c = plant_coefficients(params.to_tensordict())

    def rhs(_t, y):
        t = torch.from_numpy(y)
        d = derivatives(PSVState(t[0], t[1], t[2:8], t[8:14], t[14:20], t[20:26]), inp, c)
        return torch.cat(
            [d.froth_volume[None], d.middlings_volume[None], d.froth, d.middlings, d.tailings, d.mixer]
        ).numpy()

    y = torch.cat(
        [st.froth_volume[None], st.middlings_volume[None], st.froth, st.middlings, st.tailings, st.mixer]
    ).numpy()
    t0 = time.perf_counter()
    nfev = 0
    for _ in range(hours):
        sol = solve_ivp(rhs, (0.0, 3600.0), y, method="LSODA", rtol=1e-6, atol=1e-9)
        y, nfev = sol.y[:, -1], nfev + sol.nfev
    elapsed = time.perf_counter() - t0
    return {
        "plant_hours_per_s": hours / elapsed,
        "rhs_evaluations_per_hour": nfev / hours,
        "finite": bool(np.isfinite(y).all()),
    }


def bench_env(n: int, hours: int = 20, repeats: int = 3) -> dict:
    """Best-of-``repeats`` agent-hours per second of the PSV task env under the interface PI.

    ``n = 0`` is batch size ``()``. One repeat is one ``env.rollout`` of ``hours`` control steps
    (each 60 one-minute plant iterations) after a reset, without autograd, as a collector runs it.
    """
    from psvrl.controllers.psv_pi import PSVInterfacePIPolicy
    from psvrl.envs.psv_factory import PSVTaskConfig, make_psv_env

    env = make_psv_env(PSVTaskConfig(episode_hours=hours + 1), num_envs=n, seed=0)
    policy = PSVInterfacePIPolicy()
    best = float("inf")
    with torch.no_grad():
        env.rollout(2, policy, break_when_any_done=False)  # warm-up
        for _ in range(repeats):
            t0 = time.perf_counter()
            td = env.rollout(hours, policy, break_when_any_done=False)
            best = min(best, time.perf_counter() - t0)
    finite = bool(torch.isfinite(td["next", "measurement", "interface"]).all())
    return {"agent_hours_per_s": max(n, 1) * hours / best, "hour_ms": best / hours * 1e3, "finite": finite}


THESIS_AGENT_HOURS = 20_000 * 4000  # §4.4.2: 20,000 training episodes of 4000 h


def bench_training(
    head: str = "move", batches: int = 2, overrides: tuple[str, ...] = (), collector: str = "psv"
) -> dict:
    """Agent-hours per second of the PSV training loop (collection with the actor, then the update).

    The config is ``python -m psvrl.train task=psv_interface collector=COLLECTOR model.head=HEAD
    *overrides``'s; one untimed batch first (the collector's start, and the compiled plant's
    compilation where it compiles), then ``batches`` timed ones, each collected and learnt from
    by :meth:`psvrl.experiment.Experiment.learn`, the step of its ``run``.
    """
    import tempfile

    from hydra import compose, initialize_config_dir

    from psvrl.config import register_configs
    from psvrl.experiment import Experiment
    from psvrl.train import with_task_overrides

    register_configs()
    conf = Path(__file__).resolve().parents[1] / "psvrl" / "conf"
    args = [
        "task=psv_interface",
        f"collector={collector}",
        f"model.head={head}",
        "progress=false",
        "checkpoint.every=0",
        *overrides,
    ]
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(config_name="config", overrides=with_task_overrides(["train", *args])[1:])
    with tempfile.TemporaryDirectory() as tmp:
        exp = Experiment(cfg, Path(tmp) / "run", callbacks=[])
        frames, t0, stale, first_s = 0, None, {}, None
        start = time.perf_counter()
        for i, batch in enumerate(exp.collector):
            _, stale = exp.learn(batch, stale)  # the training step of Experiment.run
            if t0 is None:  # the first batch starts the collector: not timed
                t0 = time.perf_counter()
                first_s = t0 - start
                continue
            frames += batch.numel()
            if i >= batches:
                break
        wall = time.perf_counter() - t0
        copies = int(cfg.collector.num_workers) * int(cfg.collector.envs_per_worker)
        compiled = bool(exp.collector.env.base_env.compile_core) if hasattr(exp.collector, "env") else None
        exp.collector.shutdown()
    rate = frames / wall
    return {"head": head, "collector": collector, "copies": copies, "compiled": compiled,
            "frames_per_batch": int(cfg.collector.frames_per_batch), "agent_hours_per_s": rate, "frames": frames,
            "wall_s": wall, "first_batch_s": first_s,
            "thesis_projection_h": THESIS_AGENT_HOURS / rate / 3600}  # fmt: skip


TRAINING_TARGET = 11_000  # agent-hours/s: the thesis's 8 x 10^7 in <= 2 h (issue's acceptance)


def format_training_table(rows: list[dict], env_rows: dict) -> str:
    base = env_rows.get("64", {}).get("agent_hours_per_s")
    lines = [
        (
            "| PSV training loop (`python -m psvrl.train task=psv_interface`) | copies | plant | agent-hours/s | "
            "of (d) at N = 64 | first batch (s) | 20,000 × 4000 h would take |"
        ),
        "|---|---:|---|---:|---:|---:|---:|",
    ]
    for row in rows:
        share = f"{row['agent_hours_per_s'] / base:.2f}" if base else "-"
        plant = {True: "compiled", False: "eager", None: "-"}[row.get("compiled")]
        lines.append(
            f"| (e) `collector={row['collector']} model.head={row['head']}` | {row['copies']} | {plant} | "
            f"{_si(row['agent_hours_per_s'])} | {share} | {row['first_batch_s']:.1f} | "
            f"{row['thesis_projection_h']:.1f} h |"
        )
    best = max(rows, key=lambda r: r["agent_hours_per_s"])
    met = "met" if best["agent_hours_per_s"] >= TRAINING_TARGET else "not met"
    lines.append("")
    lines.append(
        f"Target {_si(TRAINING_TARGET)} agent-hours/s (8 x 10^7 in 2 h): best {_si(best['agent_hours_per_s'])} "
        f"at {best['copies']} copies (`collector={best['collector']}`): {met}."
    )
    return "\n".join(lines)


def format_env_table(rows: dict) -> str:
    sizes = list(rows)
    lines = ["| PSV task env (PI policy) | " + " | ".join("N = ()" if n == "0" else f"N = {n}" for n in sizes) + " |"]
    lines.append("|---|" + "---:|" * len(sizes))
    lines.append("| (d) agent-hours/s | " + " | ".join(_si(rows[n]["agent_hours_per_s"]) for n in sizes) + " |")
    lines.append("| (d) ms per control step | " + " | ".join(f"{rows[n]['hour_ms']:.3g}" for n in sizes) + " |")
    return "\n".join(lines)


def run_benchmarks(
    sizes=(1, 64, 1024), hours: float = 2.0, scipy_hours: int = 2, repeats: int = 3, compiled: bool = True
) -> dict:
    scipy_row = bench_scipy(scipy_hours)
    rows = {str(n): bench_torch(n, hours, repeats) for n in sizes}
    out = {
        "sizes": list(sizes),
        "scipy": scipy_row,
        "torch": rows,
        "machine": {"torch": torch.__version__, "threads": torch.get_num_threads(), "cpu_count": os.cpu_count()},
        "settings": {"hours": hours, "scipy_hours": scipy_hours, "repeats": repeats},
    }
    if compiled:
        out["compiled"] = {str(n): bench_torch(n, hours, repeats, compiled=True) for n in sizes}
    return out


def _si(x: float) -> str:
    for unit, scale in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if x >= scale:
            return f"{x / scale:.3g} {unit}"
    return f"{x:.3g}"


def format_table(results: dict) -> str:
    sizes = results["sizes"]
    base = results["scipy"]["plant_hours_per_s"]
    lines = ["| PSV plant | " + " | ".join(f"N = {n}" for n in sizes) + " |", "|---|" + "---:|" * len(sizes)]
    lines.append(
        "| (a) scipy solve_ivp, one env: plant-h/s | "
        + " | ".join([f"{base:.3g} (1×)"] + [""] * (len(sizes) - 1))
        + " |"
    )
    t = results["torch"]
    lines.append(
        "| (b) torch implicit 60 s: plant-h/s (× scipy) | "
        + " | ".join(
            f"{_si(t[str(n)]['plant_hours_per_s'])} ({t[str(n)]['plant_hours_per_s'] / base:,.0f}×)" for n in sizes
        )
        + " |"
    )
    lines.append("| (b) plant steps/s | " + " | ".join(_si(t[str(n)]["steps_per_s"]) for n in sizes) + " |")
    lines.append(
        "| (b) equivalent 5 s explicit sub-steps/s | "
        + " | ".join(_si(t[str(n)]["explicit_substeps_per_s"]) for n in sizes)
        + " |"
    )
    cmp = results.get("compiled")
    if cmp:
        lines.append(
            "| (c) same, `torch.compile`: plant-h/s (× scipy) | "
            + " | ".join(
                f"{_si(cmp[str(n)]['plant_hours_per_s'])} ({cmp[str(n)]['plant_hours_per_s'] / base:,.0f}×)"
                for n in sizes
            )
            + " |"
        )
        lines.append(
            "| (c) compiling call, not in the rate | "
            + " | ".join(f"{cmp[str(n)]['compile_s']:.1f} s" for n in sizes)
            + " |"
        )
    if "1024" in t:
        r = cmp["1024"] if cmp and "1024" in cmp else t["1024"]
        met = "met" if r["explicit_substeps_per_s"] >= 1e7 else "not met"
        ratio = r["plant_hours_per_s"] / base
        lines.append("")
        lines.append(
            f"Targets at N = 1024 ({'compiled' if cmp else 'eager'}): 10 M sub-steps/s: {_si(r['explicit_substeps_per_s'])}/s ({met}); "
            f"1000× scipy: {ratio:,.0f}× ({'met' if ratio >= 1000 else 'not met'}). "
            f"20,000 episodes × 4000 h would take {20000 * 4000 / r['plant_hours_per_s'] / 3600:.1f} h of plant stepping."
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,64,1024")
    ap.add_argument("--hours", type=float, default=2.0, help="plant hours per timed torch repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="tiny run (smoke test)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile rows")
    ap.add_argument("--env-sizes", default="0,64", help="copies of the task env rows (0: batch size ())")
    ap.add_argument("--env-hours", type=int, default=20, help="control steps per timed env rollout")
    ap.add_argument("--env-only", action="store_true", help="only the task env rows (d)")
    ap.add_argument("--train", action="store_true", help="also the training-loop rows (e)")
    ap.add_argument("--train-batches", type=int, default=2, help="timed batches of the training-loop rows")
    ap.add_argument("--profile", action="store_true", help="also where the compiled step's time goes at N = 1024 (f)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    env_sizes = tuple(int(x) for x in args.env_sizes.split(",")) if args.env_sizes else ()
    env_hours, env_repeats = (2, 1) if args.quick else (args.env_hours, args.repeats)
    env_rows = {str(n): bench_env(n, env_hours, env_repeats) for n in env_sizes}
    train_rows = []
    if args.train:
        batches = 1 if args.quick else args.train_batches
        if args.quick:  # a smoke test of both collectors' configs on a few copies (eager: under 256)
            train_rows = [
                bench_training(
                    "scheduled_pi",
                    batches,
                    (f"collector.envs_per_worker={n}", f"collector.frames_per_batch={2 * n}", "task.steps_per_hour=6"),
                    collector,
                )
                for collector, n in (("psv", 4), ("psv_scale", 8))
            ]
        else:
            train_rows = [bench_training(head, batches) for head in ("move", "scheduled_pi")]
            train_rows.append(bench_training("scheduled_pi", batches, collector="psv_scale"))
    if args.env_only:
        print(format_env_table(env_rows))
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(
                json.dumps({"env": env_rows, "settings": {"env_hours": env_hours, "quick": args.quick}}, indent=2)
            )
        return 0
    sizes = tuple(int(x) for x in args.sizes.split(","))
    hours, scipy_hours, repeats = (0.1, 1, 1) if args.quick else (args.hours, 2, args.repeats)
    results = run_benchmarks(sizes, hours, scipy_hours, repeats, compiled=not args.no_compile)
    results["settings"]["quick"] = args.quick
    results["env"] = env_rows
    results["train"] = train_rows
    print(format_table(results))
    if env_rows:
        print()
        print(format_env_table(env_rows))
    if train_rows:
        print()
        print(format_training_table(train_rows, env_rows))
    if args.profile:
        results["profile"] = bench_profile(64 if args.quick else 1024, 5 if args.quick else 60)
        print()
        print(format_profile(results["profile"]))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
