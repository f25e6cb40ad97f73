"""Loss terms and optimisers."""

from psvrl.objectives.a2c import LOSS_TERMS, Objective, make_a2c_loss, make_objective, make_optimizer, register_loss_term

__all__ = ["LOSS_TERMS", "Objective", "make_a2c_loss", "make_objective", "make_optimizer", "register_loss_term"]
