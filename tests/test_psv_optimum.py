"""The steady-state economic optimum (psvrl.psv_optimum): interior, moving with grade; flat for the thesis plant.

And the oracle's table (oracle_table): against the scipy-refined optimum() off its grid, in
both ore bases, keyed by the ore's bitumen volume fraction.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest
import torch

from psvrl import psv_optimum
from psvrl.envs.plants.psv import BITUMEN, ore_fractions_by_volume, psv_variant
from psvrl.psv_metrics import PSV_INTERFACE_LIMITS, PSVPrices
from psvrl.psv_optimum import main, optimum, oracle_table, ore_bitumen_mass, ore_bitumen_volume

EXTENDED = psv_variant("extended")
NOMINAL_VOLUME = EXTENDED.ore_volume_fractions[0]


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
        (["table=2"], "table='2'"),
        (["basis=mass"], "basis='mass'"),
        (["table=1", "grades=0.1"], "grades='0.1' is for the per-grade mode"),
        (["table=1", "grid=abc"], "grid='abc'"),
        (["table=1", "grid=1.2:0.8:5"], "grid='1.2:0.8:5'"),
        (["table=1", "grid=0.6:4:5"], "grid='0.6:4:5'"),
        (["table=1", "grid=0.6:1.4:inf"], "grid='0.6:1.4:inf'"),
        (["table=1", "grid=0.6:1.4:1"], "grid='0.6:1.4:1'"),
        (["grid=0.6:1.4:5"], "grid='0.6:1.4:5' is for table=1"),
        (["plant.nozzle_dept=3"], "plant.nozzle_dept: not a number of PSVParams"),
        (["plant.nozzle_depth=abc"], "plant.nozzle_depth='abc': expected a number"),
        (["plant.nozzle_depth=-3"], "nozzle_depth=-3.0 must be a finite number > 0"),
        (["plant.ore_bitumen_mass=0.1"], "grades= sets the ore's"),
        (["table=1", "plant.nozzle_depth=3"], "plant changes are for the per-grade mode"),
    ],
)
def test_bad_arguments_exit_2_and_name_the_value(args, message, tmp_path: Path, capsys):
    out = tmp_path / "keep.json"
    out.write_text("{}")
    assert main([*args, f"out={out}"]) == 2
    assert message in capsys.readouterr().err
    assert out.read_text() == "{}"


def test_volume_and_mass_fractions_round_trip():
    masses = torch.tensor([0.05, 0.09, 0.11, 0.13, 0.2], dtype=torch.float64)
    volumes = ore_bitumen_volume(EXTENDED, masses)
    for m, v in zip(masses.tolist(), volumes.tolist()):  # the PSVParams' own mass -> volume
        assert v == pytest.approx(EXTENDED.replace(ore_bitumen_mass=m).ore_volume_fractions[0], rel=1e-12)
    torch.testing.assert_close(ore_bitumen_mass(EXTENDED, volumes, "params"), masses, rtol=1e-12, atol=0)
    # the env's ore (connate water's volume fraction held): its mass fraction, from its volumes
    v = torch.tensor([0.7, 1.0, 1.3], dtype=torch.float64) * NOMINAL_VOLUME
    ore = ore_fractions_by_volume(EXTENDED, v)
    b, s = ore[..., BITUMEN].sum(-1), ore[..., 3:].sum(-1)
    w = 1.0 - b - s
    mass = b * EXTENDED.rho_bitumen / (b * EXTENDED.rho_bitumen + w * EXTENDED.rho_water + s * EXTENDED.rho_solids)
    torch.testing.assert_close(ore_bitumen_mass(EXTENDED, v, "env"), mass, rtol=1e-12, atol=0)
    # at the nominal grade both bases are the nominal ore
    assert float(ore_bitumen_mass(EXTENDED, NOMINAL_VOLUME, "env")) == pytest.approx(0.11, rel=1e-12)


def test_env_table_matches_the_refined_optimum_off_its_grid_and_rises_with_grade():
    table = oracle_table("extended")  # the default: the env's ore, 0.6-1.4 x nominal
    assert oracle_table("extended", PSVPrices(), list(table.bitumen_volume)) is table  # memoised
    assert table.bitumen_volume[0] <= 0.7 * NOMINAL_VOLUME and table.bitumen_volume[-1] >= 1.3 * NOMINAL_VOLUME
    best = table.best_setpoint
    assert all(b > a for a, b in itertools.pairwise(best))  # richer ore -> thicker froth
    assert all(PSV_INTERFACE_LIMITS[0] < x < PSV_INTERFACE_LIMITS[1] for x in best)
    assert all(j > r for j, r in zip(table.objective_best, table.objective_regulated))
    volume = 0.725 * NOMINAL_VOLUME  # between grid points, lean: the stratified draw's side
    reference = optimum("extended", float(ore_bitumen_mass(EXTENDED, volume, "params")), PSVPrices(), basis="env")
    assert abs(float(table.setpoint(torch.tensor(volume))) - reference["best_setpoint"]) < 0.05
    assert float(table.interpolate("objective_best", torch.tensor(volume))) == pytest.approx(
        reference["objective_best"], rel=1e-4
    )


def test_params_table_matches_optimum_off_its_grid():
    grades = tuple(ore_bitumen_volume(EXTENDED, torch.tensor([0.105, 0.11], dtype=torch.float64)).tolist())
    table = oracle_table("extended", grades=grades, basis="params")
    assert table.bitumen_mass == pytest.approx((0.105, 0.11), rel=1e-12)
    assert table.best_setpoint[1] > table.best_setpoint[0]
    reference = optimum("extended", 0.1075, PSVPrices())
    volume = ore_bitumen_volume(EXTENDED, 0.1075)
    assert abs(float(table.setpoint(volume)) - reference["best_setpoint"]) < 0.05


def test_setpoint_interpolates_batched_and_holds_the_ends():
    table = oracle_table("extended")
    grid, best = table.bitumen_volume, table.best_setpoint
    x = torch.tensor([grid[0] - 0.05, grid[0], 0.5 * (grid[3] + grid[4]), grid[-1], 0.8], dtype=torch.float32)
    y = table.setpoint(x.reshape(5, 1, 1).expand(5, 2, 3))
    assert y.shape == (5, 2, 3) and y.dtype == torch.float32
    expected = torch.tensor([best[0], best[0], 0.5 * (best[3] + best[4]), best[-1], best[-1]], dtype=torch.float32)
    torch.testing.assert_close(y[:, 1, 2], expected)
    assert table.setpoint(torch.tensor(grid[5], dtype=torch.float64)).shape == ()
    assert float(table.setpoint(torch.tensor(grid[5], dtype=torch.float64))) == pytest.approx(best[5], abs=1e-12)
    with pytest.raises(ValueError, match="field='colour'"):
        table.interpolate("colour", x)


def test_thesis_table_is_flat_and_the_cli_writes_it(tmp_path: Path, capsys):
    out = tmp_path / "oracle.json"
    assert main(["table=1", "variant=thesis", "grid=0.8:1.2:3", f"out={out}"]) == 0
    result = json.loads(out.read_text())
    assert result["variant"] == "thesis" and result["basis"] == "env" and len(result["table"]) == 3
    for row in result["table"]:
        assert PSV_INTERFACE_LIMITS[0] <= row["best_setpoint"] <= PSV_INTERFACE_LIMITS[1]
        assert 0 <= row["objective_best"] / row["objective_regulated"] - 1 < 1e-3  # flat: any setpoint will do
        assert set(row) >= {"bitumen_volume", "bitumen_mass", "objective_best", "rr_best", "tailings_density_best"}
    assert result["table"][1]["bitumen_volume"] == pytest.approx(NOMINAL_VOLUME, rel=1e-12)
    assert "| 1.000 | 0.1100 |" in capsys.readouterr().out


def test_a_state_that_is_not_steady_is_an_error(monkeypatch):
    monkeypatch.setattr(psv_optimum, "STEADY_RATE", 0.0)  # every residual rate counts as unconverged
    with pytest.raises(RuntimeError, match="no steady state at setpoint 23.500"):
        psv_optimum.steady_objective(EXTENDED, torch.tensor([23.5], dtype=torch.float64), PSVPrices())


def test_a_plant_change_moves_the_optimum(tmp_path: Path, capsys):
    """The middlings nozzle's depth sets the extended plant's optimum (docs/psv_model.md, "The
    optimum's one parameter"): 10 % deeper moves it up by about 2 m."""
    out = tmp_path / "deep.json"
    assert main(["grades=0.11", "points=11", "plant.nozzle_depth=3.025", f"out={out}"]) == 0
    deep = json.loads(out.read_text())
    nominal = optimum("extended", 0.11, PSVPrices(), points=11)
    assert deep["plant"] == {"nozzle_depth": 3.025}
    assert 1.5 < deep["grades"][0]["best_setpoint"] - nominal["best_setpoint"] < 2.7
