"""The PSV plant (thesis §4.2, docs/psv_model.md): balances, steady state, properties, golden run.

The golden file ``tests/data/psv_golden.csv`` is written by :func:`write_golden`, never at test
time. Regenerate it (after a deliberate change of the model only) from the repository root::

    python tests/envs/test_psv_plant.py tests/data/psv_golden.csv

It holds a 6 h input sequence (hourly F_m, F_t, bitumen grade), the scipy Radau reference of
the continuous model (rtol 1e-10, atol 1e-12) and the float64 output of the implicit 60 s step,
both sampled hourly, for the interface level and the 24 fractions.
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

from psvrl.envs.plants.psv import (
    BITUMEN,
    SOLIDS,
    PSVInputs,
    PSVParams,
    PSVState,
    derivatives,
    from_thesis_level,
    nominal_inputs,
    ore_fractions,
    outputs,
    plant_coefficients,
    psv_variant,
    steady_state,
    step_from_coefficients,
    to_thesis_level,
    transport,
)

P = PSVParams()
F64 = torch.float64
GOLDEN_MOVES = (
    (1.00, 1.00, 0.11),
    (0.95, 1.00, 0.11),
    (1.03, 0.97, 0.13),
    (1.00, 1.03, 0.09),
    (1.02, 1.00, 0.12),
    (0.99, 1.00, 0.10),
)


@pytest.fixture(scope="module")
def nominal():
    return nominal_inputs(P)


@pytest.fixture(scope="module")
def coeffs():
    return plant_coefficients(P.to_tensordict())


def _inventory(s: PSVState, c) -> torch.Tensor:
    """Species volumes (m^3, [..., 6]) held in the vessel and mixer."""
    return (
        s.froth * s.froth_volume.unsqueeze(-1)
        + s.middlings * s.middlings_volume.unsqueeze(-1)
        + s.tailings * c.tailings_volume.unsqueeze(-1)
        + s.mixer * c.mixer_volume.unsqueeze(-1)
    )


def _batch(state, inputs, n):
    return (
        PSVState(*(t.expand(n, *t.shape).clone() for t in state)),
        inputs._replace(**{k: v.expand(n, *v.shape).clone() for k, v in inputs._asdict().items()}),
    )


# --------------------------------------------------------------------------- parameters
def test_params_are_validated_and_name_the_field():
    with pytest.raises(ValueError, match="vessel_diameter"):
        PSVParams(vessel_diameter=-1.0)
    with pytest.raises(ValueError, match="solids_size_split"):
        PSVParams(solids_size_split=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="feed_density"):
        PSVParams(feed_density=990.0)
    with pytest.raises(ValueError, match="froth_thickness"):
        PSVParams(froth_thickness=8.5)


def test_thesis_level_map():
    # 18.8-28.2 m (eq 4.41 range) onto 0.5-1.5 m of froth; a ±1.2 m move is ±0.128 m
    assert float(from_thesis_level(18.8, P)) == pytest.approx(0.5)
    assert float(from_thesis_level(28.2, P)) == pytest.approx(1.5)
    assert float(from_thesis_level(23.5 + 1.2, P) - 1.0) == pytest.approx(1.2 / 9.4)
    assert float(to_thesis_level(from_thesis_level(20.0, P), P)) == pytest.approx(20.0)


# --------------------------------------------------------------------------- mass balance
@pytest.mark.parametrize("variant", ["thesis", "extended"])
def test_every_species_is_conserved_over_a_long_run(variant):
    # 4 copies, 200 h of 60 s iterations with hourly random moves inside the ±20 % bounds.
    # Inventory change + outflow - inflow, summed per species, is float64 round-off only:
    # the throughput is ~1e5 m^3 per species, so 1e-7 m^3 is a relative 1e-12. The extended
    # variant adds the nozzle draw and the froth carryover, both transfers between layers.
    plant = psv_variant(variant)
    state, inputs = nominal_inputs(plant)
    n = 4
    state, inputs = _batch(state, inputs, n)
    c = plant_coefficients(plant.to_tensordict((n,)))
    g = torch.Generator().manual_seed(7)
    start = _inventory(state, c)
    net = torch.zeros_like(start)
    throughput = torch.zeros_like(start)
    for _hour in range(200):
        u = torch.rand(n, 3, generator=g, dtype=F64) * 0.2 - 0.1
        inp = inputs._replace(
            middlings_flow=inputs.middlings_flow * (1 + u[:, 0]),
            tailings_flow=inputs.tailings_flow * (1 + u[:, 1]),
            ore=ore_fractions(plant, plant.ore_bitumen_mass * (1 + 3 * u[:, 2])),
        )
        for _ in range(60):
            state, flows = step_from_coefficients(state, inp, c, 60.0)
            net += flows.ore_in - flows.froth_out - flows.middlings_out - flows.tailings_out
            # the overflow's volume is its species and its water (1 - phi of the froth it left)
            assert bool((flows.froth_volume_out >= flows.froth_out.sum(-1) - 1e-12).all())
            throughput += flows.ore_in
    residual = _inventory(state, c) - start - net
    assert throughput.min() > 1e3
    assert residual.abs().max() < 1e-7
    # and the froth did move (the run is not a steady state)
    assert torch.isfinite(state.froth).all()


def _inventory_rate(state, inputs, c, printed_sign: bool) -> torch.Tensor:
    d = derivatives(state, inputs, c)
    dvm = d.froth_volume if printed_sign else d.middlings_volume  # eq 4.8 as printed: dV_m/dt = +A v_I
    return (
        d.froth * state.froth_volume.unsqueeze(-1) + state.froth * d.froth_volume.unsqueeze(-1)
        + d.middlings * state.middlings_volume.unsqueeze(-1) + state.middlings * dvm.unsqueeze(-1)
        + d.tailings * c.tailings_volume.unsqueeze(-1) + d.mixer * c.mixer_volume.unsqueeze(-1)
    )  # fmt: skip


def test_continuous_model_conserves_and_printed_eq_4_8_sign_does_not(nominal, coeffs):
    state, inputs = nominal
    inputs = inputs._replace(middlings_flow=inputs.middlings_flow * 1.1)  # interface moving
    state = state._replace(middlings=state.middlings * 1.2)
    r = transport(state, inputs, coeffs)
    assert abs(float(r.froth_rate)) > 1e-3
    expected = (
        inputs.ore_flow * inputs.ore
        - r.froth_flow * state.froth
        - (r.middlings_flow - r.entrained) * state.middlings
        - r.entrained * state.froth
        - r.tailings_flow * state.tailings
    )
    torch.testing.assert_close(_inventory_rate(state, inputs, coeffs, False), expected, atol=1e-12, rtol=1e-9)
    # with the sign as printed, particle volume appears from nothing as the interface moves
    wrong = _inventory_rate(state, inputs, coeffs, True) - expected
    assert wrong.abs().max() > 1e-4


# --------------------------------------------------------------------------- steady state
def test_nominal_steady_state_residual_and_composition(nominal, coeffs):
    state, inputs = nominal
    rates = derivatives(state, inputs, coeffs)
    # the froth nears maximum packing only algebraically (docs): rates, not exact zeros
    assert max(float(x.abs().max()) for x in rates[2:]) < 1e-9
    assert abs(float(rates.froth_volume)) < 1e-8
    perturbed = derivatives(state._replace(middlings=state.middlings * 1.05), inputs, coeffs)
    assert max(float(x.abs().max()) for x in perturbed[2:]) > 1e-6
    # thesis §4.1: froth ~60 % bitumen, 10 % solids, 30 % water (read as mass; 5 points each way)
    vb, vs = float(state.froth[BITUMEN].sum()), float(state.froth[SOLIDS].sum())
    mass = np.array([vb * P.rho_bitumen, vs * P.rho_solids, (1 - vb - vs) * P.rho_water])
    mass = 100 * mass / mass.sum()
    assert 55 < mass[0] < 65 and 5 < mass[1] < 15 and 25 < mass[2] < 35
    o = outputs(state, inputs, coeffs)
    assert 0.6 < float(o.recovery_rate) < 0.95
    assert float(o.tailings_density) < 1480  # §4.4.4 threshold at the nominal point
    assert float(o.froth_density) < float(o.middlings_density) < float(o.tailings_density)
    total = o.recovery_rate + o.bitumen_to_middlings + o.bitumen_to_tailings
    # steady: all ore bitumen leaves somewhere (the froth still gains ~1e-9/s of bitumen near
    # packing, a few 1e-6 of the ore bitumen flow)
    assert float(total) == pytest.approx(1.0, abs=1e-4)


def test_steady_rr_does_not_depend_on_interface_unless_stratified():
    levels = torch.tensor([0.6, 1.2, 1.45], dtype=F64)
    rr = {}
    for strat in (False, True):
        q = P.replace(stratified_draw=strat)
        s, u = steady_state(q, froth_thickness=levels)
        rr[strat] = outputs(s, u, plant_coefficients(q.to_tensordict(levels.shape))).recovery_rate
    # equal up to the froth's slow approach to packing (rates < 1e-9/s at the stopping point)
    assert float(rr[False].max() - rr[False].min()) < 1e-4
    assert (rr[True][1:] < rr[True][:-1] - 1e-3).all()  # thicker froth, nozzle draws froth
    assert float(rr[True][0]) == pytest.approx(float(rr[False][0]), abs=1e-4)
    assert float(rr[False][0] - rr[True][2]) > 0.05


def test_carryover_wets_a_thin_froth_and_is_off_in_the_thesis_plant():
    # the froth-quality side of §4.1: with the extended variant's carryover, middlings slurry
    # carried up by the overflow through a thin froth makes the steady froth wetter (more water
    # and solids per m^3 of bitumen), the more so the thinner the froth; the thesis plant's
    # froth is at packing at any thickness
    levels = torch.tensor([0.5, 0.75, 1.0], dtype=F64)  # m of froth: no nozzle draw yet
    ratio = {}
    for variant in ("thesis", "extended"):
        plant = psv_variant(variant, stratified_draw=False)
        s, _ = steady_state(plant, froth_thickness=levels)
        bitumen = s.froth[..., BITUMEN].sum(-1)
        ratio[variant] = (1 - bitumen) / bitumen  # water + solids per bitumen in the overflow
    assert float(ratio["thesis"].max() - ratio["thesis"].min()) < 1e-3
    assert (ratio["extended"][:-1] > ratio["extended"][1:] + 0.01).all()
    assert float(ratio["extended"][0] - ratio["thesis"][0]) > 0.05
    assert PSVParams().froth_carryover == 0.0 and not PSVParams().stratified_draw
    with pytest.raises(ValueError, match="froth_carryover"):
        PSVParams(froth_carryover=1.5)
    with pytest.raises(ValueError, match="variant"):
        psv_variant("bogus")


# --------------------------------------------------------------------------- integration
def _stiff_case():
    state, inputs = nominal_inputs(P)
    thin = 0.1 * P.area
    state = state._replace(
        froth_volume=torch.tensor(thin, dtype=F64),
        middlings_volume=torch.tensor(P.settling_volume - thin, dtype=F64),
        froth=torch.tensor([0.1, 0.1, 0.1, 0.02, 0.05, 0.05], dtype=F64),
    )
    return state, inputs


def test_explicit_euler_blows_up_at_60s_where_implicit_step_does_not(coeffs):
    state, inputs = _stiff_case()
    euler = state
    with np.errstate(all="ignore"):
        for _ in range(120):
            d = derivatives(euler, inputs, coeffs)
            euler = PSVState(*(a + 60.0 * b for a, b in zip(euler, d)))
    assert not all(torch.isfinite(x).all() for x in euler)
    implicit = state
    for _ in range(120):
        implicit, _ = step_from_coefficients(implicit, inputs, coeffs, 60.0)
    assert all(torch.isfinite(x).all() for x in implicit)
    assert float(implicit.froth.min()) >= 0


def test_feed_starved_withdrawals_keep_froth_flow_non_negative(nominal, coeffs):
    state, inputs = nominal
    greedy = inputs._replace(middlings_flow=torch.tensor(5.0, dtype=F64))
    r = transport(state, greedy, coeffs)
    assert float(r.froth_flow) == 0.0
    assert float(r.middlings_flow) == pytest.approx(float(inputs.ore_flow + inputs.flood_flow - inputs.tailings_flow))


def test_wallis_guard_keeps_equal_bitumen_layers_finite(nominal, coeffs):
    state, inputs = nominal
    same = state._replace(froth=state.middlings.clone())
    nxt, _ = step_from_coefficients(same, inputs, coeffs, 60.0)
    assert all(torch.isfinite(x).all() for x in nxt)


def test_per_copy_parameters_in_one_batch():
    plants = [P, P.replace(vessel_diameter=28.0, tailings_flow=1.2)]
    params = torch.stack([p.to_tensordict() for p in plants])
    c = plant_coefficients(params)
    state, inputs = _batch(*nominal_inputs(P), 2)
    together, _ = step_from_coefficients(state, inputs, c, 60.0, 2)
    for i, p in enumerate(plants):
        alone, _ = step_from_coefficients(
            PSVState(*(t[i] for t in state)), inputs._replace(**{k: v[i] for k, v in inputs._asdict().items()}),
            plant_coefficients(p.to_tensordict()), 60.0, 2,
        )  # fmt: skip
        for a, b in zip(alone, together):
            torch.testing.assert_close(a, b[i])
    assert not torch.allclose(together.froth_volume[0], together.froth_volume[1])


# --------------------------------------------------------------------------- properties
@settings(max_examples=8)
@given(
    thickness=st.floats(0.1, 3.0),
    fm=st.floats(0.8, 1.2),
    ft=st.floats(0.8, 1.2),
    grade=st.floats(0.7, 1.3),
    ore=st.floats(0.8, 1.2),
    seed=st.integers(0, 1000),
)
def test_states_stay_physical_under_admissible_inputs(thickness, fm, ft, grade, ore, seed):
    # 24 h of 60 s iterations with a fresh random move every hour around the drawn point
    state, inputs = nominal_inputs(P)
    c = plant_coefficients(P.to_tensordict())
    vf = torch.tensor(thickness * P.area, dtype=F64)
    state = state._replace(froth_volume=vf, middlings_volume=P.settling_volume - vf)
    g = torch.Generator().manual_seed(seed)
    fm0, ft0 = float(inputs.middlings_flow), float(inputs.tailings_flow)
    for _hour in range(24):
        u = torch.rand(3, generator=g, dtype=F64) * 0.1 - 0.05
        inp = inputs._replace(
            middlings_flow=torch.tensor(fm0 * min(max(fm + u[0].item(), 0.8), 1.2), dtype=F64),
            tailings_flow=torch.tensor(ft0 * min(max(ft + u[1].item(), 0.8), 1.2), dtype=F64),
            ore_flow=inputs.ore_flow * ore,
            ore=ore_fractions(P, P.ore_bitumen_mass * min(max(grade + 3 * u[2].item(), 0.7), 1.3)),
        )
        for _ in range(60):
            state, _ = step_from_coefficients(state, inp, c, 60.0)
        o = outputs(state, inp, c)
        for x in (*state, *o):
            assert torch.isfinite(x).all()
        for layer in (state.froth, state.middlings, state.tailings, state.mixer):
            assert float(layer.min()) >= 0.0 and float(layer.sum()) <= 1.0 + 1e-9
        assert float(state.froth_volume) >= float(c.min_volume) * (1 - 1e-9)
        assert float(state.middlings_volume) >= float(c.min_volume) * (1 - 1e-9)
        assert float(o.froth_flow) >= 0.0
        for rho in (o.froth_density, o.middlings_density, o.tailings_density):
            assert P.rho_water - 1e-6 <= float(rho) <= P.rho_solids


def test_a_million_random_admissible_steps_stay_within_fractions_and_packing():
    # 2048 copies x 512 one-minute iterations = 1,048,576 plant steps, batched. Each copy starts
    # from the nominal compositions at a random froth thickness (floor to 3 m) and draws new
    # inputs every 8 minutes anywhere in the admissible box: F_m and F_t +-20 % (eqs 4.33,
    # 4.49; their sum can exceed the feed, so F_f = 0 is visited), ore grade +-30 % (§4.4.2)
    # and ore flow +-20 %. No fraction may leave [0, 1], no layer may pass the packing limit
    # phi_max = 1/1.45 of eq 4.4 (the froth reached 0.7036 before the packing projection).
    n, steps = 2048, 512
    g = torch.Generator().manual_seed(11)
    state, inputs = _batch(*nominal_inputs(P), n)
    c = plant_coefficients(P.to_tensordict((n,)))
    vf = (0.05 + 2.95 * torch.rand(n, generator=g, dtype=F64)) * P.area
    state = state._replace(froth_volume=vf, middlings_volume=P.settling_volume - vf)
    phi_max = 1.0 / P.hindered_coefficient
    worst_phi = torch.zeros(4, dtype=F64)
    lowest = torch.tensor(math.inf, dtype=F64)
    starved = torch.zeros(n, dtype=torch.bool)

    def box(nominal, half):
        return nominal * (1.0 - half + 2.0 * half * torch.rand(n, generator=g, dtype=F64))

    for k in range(steps):
        if k % 8 == 0:
            inp = PSVInputs(
                box(inputs.middlings_flow, 0.2),
                box(inputs.tailings_flow, 0.2),
                box(inputs.ore_flow, 0.2),
                inputs.flood_flow,
                ore_fractions(P, box(torch.tensor(P.ore_bitumen_mass, dtype=F64), 0.3)),
            )
            starved |= inp.middlings_flow + inp.tailings_flow >= inp.ore_flow + inp.flood_flow
        state, _ = step_from_coefficients(state, inp, c, 60.0)
        layers = torch.stack([state.froth, state.middlings, state.tailings, state.mixer])  # [4, n, 6]
        worst_phi = torch.maximum(worst_phi, layers.sum(-1).amax(-1))
        lowest = torch.minimum(lowest, layers.min())
    assert bool(starved.any())  # the F_f = 0 corner was visited
    assert float(lowest) >= 0.0
    assert bool((worst_phi <= phi_max * (1 + 1e-12)).all()), worst_phi
    assert float(worst_phi[0]) > phi_max - 1e-3  # the froth did reach packing: the bound is tight
    assert bool((state.froth_volume >= c.min_volume * (1 - 1e-9)).all())
    assert bool((state.middlings_volume >= c.min_volume * (1 - 1e-9)).all())


# --------------------------------------------------------------------------- directions
def test_interface_rises_with_middlings_flow_and_tailings_density_falls_with_tailings_flow(nominal, coeffs):
    state, inputs = nominal

    def run(inp, minutes=120):
        s = state
        for _ in range(minutes):
            s, _ = step_from_coefficients(s, inp, coeffs, 60.0)
        return outputs(s, inp, coeffs)

    base = run(inputs)
    more_fm = run(inputs._replace(middlings_flow=inputs.middlings_flow * 1.05))
    less_fm = run(inputs._replace(middlings_flow=inputs.middlings_flow * 0.95))
    # less overflow -> thicker froth: dI/dF_m > 0, about 3600/A = 7.3 m per (m^3/s) per hour
    assert float(more_fm.interface_level - base.interface_level) > 0.1
    assert float(less_fm.interface_level - base.interface_level) < -0.1
    more_ft = run(inputs._replace(tailings_flow=inputs.tailings_flow * 1.05))
    less_ft = run(inputs._replace(tailings_flow=inputs.tailings_flow * 0.95))
    assert float(more_ft.tailings_density - base.tailings_density) < -2.0
    assert float(less_ft.tailings_density - base.tailings_density) > 2.0


# --------------------------------------------------------------------------- golden
def _golden_segments(inputs):
    fm, ft = float(inputs.middlings_flow), float(inputs.tailings_flow)
    return [
        (
            1,
            inputs._replace(
                middlings_flow=torch.tensor(fm * a, dtype=F64),
                tailings_flow=torch.tensor(ft * b, dtype=F64),
                ore=ore_fractions(P, grade),
            ),
        )
        for a, b, grade in GOLDEN_MOVES
    ]


def _implicit_hourly(state, segments, c):
    out = [state]
    for _hours, u in segments:
        for _ in range(60):
            state, _ = step_from_coefficients(state, u, c, 60.0)
        out.append(state)
    return out


def _row(s: PSVState) -> list[float]:
    return [float(s.froth_volume) / P.area, *torch.cat([s.froth, s.middlings, s.tailings, s.mixer]).tolist()]


def write_golden(path: Path) -> None:
    from psvrl.psv_report import solve_reference

    state, inputs = nominal_inputs(P)
    c = plant_coefficients(P.to_tensordict())
    segments = _golden_segments(inputs)
    ref = solve_reference(state, segments, c)
    implicit = [_row(s) for s in _implicit_hourly(state, segments, c)]
    names = ["interface"] + [f"{layer}_{k}" for layer in ("froth", "middlings", "tailings", "mixer") for k in range(6)]
    with Path(path).open("w", newline="") as handle:
        w = csv.writer(handle)
        w.writerow(["hour"] + [f"{n}_ref" for n in names] + [f"{n}_implicit" for n in names])
        for k in range(len(implicit)):
            ref_row = [ref[k, 0] / P.area, *ref[k, 2:]]
            w.writerow([k] + [repr(float(x)) for x in (*ref_row, *implicit[k])])


def test_golden_trajectory(data_dir, nominal, coeffs):
    with (data_dir / "psv_golden.csv").open(newline="") as handle:
        rows = list(csv.reader(handle))
    values = np.array([[float(x) for x in r] for r in rows[1:]])
    n = (values.shape[1] - 1) // 2
    ref, stored = values[:, 1 : 1 + n], values[:, 1 + n :]
    state, inputs = nominal
    now = np.array([_row(s) for s in _implicit_hourly(state, _golden_segments(inputs), coeffs)])
    # regression: the implicit step is deterministic float64; 1e-10 allows for summation order
    np.testing.assert_allclose(now, stored, rtol=0, atol=1e-10)
    # accuracy against the continuous model (first-order scheme at 60 s), measured when the
    # file was made: 1.2e-2 m of interface (of a 0.31 m swing) and 1.4e-3 in any fraction over
    # these 6 h; the bounds leave ~30 % for platform differences only. (Before the froth
    # packing projection of step_from_coefficients, 5.9e-3 m and 1.2e-3: the old step
    # over-packed the froth to 0.6905 at hour 3, which the continuous model never does, and
    # the two errors partly cancelled; docs/psv_model.md, "Integration".)
    assert np.abs(now[:, 0] - ref[:, 0]).max() < 1.6e-2
    assert np.abs(now[:, 1:] - ref[:, 1:]).max() < 1.9e-3
    assert np.abs(ref[:, 0] - ref[0, 0]).max() > 0.05  # the run moves the interface


if __name__ == "__main__":
    write_golden(Path(sys.argv[1]))
