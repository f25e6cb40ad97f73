"""Smoke test of ``benchmarks.psv_throughput`` at toy sizes (asserts structure, never speed)."""

from __future__ import annotations

import json

from benchmarks.psv_throughput import bench_env, bench_torch, format_env_table, format_table, main, run_benchmarks


def test_rates_and_table():
    assert bench_torch(4, hours=0.05, repeats=1)["plant_hours_per_s"] > 0
    results = run_benchmarks((1, 4), hours=0.05, scipy_hours=1, repeats=1, compiled=False)
    json.dumps(results)
    assert results["scipy"]["finite"] and all(r["finite"] for r in results["torch"].values())
    lines = format_table(results).splitlines()
    assert lines[0] == "| PSV plant | N = 1 | N = 4 |"
    assert lines[2].startswith("| (a) scipy solve_ivp") and "(1×)" in lines[2]
    assert not any("Targets" in line for line in lines)  # N = 1024 not measured


def test_main_quick_writes_json(tmp_path, capsys):
    path = tmp_path / "b.json"
    assert main(["--quick", "--sizes", "1,2", "--no-compile", "--json", str(path)]) == 0
    assert capsys.readouterr().out.startswith("| PSV plant |")
    assert json.loads(path.read_text())["settings"]["quick"] is True


def test_compiled_row_is_measured_apart_from_its_compile_time():
    row = bench_torch(2, hours=0.02, repeats=1, compiled=True)
    assert row["finite"] and row["plant_hours_per_s"] > 0 and row["compile_s"] > 0
    eager = run_benchmarks((2,), hours=0.02, scipy_hours=1, repeats=1, compiled=False)
    table = format_table({**eager, "compiled": {"2": row}})
    assert "| (c) same, `torch.compile`" in table and "| (c) compiling call" in table


def test_env_rows_measure_the_task_env(capsys):
    row = bench_env(0, hours=1, repeats=1)
    assert row["finite"] and row["agent_hours_per_s"] > 0
    table = format_env_table({"0": row, "2": bench_env(2, hours=1, repeats=1)})
    assert table.splitlines()[0] == "| PSV task env (PI policy) | N = () | N = 2 |"
    assert main(["--env-only", "--quick", "--env-sizes", "0"]) == 0
    assert capsys.readouterr().out.startswith("| PSV task env")


def test_training_rows_run_the_training_loop():
    """Row (e): the default PSV training's collect-and-learn loop, at toy size; the table names
    the copies, whether the plant is compiled and whether the target is met."""
    from benchmarks.psv_throughput import TRAINING_TARGET, bench_training, format_training_table

    small = ("collector.envs_per_worker=2", "collector.frames_per_batch=4", "task.steps_per_hour=6")
    row = bench_training("scheduled_pi", batches=1, overrides=small)
    assert row["frames"] == 4 and row["agent_hours_per_s"] > 0 and row["copies"] == 2
    assert row["compiled"] is False and row["first_batch_s"] > 0
    assert row["thesis_projection_h"] == 20_000 * 4000 / row["agent_hours_per_s"] / 3600
    table = format_training_table([row], {"64": {"agent_hours_per_s": 2 * row["agent_hours_per_s"]}})
    assert table.splitlines()[2].startswith("| (e) `collector=psv model.head=scheduled_pi` | 2 | eager |")
    assert "| 0.50 |" in table and table.endswith(": not met.")
    fast = {**row, "agent_hours_per_s": TRAINING_TARGET, "copies": 1024, "collector": "psv_scale"}
    assert format_training_table([row, fast], {}).endswith("at 1024 copies (`collector=psv_scale`): met.")


def test_evaluate_benchmark_rows_and_tables(tmp_path):
    """``benchmarks.psv_evaluate`` at toy sizes: its ore profile loads, both steps run, the table
    names the target only at the target's size (structure, never speed)."""
    from benchmarks.psv_evaluate import bench_env as bench_eval_env
    from benchmarks.psv_evaluate import format_tables, write_ore_profile
    from psvrl.envs.plants.psv_disturbances import load_ore_profile

    profile = write_ore_profile(tmp_path / "ore.csv", 12)
    assert len(load_ore_profile(profile).time_h) == 12
    floats, torch_step = bench_eval_env(str(profile), 2, True), bench_eval_env(str(profile), 2, False)
    assert floats["finite"] and torch_step["finite"]
    results = {
        "settings": {"quick": True, "episode_hours": 200, "env_hours": 2},
        "evaluate": {"ore CSV": {"wall_s": 1.0, "episode_return": -1.0}},
        "env": {"ore CSV": {"floats": floats, "torch": torch_step, "ratio": 2.0}},
    }
    table = format_tables(results)
    assert "(quick: not the target's size)" in table and "| ore CSV |" in table
    results["settings"]["episode_hours"] = 4000
    assert "≤ 20 s" in format_tables(results)


def test_profile_of_the_compiled_step():
    """The profile row's structure at a toy size: the graph's arithmetic counted per copy (the
    implicit minute has hundreds of element operations per copy; views are left out)."""
    from benchmarks.psv_throughput import bench_profile, format_profile

    row = bench_profile(8, steps=2)
    census = row["census"]
    assert 100 < census["elements_per_copy"] < 5000 and census["ops"] > 50
    assert "getitem" not in census["by_op"] and census["by_op"]["mul"] > 0
    assert 0.0 < row["kernel_share"] <= 1.0 and row["step_us"] > 0
    table = format_profile(row)
    assert "graph: elements of arithmetic per copy and step" in table and "N = 8" in table
    assert 50 < row["reference"]["elements_per_copy"] < census["elements_per_copy"]  # a part of the step
