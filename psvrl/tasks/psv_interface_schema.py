"""The typed Hydra schema of the ``psv_interface`` task (``psvrl/conf/task/psv_interface.yaml``).

Apart from :mod:`psvrl.tasks.psv_interface` so that the env factory
(:func:`psvrl.envs.psv_factory.make_psv_env`, which fills a task's missing keys from these
defaults) and the gymnasium wrapper can import it without importing the task.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Optional

from psvrl.envs.plants.psv import PSVParams

__all__ = ["PSVCoerceConfig", "PSVModelPlantConfig", "PSVPlantConfig", "PSVSandingConfig", "PSVTaskConfig"]


def _plant_config_fields() -> list[tuple]:
    fields = []
    for f in dataclasses.fields(PSVParams):
        if isinstance(f.default, tuple):
            fields.append((f.name, list[float], field(default_factory=functools.partial(list, f.default))))
        else:
            fields.append((f.name, type(f.default), f.default))
    return fields


# The plant's fields as a typed Hydra node (tuples as lists): generated from PSVParams so the
# two cannot drift apart; units, sources and checks are those of PSVParams.
PSVPlantConfig = dataclasses.make_dataclass("PSVPlantConfig", _plant_config_fields())
PSVPlantConfig.__module__ = __name__
PSVPlantConfig.__doc__ = "PSV parameters (see :class:`psvrl.envs.plants.psv.PSVParams`, which validates them)."

# task.model_plant: the controller's own model of the plant, field by field (as qt_servo's): what
# the agents' observation normalisation, the move's and the sanding move's flow per unit of
# action, the expert PI's level scale and the density PI's rest flow are computed with. Null
# fields: a checkpoint's own model (saved with it), else task.plant.
PSVModelPlantConfig = dataclasses.make_dataclass(
    "PSVModelPlantConfig",
    [("variant", Optional[str], None)] + [(name, Optional[kind], None) for name, kind, _ in _plant_config_fields()],  # noqa: UP045 (OmegaConf's Optional)
)
PSVModelPlantConfig.__module__ = __name__
PSVModelPlantConfig.__doc__ = (
    "The controllers' own model of the PSV: each PSVPlantConfig field (and variant), null where not given."
)


@dataclass
class PSVCoerceConfig:
    """Coerced learning's first phase (thesis §4.3.5, eqs 4.52-4.53) in the training env only.

    :class:`psvrl.envs.transforms.CoercedAction` on the agent's move and the expert PI's;
    ``hours``: its length in hours of each training env copy (0: no coercion), so the run's
    first phase is ``hours`` x the collector's env copies frames. Validation and evaluation
    envs never coerce. See docs/psv_model.md ("Coerced learning").
    """

    hours: int = 1000  # phase 1 per training env copy (0: none; the thesis: 1500 of 20,000 episodes of 4000 h)
    fraction: float = 0.05  # eq 4.52's ±5 %
    band: str = "expert"  # expert: |a - a_C| < fraction |a_C| (eq 4.52) | range: < fraction A
    outside: str = "agent"  # agent: eq 4.52 as printed | clip: clipped into the band
    cc: float = -2.0  # eq 4.53's factor (not given in the thesis): reward cc / (A - |a_C - a|), A = 2


@dataclass
class PSVSandingConfig:
    """The sanding agent (thesis §4.3.5 "Sanding Prevention", §4.4.4, eqs 4.45-4.51), the agent
    group ``psv_sanding`` of ``task.density_control=agent``. See docs/psv_model.md ("The sanding agent")."""

    action_scale: float = 0.1  # |dF_t| per hour at |action| = 1, fraction of F_t-bar (the thesis gives none)
    observation: str = "markov"  # thesis (eq 4.45: rho_t, rho_tSP) | markov (+ the held F_t, the hour's density change)
    # reward - weight x (kg/m^3 by which the hour's highest density passed 1480); 0: eq 4.51 as printed
    threshold_penalty: float = 0.0


@dataclass
class PSVTaskConfig:
    """The PSV interface-level task (thesis §4.3.5, §4.4.2). Levels in thesis metres."""

    name: str = "psv_interface"
    plant: PSVPlantConfig = field(default_factory=PSVPlantConfig)  # task.plant.stratified_draw=true etc.
    model_plant: PSVModelPlantConfig = field(default_factory=PSVModelPlantConfig)  # the controllers' model (above)
    episode_hours: int = 4000  # §4.4.2: training episodes of 4000 h (evaluation episodes here)
    # training and validation episodes (psvrl.train); null: episode_hours. Shorter ones give
    # more episodes (and validations) per hour of compute; docs/psv_model.md ("Training")
    train_episode_hours: int | None = 800
    steps_per_hour: int = 60  # §4.3.5: 1-minute iterations in a 1 h control step
    substeps: int = 1  # plant sub-steps per iteration
    # batched envs: the plant minute under torch.compile, one graph (the eager step to float32
    # rounding; docs/results/benchmarks.md); null: at 256 copies or more (psv_factory.COMPILE_AUTO_COPIES).
    # Batch-() envs keep the float step
    compile_core: bool | None = None
    setpoints: str = "random"  # random | constant | standard | FILE.csv (time_h,interface_setpoint)
    eval_setpoints: str = "standard"  # the same choices, for evaluation
    setpoint_period_hours: int = 400  # §4.4.2: a setpoint change every 400 h
    setpoint_low: float = 18.8  # m, §4.3.5
    setpoint_high: float = 28.2  # m, §4.3.5
    setpoint_move_max: float | None = 1.2  # m, eq 4.41; null: each setpoint uniform in the range
    initial: str = "nominal"  # nominal (23.5 m) | random (uniform in the setpoint range)
    # constant | noise (±ore_noise white noise, §4.4.2) | blocks (mine blocks within ±ore_noise, autocorrelated) |
    # mix (even copies one family, odd the other, the offset drawn per seed) | FILE.csv
    ore: str = "constant"
    ore_noise: float = 0.3  # §4.4.2: ±30 % of the ore's nominal bitumen volume fraction (eq 4.12's alpha_b^ore)
    ore_hold: str = "hour"  # minute | hour | 2h: how long a noise draw holds (docs/psv_model.md)
    # the plant-floor layering (docs/psv_model.md, "The plant-floor layering"): the low-level loops'
    # period in minutes (60: the thesis's hour, §4.3.5; 1-30, divisors of 60: a DCS's loops), for the
    # PIs and the agents alike; episode_hours, coerce.hours and the setpoint schedules stay in hours
    low_level_minutes: int = 60
    # none | nir: an on-line ore-grade analyser on the feed (its reading ("measurement", "ore_grade")
    # in the agents' observation and the interface PI's feedforward)
    ore_analyser: str = "none"
    analyser_noise: float = 0.015  # relative standard deviation of a reading (±1.5 % against the lab)
    analyser_delay_minutes: int = 1  # how old the ore a reading describes is
    # the interface PI's gains, null: the tuned ones of the layering (PSVPIGains' at 60 min, the
    # plant-floor table's below, psvrl.envs.psv_factory.PLANT_FLOOR_GAINS); Kp in (m^3/s) per model m, Ti in h
    pi_kp: Optional[float] = None  # noqa: UP045
    pi_ti: Optional[float] = None  # noqa: UP045
    pi_feedforward: Optional[float] = None  # its feedforward gain on the analyser's grade; null: the tuned one  # noqa: UP045
    # pi (the sanding PI on F_t inside the env) | agent (the sanding agent group psv_sanding moves F_t) | off (F_t held)
    density_control: str = "pi"
    density_setpoint: float = 1460.0  # kg/m^3, under the 1480 threshold of §4.4.4
    action_scale: float = 0.2  # |dF_m| per hour at |action| = 1, fraction of F_m-bar
    middlings_bound: float = 0.2  # eq 4.33: ±20 % of F_m-bar
    reward_lambda: float = 0.0  # move penalty; 0 = eq 4.37 as printed
    observation: str = "markov"  # thesis (eq 4.29) | markov (+ F_m, interface change)
    critic_observation: str = "actor"  # actor | thesis (eq 4.34: the interface error alone)
    param_spread: float = 0.0  # per-copy settling parameters (sizes, viscosity) x (1 ± spread), batched envs
    # per-copy middlings nozzle depth x (1 ± spread), batched envs: the parameter that sets the
    # extended plant's optimum (docs/psv_model.md, "The optimum's one parameter"); no controller sees it
    nozzle_depth_spread: float = 0.0
    coerce: PSVCoerceConfig = field(default_factory=PSVCoerceConfig)  # coerced learning, training envs only
    # who moves F_m: agent (the interface agent, the root agent group) | pi (the interface PI, as
    # the group's controller: the sanding agent trains alone); with pi nothing is coerced
    interface_control: str = "agent"
    sanding: PSVSandingConfig = field(default_factory=PSVSandingConfig)  # density_control=agent
