"""Loss terms and optimisers: A2C (``a2c``) and behavioural cloning (``bc``) in :data:`LOSS_TERMS`."""

from psvrl.objectives.a2c import (
    LOSS_TERMS,
    Objective,
    make_a2c_loss,
    make_objective,
    make_optimizer,
    register_loss_term,
)
from psvrl.objectives.bc import BehaviourCloningLoss, make_bc_loss

__all__ = [
    "LOSS_TERMS",
    "BehaviourCloningLoss",
    "Objective",
    "make_a2c_loss",
    "make_bc_loss",
    "make_objective",
    "make_optimizer",
    "register_loss_term",
]
