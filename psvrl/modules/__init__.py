"""Policy and value networks."""

from psvrl.modules.models import (
    ACTIVATIONS,
    deterministic_module,
    make_action_value_critic,
    make_actor,
    make_state_value_critic,
)

__all__ = ["ACTIVATIONS", "deterministic_module", "make_action_value_critic", "make_actor", "make_state_value_critic"]
