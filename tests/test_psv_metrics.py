"""PSV evaluation metrics (psvrl.psv_metrics) and `python -m psvrl.evaluate task=psv_interface`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from psvrl.psv_metrics import format_psv_table, psv_metrics
from psvrl.tasks import TASKS

REPO = Path(__file__).resolve().parents[1]


def _rollout() -> TensorDict:
    """Four hours of one episode, numbers chosen by hand."""
    t = 4

    def col(*values):
        return torch.tensor(values, dtype=torch.float64).reshape(t, 1)

    measurement = {
        "interface": col(24.0, 23.0, 19.0, 28.5),
        "interface_min": col(23.5, 22.0, 18.5, 25.0),
        "interface_max": col(24.0, 23.5, 19.0, 28.5),
        "tailings_density_max": col(1450.0, 1485.0, 1470.0, 1460.0),
        "recovery_rate": col(0.7, 0.8, 0.9, 1.0),
        "bitumen_in": col(10.0, 10.0, 10.0, 10.0),
        "bitumen_froth": col(7.0, 8.0, 9.0, 6.0),
        "froth_water_solids": col(4.0, 4.0, 5.0, 3.0),
        "froth_bitumen_change": col(0.0, -1.0, -2.0, 1.0),
        "recovery_rate_window": col(0.7, 0.75, 0.9, 0.75),
        "recovery_rate_corrected": col(0.7, 0.7, 0.75, 0.7),
        "flow_cut": col(0.0, 0.1, 0.0, 0.2),
    }
    return TensorDict(
        {
            "setpoint": {"interface": col(23.5, 23.5, 19.0, 28.2)},
            "next": {
                "measurement": measurement,
                "plant": {"F_m": col(0.5, 0.6, 0.7, 0.6)},
                "reward": col(-0.5, -0.5, 0.0, -0.3),
            },
        },
        batch_size=[t],
    )


def test_psv_metrics_by_hand():
    m = psv_metrics(_rollout())
    errors = [0.5, -0.5, 0.0, 0.3]
    assert m["interface"]["mse"] == pytest.approx(sum(e * e for e in errors) / 4)
    assert m["interface"]["iae"] == pytest.approx(1.3)
    assert m["interface"]["vc"] == pytest.approx(float(torch.tensor([0.5, 0.6, 0.7, 0.6]).double().var()))
    assert m["rho_t_max"] == 1485.0
    assert m["rr_mean"] == pytest.approx(30.0 / 40.0)
    assert m["rr_inventory_corrected"] == pytest.approx((30.0 - 2.0) / 40.0)
    assert m["rr_eq413_mean"] == pytest.approx(0.85)
    assert m["rr_window"]["raw"]["mean"] == pytest.approx(0.75)  # the windows end at hours 2 and 4
    assert m["rr_window"]["corrected"]["max"] == pytest.approx(0.7)
    assert m["economic_mean"] == pytest.approx(250.0 * (30.0 - 16.0) / 4)  # PSVPrices: 250 $/m^3 each
    assert m["flow_cut_hours"] == 2.0
    assert m["violations"] == {"interface_low": 1.0, "interface_high": 1.0, "sanding": 1.0}
    assert m["episode_return"] == pytest.approx(-1.3)
    table = format_psv_table(m)
    assert (
        "| RR, froth inventory corrected | 0.7000 |" in table and "| economic objective, mean [$/h] | 875.0 |" in table
    )


def test_every_task_names_its_metrics_and_table():
    for spec in TASKS.values():
        assert callable(spec.metrics) and callable(spec.format_table)
    assert TASKS["psv_interface"].metrics is psv_metrics


def _evaluate(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run(
        [sys.executable, "-m", "psvrl.evaluate", "task=psv_interface", "policy=pi", *args],
        check=False,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )


def test_evaluate_cli_on_a_psv_schedule_and_ore_profile(tmp_path: Path):
    # moves within eq 4.41's 1.2 m every 8 h and a lean / rich ore profile, 32 h
    schedule = tmp_path / "sp.csv"
    schedule.write_text("time_h,interface_setpoint\n0,23.5\n8,24.7\n16,23.5\n24,22.3\n")
    ore = tmp_path / "ore.csv"
    ore.write_text("time_h,bitumen_fraction\n0,0.11\n6,0.09\n20,0.13\n")
    out = tmp_path / "psv.json"
    proc = _evaluate(f"task.setpoints={schedule}", f"task.ore={ore}", "task.episode_hours=32", f"out={out}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert set(result["interface"]) == {"mse", "iae", "vc"}
    for key in ("rho_t_max", "rr_mean", "rr_inventory_corrected", "economic_mean", "flow_cut_hours"):
        assert key in result
    assert set(result["violations"]) == {"interface_low", "interface_high", "sanding"}
    assert result["hours"] == 32 and result["policy"] == "pi"
    assert 0 < result["interface"]["iae"] and result["rho_t_max"] < 1480
    assert sum(result["violations"].values()) == 0
    assert 0.5 < result["rr_inventory_corrected"] < 1.0
    assert "| RR over the episode |" in proc.stdout


def test_evaluate_cli_rejects_a_bad_ore_profile_and_keeps_out(tmp_path: Path):
    bad = tmp_path / "ore.csv"
    bad.write_text("time_h,bitumen_fraction\n0,0.11\n5,0.9\n")
    out = tmp_path / "psv.json"
    out.write_text("{}")
    proc = _evaluate(f"task.ore={bad}", "task.episode_hours=4", f"out={out}")
    assert proc.returncode == 2
    assert "line 3" in proc.stderr and "bitumen_fraction=0.9" in proc.stderr
    assert out.read_text() == "{}"
