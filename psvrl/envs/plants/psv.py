"""Primary Separation Vessel (PSV) plant: thesis §4.2 (eqs 4.1-4.13) as a pure batched torch function.

The plant knows nothing of TorchRL. Everything is a tensor with a leading batch shape ``[...]``.

State (:class:`PSVState`): the froth and middlings volumes ``V_f``, ``V_m`` (m^3) and the volume
fractions of six particle classes in the froth, middlings, tailings and feed mixer (§4.2.1),
each ``[..., 6]`` in the column order of :data:`CLASSES` (three bitumen droplet sizes, then
fine / medium / coarse solids). Water is the rest, ``1 - sum``.

Inputs (:class:`PSVInputs`): middlings withdrawal ``F_m``, tailings withdrawal ``F_t``, ore feed
``F_ore``, flood water ``F_fl`` (all m^3/s) and the ore's volume fractions ``[..., 6]``.

Outputs (:func:`outputs`): interface level (eq 4.28, froth thickness ``V_f / A``) and its value
on the thesis's 18.8-28.2 m scale, layer densities (eq 4.6) including the tailings density,
froth overflow ``F_f`` (§4.2.5, >= 0), recovery rate RR (eq 4.13 on instantaneous flows) and the
bitumen lost to middlings and tailings.

Two integrators share one set of transport rates (:func:`transport`):

* :func:`derivatives`, the continuous right-hand side (used by the scipy reference and for
  explicit Euler, which the model's stiffness rules out at 60 s, see ``docs/psv_model.md``);
* :func:`step` (the one to use): frozen-coefficient backward Euler in conservative holdup form.
  Settling velocities, interface velocity and flows are evaluated at the start of a step; the
  species transport, linear in the fractions given those, is then solved implicitly and
  exactly (a 3-layer arrow system per class, closed form). The scheme is stable at the
  thesis's 60 s iteration, keeps every fraction >= 0 and conserves every species to round-off:
  what leaves one layer enters the other, and the step returns the outflows it used
  (:class:`StepFlows`), so a balance closes exactly.

Corrections of the printed equations and additions to them are listed in the module's
documentation (``docs/psv_model.md``), each with the test that fails without it. In brief:
eq 4.4 lost its volume fraction; eq 4.5 is read in a dimensionally consistent (Swanson) form;
eq 4.8 has the wrong sign (``dV_m/dt = -A v_I``); bulk flow is added to the interface and
middlings-tailings fluxes and to the Wallis interface velocity (eq 4.7); both transfers are
upwinded; the Wallis denominator is guarded; the particle flux into the froth is capped at
what the froth can hold at maximum packing; layer volumes are floored; ``F_f >= 0`` is
enforced by starving the withdrawals. An optional, off-by-default mechanism
(``stratified_draw``) lets the middlings nozzle entrain froth when the interface comes within
the critical selective-withdrawal distance of it (Craya 1949), the only route in this model to
a steady-state dependence of recovery on interface position.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDict

from psvrl.envs.plants import PlantSpec, register_plant

__all__ = [
    "BITUMEN",
    "CLASSES",
    "PSV_VARIANTS",
    "SOLIDS",
    "PSVCoefficients",
    "PSVInputs",
    "PSVOutputs",
    "PSVParams",
    "PSVState",
    "StepFlows",
    "derivatives",
    "from_thesis_level",
    "initial_state",
    "inputs_like",
    "nominal_inputs",
    "ore_fractions",
    "ore_fractions_by_volume",
    "outputs",
    "plant_coefficients",
    "psv_variant",
    "steady_state",
    "step",
    "step_from_coefficients",
    "to_thesis_level",
    "transport",
]

CLASSES = ("bitumen_small", "bitumen_medium", "bitumen_large", "solids_fine", "solids_medium", "solids_coarse")
BITUMEN = slice(0, 3)
SOLIDS = slice(3, 6)
SECONDS_PER_HOUR = 3600.0


@dataclass(frozen=True)
class PSVParams:
    """Physical parameters of the PSV. The thesis (§4.2) gives none: every value says why.

    Units are SI. "PSV_MODEL" refers to the review ``shared/PSV_MODEL.md``; values marked
    "assumption" are choices of ours with the reason given, and the tests exercise them only
    through the model (nothing is tuned to a test).
    """

    # --- geometry
    vessel_diameter: float = 25.0  # m, public PSV diameters are 24-30 m (PSV_MODEL "plant facts")
    settling_volume: float = (
        4000.0  # m^3, froth + middlings (V_f + V_m, constant, eqs 4.1/4.8): 8.1 m of cylinder at 25 m; assumption
    )
    tailings_volume: float = 1500.0  # m^3, V_t (constant, §4.2.4): the cone below the middlings; assumption
    mixer_volume: float = (
        300.0  # m^3, V_mix (eq 4.12): 2.4 min of the nominal 2.075 m^3/s feed, a pump-box scale; assumption
    )
    min_layer_thickness: float = 0.05  # m, floor of V_f/A and V_m/A (not in the thesis: keeps 1/V finite)
    # --- materials
    rho_water: float = 1000.0  # kg/m^3, water (thesis: constant species densities, §4.2.1)
    rho_bitumen: float = (
        1000.0  # kg/m^3, Athabasca bitumen ~1000-1010; it floats on the denser suspension (eq 4.5 uses rho_i)
    )
    rho_solids: float = 2650.0  # kg/m^3, quartz sand
    viscosity: float = (
        5.5e-4  # Pa s, water at ~50 C (hot-water extraction); thesis: middlings viscosity = water's (§4.2.1)
    )
    g: float = 9.81  # m/s^2 (Table 4.1 prints the unit m^2/s^-1)
    # --- particle classes (§4.2.1: three sizes each; no numbers in the thesis)
    bitumen_diameters: tuple[float, float, float] = (
        0.15e-3,
        0.3e-3,
        0.6e-3,
    )  # m, droplets of order 0.1-1 mm; picked by a scan (docs) so that the regulated RR is near Table 4.3's 0.761
    solids_diameters: tuple[float, float, float] = (
        10e-6,
        75e-6,
        250e-6,
    )  # m, clay fines (<44 um), fine sand, Athabasca sand median ~200 um; assumption
    # Swanson shape factors (eq 4.5 as read here): theta^2 is the Newton-regime drag coefficient,
    # eps the Stokes-drag multiplier. Spheres: C_D = 0.44, eps = 1 (Stokes' law). Platelet
    # fines (§4.2.1): disc broadside C_D ~1.17, eps ~1.3 (order of a disc's dynamic shape
    # factor); it only scales a ~1e-5 m/s velocity. Assumptions, no thesis values.
    theta: tuple[float, ...] = (0.6633, 0.6633, 0.6633, 1.0817, 0.6633, 0.6633)  # -, per class (CLASSES order)
    epsilon: tuple[float, ...] = (1.0, 1.0, 1.0, 1.3, 1.0, 1.0)  # -, per class
    # --- hindered settling (eq 4.4, Concha's correlation as corrected, PSV_MODEL point 1)
    hindered_coefficient: float = 1.45  # -, eq 4.4 (1/1.45 = 0.69 is the maximum packing)
    hindered_exponent: float = 1.83  # -, eq 4.4
    hindered_denominator: float = 0.75  # -, eq 4.4
    wallis_min_jump: float = 0.05  # -, guard on |sum alpha_b^m - sum alpha_b^f| in eq 4.7 (not in the thesis)
    # --- ore and feed (nominal operating point)
    ore_tonnage: float = 5000.0  # t/h, a large PSV's ore rate (PSV_MODEL); assumption
    ore_bitumen_mass: float = 0.11  # -, Athabasca ore ~11 wt% bitumen (public, PSV_MODEL)
    ore_water_mass: float = 0.05  # -, ~5 wt% connate water (public, PSV_MODEL); solids are the rest (84 wt%)
    solids_size_split: tuple[float, float, float] = (
        0.18,
        0.41,
        0.41,
    )  # -, fines <44 um are 15-20 % of mineral (public); rest halved
    bitumen_size_split: tuple[float, float, float] = (1 / 3, 1 / 3, 1 / 3)  # -, equal thirds; assumption
    feed_density: float = 1350.0  # kg/m^3, PSV feed after flood water (sets F_fl): below the 1500-1580 of hydrotransport slurry, flood water ~2x ore by volume as in PSV_MODEL; assumption
    tailings_flow: float = (
        1.3  # m^3/s, nominal F_t (the bar of eq 4.49): nominal rho_t ~1450 kg/m^3, under the 1480 of §4.4.4; assumption
    )
    froth_thickness: float = 1.0  # m, nominal interface I = V_f/A (eq 4.28) in model units; assumption
    # --- thesis interface scale (§4.3.5: setpoints 18.8-28.2 m, moves of +-1.2 m)
    thesis_level_nominal: float = 23.5  # m, midpoint of 18.8-28.2 (both are 23.5 -+ 20 %), mapped onto froth_thickness
    thesis_level_per_metre: float = (
        9.4  # thesis-m per model-m: 18.8-28.2 m <-> 0.5-1.5 m of froth, +-1.2 m <-> +-0.128 m; assumption (docs)
    )
    # --- optional mechanism, off in the thesis-faithful configuration
    stratified_draw: bool = False  # entrain froth into the middlings draw near the nozzle (not in the thesis)
    nozzle_depth: float = 2.75  # m below the froth top, fixed: 1.75 m under the nominal interface, about the critical distance at nominal F_m, so froth is drawn only as the interface falls toward it; assumption
    craya_froude: float = 0.154  # -, critical Q/(g'^1/2 h^5/2) of a point sink in a two-layer fluid (Craya 1949)
    # optional mechanism, off in the thesis-faithful configuration: middlings slurry carried up
    # into the froth by the overflow when the froth is thin (too little froth to drain it), the
    # froth-quality side of §4.1 ("reducing the quality of the froth being recovered [38]")
    froth_carryover: float = 0.0  # -, carried volume per volume of overflow at zero froth thickness (not in the thesis)
    carryover_length: float = 0.25  # m, froth thickness over which the carryover falls by e; assumption (docs)

    def __post_init__(self) -> None:
        problems = []
        positive = (
            "vessel_diameter", "settling_volume", "tailings_volume", "mixer_volume", "min_layer_thickness",
            "rho_water", "rho_bitumen", "rho_solids", "viscosity", "g", "hindered_coefficient",
            "hindered_exponent", "wallis_min_jump", "ore_tonnage", "feed_density", "tailings_flow",
            "froth_thickness", "thesis_level_nominal", "thesis_level_per_metre", "nozzle_depth", "craya_froude",
            "carryover_length",
        )  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                problems.append(f"{name}={value!r} must be a finite number > 0")
        if not (isinstance(self.froth_carryover, (int, float)) and 0 <= self.froth_carryover <= 1):
            problems.append(f"froth_carryover={self.froth_carryover!r} must lie in [0, 1]")
        if not (isinstance(self.hindered_denominator, (int, float)) and self.hindered_denominator >= 0):
            problems.append(f"hindered_denominator={self.hindered_denominator!r} must be >= 0")
        for name, n in (("bitumen_diameters", 3), ("solids_diameters", 3), ("theta", 6), ("epsilon", 6)):
            value = tuple(getattr(self, name))
            if len(value) != n or not all(math.isfinite(x) and x > 0 for x in value):
                problems.append(f"{name}={value!r} must be {n} finite numbers > 0")
        for name in ("solids_size_split", "bitumen_size_split"):
            value = tuple(getattr(self, name))
            if len(value) != 3 or min(value) < 0 or abs(sum(value) - 1.0) > 1e-9:
                problems.append(f"{name}={value!r} must be 3 non-negative shares summing to 1")
        if not problems:
            if not (
                0 < self.ore_bitumen_mass
                and 0 <= self.ore_water_mass
                and self.ore_bitumen_mass + self.ore_water_mass < 1
            ):
                problems.append("ore_bitumen_mass + ore_water_mass must lie in (0, 1) (solids are the rest)")
            if not self.rho_bitumen < self.rho_solids:
                problems.append("rho_bitumen must be below rho_solids")
            if self.froth_thickness >= self.settling_height - self.min_layer_thickness:
                problems.append(
                    f"froth_thickness={self.froth_thickness!r} leaves no middlings in a settling zone"
                    f" {self.settling_height:.2f} m tall"
                )
            if self.min_layer_thickness * 4 > self.settling_height:
                problems.append("min_layer_thickness is too large for the settling zone")
            if not (self.rho_water < self.feed_density < self.ore_density):
                problems.append(
                    f"feed_density={self.feed_density!r} must lie between rho_water and the ore density"
                    f" {self.ore_density:.0f} kg/m^3 (flood water dilutes the ore)"
                )
        if problems:
            raise ValueError("invalid PSV parameters: " + "; ".join(problems))

    # ---------------------------------------------------------------- derived quantities
    @property
    def area(self) -> float:
        """m^2, A_vessel of eqs 4.1 and 4.28."""
        return math.pi * self.vessel_diameter**2 / 4.0

    @property
    def settling_height(self) -> float:
        """m, height of the froth + middlings zone."""
        return self.settling_volume / self.area

    @property
    def ore_volume_fractions(self) -> tuple[float, float, float]:
        """(bitumen, water, solids) volume fractions of the ore from its mass fractions."""
        solids_mass = 1.0 - self.ore_bitumen_mass - self.ore_water_mass
        vols = (
            self.ore_bitumen_mass / self.rho_bitumen,
            self.ore_water_mass / self.rho_water,
            solids_mass / self.rho_solids,
        )
        total = sum(vols)
        return tuple(v / total for v in vols)  # type: ignore[return-value]

    @property
    def ore_density(self) -> float:
        """kg/m^3, density of the ore (bitumen + connate water + solids)."""
        b, w, s = self.ore_volume_fractions
        return b * self.rho_bitumen + w * self.rho_water + s * self.rho_solids

    @property
    def ore_flow(self) -> float:
        """m^3/s, nominal F_ore from the ore tonnage."""
        return self.ore_tonnage * 1000.0 / SECONDS_PER_HOUR / self.ore_density

    @property
    def flood_flow(self) -> float:
        """m^3/s, nominal F_fl: the water that brings the ore to ``feed_density``."""
        return self.ore_flow * (self.ore_density - self.feed_density) / (self.feed_density - self.rho_water)

    def replace(self, **changes) -> PSVParams:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_tensordict(self, batch_size: tuple[int, ...] | torch.Size = (), dtype=torch.float64) -> TensorDict:
        """Per-copy parameters: scalars ``[*batch]``, per-class tuples ``[*batch, n]``."""
        shape = torch.Size(batch_size)
        data = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple):
                data[f.name] = torch.tensor(value, dtype=dtype).expand(*shape, len(value)).clone()
            else:
                data[f.name] = torch.full(shape, float(value), dtype=dtype)
        return TensorDict(data, batch_size=shape)


# Plant configurations by name: the thesis-faithful plant (the default, for Table 4.3's
# reproduction) and the extended one with both sides of §4.1's trade-off, froth quality lost
# through a thin froth (carryover) and bitumen lost when the interface nears the middlings
# nozzle (stratified draw). Values: docs/psv_model.md, "The extended variant".
PSV_VARIANTS: dict[str, dict] = {
    "thesis": {},
    "extended": {"stratified_draw": True, "froth_carryover": 0.7, "carryover_length": 0.35},
}


def psv_variant(name: str, **changes) -> PSVParams:
    """The named configuration (``"thesis"`` or ``"extended"``), with further field changes."""
    if name not in PSV_VARIANTS:
        raise ValueError(f"variant={name!r}; allowed: {sorted(PSV_VARIANTS)}")
    return PSVParams(**{**PSV_VARIANTS[name], **changes})


class PSVState(NamedTuple):
    """Plant state. Volumes ``[...]`` in m^3, fractions ``[..., 6]`` (CLASSES order)."""

    froth_volume: torch.Tensor  # V_f, eq 4.1
    middlings_volume: torch.Tensor  # V_m, eq 4.8 (corrected sign)
    froth: torch.Tensor  # alpha^f, eq 4.2
    middlings: torch.Tensor  # alpha^m, eq 4.9
    tailings: torch.Tensor  # alpha^t, eq 4.11
    mixer: torch.Tensor  # alpha^fd, eq 4.12

    def to_tensordict(self) -> TensorDict:
        return TensorDict(self._asdict(), batch_size=self.froth_volume.shape)

    @classmethod
    def from_tensordict(cls, td) -> PSVState:
        return cls(*(td[name] for name in cls._fields))


class PSVInputs(NamedTuple):
    """Manipulated and disturbance inputs, flows ``[...]`` in m^3/s, ore fractions ``[..., 6]``."""

    middlings_flow: torch.Tensor  # F_m
    tailings_flow: torch.Tensor  # F_t
    ore_flow: torch.Tensor  # F_ore
    flood_flow: torch.Tensor  # F_fl
    ore: torch.Tensor  # alpha^ore, eq 4.12


class PSVCoefficients(NamedTuple):
    """Per-copy constants gathered once from a parameter TensorDict (see :func:`plant_coefficients`)."""

    area: torch.Tensor  # [...], m^2
    settling_volume: torch.Tensor  # [...], m^3
    tailings_volume: torch.Tensor  # [...]
    mixer_volume: torch.Tensor  # [...]
    min_volume: torch.Tensor  # [...], m^3, floor of each layer volume
    rho_water: torch.Tensor  # [...]
    species_excess: torch.Tensor  # [..., 1, 6], rho_j - rho_water, kg/m^3
    species_density: torch.Tensor  # [..., 1, 6]
    stokes_numerator: torch.Tensor  # [..., 1, 6], (4/3) g d^2
    inertial_factor: torch.Tensor  # [..., 1, 6], theta 2 d^1.5 (g/3)^0.5
    viscous_term: torch.Tensor  # [..., 1, 6], 24 eps eta
    hindered_coefficient: torch.Tensor  # [..., 1]
    hindered_exponent: torch.Tensor  # [..., 1]
    hindered_denominator: torch.Tensor  # [..., 1]
    wallis_min_jump: torch.Tensor  # [...]
    stratified: torch.Tensor  # [...], 1.0 where the stratified draw is on
    nozzle_depth: torch.Tensor  # [...]
    craya_froude: torch.Tensor  # [...]
    froth_carryover: torch.Tensor  # [...], 0 unless the carryover is on
    carryover_length: torch.Tensor  # [...], m
    g: torch.Tensor  # [...]
    froth_thickness: torch.Tensor  # [...], nominal interface (m), for the thesis-scale map
    thesis_level_nominal: torch.Tensor  # [...]
    thesis_level_per_metre: torch.Tensor  # [...]


def plant_coefficients(params: TensorDict) -> PSVCoefficients:
    """Gather the constants of eqs 4.1-4.12 from ``params`` (batch shape ``[...]``)."""
    d = torch.cat([params["bitumen_diameters"], params["solids_diameters"]], dim=-1)
    rho_w = params["rho_water"]
    rho_species = torch.stack([params["rho_bitumen"]] * 3 + [params["rho_solids"]] * 3, dim=-1)  # [..., 6]
    g = params["g"].unsqueeze(-1)
    area = math.pi / 4.0 * params["vessel_diameter"] ** 2

    def per_class(x: torch.Tensor) -> torch.Tensor:
        return x.unsqueeze(-2)  # [..., 1, 6]: broadcast over the three layers

    return PSVCoefficients(
        area=area,
        settling_volume=params["settling_volume"],
        tailings_volume=params["tailings_volume"],
        mixer_volume=params["mixer_volume"],
        min_volume=params["min_layer_thickness"] * area,
        rho_water=rho_w,
        species_excess=per_class(rho_species - rho_w.unsqueeze(-1)),
        species_density=per_class(rho_species),
        stokes_numerator=per_class(4.0 / 3.0 * g * d**2),
        inertial_factor=per_class(params["theta"] * 2.0 * d**1.5 * torch.sqrt(g / 3.0)),
        viscous_term=per_class(24.0 * params["epsilon"] * params["viscosity"].unsqueeze(-1)),
        hindered_coefficient=params["hindered_coefficient"].unsqueeze(-1),
        hindered_exponent=params["hindered_exponent"].unsqueeze(-1),
        hindered_denominator=params["hindered_denominator"].unsqueeze(-1),
        wallis_min_jump=params["wallis_min_jump"],
        stratified=params["stratified_draw"],
        nozzle_depth=params["nozzle_depth"],
        craya_froude=params["craya_froude"],
        froth_carryover=params["froth_carryover"],
        carryover_length=params["carryover_length"],
        g=params["g"],
        froth_thickness=params["froth_thickness"],
        thesis_level_nominal=params["thesis_level_nominal"],
        thesis_level_per_metre=params["thesis_level_per_metre"],
    )


class Transport(NamedTuple):
    """Volumetric transfer rates (m^3/s) at one instant; per class ``[..., 6]`` unless noted."""

    froth_flow: torch.Tensor  # [...], F_f >= 0 (§4.2.5)
    middlings_flow: torch.Tensor  # [...], effective F_m (starved where F_f would be < 0)
    tailings_flow: torch.Tensor  # [...], effective F_t
    feed_flow: torch.Tensor  # [...], F_fd = F_ore + F_fl
    froth_rate: torch.Tensor  # [...], dV_f/dt (eq 4.1 with the entrainment sink)
    interface_velocity: torch.Tensor  # [...], v_I, downward positive, after the floors
    entrained: torch.Tensor  # [...], q_e: froth drawn into the middlings nozzle (0 unless stratified)
    carried: torch.Tensor  # [...], q_c: middlings carried up into the froth (0 unless froth_carryover)
    up: torch.Tensor  # middlings -> froth across the interface (eq 4.3, first case)
    down: torch.Tensor  # froth -> middlings (eq 4.3, second case)
    to_tailings: torch.Tensor  # middlings -> tailings (eq 4.11)
    from_tailings: torch.Tensor  # tailings -> middlings (upwinded: bitumen rising against F_t)
    velocities: torch.Tensor  # [..., 3, 6], hindered settling velocity (eq 4.4) in froth, middlings, tailings
    densities: torch.Tensor  # [..., 3], eq 4.6 for froth, middlings, tailings


def _layer_densities(layers: torch.Tensor, c: PSVCoefficients) -> torch.Tensor:
    # eq 4.6: rho_i = rho_w alpha_w + sum_j rho_j alpha_j, with alpha_w = 1 - sum_j alpha_j
    return c.rho_water.unsqueeze(-1) + (layers * c.species_excess).sum(-1)


def settling_velocities(layers: torch.Tensor, c: PSVCoefficients) -> tuple[torch.Tensor, torch.Tensor]:
    """Hindered settling velocities ``[..., 3, 6]`` (m/s, downward positive) and layer densities.

    Eq 4.5 (Swanson) in the form ``v = (4/3) g d^2 (rho_j - rho_i) / (theta 2 d^1.5 (g |rho_j -
    rho_i| rho_i / 3)^0.5 + 24 eps eta)``, which is Stokes' law at small d and Newton's law
    (``C_D = theta^2``) at large d; eq 4.4 (Concha) as ``(1 - 1.45 phi)^1.83 / (1 + 0.75
    phi^(1/3))`` with phi the layer's particle fraction, the base clipped at 0 (phi >= 0.69 is
    packed: nothing moves).
    """
    rho = _layer_densities(layers, c)  # [..., 3]
    rho_i = rho.unsqueeze(-1)
    delta = c.species_density - rho_i
    inertial = c.inertial_factor * torch.sqrt(delta.abs() * rho_i)
    free = c.stokes_numerator * delta / (inertial + c.viscous_term)
    phi = layers.sum(-1).clamp(0.0, 1.0)
    base = (1.0 - c.hindered_coefficient * phi).clamp_min(0.0)
    hinder = base**c.hindered_exponent / (1.0 + c.hindered_denominator * phi ** (1.0 / 3.0))
    return free * hinder.unsqueeze(-1), rho


def transport(state: PSVState, inputs: PSVInputs, c: PSVCoefficients, dt: float | None = None) -> Transport:
    """Transfer rates at ``state`` (eqs 4.3, 4.7, 4.10, 4.11 with the corrections of the docs).

    ``dt`` (s) is the step the rates will be held for: the froth and middlings floors then
    limit the interface velocity so that neither volume passes its floor within the step.
    With ``dt=None`` (the continuous model) a layer at its floor may not shrink further.
    """
    layers = torch.stack([state.froth, state.middlings, state.tailings], dim=-2)
    v, rho = settling_velocities(layers, c)
    v_f, v_m, v_t = v.unbind(-2)
    area = c.area

    # §4.2.5 flow balance, with F_f >= 0 enforced by starving the withdrawals: the vessel
    # cannot deliver more than its feed (F_m gives way first, then F_t).
    feed = inputs.ore_flow + inputs.flood_flow
    tailings_flow = torch.minimum(inputs.tailings_flow.clamp_min(0.0), feed)
    middlings_flow = torch.minimum(inputs.middlings_flow.clamp_min(0.0), feed - tailings_flow)
    froth_flow = (feed - middlings_flow - tailings_flow).clamp_min(0.0)
    bulk_up = froth_flow / area  # m/s, upward mixture flux through the froth and the interface

    # eq 4.7, Wallis shock speed of the total bitumen jump, plus the bulk flux (an addition:
    # the shock moves with the mixture). Denominator guarded away from zero.
    bm = state.middlings[..., BITUMEN]
    bf = state.froth[..., BITUMEN]
    num = (bm * v_m[..., BITUMEN]).sum(-1) - (bf * v_f[..., BITUMEN]).sum(-1)
    jump = bm.sum(-1) - bf.sum(-1)
    jump = torch.where(jump < 0, jump.clamp_max(-c.wallis_min_jump), jump.clamp_min(c.wallis_min_jump))
    v_i = num / jump - bulk_up

    # Optional: froth entrained by the middlings nozzle (selective withdrawal, Craya 1949).
    froth_thickness = state.froth_volume / area
    distance = (c.nozzle_depth - froth_thickness).clamp_min(0.0)
    g_reduced = c.g * ((rho[..., 1] - rho[..., 0]) / rho[..., 1]).clamp_min(1e-3)
    critical = (middlings_flow / (c.craya_froude * torch.sqrt(g_reduced))).clamp_min(1e-12) ** 0.4
    entrain_share = (1.0 - distance / critical).clamp(0.0, 1.0) ** 2 * c.stratified
    entrained = entrain_share * middlings_flow

    # Optional: middlings carried into a thin froth by the overflow (an addition, docs): a share
    # of F_f that decays with froth thickness, transferred at the middlings' composition.
    carried = c.froth_carryover * froth_flow * torch.exp(-froth_thickness / c.carryover_length)

    # Floors: the interface cannot pass the froth top or the middlings-tailings boundary.
    froth_rate = area * v_i - entrained + carried
    if dt is None:
        lower = torch.where(state.froth_volume <= c.min_volume, 0.0, -math.inf)
        upper = torch.where(state.middlings_volume <= c.min_volume, 0.0, math.inf)
    else:
        lower = (c.min_volume - state.froth_volume) / dt
        upper = (state.middlings_volume - c.min_volume) / dt
    froth_rate = torch.minimum(torch.maximum(froth_rate, lower.expand_as(froth_rate)), upper.expand_as(froth_rate))
    v_i = (froth_rate + entrained - carried) / area

    # eq 4.3 / 4.10 with bulk flow, split by direction (upwind on each side of the interface):
    # a class crosses upward at the middlings' concentration when it rises relative to the
    # interface, and downward at the froth's when it sinks relative to it.
    rel = (v_i + bulk_up).unsqueeze(-1)
    up = area.unsqueeze(-1) * (rel - v_m).clamp_min(0.0)
    down = area.unsqueeze(-1) * (v_f - rel).clamp_min(0.0)
    # Froth capacity (an addition): particles cannot enter the froth faster than it has room
    # for them at maximum packing phi_max = 1/1.45, else its water fraction goes negative
    # (when the interface is held by a floor or F_f = 0, the Wallis closure no longer keeps
    # the froth at packing). Room: phi_max of the volume entering, plus the froth's free
    # packing volume filled over one step (or 60 s in the continuous model).
    phi_max = 1.0 / c.hindered_coefficient.squeeze(-1)
    phi_f = state.froth.sum(-1)
    entering = (area * rel.squeeze(-1)).clamp_min(0.0)
    fill_time = 60.0 if dt is None else dt
    room = phi_max * entering + (phi_max - phi_f).clamp_min(0.0) * state.froth_volume / fill_time
    demand = (up * state.middlings).sum(-1)
    up = up * (room / demand.clamp_min(1e-30)).clamp(max=1.0).unsqueeze(-1)
    # the carried slurry brings its own water (it is below packing), so it is not capped
    up = up + carried.unsqueeze(-1)
    # eq 4.11 with the bulk flow F_t/A, upwinded (thesis: v^t, the tailings-side velocity)
    through = tailings_flow.unsqueeze(-1) + area.unsqueeze(-1) * v_t
    return Transport(
        froth_flow=froth_flow,
        middlings_flow=middlings_flow,
        tailings_flow=tailings_flow,
        feed_flow=feed,
        froth_rate=froth_rate,
        interface_velocity=v_i,
        entrained=entrained,
        carried=carried,
        up=up,
        down=down,
        to_tailings=through.clamp_min(0.0),
        from_tailings=(-through).clamp_min(0.0),
        velocities=v,
        densities=rho,
    )


def derivatives(state: PSVState, inputs: PSVInputs, c: PSVCoefficients) -> PSVState:
    """Continuous right-hand side (eqs 4.1, 4.2, 4.8, 4.9, 4.11, 4.12 as corrected), per second."""
    r = transport(state, inputs, c)
    vf, vm = state.froth_volume.unsqueeze(-1), state.middlings_volume.unsqueeze(-1)
    vt, vx = c.tailings_volume.unsqueeze(-1), c.mixer_volume.unsqueeze(-1)
    dvf = r.froth_rate
    dvm = -dvf  # eq 4.8 corrected: the froth grows at the middlings' expense
    q_e, f_f = r.entrained.unsqueeze(-1), r.froth_flow.unsqueeze(-1)
    f_m_own = (r.middlings_flow - r.entrained).unsqueeze(-1)
    f_fd, f_t, f_ore = r.feed_flow.unsqueeze(-1), r.tailings_flow.unsqueeze(-1), inputs.ore_flow.unsqueeze(-1)
    a_f, a_m, a_t, a_x = state.froth, state.middlings, state.tailings, state.mixer
    # holdup rates d(alpha V)/dt, then d alpha/dt = (rate - alpha dV/dt) / V
    n_f = r.up * a_m - (r.down + f_f + q_e) * a_f
    n_m = f_fd * a_x + r.down * a_f + r.from_tailings * a_t - (r.up + f_m_own + r.to_tailings) * a_m
    n_t = r.to_tailings * a_m - (r.from_tailings + f_t) * a_t
    n_x = f_ore * inputs.ore - f_fd * a_x
    return PSVState(
        froth_volume=dvf,
        middlings_volume=dvm,
        froth=(n_f - a_f * dvf.unsqueeze(-1)) / vf,
        middlings=(n_m - a_m * dvm.unsqueeze(-1)) / vm,
        tailings=n_t / vt,
        mixer=n_x / vx,
    )


class StepFlows(NamedTuple):
    """Species volumes (m^3, ``[..., 6]``) that crossed the vessel's boundary during a step."""

    ore_in: torch.Tensor
    froth_out: torch.Tensor
    middlings_out: torch.Tensor  # includes entrained froth
    tailings_out: torch.Tensor
    froth_volume_out: torch.Tensor  # [...], m^3 of froth overflow, water included (F_f h)


def step_from_coefficients(
    state: PSVState, inputs: PSVInputs, c: PSVCoefficients, dt: float = 60.0, substeps: int = 1
) -> tuple[PSVState, StepFlows]:
    """Advance ``dt`` seconds in ``substeps`` frozen-coefficient backward-Euler steps.

    Within a sub-step of length h the rates of :func:`transport` are held; then per class,
    with end-of-step unknowns x and volumes V' = V + h dV/dt:

    * mixer:  V_x x_x' = V_x x_x + h (F_ore a_ore - F_fd x_x')
    * froth:  V_f' x_f = V_f x_f0 + h (up x_m - (down + F_f + q_e) x_f)
    * tails:  V_t x_t  = V_t x_t0 + h (to_t x_m - (from_t + F_t) x_t)
    * middl.: V_m' x_m = V_m x_m0 + h (F_fd x_x' + down x_f + from_t x_t - (up + F_m - q_e + to_t) x_m)

    Froth and tailings are eliminated into the middlings equation (an arrow system), so the
    solve is closed form. Every coefficient is positive, so fractions stay >= 0, and each
    transfer enters two equations with opposite signs, so species are conserved exactly.
    """
    if substeps < 1:
        raise ValueError(f"substeps={substeps!r} must be an integer >= 1")
    h = dt / substeps
    totals = None
    vt, vx = c.tailings_volume.unsqueeze(-1), c.mixer_volume.unsqueeze(-1)
    for _ in range(substeps):
        r = transport(state, inputs, c, dt=h)
        vf0, vm0 = state.froth_volume, state.middlings_volume
        vf1 = vf0 + h * r.froth_rate
        vm1 = c.settling_volume - vf1  # eq 4.8 corrected, exactly complementary
        vf0, vm0, vf1, vm1 = (x.unsqueeze(-1) for x in (vf0, vm0, vf1, vm1))
        f_f, q_e = r.froth_flow.unsqueeze(-1), r.entrained.unsqueeze(-1)
        f_m_own = (r.middlings_flow - r.entrained).unsqueeze(-1)
        f_fd, f_t, f_ore = r.feed_flow.unsqueeze(-1), r.tailings_flow.unsqueeze(-1), inputs.ore_flow.unsqueeze(-1)

        x_x = (vx * state.mixer + h * f_ore * inputs.ore) / (vx + h * f_fd)
        den_f = vf1 + h * (r.down + f_f + q_e)
        p_f, q_f = vf0 * state.froth / den_f, h * r.up / den_f  # x_f = p_f + q_f x_m
        den_t = vt + h * (r.from_tailings + f_t)
        p_t, q_t = vt * state.tailings / den_t, h * r.to_tailings / den_t  # x_t = p_t + q_t x_m
        hd, he = h * r.down, h * r.from_tailings
        x_m = (vm0 * state.middlings + h * f_fd * x_x + hd * p_f + he * p_t) / (
            vm1 + h * (r.up + f_m_own + r.to_tailings) - hd * q_f - he * q_t
        )
        x_f = p_f + q_f * x_m
        x_t = p_t + q_t * x_m

        flows = (
            h * f_ore * inputs.ore,
            h * f_f * x_f,
            h * (f_m_own * x_m + q_e * x_f),
            h * f_t * x_t,
            h * f_f.squeeze(-1),
        )
        # Froth packing (an addition): the capacity cap of :func:`transport` limits the upward
        # flux with the start-of-step middlings, but the implicit x_m can be richer, and with
        # F_f ~ 0 the froth then ends the step above phi_max = 1/1.45 (0.7036 was seen). What the
        # froth cannot hold at packing stays in the middlings: the excess is moved back across
        # the interface, per class in proportion. Conservative (V_f' x_f + V_m' x_m unchanged,
        # the outflows of the solve are kept) and it keeps every fraction >= 0.
        phi_f = x_f.sum(-1, keepdim=True)
        phi_max = 1.0 / c.hindered_coefficient
        keep = torch.where(phi_f > phi_max, phi_max / phi_f.clamp_min(1e-30), torch.ones_like(phi_f))
        x_m = x_m + (1.0 - keep) * x_f * vf1 / vm1
        x_f = x_f * keep
        totals = flows if totals is None else tuple(a + b for a, b in zip(totals, flows))
        state = PSVState(vf1.squeeze(-1), vm1.squeeze(-1), x_f, x_m, x_t, x_x)
    return state, StepFlows(*totals)


def step(state: PSVState, inputs: PSVInputs, params: TensorDict, dt: float = 60.0, substeps: int = 1) -> PSVState:
    """Advance the plant ``dt`` seconds (default: one of the thesis's 1-minute iterations, §4.3.5)."""
    return step_from_coefficients(state, inputs, plant_coefficients(params), dt, substeps)[0]


class PSVOutputs(NamedTuple):
    """Measured and derived quantities (each ``[...]``)."""

    interface_level: torch.Tensor  # m, eq 4.28: I = V_f / A (froth thickness)
    thesis_interface_level: torch.Tensor  # m on the thesis's 18.8-28.2 m scale (affine map, docs)
    froth_density: torch.Tensor  # kg/m^3, eq 4.6
    middlings_density: torch.Tensor  # kg/m^3, eq 4.6
    tailings_density: torch.Tensor  # kg/m^3, eq 4.6 (sanding variable, §4.4.4)
    froth_flow: torch.Tensor  # m^3/s, F_f >= 0
    middlings_flow: torch.Tensor  # m^3/s, effective F_m
    tailings_flow: torch.Tensor  # m^3/s, effective F_t
    recovery_rate: torch.Tensor  # -, eq 4.13: sum alpha_b^f F_f / sum alpha_b^ore F_ore
    bitumen_to_middlings: torch.Tensor  # -, bitumen in the middlings draw / bitumen in the ore
    bitumen_to_tailings: torch.Tensor  # -, bitumen in the tailings draw / bitumen in the ore


def outputs(state: PSVState, inputs: PSVInputs, c: PSVCoefficients) -> PSVOutputs:
    """Outputs at ``state`` under ``inputs`` (instantaneous flows, as eq 4.13 is written)."""
    r = transport(state, inputs, c)
    ore_bitumen = inputs.ore_flow * inputs.ore[..., BITUMEN].sum(-1)
    froth_bitumen = state.froth[..., BITUMEN].sum(-1)
    level = state.froth_volume / c.area
    to_middlings = (r.middlings_flow - r.entrained) * state.middlings[..., BITUMEN].sum(
        -1
    ) + r.entrained * froth_bitumen
    return PSVOutputs(
        interface_level=level,
        thesis_interface_level=c.thesis_level_nominal + (level - c.froth_thickness) * c.thesis_level_per_metre,
        froth_density=r.densities[..., 0],
        middlings_density=r.densities[..., 1],
        tailings_density=r.densities[..., 2],
        froth_flow=r.froth_flow,
        middlings_flow=r.middlings_flow,
        tailings_flow=r.tailings_flow,
        recovery_rate=froth_bitumen * r.froth_flow / ore_bitumen,
        bitumen_to_middlings=to_middlings / ore_bitumen,
        bitumen_to_tailings=r.tailings_flow * state.tailings[..., BITUMEN].sum(-1) / ore_bitumen,
    )


# -------------------------------------------------------------------- operating points
def ore_fractions(
    params: PSVParams, bitumen_mass: float | torch.Tensor | None = None, dtype=torch.float64
) -> torch.Tensor:
    """Ore volume fractions ``[..., 6]`` for a bitumen mass fraction (default: the nominal grade).

    The connate water mass fraction is held; solids make up the rest. Size splits as in params.
    """
    b = torch.as_tensor(params.ore_bitumen_mass if bitumen_mass is None else bitumen_mass, dtype=dtype)
    w = torch.as_tensor(params.ore_water_mass, dtype=dtype)
    s = 1.0 - b - w
    vb, vw, vs = b / params.rho_bitumen, w / params.rho_water, s / params.rho_solids
    total = vb + vw + vs
    bsplit = torch.tensor(params.bitumen_size_split, dtype=dtype)
    ssplit = torch.tensor(params.solids_size_split, dtype=dtype)
    return torch.cat([(vb / total).unsqueeze(-1) * bsplit, (vs / total).unsqueeze(-1) * ssplit], dim=-1)


def ore_fractions_by_volume(
    params: PSVParams, bitumen_volume: float | torch.Tensor, dtype=torch.float64
) -> torch.Tensor:
    """Ore volume fractions ``[..., 6]`` for a bitumen *volume* fraction alpha_b^ore (eq 4.12's variable).

    The connate water's volume fraction is held at the nominal ore's; solids make up the rest.
    Size splits as in params. This is how the ±30 % of §4.4.2 ("of the nominal bitumen
    content in the ore (alpha_b^ore)") is applied: to the volume fraction eq 4.12 names.
    """
    b = torch.as_tensor(bitumen_volume, dtype=dtype)
    w = params.ore_volume_fractions[1]
    s = 1.0 - w - b
    bsplit = torch.tensor(params.bitumen_size_split, dtype=dtype)
    ssplit = torch.tensor(params.solids_size_split, dtype=dtype)
    return torch.cat([b.unsqueeze(-1) * bsplit, s.unsqueeze(-1) * ssplit], dim=-1)


def inputs_like(
    batch_shape: tuple[int, ...] | torch.Size,
    middlings_flow: float | torch.Tensor,
    tailings_flow: float | torch.Tensor,
    ore_flow: float | torch.Tensor,
    flood_flow: float | torch.Tensor,
    ore: torch.Tensor,
    dtype=torch.float64,
) -> PSVInputs:
    """A :class:`PSVInputs` with every field broadcast to ``batch_shape``."""
    shape = torch.Size(batch_shape)

    def full(x):
        return torch.as_tensor(x, dtype=dtype).expand(shape).clone()

    return PSVInputs(
        full(middlings_flow),
        full(tailings_flow),
        full(ore_flow),
        full(flood_flow),
        torch.as_tensor(ore, dtype=dtype).expand(*shape, 6).clone(),
    )


def initial_state(params: PSVParams, batch_shape=(), dtype=torch.float64) -> PSVState:
    """A rough start (thesis's quoted froth and middlings compositions, §4.1), before settling.

    Froth 60 % bitumen, 10 % solids; middlings 24 % bitumen, 17 % solids (§4.1, read as volume
    fractions); tailings 25 % coarse-weighted solids; mixer at the nominal feed composition.
    """
    shape = torch.Size(batch_shape)
    bs = torch.tensor(params.bitumen_size_split, dtype=dtype)
    ss = torch.tensor(params.solids_size_split, dtype=dtype)

    def comp(bit: float, sol: float, split_s=ss) -> torch.Tensor:
        return torch.cat([bit * bs, sol * split_s]).expand(*shape, 6).clone()

    ore = ore_fractions(params, dtype=dtype)
    feed = ore * params.ore_flow / (params.ore_flow + params.flood_flow)
    vf = params.froth_thickness * params.area
    return PSVState(
        froth_volume=torch.full(shape, vf, dtype=dtype),
        middlings_volume=torch.full(shape, params.settling_volume - vf, dtype=dtype),
        froth=comp(0.60, 0.10),
        middlings=comp(0.24, 0.17),
        tailings=comp(0.0, 0.25, torch.tensor([0.05, 0.45, 0.50], dtype=dtype)),
        mixer=feed.expand(*shape, 6).clone(),
    )


def holding_middlings_flow(state: PSVState, inputs: PSVInputs, c: PSVCoefficients) -> torch.Tensor:
    """The F_m (m^3/s) at which the interface does not move at ``state`` (dV_f/dt = 0, eq 4.1).

    From eq 4.7 with bulk flow, ``A v_I = A W - F_f`` with ``F_f = F_fd - F_m - F_t``, so
    ``F_m = F_fd - F_t - A W``, where W is the Wallis term (which does not depend on F_m).
    Without the optional entrainment and carryover only.
    """
    probe = inputs._replace(middlings_flow=torch.zeros_like(inputs.middlings_flow))
    r = transport(state, probe, c)
    wallis = r.interface_velocity + r.froth_flow / c.area  # W, independent of F_m
    return r.feed_flow - r.tailings_flow - c.area * wallis


def steady_state(
    params: PSVParams,
    tailings_flow: float | None = None,
    froth_thickness: float | torch.Tensor | None = None,
    bitumen_mass: float | None = None,
    hours: float = 5000.0,
    dt: float = 1800.0,
    tol: float = 1e-9,
    ore: torch.Tensor | None = None,
    ore_flow: float | torch.Tensor | None = None,
    flood_flow: float | torch.Tensor | None = None,
) -> tuple[PSVState, PSVInputs]:
    """Steady state at a held interface (float64), and the inputs that hold it.

    The interface is a pure integrator in F_m (docs), so a steady state needs a held interface:
    the froth volume is pinned at ``froth_thickness`` (m; default nominal; a tensor gives a batch
    of steady states) and F_m is, at every step, the flow that keeps it there
    (:func:`holding_middlings_flow`). The compositions are integrated with
    :func:`step_from_coefficients` until the continuous model's fraction rates
    (:func:`derivatives`) are all below ``tol`` (1/s), or ``hours`` pass. The implicit scheme is
    stable at any step and its fixed point is the continuous model's steady state, so a long
    ``dt`` (default 30 min) gets there in tens of steps. The froth approaches maximum packing
    only algebraically (the hindered-settling factor of eq 4.4 vanishes there like
    (1 - 1.45 phi)^1.83), which is why the test is on rates, not on exact stationarity.

    With ``stratified_draw`` the froth drawn into the nozzle, q_e(F_m), must be made up by the
    froth's inflow: F_m = F_fd - F_t - A W + q_e(F_m), solved by fixed-point iteration (q_e
    grows slower than F_m, so the iteration contracts). The froth carryover q_c(F_f) adds to the
    froth's inflow the same way: F_m = F_fd - F_t - A W + q_e - q_c.

    ``ore`` (volume fractions ``[..., 6]``, e.g. :func:`ore_fractions_by_volume`; it replaces
    ``bitumen_mass``), ``ore_flow`` and ``flood_flow`` (m^3/s; default the params') may be
    tensors that broadcast against the thickness's shape: a batch of ores solved at once. For a
    lean ore (<= 0.75 x the nominal bitumen volume fraction) under a thin froth of the extended
    plant the default ``dt`` stalls on a state that is not steady; ``dt=900`` converges
    (docs/psv_model.md, "A steady-state pitfall").
    """
    if ore is not None and bitumen_mass is not None:
        raise ValueError("steady_state: give ore or bitumen_mass, not both")
    thickness = torch.as_tensor(
        params.froth_thickness if froth_thickness is None else froth_thickness, dtype=torch.float64
    )
    shape = thickness.shape
    c = plant_coefficients(params.to_tensordict(shape))
    state = initial_state(params, shape)
    vf = thickness * params.area
    state = state._replace(froth_volume=vf.clone(), middlings_volume=params.settling_volume - vf)
    ore = ore_fractions(params, bitumen_mass) if ore is None else ore
    f_t = params.tailings_flow if tailings_flow is None else tailings_flow
    f_ore = params.ore_flow if ore_flow is None else ore_flow
    f_fl = params.flood_flow if flood_flow is None else flood_flow
    inputs = inputs_like(shape, 0.0, f_t, f_ore, f_fl, ore)

    def hold(state: PSVState) -> PSVInputs:
        f_m = holding_middlings_flow(state, inputs, c)
        if params.stratified_draw or params.froth_carryover > 0:
            base = f_m
            for _ in range(25):
                r = transport(state, inputs._replace(middlings_flow=f_m), c)
                f_m = base + r.entrained - r.carried
        return inputs._replace(middlings_flow=f_m)

    held = hold(state)
    for k in range(math.ceil(hours * SECONDS_PER_HOUR / dt)):
        state, _ = step_from_coefficients(state, held, c, dt)
        state = state._replace(froth_volume=vf.clone(), middlings_volume=params.settling_volume - vf)
        held = hold(state)
        if k % 10 == 9:
            rates = derivatives(state, held, c)
            if max(float(x.abs().max()) for x in rates[2:]) < tol:
                break
    return state, held


@functools.lru_cache(maxsize=32)
def _nominal_cache(params: PSVParams) -> tuple[float, tuple]:
    state, inputs = steady_state(params)
    return float(inputs.middlings_flow), tuple(t.clone() for t in state)


def nominal_inputs(params: PSVParams) -> tuple[PSVState, PSVInputs]:
    """Nominal steady state and inputs (F_m-bar of eq 4.33 is ``inputs.middlings_flow``). Cached."""
    f_m, state = _nominal_cache(params)
    state = PSVState(*(t.clone() for t in state))
    inputs = inputs_like((), f_m, params.tailings_flow, params.ore_flow, params.flood_flow, ore_fractions(params))
    return state, inputs


# ------------------------------------------------------------------ thesis level scale
def to_thesis_level(interface_level, params: PSVParams):
    """Model froth thickness (m) -> thesis interface scale (m): nominal -> 23.5 m, affine."""
    return params.thesis_level_nominal + (interface_level - params.froth_thickness) * params.thesis_level_per_metre


def from_thesis_level(thesis_level, params: PSVParams):
    """Thesis interface scale (m) -> model froth thickness (m); 18.8-28.2 m -> 0.5-1.5 m by default."""
    return params.froth_thickness + (thesis_level - params.thesis_level_nominal) / params.thesis_level_per_metre


register_plant(PlantSpec("psv", PSVParams, derivatives=derivatives, step=step))
