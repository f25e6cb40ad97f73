"""Loss terms and optimisers: A2C or PPO (``a2c``), behavioural cloning (``bc``), the KL anchor to
the starting policy (``anchor``) and the constrained term (``constraint``: a cost critic and
Lagrange multipliers) in :data:`LOSS_TERMS`."""

from psvrl.objectives.a2c import (
    LOSS_TERMS,
    Objective,
    make_a2c_loss,
    make_objective,
    make_optimizer,
    register_loss_term,
)
from psvrl.objectives.anchor import AnchorLoss, make_anchor_loss
from psvrl.objectives.bc import BehaviourCloningLoss, make_bc_loss
from psvrl.objectives.lagrangian import ConstraintLoss, LagrangeMultiplier, make_constraint_loss

__all__ = [
    "LOSS_TERMS",
    "AnchorLoss",
    "BehaviourCloningLoss",
    "ConstraintLoss",
    "LagrangeMultiplier",
    "Objective",
    "make_a2c_loss",
    "make_anchor_loss",
    "make_bc_loss",
    "make_constraint_loss",
    "make_objective",
    "make_optimizer",
    "register_loss_term",
]
