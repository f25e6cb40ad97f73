"""Section 9 of ``python -m psvrl.psv_report``: what a ±30 % grade step does in its first hour."""

from __future__ import annotations

from psvrl.envs.plants.psv import psv_variant
from psvrl.psv_report import ore_step_episodes


def test_a_grade_step_moves_the_interface_metres_before_an_hourly_controller_acts() -> None:
    r = ore_step_episodes(psv_variant("extended"), 23.5, hours=72, copies=4)
    assert r["steps"] == 4 * 5  # the first hour of every 12 h step after the first draw
    assert 0 <= r["first_hour_share"] <= 1 and r["hours_outside_per_100h"] >= 0 and r["mse"] > 0
    # the docs' claim: metres within the hour, against the 4.7 m margin of 23.5 m
    assert max(r["rise_max"], r["fall_max"]) > 1.0
    assert r["rise_q95"] <= r["rise_max"] and r["fall_q95"] <= r["fall_max"]
