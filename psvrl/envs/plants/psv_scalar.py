"""One copy of the PSV plant in Python floats: :func:`psvrl.envs.plants.psv.step_from_coefficients` without torch.

The same arithmetic as the batched torch step (thesis eqs 4.1-4.13 with the corrections of
``docs/psv_model.md``: the transport rates of :func:`~psvrl.envs.plants.psv.transport`, then
the frozen-coefficient backward-Euler solve and the froth-packing correction), written out
per particle class on floats, in float64. At batch size ``()`` each of the torch step's ~150
tensor operations costs its dispatch (0.3-0.6 ms an iteration); here an iteration is a few
hundred float operations (tens of microseconds), which is what lets the gymnasium env
(:mod:`psvrl.gym_psv`) run an hour of 60 iterations in a millisecond or two.

Nothing here is a second model: every line mirrors a line of
:mod:`psvrl.envs.plants.psv` (``tests/envs/test_psv_scalar.py`` holds the two equal to
round-off over random states, floors, starved flows, packing and both plant variants).

A state is ``(V_f, V_m, froth, middlings, tailings, mixer)``: two floats (m^3) and four
lists of 6 volume fractions in :data:`~psvrl.envs.plants.psv.CLASSES` order.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from psvrl.envs.plants.psv import BITUMEN, PSVCoefficients, PSVState

assert (BITUMEN.start, BITUMEN.stop) == (0, 3), "the sums below write out the bitumen classes 0-2"

__all__ = ["ScalarCoefficients", "minute", "scalar_coefficients", "scalar_state", "tensor_state"]


_J = range(6)


class ScalarCoefficients(NamedTuple):
    """:class:`~psvrl.envs.plants.psv.PSVCoefficients` of one copy as floats (per-class lists of 6)."""

    area: float
    settling_volume: float
    tailings_volume: float
    mixer_volume: float
    min_volume: float
    rho_water: float
    species_excess: list
    species_density: list
    stokes_numerator: list
    inertial_factor: list
    viscous_term: list
    hindered_coefficient: float
    hindered_exponent: float
    hindered_denominator: float
    wallis_min_jump: float
    stratified: float
    nozzle_depth: float
    craya_froude: float
    froth_carryover: float
    carryover_length: float
    g: float
    settling: tuple  # per class (species_density, stokes_numerator, inertial_factor, viscous_term): eq 4.5's constants, zipped once


def scalar_coefficients(c: PSVCoefficients) -> ScalarCoefficients:
    """The floats of ``c``, a coefficient set of batch size ``()`` (or the first copy of a batch)."""

    def one(x) -> float:
        return float(x.reshape(-1)[0])

    def per_class(x) -> list:
        return [float(v) for v in x.reshape(-1, 6)[0].tolist()]

    return ScalarCoefficients(
        area=one(c.area),
        settling_volume=one(c.settling_volume),
        tailings_volume=one(c.tailings_volume),
        mixer_volume=one(c.mixer_volume),
        min_volume=one(c.min_volume),
        rho_water=one(c.rho_water),
        species_excess=per_class(c.species_excess),
        species_density=per_class(c.species_density),
        stokes_numerator=per_class(c.stokes_numerator),
        inertial_factor=per_class(c.inertial_factor),
        viscous_term=per_class(c.viscous_term),
        hindered_coefficient=one(c.hindered_coefficient),
        hindered_exponent=one(c.hindered_exponent),
        hindered_denominator=one(c.hindered_denominator),
        wallis_min_jump=one(c.wallis_min_jump),
        stratified=one(c.stratified),
        nozzle_depth=one(c.nozzle_depth),
        craya_froude=one(c.craya_froude),
        froth_carryover=one(c.froth_carryover),
        carryover_length=one(c.carryover_length),
        g=one(c.g),
        settling=tuple(
            zip(*(per_class(x) for x in (c.species_density, c.stokes_numerator, c.inertial_factor, c.viscous_term)))
        ),
    )


def scalar_state(state: PSVState) -> tuple:
    """A batch-size-``()`` :class:`PSVState` as floats."""
    return (
        float(state.froth_volume),
        float(state.middlings_volume),
        *([float(v) for v in x.reshape(6).tolist()] for x in state[2:]),
    )


def tensor_state(state: tuple, like: PSVState) -> PSVState:
    """Floats back into a :class:`PSVState` with ``like``'s dtype and device."""
    ref = like.froth
    return PSVState(
        ref.new_tensor(state[0]).reshape(like.froth_volume.shape),
        ref.new_tensor(state[1]).reshape(like.middlings_volume.shape),
        *(ref.new_tensor(x).reshape(ref.shape) for x in state[2:]),
    )


# In minute() ``max(a, b)`` is written ``b if b > a else a`` and ``min(a, b)`` ``b if b < a else a``:
# what the builtins return for every pair of floats, NaN and signed zeros included (they keep
# the first argument unless the second compares greater / less), without a call each; about
# 45 of them an iteration were a fifth of its time.


def minute(
    state: tuple, f_m: float, f_t: float, f_ore: float, f_fl: float, ore: list, c: ScalarCoefficients, dt: float,
    substeps: int = 1,
) -> tuple[tuple, list, list, float]:  # fmt: skip
    """Advance ``dt`` seconds in ``substeps`` sub-steps (:func:`~psvrl.envs.plants.psv.step_from_coefficients`).

    Returns the new state, the species volumes in with the ore and out with the froth over
    the step (m^3, lists of 6; :class:`~psvrl.envs.plants.psv.StepFlows`) and the froth
    overflow volume (m^3).
    """
    h = dt / substeps
    area, vt, vx = c.area, c.tailings_volume, c.mixer_volume
    e0, e1, e2, e3, e4, e5 = c.species_excess
    rho_water, k_hin, n_hin, d_hin = c.rho_water, c.hindered_coefficient, c.hindered_exponent, c.hindered_denominator
    third = 1.0 / 3.0
    settling = c.settling
    phi_max = 1.0 / k_hin
    sqrt = math.sqrt
    ore_in, froth_out, froth_volume_out = [0.0] * 6, [0.0] * 6, 0.0
    vf0, vm0, a_f, a_m, a_t, a_x = state
    feed = f_ore + f_fl
    tailings_flow = 0.0 if 0.0 > f_t else f_t
    tailings_flow = feed if feed < tailings_flow else tailings_flow
    middlings_flow = 0.0 if 0.0 > f_m else f_m
    room_m = feed - tailings_flow
    middlings_flow = room_m if room_m < middlings_flow else middlings_flow
    froth_flow = feed - middlings_flow - tailings_flow
    froth_flow = 0.0 if 0.0 > froth_flow else froth_flow  # §4.2.5, F_f >= 0
    bulk_up = froth_flow / area
    ha = h * area
    for _ in range(substeps):
        # --- transport (psv.transport with dt = h): eqs 4.4-4.6 per layer and class
        v_f, v_m, v_t = [], [], []
        densities = []
        for layer, out in ((a_f, v_f), (a_m, v_m), (a_t, v_t)):  # eq 4.6's density, eq 4.4's hindrance, eq 4.5 (docs)
            l0, l1, l2, l3, l4, l5 = layer
            rho = rho_water + (l0 * e0 + l1 * e1 + l2 * e2 + l3 * e3 + l4 * e4 + l5 * e5)
            phi = l0 + l1 + l2 + l3 + l4 + l5
            phi = 0.0 if 0.0 > phi else phi
            phi = 1.0 if 1.0 < phi else phi
            base = 1.0 - k_hin * phi
            base = 0.0 if 0.0 > base else base
            hin = base**n_hin / (1.0 + d_hin * phi**third)
            for density, stokes, inertial, viscous in settling:
                d = density - rho
                out.append(stokes * d / (inertial * sqrt(abs(d) * rho) + viscous) * hin)
            densities.append(rho)
        rho_f, rho_m, _ = densities
        # eq 4.7 with the bulk flux, the denominator guarded
        num = (a_m[0] * v_m[0] + a_m[1] * v_m[1] + a_m[2] * v_m[2]) - (
            a_f[0] * v_f[0] + a_f[1] * v_f[1] + a_f[2] * v_f[2]
        )
        jump = (a_m[0] + a_m[1] + a_m[2]) - (a_f[0] + a_f[1] + a_f[2])
        if jump < 0:
            guard = -c.wallis_min_jump
            jump = guard if guard < jump else jump
        else:
            guard = c.wallis_min_jump
            jump = guard if guard > jump else jump
        v_i = num / jump - bulk_up
        thickness = vf0 / area
        distance = c.nozzle_depth - thickness
        distance = 0.0 if 0.0 > distance else distance
        contrast = (rho_m - rho_f) / rho_m
        g_reduced = c.g * (1e-3 if 1e-3 > contrast else contrast)
        critical = middlings_flow / (c.craya_froude * sqrt(g_reduced))
        critical = (1e-12 if 1e-12 > critical else critical) ** 0.4
        closeness = 1.0 - distance / critical
        closeness = 0.0 if 0.0 > closeness else closeness
        closeness = 1.0 if 1.0 < closeness else closeness
        entrained = closeness**2 * c.stratified * middlings_flow
        carried = c.froth_carryover * froth_flow * math.exp(-thickness / c.carryover_length)
        froth_rate = area * v_i - entrained + carried
        low, high = (c.min_volume - vf0) / h, (vm0 - c.min_volume) / h
        froth_rate = low if low > froth_rate else froth_rate
        froth_rate = high if high < froth_rate else froth_rate
        rel = (froth_rate + entrained - carried) / area + bulk_up
        # eq 4.3 / 4.10 upwinded, the flux into the froth capped at its packing room
        up = [area * (0.0 if 0.0 > rel - v else rel - v) for v in v_m]
        demand = up[0] * a_m[0] + up[1] * a_m[1] + up[2] * a_m[2] + up[3] * a_m[3] + up[4] * a_m[4] + up[5] * a_m[5]
        phi_f = a_f[0] + a_f[1] + a_f[2] + a_f[3] + a_f[4] + a_f[5]
        inflow, free = area * rel, phi_max - phi_f
        room = phi_max * (0.0 if 0.0 > inflow else inflow) + (0.0 if 0.0 > free else free) * vf0 / h
        share = room / (1e-30 if 1e-30 > demand else demand)
        share = 1.0 if 1.0 < share else share
        # --- the implicit solve (psv.step_from_coefficients), per class
        vf1 = vf0 + h * froth_rate
        vm1 = c.settling_volume - vf1
        h_ore, h_feed, h_ff = h * f_ore, h * feed, h * froth_flow
        den_x = vx + h_feed
        den_f0 = vf1 + h * (froth_flow + entrained)
        den_t0 = vt + h * tailings_flow
        den_m0 = vm1 + h * (middlings_flow - entrained)
        x_f, x_m, x_t, x_x = [], [], [], []
        for j in _J:
            u = h * (up[j] * share + carried)
            sinking = v_f[j] - rel
            down = ha * (0.0 if 0.0 > sinking else sinking)
            through = tailings_flow + area * v_t[j]  # eq 4.11, upwinded
            to_t = h * (0.0 if 0.0 > through else through)
            from_t = h * (0.0 if 0.0 > -through else -through)
            ore_j = h_ore * ore[j]
            xx = (vx * a_x[j] + ore_j) / den_x
            den_f = den_f0 + down
            p_f, q_f = vf0 * a_f[j] / den_f, u / den_f
            den_t = den_t0 + from_t
            p_t, q_t = vt * a_t[j] / den_t, to_t / den_t
            xm = (vm0 * a_m[j] + h_feed * xx + down * p_f + from_t * p_t) / (
                den_m0 + u + to_t - down * q_f - from_t * q_t
            )
            xf = p_f + q_f * xm
            x_f.append(xf)
            x_m.append(xm)
            x_t.append(p_t + q_t * xm)
            x_x.append(xx)
            ore_in[j] += ore_j
            froth_out[j] += h_ff * xf
        froth_volume_out += h_ff
        # froth packing: what the froth cannot hold at 1/1.45 goes back to the middlings
        phi = x_f[0] + x_f[1] + x_f[2] + x_f[3] + x_f[4] + x_f[5]
        if phi > phi_max:
            keep = phi_max / phi
            ratio = (1.0 - keep) * vf1 / vm1
            x_m = [m + ratio * f for m, f in zip(x_m, x_f)]
            x_f = [f * keep for f in x_f]
        vf0, vm0, a_f, a_m, a_t, a_x = vf1, vm1, x_f, x_m, x_t, x_x
    return (vf0, vm0, a_f, a_m, a_t, a_x), ore_in, froth_out, froth_volume_out
