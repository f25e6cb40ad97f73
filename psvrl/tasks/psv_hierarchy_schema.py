"""The typed Hydra schema of the ``psv_hierarchy`` task (``psvrl/conf/task/psv_hierarchy.yaml``).

The hierarchy's low level is the interface task's env (:func:`psvrl.envs.psv_factory.make_psv_env`),
so the schema extends :class:`~psvrl.tasks.psv_interface_schema.PSVTaskConfig` with the
supervisor's settings (thesis §4.3.6, §4.4.3, eqs 4.38-4.44) and the low-level policies.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from psvrl.tasks.psv_interface_schema import PSVCoerceConfig, PSVPlantConfig, PSVTaskConfig

__all__ = ["PSVHierarchyConfig", "PSVHierarchyPlantConfig"]

# The plant's fields plus the named configuration they start from (task.plant.variant=extended).
PSVHierarchyPlantConfig = dataclasses.make_dataclass(
    "PSVHierarchyPlantConfig", [("variant", str, "extended")], bases=(PSVPlantConfig,)
)
PSVHierarchyPlantConfig.__module__ = __name__
PSVHierarchyPlantConfig.__doc__ = (
    "PSV parameters: ``variant`` (thesis | extended, psvrl.envs.plants.psv.PSV_VARIANTS) and the fields"
    " of :class:`psvrl.envs.plants.psv.PSVParams` that differ from it."
)


@dataclass
class PSVHierarchyConfig(PSVTaskConfig):
    """A supervisor over the PSV's interface and sanding loops (thesis §4.3.6, §4.4.3). Levels in thesis m."""

    name: str = "psv_hierarchy"
    plant: PSVHierarchyPlantConfig = field(default_factory=PSVHierarchyPlantConfig)
    episode_hours: int = 100  # §4.4.3: episodes of 100 h
    train_episode_hours: int | None = None  # training and validation episodes (null: episode_hours)
    coerce: PSVCoerceConfig = field(
        default_factory=lambda: PSVCoerceConfig(hours=0)
    )  # the low level is not trained here
    setpoints: str = "held"  # the supervisor sets the interface setpoint (nothing else is allowed)
    ore: str = "noise"  # constant | noise | blocks | mix | FILE.csv
    ore_hold: str = "12h"  # a noise draw holds a shift: a grade the 2-hourly lab sample can act on
    supervisor_hours: int = 2  # §4.3.6: the lab sample's period, the supervisor's step
    setpoint_move: float = 1.2  # m, eq 4.41: the largest |dI_SP| per step
    # target: the action names a setpoint, reached at <= setpoint_move per step | move: eqs 4.40-4.41, dI_SP = 1.2 a
    supervisor_action: str = "target"
    reward: str = "economic"  # thesis (eq 4.44 as printed) | economic (the objective's gain over the regulated)
    move_penalty: float = 0.5  # economic reward: - this x |dI_SP| (m), eq 4.44's weight
    # economic reward: - this x (m by which the block's interface left 18.8-28.2 m + (rho_t - 1480) / 20 kg/m^3)
    limit_penalty: float = 10.0
    supervisor_observation: str = (
        "lab"  # thesis (eq 4.38: RR, RR_SP) | lab (+ the lab sample, the setpoint, the interface)
    )
    supervisor_critic: str = "actor"  # actor | thesis (eqs 4.42-4.43: dRR, -dI_SP)
    # the low-level policies: the interface PI (pi), the shipped interface agent (pretrained) or a
    # psv_interface checkpoint (PATH); the sanding PI in the env (pi), the shipped sanding agent
    # (pretrained, psvrl/pretrained/psv_sanding.pt) or a checkpoint with the psv_sanding group (PATH)
    interface_policy: str = "pi"
    sanding_policy: str = "pi"
