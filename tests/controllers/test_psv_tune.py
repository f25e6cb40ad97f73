"""The interface-PI search (psvrl.controllers.psv_tune): training schedules, overshoot, choice, CLI errors."""

from __future__ import annotations

import json

import torch

from psvrl.controllers.psv_pi import PSVPIGains
from psvrl.controllers.psv_tune import main, overshoot, search, simulate, training_schedules
from psvrl.envs.plants.psv import PSVParams

P = PSVParams()


def test_training_schedules_are_the_envs_random_moves():
    sched = training_schedules(P, [0, 1], hours=36, period=12)
    assert sched.shape == (2, 36)
    moves = sched[:, 12::12] - sched[:, 11:-1:12]
    assert float(moves.abs().max()) <= 1.2 + 1e-6 and float(moves.abs().min()) > 0  # eq 4.41
    assert float(sched.min()) >= 18.8 and float(sched.max()) <= 28.2
    assert not torch.equal(sched[0], sched[1])


def test_the_old_kick_overshoots_and_p_on_measurement_does_not():
    sched = torch.tensor([[24.0] * 2 + [22.8] * 22], dtype=torch.float64)  # a -1.2 m move
    old = PSVPIGains(interface_kp=0.06, interface_ti=3.0, interface_setpoint_weight=1.0)
    run = simulate(P, sched, [old, PSVPIGains()])
    over = overshoot(run)
    assert float(over[0]) > 0.05 and float(over[1]) < 1e-4
    assert abs(float(run["level"][1, 0, -1]) - 22.8) < 0.05  # and it gets there


def test_search_keeps_only_candidates_without_overshoot(tmp_path):
    result = search(P, [0.06, 0.1], [6.0], [0.5, 1.0], seeds=(0,), hours=24, period=12, ore_hold=None)
    assert len(result["candidates"]) == 4
    best = result["best"]
    assert best is not None and best["beta"] == 0.5  # beta = 1 kicks and overshoots
    assert all(r["overshoot"] > 1e-3 for r in result["candidates"] if r["beta"] == 1.0)
    assert max(best["overshoot"], best["overshoot_gain_margin"]) <= result["tolerance"]
    out = tmp_path / "t.json"
    assert (
        main(["--kp", "0.1", "--ti", "6", "--beta", "0.5", "--hours", "24", "--ore-hold", "none", "--out", str(out)])
        == 0
    )
    assert json.loads(out.read_text())["best"]["kp"] == 0.1


def test_cli_rejects_bad_values(capsys):
    assert main(["--beta", "2"]) == 2
    assert "interface_setpoint_weight=2.0" in capsys.readouterr().err
    assert main(["--hours", "10", "--period", "12"]) == 2
    assert "--hours=10" in capsys.readouterr().err
