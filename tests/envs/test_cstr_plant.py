"""The CSTR plant (psvrl.envs.plants.cstr): steady states, their stability, the integrator against solve_ivp."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from psvrl.envs.plants import get_plant
from psvrl.envs.plants.cstr import CSTRParams, derivatives, rk4_step, steady_state_of_concentration, steady_states

P64 = CSTRParams().to_tensordict(dtype=torch.float64)


def _jacobian_eigenvalues(ca: float, temp: float, tc: float) -> np.ndarray:
    x = torch.tensor([ca, temp], dtype=torch.float64)
    u = torch.tensor([tc], dtype=torch.float64)
    jac = torch.autograd.functional.jacobian(lambda s: derivatives(s, u, P64), x)
    return np.linalg.eigvals(jac.numpy())


@pytest.mark.parametrize(
    "tc, expected",
    [
        (300.0, [(0.8773, 324.48), (0.4999, 350.0), (0.2088, 369.70)]),
        (295.0, [(0.9268, 317.74)]),
        (305.0, [(0.1352, 378.07)]),
    ],
)
def test_steady_states_are_the_textbook_examples(tc, expected):
    found = steady_states(tc, CSTRParams())
    assert len(found) == len(expected)
    for (ca, temp), (ca_ref, temp_ref) in zip(found, expected):
        assert ca == pytest.approx(ca_ref, abs=2e-4) and temp == pytest.approx(temp_ref, abs=0.02)
        rates = derivatives(torch.tensor([ca, temp], dtype=torch.float64), torch.tensor([tc], dtype=torch.float64), P64)
        assert rates.abs().max() < 1e-8  # a root of both balances


def test_the_low_branch_exists_at_the_coolant_maximum_and_not_beyond_the_fold():
    low_at_max = steady_states(302.0, CSTRParams())[0]
    assert low_at_max == pytest.approx((0.8348, 328.70), abs=2e-3)
    assert all(temp > 370 for _, temp in steady_states(305.0, CSTRParams()))  # only the ignited branch


def test_stability_at_300_k_stable_saddle_unstable():
    (low, mid, high) = steady_states(300.0, CSTRParams())
    assert (_jacobian_eigenvalues(*low, 300.0).real < 0).all()
    mid_eig = np.sort(_jacobian_eigenvalues(*mid, 300.0).real)
    assert mid_eig[0] < 0 < mid_eig[1]  # a saddle
    assert (_jacobian_eigenvalues(*high, 300.0).real > 0).any()


def test_steady_state_of_concentration_is_the_inverse_of_the_balances():
    ca = torch.linspace(0.85, 0.92, 8, dtype=torch.float64)
    params = CSTRParams().to_tensordict((8,), dtype=torch.float64)
    temp, tc = steady_state_of_concentration(ca, params)
    rates = derivatives(torch.stack([ca, temp], -1), tc.unsqueeze(-1), params)
    assert rates.abs().max() < 1e-9
    # the setpoint range needs coolant temperatures inside [295, 302] K
    assert 295.0 < float(tc.min()) and float(tc.max()) < 302.0


def test_rk4_at_the_task_step_matches_solve_ivp():
    """60 min of 15 s steps (2 RK4 sub-steps each) with a random coolant schedule, against LSODA at rtol 1e-10.

    The error is the integrator's alone (float64 here): measured 4.9e-7 mol/L and 2.5e-5 K
    over the hour; one sub-step gives 9.2e-6 mol/L and 4.5e-4 K, which the bounds refuse.
    """
    gen = torch.Generator().manual_seed(3)
    tcs = 295.0 + 7.0 * torch.rand(240, generator=gen, dtype=torch.float64)
    x = torch.tensor([0.88, 324.17], dtype=torch.float64)
    dt = 0.25  # min
    ours = [x]
    for tc in tcs:
        x = rk4_step(x, tc.reshape(1), P64, dt, substeps=2)
        ours.append(x)
    ours = torch.stack(ours).numpy()

    state = np.array([0.88, 324.17])
    reference = [state]
    for tc in tcs.numpy():
        u = torch.tensor([tc], dtype=torch.float64)
        sol = solve_ivp(
            lambda t, s, u=u: derivatives(torch.from_numpy(s), u, P64).numpy(),
            (0.0, dt),
            state,
            method="LSODA",
            rtol=1e-10,
            atol=1e-12,
        )
        state = sol.y[:, -1]
        reference.append(state)
    reference = np.array(reference)
    error = np.abs(ours - reference).max(axis=0)
    assert error[0] < 2e-6 and error[1] < 1e-4, error


def test_the_coolant_range_keeps_the_reactor_on_the_low_branch():
    """From steady states across the setpoint range, any coolant sequence inside [295, 302] K stays unignited."""
    gen = torch.Generator().manual_seed(0)
    n = 64
    params = CSTRParams().to_tensordict((n,))
    ca = 0.85 + 0.07 * torch.rand(n, generator=gen)
    temp, _ = steady_state_of_concentration(ca, params)
    x = torch.stack([ca, temp], -1)
    for _ in range(480):  # 2 h of 15 s steps, coolant switching between its extremes at random
        tc = torch.where(torch.rand(n, 1, generator=gen) < 0.5, 295.0, 302.0)
        x = rk4_step(x, tc, params, 0.25, substeps=2)
        assert (x[:, 1] < 335.0).all() and ((x[:, 0] > 0.75) & (x[:, 0] < 1.0)).all()


def test_the_registered_step_is_rk4_and_bad_parameters_are_named():
    spec = get_plant("cstr")
    assert spec.step is rk4_step and spec.params is CSTRParams
    with pytest.raises(ValueError, match=r"UA=-1.0 must be a finite number > 0"):
        CSTRParams(UA=-1.0)
    with pytest.raises(ValueError, match=r"Tc_min=303.0, Tc_max=302.0: need Tc_min < Tc_max"):
        CSTRParams(Tc_min=303.0)
    with pytest.raises(ValueError, match="substeps=0"):
        rk4_step(torch.zeros(2), torch.zeros(1), P64, 0.25, substeps=0)
