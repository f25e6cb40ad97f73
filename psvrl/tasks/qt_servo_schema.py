"""The typed Hydra schema of the ``qt_servo`` task (``conf/task/qt_servo.yaml``).

Torch-free and apart from :mod:`psvrl.tasks.qt_servo` so that the env factory, the gymnasium
wrapper and the controllers can build a default task without importing the task's baselines
and recording spec.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Optional

__all__ = ["QTModelPlantConfig", "QTPlantConfig", "QTTaskConfig"]


@dataclass
class QTPlantConfig:
    """Quadruple-tank parameters (Table 3.1; see :class:`psvrl.envs.plants.QuadrupleTankParams`)."""

    A1: float = 28.0
    A2: float = 32.0
    A3: float = 28.0
    A4: float = 32.0
    a1: float = 0.071
    a2: float = 0.057
    a3: float = 0.071
    a4: float = 0.057
    k1: float = 3.14
    k2: float = 3.29
    gamma1: float = 0.35
    gamma2: float = 0.35
    g: float = 981.0
    tank_height: float = 20.0
    v_min: float = 0.0
    v_max: float = 6.0


# task.model_plant: the controller's own model of the plant, field by field. A field left null
# is the trained policy's model (the plant of its checkpoint) or, for a run being trained and
# for the baselines, task.plant; a number gives the controller that value deliberately
# (e.g. task.model_plant.gamma1=0.30 for an observer that believes gamma1 = 0.30).
QTModelPlantConfig = dataclasses.make_dataclass(
    "QTModelPlantConfig",
    [(f.name, Optional[float], None) for f in dataclasses.fields(QTPlantConfig)],  # noqa: UP045 (OmegaConf's Optional)
)
QTModelPlantConfig.__doc__ = "The controller's own model of the plant: each QTPlantConfig field, null where not given."
QTModelPlantConfig.__module__ = __name__


@dataclass
class QTTaskConfig:
    """The quadruple-tank servo task (thesis chapter 3)."""

    name: str = "qt_servo"
    plant: QTPlantConfig = field(default_factory=QTPlantConfig)
    episode_steps: int = 1800  # 2.5 h at 5 s (§3.4)
    dt: float = 5.0  # s, sample time (§3.4)
    substeps: int = 1  # Euler sub-steps per sample; 1 is the thesis's scheme
    dv_max: float = 0.5  # V per step, action bound
    reward_lambda: float = 0.25  # eq 3.18
    noise_std: float = 0.0  # cm, level measurement noise
    initial: str = "random"  # nominal | random
    setpoints: str = "random"  # random | standard | path to a CSV file (training)
    eval_setpoints: str = "standard"  # standard | random | path to a CSV file (evaluation)
    # the defaults are conf/task/qt_servo.yaml's, so code that builds QTTaskConfig() (or
    # gymnasium.make("psvrl/QuadrupleTank-v0")) gets the task the shipped policy was trained on
    observation: str = "voltages_integral"  # thesis (eq 3.12) | voltages (+ v1, v2) | voltages_error (+ sp - h) | voltages_integral (+ e, its integral) | voltages_integral_disturbance (+ the MPC's disturbance estimate)
    reward: str = "thesis"  # thesis (eq 3.18, |e|) | squared (e^2 in place of |e|)
    critic_observation: str = "preview"  # actor (the critic sees the actor's input) | preview (+ schedule preview)
    param_spread: float = 0.0  # relative spread of per-copy plant parameters (§3.2.3)
    # the controller's own model of the plant, field by field (QTModelPlantConfig): what the
    # observation's normalisation and the disturbance estimate of
    # observation=voltages_integral_disturbance are computed with, and the MPC's model. Null
    # fields: a checkpoint's own model (saved with it), else task.plant. So task.plant.KEY=X
    # moves only the plant; task.model_plant.KEY=X tells the controller deliberately
    model_plant: QTModelPlantConfig = field(default_factory=QTModelPlantConfig)
