"""The quadruple-tank plant (eqs 3.8-3.11, Table 3.1): equilibria, validation, golden trajectories.

The golden file ``tests/data/qt_golden.csv`` is made by :func:`write_golden` below, never at
test time. To regenerate it (after a deliberate change of the discretisation only)::

    python tests/envs/test_qt_plant.py tests/data/qt_golden.csv

It holds a 300-step (25 min) voltage sequence, the scipy ``solve_ivp`` reference of the
continuous model (RK45, rtol 1e-10, atol 1e-12, written from the equations in numpy, not
from :func:`derivatives`) and the exact float64 output of ``euler_step(substeps=1)``.
"""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from psvrl.envs.plants.quadruple_tank import (
    QuadrupleTankParams,
    derivatives,
    euler_step,
    steady_state_levels,
    steady_state_voltages,
)

DT = 5.0  # s, the thesis's sample time (§3.4)
TABLE_H0 = (10.43, 15.98, 6.6, 9.57)  # cm, Table 3.1 "steady-state levels"
NOMINAL_V = 3.15  # V, Table 3.1 v1^0 = v2^0
MINIMUM_PHASE = {"gamma1": 0.7, "gamma2": 0.6}  # gamma1 + gamma2 > 1

# The golden voltage sequence: 10 holds of 30 steps (150 s each), all inside 1.8-3.4 V so the
# levels stay well inside (0, 20) cm and the clip of euler_step never acts (the continuous
# reference has no clip).
GOLDEN_HOLDS = (
    (3.15, 3.15),
    (3.40, 2.60),
    (2.20, 3.30),
    (3.00, 3.00),
    (1.80, 2.00),
    (3.30, 3.40),
    (2.50, 1.70),
    (3.40, 3.10),
    (2.00, 2.80),
    (2.90, 2.40),
)
GOLDEN_HOLD_STEPS = 30


# --------------------------------------------------------------------------- helpers
def _f64(params: QuadrupleTankParams):
    return params.to_tensordict(dtype=torch.float64)


def _v(v1: float, v2: float) -> torch.Tensor:
    return torch.tensor([v1, v2], dtype=torch.float64)


def _numpy_rhs(h: np.ndarray, v: np.ndarray, p: QuadrupleTankParams) -> np.ndarray:
    """Eqs 3.8-3.11 written out again, independent of :func:`derivatives`.

    Eq 3.8 as printed divides tank 3's outflow by A3; the volume it carries arrives in tank 1,
    so it must be divided by A1 (Johansson 2000, eq 1). With Table 3.1 A1 = A3 and A2 = A4,
    so both forms give the same numbers here.
    """
    s = np.sqrt(2.0 * p.g * np.maximum(h, 0.0))
    return np.array(
        [
            (-p.a1 * s[0] + p.a3 * s[2] + p.gamma1 * p.k1 * v[0]) / p.A1,
            (-p.a2 * s[1] + p.a4 * s[3] + p.gamma2 * p.k2 * v[1]) / p.A2,
            (-p.a3 * s[2] + (1.0 - p.gamma2) * p.k2 * v[1]) / p.A3,
            (-p.a4 * s[3] + (1.0 - p.gamma1) * p.k1 * v[0]) / p.A4,
        ]
    )


def golden_voltages() -> np.ndarray:
    return np.repeat(np.array(GOLDEN_HOLDS, dtype=np.float64), GOLDEN_HOLD_STEPS, axis=0)


def reference_trajectory(h0: np.ndarray, voltages: np.ndarray, params: QuadrupleTankParams) -> np.ndarray:
    """``[steps + 1, 4]`` levels of the continuous model, zero-order hold on each 5 s step."""
    from scipy.integrate import solve_ivp

    out = [np.asarray(h0, dtype=np.float64)]
    for v in voltages:
        sol = solve_ivp(
            lambda _t, h, v=v: _numpy_rhs(h, v, params), (0.0, DT), out[-1], method="RK45", rtol=1e-10, atol=1e-12
        )
        assert sol.success, sol.message
        out.append(sol.y[:, -1])
    return np.stack(out)


def euler_trajectory(h0, voltages, params_td, substeps: int) -> torch.Tensor:
    h = torch.as_tensor(h0, dtype=torch.float64)
    out = [h]
    for v in torch.as_tensor(voltages, dtype=torch.float64):
        h = euler_step(h, v, params_td, DT, substeps)
        out.append(h)
    return torch.stack(out)


def write_golden(path: Path) -> None:
    """Write the golden CSV (run by hand, see the module docstring)."""
    params = QuadrupleTankParams()
    voltages = golden_voltages()
    h0 = np.array(TABLE_H0)
    ref = reference_trajectory(h0, voltages, params)
    assert 0.5 < ref.min() and ref.max() < 19.5, "the clip must not act on the golden trajectory"
    euler = euler_trajectory(h0, voltages, _f64(params), substeps=1).numpy()
    v_col = np.vstack([voltages, [np.nan, np.nan]])  # v[k] drives step k -> k+1; none after the last
    with Path(path).open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(
            ["step", "v1", "v2"] + [f"h{i}_ref" for i in range(1, 5)] + [f"h{i}_euler1" for i in range(1, 5)]
        )
        for k in range(len(ref)):
            writer.writerow([k] + [repr(float(x)) for x in (*v_col[k], *ref[k], *euler[k])])


def _load_golden(data_dir: Path) -> dict[str, torch.Tensor]:
    with (data_dir / "qt_golden.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    col = lambda names: torch.tensor([[float(r[n]) for n in names] for r in rows], dtype=torch.float64)
    return {
        "v": col(["v1", "v2"])[:-1],
        "ref": col([f"h{i}_ref" for i in range(1, 5)]),
        "euler1": col([f"h{i}_euler1" for i in range(1, 5)]),
    }


# --------------------------------------------------------------------------- equilibria
@pytest.mark.parametrize("plant", [{}, MINIMUM_PHASE], ids=["non_minimum_phase_0.35_0.35", "minimum_phase_0.7_0.6"])
@pytest.mark.parametrize("voltages", [(3.15, 3.15), (2.0, 3.5), (4.0, 1.5), (0.5, 0.5)])
def test_steady_state_levels_are_equilibria(plant, voltages):
    params = _f64(QuadrupleTankParams(**plant))
    v = _v(*voltages)
    h = steady_state_levels(v, params)
    assert (h > 0).all()
    rates = derivatives(h, v, params)
    # float64 round-off only: levels ~10 cm, rates of ~1e-16 cm/s.
    assert rates.abs().max() < 1e-12
    # And a state off the equilibrium is not one: the test can fail.
    assert derivatives(h + 0.5, v, params).abs().max() > 1e-3


def test_steady_state_levels_batched_per_copy_params():
    plants = [QuadrupleTankParams(), QuadrupleTankParams(**MINIMUM_PHASE)]
    params = torch.stack([_f64(p) for p in plants])
    v = torch.tensor([[3.0, 2.5], [3.0, 2.5]], dtype=torch.float64)
    h = steady_state_levels(v, params)
    for i, p in enumerate(plants):
        torch.testing.assert_close(h[i], steady_state_levels(v[i], _f64(p)))
    assert not torch.allclose(h[0], h[1])
    assert derivatives(h, v, params).abs().max() < 1e-12


def test_table_3_1_levels_are_not_an_equilibrium(thesis_params_f64):
    v = _v(NOMINAL_V, NOMINAL_V)
    table = torch.tensor(TABLE_H0, dtype=torch.float64)
    # At the listed levels tanks 1 and 2 still rise and tanks 3 and 4 still fall by ~0.045
    # cm/s (0.2 cm per 5 s step): Table 3.1 is not self-consistent (docs/qt_model.md).
    rates = derivatives(table, v, thesis_params_f64)
    assert rates.abs().min() > 0.03
    assert (rates[:2] > 0).all() and (rates[2:] < 0).all()

    computed = steady_state_levels(v, thesis_params_f64)
    torch.testing.assert_close(computed, torch.tensor([10.5, 15.9, 4.6, 6.5], dtype=torch.float64), atol=0.05, rtol=0.0)
    assert derivatives(computed, v, thesis_params_f64).abs().max() < 1e-12
    # The bottom levels nearly agree with the table, the upper ones do not.
    assert (computed[:2] - table[:2]).abs().max() < 0.15
    assert (computed[2:] - table[2:]).abs().min() > 1.5


@pytest.mark.parametrize(
    "plant, v, published",
    [
        # Johansson (2000) Table II, P+ (non-minimum-phase), and P- (minimum-phase) with its
        # own pump gains. His levels are measured on the lab process and his parameters are
        # rounded to 2-3 digits, so agreement to 0.25 cm is all one can ask.
        ({"gamma1": 0.43, "gamma2": 0.34}, 3.15, (12.6, 13.0, 4.8, 4.9)),
        ({"gamma1": 0.70, "gamma2": 0.60, "k1": 3.33, "k2": 3.35}, 3.00, (12.4, 12.7, 1.8, 1.4)),
    ],
    ids=["johansson_P+", "johansson_P-"],
)
def test_steady_state_matches_johansson_operating_points(plant, v, published):
    h = steady_state_levels(_v(v, v), _f64(QuadrupleTankParams(**plant)))
    torch.testing.assert_close(h, torch.tensor(published, dtype=torch.float64), atol=0.25, rtol=0.0)


@pytest.mark.parametrize("plant", [{}, MINIMUM_PHASE], ids=["non_minimum_phase", "minimum_phase"])
def test_steady_state_voltages_inverts_steady_state_levels(plant):
    params = _f64(QuadrupleTankParams(**plant))
    gen = torch.Generator().manual_seed(0)
    v = 0.5 + 5.0 * torch.rand(64, 2, generator=gen, dtype=torch.float64)
    h = steady_state_levels(v, params)
    torch.testing.assert_close(steady_state_voltages(h[..., :2], params), v, atol=1e-10, rtol=1e-10)
    # The other way round: levels -> voltages -> levels returns the bottom levels.
    h12 = torch.tensor([[12.0, 14.0], [9.0, 12.0], [8.0, 13.0]], dtype=torch.float64)
    back = steady_state_levels(steady_state_voltages(h12, params), params)[..., :2]
    torch.testing.assert_close(back, h12, atol=1e-10, rtol=1e-10)


def test_mass_balance_with_unequal_areas():
    """Water leaving tank 3 arrives in tank 1: sum A_i dh_i/dt = pumped in - drained out.

    This holds only if tank 3's outflow is divided by A1 in eq 3.8 (not A3, as printed); it
    tells the two apart because the areas here differ.
    """
    p = QuadrupleTankParams(A1=20.0, A2=40.0, A3=30.0, A4=25.0)
    params = _f64(p)
    h = torch.tensor([7.0, 11.0, 5.0, 3.0], dtype=torch.float64)
    v = _v(2.7, 3.6)
    rates = derivatives(h, v, params)
    areas = torch.tensor([p.A1, p.A2, p.A3, p.A4], dtype=torch.float64)
    drained = p.a1 * math.sqrt(2 * p.g * 7.0) + p.a2 * math.sqrt(2 * p.g * 11.0)
    pumped = p.k1 * 2.7 + p.k2 * 3.6
    assert float((areas * rates).sum()) == pytest.approx(pumped - drained, rel=1e-12)


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "changes, field",
    [
        ({"A1": 0.0}, "A1"),
        ({"A3": -28.0}, "A3"),
        ({"a2": 0.0}, "a2"),
        ({"k2": -1.0}, "k2"),
        ({"tank_height": 0.0}, "tank_height"),
        ({"g": float("nan")}, "g"),
        ({"gamma1": 0.0}, "gamma1"),
        ({"gamma1": 1.0}, "gamma1"),
        ({"gamma2": -0.2}, "gamma2"),
        ({"gamma2": 1.5}, "gamma2"),
        ({"v_min": 6.0, "v_max": 6.0}, "v_min"),
        ({"v_min": 4.0, "v_max": 3.0}, "v_max"),
        ({"v_min": -1.0}, "v_min"),
        ({"a1": 28.0}, "a1"),
        ({"a4": 40.0}, "a4"),
    ],
)
def test_invalid_parameters_name_the_field(changes, field):
    with pytest.raises(ValueError, match=rf"\b{field}\b"):
        QuadrupleTankParams(**changes)


def test_params_are_frozen_and_replace_revalidates(thesis_params):
    with pytest.raises(AttributeError):
        thesis_params.gamma1 = 0.5  # type: ignore[misc]
    assert thesis_params.replace(gamma1=0.5).gamma1 == 0.5
    with pytest.raises(ValueError, match="gamma2"):
        thesis_params.replace(gamma2=1.2)
    assert not thesis_params.minimum_phase
    assert QuadrupleTankParams(**MINIMUM_PHASE).minimum_phase


def test_euler_step_rejects_zero_substeps(thesis_params_f64):
    with pytest.raises(ValueError, match="substeps"):
        euler_step(torch.ones(4, dtype=torch.float64), _v(3.0, 3.0), thesis_params_f64, DT, substeps=0)


# --------------------------------------------------------------------------- golden trajectories
@pytest.fixture(scope="module")
def golden(data_dir_module) -> dict[str, torch.Tensor]:
    return _load_golden(data_dir_module)


@pytest.fixture(scope="module")
def data_dir_module() -> Path:
    return Path(__file__).resolve().parents[1] / "data"


def test_golden_file_is_the_documented_input(golden):
    assert golden["ref"].shape == (301, 4)
    torch.testing.assert_close(golden["v"], torch.from_numpy(golden_voltages()))
    torch.testing.assert_close(golden["ref"][0], torch.tensor(TABLE_H0, dtype=torch.float64))
    # The clip never acts on it, so the unclipped continuous reference is the right one.
    assert 0.5 < float(golden["ref"].min()) and float(golden["ref"].max()) < 19.5


def test_euler_against_continuous_reference(golden, thesis_params_f64):
    h0 = golden["ref"][0]
    err1 = (euler_trajectory(h0, golden["v"], thesis_params_f64, 1) - golden["ref"]).abs().max()
    err20 = (euler_trajectory(h0, golden["v"], thesis_params_f64, 20) - golden["ref"]).abs().max()
    # Measured when the golden was made: max |h_euler - h_ref| = 0.148 cm with 1 sub-step and
    # 0.0069 cm with 20 (levels 1.3-17.3 cm). Euler is first order, so the error is about
    # c * dt / substeps: the bounds are the measured errors with a ~1.4x margin; a wrong rate,
    # a clip that acts or a second-order slip all move them by far more.
    assert err1 < 0.2
    assert err20 < 0.01
    # First order: 20 sub-steps cut the error about 20x (measured 21.6x); demand at least 15x.
    assert err20 * 15 < err1
    # And one sub-step is not accidentally exact (a test that cannot fail proves nothing).
    assert err1 > 0.1


def test_euler_regression_exact(golden, thesis_params_f64):
    """Any change to the discretisation (sub-steps, clip, update order, dtype) is caught.

    atol 1e-10 cm: re-ordering float64 operations changes each step by ~1e-15 and the plant
    is stable, so 300 steps stay below ~1e-12; one more sub-step or a float32 pass changes
    the trajectory by 1e-6 cm or more.
    """
    h0 = golden["euler1"][0]
    out = euler_trajectory(h0, golden["v"], thesis_params_f64, 1)
    torch.testing.assert_close(out, golden["euler1"], atol=1e-10, rtol=0.0)


def test_float32_euler_stays_close_to_float64(golden, thesis_params):
    """The env runs in float32: over 300 steps that costs < 1e-4 cm (measured 3.7e-6 cm)."""
    h0 = golden["euler1"][0].float()
    params32 = thesis_params.to_tensordict()
    h = h0
    out = [h]
    for v in golden["v"].float():
        h = euler_step(h, v, params32, DT, 1)
        out.append(h)
    torch.testing.assert_close(torch.stack(out).double(), golden["euler1"], atol=1e-4, rtol=0.0)


def test_euler_step_clips_to_tank(thesis_params_f64):
    height = QuadrupleTankParams().tank_height
    full = torch.full((4,), height - 0.01, dtype=torch.float64)
    over = euler_step(full, _v(6.0, 6.0), thesis_params_f64, DT)
    assert float(over.max()) == height  # spills over, no level above the rim
    empty = euler_step(torch.zeros(4, dtype=torch.float64), _v(0.0, 0.0), thesis_params_f64, DT)
    assert (empty == 0).all()
    # A long step on nearly empty bottom tanks (upper ones empty) would go negative without
    # the clip: 0.01 cm drains at ~0.11 cm/s.
    low = torch.tensor([0.01, 0.01, 0.0, 0.0], dtype=torch.float64)
    assert (derivatives(low, _v(0.0, 0.0), thesis_params_f64)[:2] * 50.0 < -0.01).all()
    assert (euler_step(low, _v(0.0, 0.0), thesis_params_f64, 50.0) == 0).all()


# --------------------------------------------------------------------------- properties
@settings(max_examples=50, deadline=None)
@given(
    h0=st.lists(st.floats(0.0, 20.0), min_size=4, max_size=4),
    v0=st.lists(st.floats(0.0, 6.0), min_size=2, max_size=2),
    moves=st.lists(st.lists(st.floats(-0.5, 0.5), min_size=2, max_size=2), min_size=1, max_size=60),
    substeps=st.integers(1, 5),
    gammas=st.tuples(st.floats(0.05, 0.95), st.floats(0.05, 0.95)),
)
def test_plant_stays_physical_under_admissible_moves(h0, v0, moves, substeps, gammas):
    p = QuadrupleTankParams(gamma1=gammas[0], gamma2=gammas[1])
    params = p.to_tensordict()
    h = torch.tensor(h0)
    v = torch.tensor(v0)
    for dv in torch.tensor(moves):
        v = torch.minimum((v + dv).clamp_min(p.v_min), torch.tensor(p.v_max))  # as the env does
        h = euler_step(h, v, params, DT, substeps)
        assert torch.isfinite(h).all()
        assert (h >= 0).all() and (h <= p.tank_height).all()
        assert (v >= p.v_min).all() and (v <= p.v_max).all()


# --------------------------------------------------------------------------- generator
if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit("usage: python tests/envs/test_qt_plant.py tests/data/qt_golden.csv")
    write_golden(Path(sys.argv[1]))
