"""Smoke tests of ``benchmarks.qt_throughput``: every measurement runs at toy sizes, and the
results and table keep their structure. Nothing here asserts a speed (the machine is shared);
the ``torch.compile`` rows are left out because compiling alone takes seconds.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from benchmarks.qt_throughput import (
    ROWS,
    bench_env,
    bench_euler,
    bench_numpy,
    bench_training,
    format_table,
    main,
    numpy_qt_step,
    run_benchmarks,
)
from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams, euler_step


def test_numpy_step_is_the_plant_of_the_package(thesis_params: QuadrupleTankParams) -> None:
    # Baseline and torch rows must integrate the same equations: float64 on both sides, so
    # only the order of a few roundings differs (1e-9 cm is far below that of any real error).
    rng = np.random.default_rng(3)
    h = rng.uniform(-2.0, 25.0, size=(200, 4))  # includes empty and overflowing tanks
    v = rng.uniform(0.0, 6.0, size=(200, 2))
    expected = euler_step(
        torch.as_tensor(h), torch.as_tensor(v), thesis_params.to_tensordict((200,), dtype=torch.float64), 5.0
    ).numpy()
    got = np.stack([numpy_qt_step(h[i], v[i], thesis_params) for i in range(200)])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    assert got.min() >= 0.0 and got.max() <= thesis_params.tank_height


def test_single_measurements_return_rates() -> None:
    assert bench_numpy(2, env_steps=10, repeats=1) > 0
    rate, first_call = bench_euler(4, steps=3, repeats=1)
    assert rate > 0 and first_call is None
    for kind in ("env_task", "env_plant", "env_bookkeeping"):
        out = bench_env(kind, 4, steps=3, repeats=1)
        assert set(out) == {"env_steps_per_s", "first_step_s", "reset_ms"}, kind
        assert out["env_steps_per_s"] > 0 and out["reset_ms"] > 0, kind
    with pytest.raises(ValueError, match="unknown env benchmark"):
        bench_env("gym", 4, steps=1, repeats=1)


def test_results_and_table_structure() -> None:
    results = run_benchmarks(
        (1, 4), repeats=1, step_budget=8, max_steps=3, numpy_env_steps=8, compile=False, train_frames=None
    )
    json.dumps(results)  # what --json writes
    assert results["sizes"] == [1, 4]
    rows = results["env_steps_per_s"]
    assert set(rows) == set(ROWS) - {"euler_compiled", "env_plant_compiled"}
    for key, per_size in rows.items():
        assert set(per_size) == {"1", "4"}, key
        assert all(rate > 0 for rate in per_size.values()), key
    assert results["baseline_env_steps_per_s"] == rows["numpy"]["1"]
    assert results["training"] is None and results["compile_first_call_s"] == {}

    table = format_table(results).splitlines()
    assert table[0] == "| env-steps/s (× numpy one-env) | N = 1 | N = 4 |"
    assert table[1] == "|---|---:|---:|"
    body = [line for line in table[2:] if line.startswith("| ")]
    labels = [line.split(" | ")[0][2:] for line in body]
    assert labels == [ROWS[key] for key in ROWS if key in rows] + ["(d) one full reset, not in the rate"]
    assert all(line.count(" | ") == 2 for line in body)
    assert body[0].split(" | ")[1].endswith("(1×)")  # numpy at N = 1 is the unit
    assert not any("Target" in line for line in table)  # N = 4096 was not measured


def test_table_says_whether_the_target_is_met() -> None:
    rates = {key: {"4096": 1e6} for key in ROWS}
    rates["env_task"]["4096"], rates["env_plant"]["4096"], rates["env_bookkeeping"]["4096"] = 5e6, 25e6, 40e6
    results = {
        "sizes": [4096],
        "env_steps_per_s": rates,
        "baseline_env_steps_per_s": 1e5,
        "compile_first_call_s": {"4096": 3.0},
        "env_details": {},
        "training": None,
        "machine": {"torch": "x", "torch_threads": 1, "cpu_count": 2, "loadavg_before": [0.0], "loadavg_after": [0.0]},
        "settings": {"repeats": 1},
    }
    text = format_table(results)
    assert "| (a) numpy, one env at a time | 1 M/s (10×) |" in text
    assert "| (c) compiling call, not in the rate | 3.0 s |" in text
    assert "task env 5 M/s (not met), plant env 25 M/s (met)" in text


def test_main_quick_prints_table_and_writes_json(tmp_path, capsys) -> None:
    path = tmp_path / "out" / "bench.json"
    argv = ["--quick", "--sizes", "1,2", "--repeats", "1", "--no-compile", "--no-train", "--json", str(path)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("| env-steps/s (× numpy one-env) | N = 1 | N = 2 |")
    written = json.loads(path.read_text())
    assert written["settings"]["quick"] is True and written["settings"]["train_frames"] is None
    assert written["machine"]["torch_threads"] == 1


def test_training_run_reports_its_frames_and_own_peak_memory() -> None:
    # A few hundred frames with short episodes: the point is the plumbing (subprocess,
    # eval.json, wait4's ru_maxrss), not the rate.
    tiny = ["collector.envs_per_worker=8", "collector.frames_per_batch=64", "task.episode_steps=64", "num_threads=1"]
    out = bench_training(128, tiny, timeout_s=300)
    assert out["returncode"] == 0, out.get("error")
    assert out["frames"] == 128
    assert out["peak_rss_mb"] > 100  # torch alone takes more: this is the child's, in MB
    assert out["command"].startswith(
        "python -m psvrl.train collector.total_frames=128 eval_every=0 algo.critic_warmup_batches=0 progress=false"
    )
    assert "hydra.run.dir" not in out["command"]
    assert out["config"]["num_threads"] == 1 and out["config"]["collector"]["envs_per_worker"] == 8
