"""Learning metrics of Table 3.2 (psvrl.metrics) on hand-made data."""

from __future__ import annotations

import pytest
import torch

from psvrl.metrics import convergence_episode, variance_after_convergence

RETURNS = [-400.0, -150.0, -60.0, -12.0, -10.5, -10.0, -11.0, -10.2]


def test_convergence_episode_within_ten_percent_of_best():
    # Best -10.0; within 10 %: returns >= -11.0. The first is -10.5 at index 4 (-12 is 20 % off).
    assert convergence_episode(RETURNS) == 4
    assert convergence_episode(RETURNS, tolerance=0.25) == 3
    assert convergence_episode(RETURNS, tolerance=0.0) == 5  # only the best itself
    assert convergence_episode(torch.tensor(RETURNS)) == 4
    assert convergence_episode([-5.0]) == 0


def test_convergence_episode_boundary_is_inclusive():
    # -11.0 is exactly 10 % below -10.0 (exact in binary: 1.0 <= 0.1 * 10.0 after rounding).
    assert convergence_episode([-20.0, -11.0, -10.0]) == 1


def test_convergence_episode_rejects_bad_input():
    with pytest.raises(ValueError, match="at least one"):
        convergence_episode([])
    with pytest.raises(ValueError, match="tolerance"):
        convergence_episode([-1.0, -2.0], tolerance=-0.1)


def test_variance_after_convergence():
    tail = torch.tensor(RETURNS[4:], dtype=torch.float64)  # from the convergence episode on
    assert variance_after_convergence(RETURNS) == pytest.approx(float(tail.var()))
    # By hand: mean of (-10.5, -10, -11, -10.2) is -10.425; squared deviations sum to 0.5675.
    assert variance_after_convergence(RETURNS) == pytest.approx(0.5675 / 3)
    # A fixed window (the thesis uses the slowest cohort's count for all): (-10.5, -10.0).
    assert variance_after_convergence(RETURNS, window=2) == pytest.approx(0.125)
    # Fewer than two episodes after convergence: no spread to measure.
    assert variance_after_convergence([-100.0, -50.0, -10.0]) == 0.0
    assert variance_after_convergence(RETURNS, window=1) == 0.0
