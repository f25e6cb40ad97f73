"""The steady-state economic optimum (psvrl.psv_optimum): interior, moving with grade; flat for the thesis plant."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from psvrl.psv_optimum import main


def test_extended_optimum_is_inside_the_range_and_moves_with_grade(tmp_path: Path, capsys):
    out = tmp_path / "opt.json"
    assert main(["variant=extended", "grades=0.09,0.13", "points=11", f"out={out}"]) == 0
    result = json.loads(out.read_text())
    assert result["variant"] == "extended" and "objective" in result
    lean, rich = result["grades"]
    for g in (lean, rich):
        assert 18.8 < g["best_setpoint"] < 28.2
        assert g["objective_best"] >= 1.02 * g["objective_regulated"]  # >= 2 % over 23.5 m
        assert len(g["curve"]) == 11 and all(len(p) == 3 for p in g["curve"])
        # the refined best is at least as good as every curve point
        assert g["objective_best"] >= max(p[1] for p in g["curve"]) - 1e-6
    assert rich["best_setpoint"] - lean["best_setpoint"] >= 1.0  # the supervisor has a reason to exist
    assert "| 0.09 |" in capsys.readouterr().out


def test_thesis_plant_gives_a_flat_curve(tmp_path: Path):
    out = tmp_path / "flat.json"
    assert main(["variant=thesis", "grades=0.11", "points=5", f"out={out}"]) == 0
    (g,) = json.loads(out.read_text())["grades"]
    objective = [p[1] for p in g["curve"]]
    assert max(objective) - min(objective) < 2e-3 * abs(g["objective_regulated"])  # within the packing approach
    rr = [p[2] for p in g["curve"]]
    assert max(rr) - min(rr) < 1e-4


@pytest.mark.parametrize(
    "args,message",
    [
        (["variant=bogus"], "variant='bogus'"),
        (["grades=0.9"], "grades='0.9'"),
        (["grades=abc"], "grades='abc'"),
        (["points=2"], "points=2"),
        (["treatment_price=-1"], "froth_treatment=-1.0"),
        (["colour=red"], "colour=red"),
    ],
)
def test_bad_arguments_exit_2_and_name_the_value(args, message, tmp_path: Path, capsys):
    out = tmp_path / "keep.json"
    out.write_text("{}")
    assert main([*args, f"out={out}"]) == 2
    assert message in capsys.readouterr().err
    assert out.read_text() == "{}"
