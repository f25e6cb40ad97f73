"""Smoke test of ``benchmarks.schedule_csv`` at a toy size: the readers run and agree; no speed asserted."""

from __future__ import annotations

import pytest

from benchmarks.schedule_csv import measure, write_schedule
from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams
from psvrl.envs.schedules import ScheduleError, read_schedule_csv


def test_measure_reports_every_reader() -> None:
    results = measure(2_000, 1)
    assert set(results) == {
        "csv.reader (split only)",
        "numpy.loadtxt (parse only)",
        "read_schedule_csv (valid file)",
        "read_schedule_csv (faulty last row)",
    }
    assert results["csv.reader (split only)"]["vs_csv_reader"] == pytest.approx(1.0)
    assert all(r["rows_per_s"] > 0 for r in results.values())


def test_benchmark_files_are_what_they_claim(tmp_path) -> None:
    params = QuadrupleTankParams().to_tensordict()
    assert read_schedule_csv(write_schedule(tmp_path / "good.csv", 300), params).shape == (300, 3)
    with pytest.raises(ScheduleError, match="row 302: setpoint"):
        read_schedule_csv(write_schedule(tmp_path / "bad.csv", 300, bad_last_row=True), params)
