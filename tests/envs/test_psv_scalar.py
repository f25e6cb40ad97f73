"""The float PSV minute (psvrl.envs.plants.psv_scalar) is the torch step (psv.step_from_coefficients).

Random states over the whole domain, not only near the operating point: layer volumes from the
floors to the full zone, froths past their packing limit, withdrawals larger than the feed, both
plant variants and several sub-steps. Each case is checked against the float64 torch step to
round-off, and the cases are made to reach every branch of the step (counted from the torch
transport, so the comparison is not vacuous).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from psvrl.envs.plants.psv import (
    PSVInputs,
    PSVState,
    nominal_inputs,
    plant_coefficients,
    psv_variant,
    step_from_coefficients,
    transport,
)
from psvrl.envs.plants.psv_scalar import minute, scalar_coefficients, scalar_state, tensor_state


def _random_case(rng: np.random.Generator, p, f_m_bar: float) -> tuple[PSVState, tuple[float, float], list]:
    zone, floor = p.settling_volume, p.min_layer_thickness * p.area
    kind = rng.integers(4)
    if kind == 0:
        vf = floor  # an empty froth
    elif kind == 1:
        vf = zone - floor  # an empty middlings zone
    else:
        vf = float(rng.uniform(floor, zone - floor))

    def layer(particles_max: float) -> torch.Tensor:
        share = rng.dirichlet(np.ones(6))
        return torch.tensor(share * rng.uniform(0.0, particles_max), dtype=torch.float64)

    state = PSVState(
        torch.tensor(vf, dtype=torch.float64),
        torch.tensor(zone - vf, dtype=torch.float64),
        layer(0.75),  # up to past the 1/1.45 packing limit
        layer(0.5),
        layer(0.6),
        layer(0.4),
    )
    feed = p.ore_flow + p.flood_flow
    flows = (float(rng.uniform(0.0, 1.6 * f_m_bar)), float(rng.uniform(0.0, 1.2 * feed)))
    ore_b = rng.uniform(0.7, 1.3) * p.ore_volume_fractions[0]
    ore = [ore_b / 3] * 3 + [(1 - p.ore_volume_fractions[1] - ore_b) * s for s in p.solids_size_split]
    return state, flows, ore


@pytest.mark.parametrize("variant", ["thesis", "extended"])
@pytest.mark.parametrize("substeps", [1, 3])
def test_minute_equals_the_torch_step_over_the_domain(variant: str, substeps: int) -> None:
    p = psv_variant(variant)
    _, nominal = nominal_inputs(p)
    c = plant_coefficients(p.to_tensordict(()))
    sc = scalar_coefficients(c)
    rng = np.random.default_rng(7)
    branches = {"floor": 0, "starved": 0, "down": 0, "capped": 0, "packed": 0}
    for _ in range(300):
        state, (f_m, f_t), ore = _random_case(rng, p, float(nominal.middlings_flow))
        inputs = PSVInputs(
            *(torch.tensor(x, dtype=torch.float64) for x in (f_m, f_t, p.ore_flow, p.flood_flow)),
            torch.tensor(ore, dtype=torch.float64),
        )
        ref, flows = step_from_coefficients(state, inputs, c, 60.0, substeps)
        got, ore_in, froth_out, froth_volume_out = minute(
            scalar_state(state), f_m, f_t, p.ore_flow, p.flood_flow, ore, sc, 60.0, substeps
        )
        want = scalar_state(ref)
        assert got[0] == pytest.approx(want[0], rel=1e-12, abs=1e-9)
        assert got[1] == pytest.approx(want[1], rel=1e-12, abs=1e-9)
        for g, w in zip(got[2:], want[2:]):
            np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-13)
        np.testing.assert_allclose(ore_in, flows.ore_in.tolist(), rtol=1e-12)
        np.testing.assert_allclose(froth_out, flows.froth_out.tolist(), rtol=1e-9, atol=1e-13)
        assert froth_volume_out == pytest.approx(float(flows.froth_volume_out), rel=1e-12, abs=1e-12)
        # which branches of the step this case reached (from the torch side)
        h = 60.0 / substeps
        r = transport(state, inputs, c, dt=h)
        bounds = (
            (float(c.min_volume) - float(state.froth_volume)) / h,
            (float(state.middlings_volume) - float(c.min_volume)) / h,
        )
        branches["floor"] += int(any(abs(float(r.froth_rate) - b) < 1e-12 for b in bounds))
        branches["starved"] += int(float(r.middlings_flow) < f_m - 1e-12 or float(r.tailings_flow) < f_t - 1e-12)
        branches["down"] += int(float(r.down.sum()) > 0)
        uncapped = p.area * (r.interface_velocity + r.froth_flow / p.area - r.velocities[1]).clamp_min(0.0)
        branches["capped"] += int(bool((r.up - r.carried < uncapped - 1e-12).any()))
        branches["packed"] += int(float(ref.froth.sum()) >= 1 / p.hindered_coefficient - 1e-12)
    assert all(n > 0 for n in branches.values()), branches


def test_state_round_trip() -> None:
    p = psv_variant("thesis")
    state, _ = nominal_inputs(p)
    back = tensor_state(scalar_state(state), state)
    for a, b in zip(back, state):
        assert a.dtype == b.dtype and a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert math.isclose(scalar_coefficients(plant_coefficients(p.to_tensordict(()))).area, p.area, rel_tol=1e-15)


def test_an_empty_middlings_zone_amplifies_round_off() -> None:
    """Why the gymnasium env's equality test keeps the vessel off its floors (docs/psv_model.md,
    "One copy in floats"): with the middlings zone at its floor, the floor's limit on the
    interface velocity acts on a margin of round-off size, and the hour that follows moves the
    froth volume by orders of magnitude more than a 1e-12 relative change of the middlings
    fractions. Both the torch step and the float one do this; it is the model's, not the
    port's. State: 44 h of uniform random moves in [-1.2, 1.2] from seed 4 (ore noise)."""
    from psvrl.gym_psv import PSVInterfaceGymEnv

    env = PSVInterfaceGymEnv({"episode_hours": 60, "ore": "noise", "initial": "random"})
    env.reset(seed=4)
    copies = env._copies
    moves = np.random.default_rng(0).uniform(-1.2, 1.2, (45, 1)).astype(np.float32)
    for a in moves[:44]:
        env.step(a)
    start = copies.state
    assert start[1] == pytest.approx(copies.coeffs.min_volume, rel=1e-12)  # the middlings at their floor
    env.step(moves[44])
    v = copies.values
    f_m, f_t, ore = v[("plant", "F_m")], v[("plant", "F_t")], copies.base._noise._value.tolist()

    def hour(relative: float) -> float:
        state = (*start[:3], [x * (1 + relative) for x in start[3]], *start[4:])
        for _ in range(60):
            state = minute(state, f_m, f_t, copies.ore_flow, copies.flood_flow, ore, copies.coeffs, 60.0)[0]
        return state[0]

    assert hour(0.0) == pytest.approx(copies.state[0], rel=1e-12)  # the env's own hour
    moved = {eps: abs(hour(eps) - hour(0.0)) for eps in (1e-12, -1e-12, 1e-11)}
    print(f"froth volume moved (m^3) by a relative change of the middlings fractions: {moved}")
    # a change of ~1e-12 m^3 of middlings solids moves the froth by > 1 litre; 1e-11 by > 0.1 m^3
    assert moved[1e-12] > 1e-3 and moved[-1e-12] > 1e-3 and moved[1e-11] > 0.1
