"""Smoke test of ``benchmarks.gym_clients`` without pc-gym (the ``bench`` extra): the psvrl
measurements run at toy durations and the report keeps its structure. No speed is asserted."""

from __future__ import annotations

import gymnasium

from benchmarks.gym_clients import (
    PSV,
    QT,
    bench_one_copy,
    bench_psv_one_copy,
    bench_single,
    bench_torchrl_step,
    bench_vector,
    format_report,
)
from psvrl.envs.psv_factory import make_psv_env
from psvrl.envs.qt_factory import make_qt_env
from psvrl.tasks.psv_interface_schema import PSVTaskConfig
from psvrl.tasks.qt_servo_schema import QTTaskConfig


def test_measurements_run_and_the_report_has_every_row():
    single = bench_single(lambda: gymnasium.make(QT, task={"episode_steps": 5}), 0.02)  # resets included
    vector, reset_s = bench_vector(PSV, 2, 0.01, task={"episode_hours": 2})
    one = bench_one_copy(0.01)
    torchrl = bench_torchrl_step(lambda: make_qt_env(QTTaskConfig(), num_envs=0, seed=0), 0.01)
    # the PSV plant env's actions are flow commands, not "action" (this row once crashed on that)
    psv_torchrl = bench_torchrl_step(lambda: make_psv_env(PSVTaskConfig(episode_hours=100), num_envs=0, seed=0), 0.01)
    psv_one = bench_psv_one_copy(0.01)
    rates = (*one.values(), *torchrl.values(), *psv_torchrl.values(), *psv_one.values())
    assert single > 0 and vector > 0 and reset_s > 0 and all(v > 0 for v in rates)
    res = {
        # the report's baseline row is pc-gym's; here the measured QT rate stands in for it
        "single": {"pcgym_four_tank": single, QT: single, PSV: vector / 2},
        "one_copy": one,
        "psv_one_copy": psv_one,
        "torchrl": {QT: torchrl, PSV: psv_torchrl},
        "vector": {PSV: {2: {"steps_per_s": vector, "reset_s": reset_s}}},
        "ppo": {
            "n_envs": 2,
            "frames": 8,
            "settings": {"n_steps": 4, "batch_size": 8, "n_epochs": 1},
            "pcgym_four_tank": 1.0,
            QT: 2.0,
        },
    }
    table = format_report(res)
    for label in (
        "pcgym_four_tank",
        "floats",
        "numpy",
        "torch",
        "TorchRL `env.step`",
        "PSV hour alone",
        f"| {PSV} | 2 |",
        "via `psvrl.sb3`",
    ):
        assert label in table, label
