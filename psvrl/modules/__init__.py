"""Policy and value networks."""

from psvrl.modules.models import ACTIVATIONS, make_action_value_critic, make_actor, make_state_value_critic

__all__ = ["ACTIVATIONS", "make_action_value_critic", "make_actor", "make_state_value_critic"]
