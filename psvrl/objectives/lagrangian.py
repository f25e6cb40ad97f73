"""Constraints as costs with budgets (a constrained MDP), learned with a Lagrange multiplier per cost.

A task's env writes a per-step cost vector under its own key (``("next", "cost")``, one entry
per named cost, never folded into the reward); cost ``i`` has a budget ``d_i`` per episode.
The constrained problem is ``max_pi J_r(pi)`` subject to ``J_c,i(pi) <= d_i``, with ``J`` the
expected episode sums, and its Lagrangian ``L(pi, lambda) = J_r - sum_i lambda_i (J_c,i - d_i)``
with ``lambda_i >= 0`` (Altman 1999; Achiam et al. 2017; the thesis's future work, §5.2.1).

:class:`LagrangeMultiplier` updates ``lambda`` once per batch from the batch's episode costs
by the PID rule of Stooke, Achiam and Abbeel (2020, "Responsive Safety in Reinforcement
Learning by PID Lagrangian Methods", Algorithm 2), with error ``e = J_c - d``::

    I      <- max(0, I + K_i e)                  (the integral, never negative)
    D      =  max(0, J_c - J_c,previous)         (only a rising cost pushes)
    lambda =  max(0, K_p e + I + K_d D)

``K_p = K_d = 0`` is the plain gradient-ascent rule on ``lambda`` (``lambda <- max(0, lambda +
K_i (J_c - d))``, learning rate ``K_i``), the reference answer of PPO-Lagrangian (OmniSafe).

:class:`ConstraintLoss` is a TorchRL :class:`~torchrl.objectives.LossModule` beside A2C's:
a cost critic with one value head per cost regressed on the costs' GAE targets (TorchRL's
``generalized_advantage_estimate`` on the cost key), and the policy-gradient term of
``sum_i lambda_i J_c,i``, ``loss_constraint = mean(sum_i lambda_i A_c,i log pi(a|s))`` with
the multipliers held fixed in the step (``A_c`` centred per cost, not scaled, so that
``lambda`` keeps its units of reward per unit of cost). Added to A2C's ``loss_objective``
(``-A_r log pi``), the actor descends ``-L``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule
from torchrl.objectives.value.functional import generalized_advantage_estimate

__all__ = ["ConstraintLoss", "LagrangeMultiplier"]


class LagrangeMultiplier(nn.Module):
    """One multiplier per cost, updated by the PID rule (module docstring); its state is buffers,
    so it travels in the state dict of whatever holds it (checkpoints, ``resume=``).

    Args:
        budgets: ``d_i``, each cost's budget per episode (>= 0).
        kp, ki, kd: the PID gains (>= 0; ``kp = kd = 0``: the plain gradient rule, rate ``ki``).
        initial: ``lambda_i`` before the first update (>= 0).
    """

    def __init__(
        self, budgets: Sequence[float], kp: float = 0.0, ki: float = 0.01, kd: float = 0.0, initial: float = 0.0
    ):
        super().__init__()
        budgets = [float(b) for b in budgets]
        if not budgets or any(not b >= 0 for b in budgets):
            raise ValueError(f"budgets={budgets!r}: one budget per cost, each >= 0")
        for name, value in (("kp", kp), ("ki", ki), ("kd", kd), ("initial", initial)):
            if not float(value) >= 0:
                raise ValueError(f"{name}={value!r} must be >= 0")
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.register_buffer("budget", torch.tensor(budgets, dtype=torch.float64))
        self.register_buffer("value", torch.full_like(self.budget, float(initial)))
        self.register_buffer("integral", torch.full_like(self.budget, float(initial)))
        self.register_buffer("previous", torch.full_like(self.budget, float("nan")))

    @torch.no_grad()
    def update(self, episode_costs: torch.Tensor) -> torch.Tensor:
        """One step of the rule from this batch's mean episode cost of each cost (shape ``[n]``); returns ``lambda``."""
        cost = torch.as_tensor(episode_costs, dtype=torch.float64).reshape(self.budget.shape)
        if not bool(torch.isfinite(cost).all()):
            raise ValueError(f"episode costs {cost.tolist()} must be finite")
        error = cost - self.budget
        self.integral.copy_((self.integral + self.ki * error).clamp_min(0.0))
        rise = torch.where(torch.isnan(self.previous), torch.zeros_like(cost), (cost - self.previous).clamp_min(0.0))
        self.value.copy_((self.kp * error + self.integral + self.kd * rise).clamp_min(0.0))
        self.previous.copy_(cost)
        return self.value.clone()


class ConstraintLoss(LossModule):
    """The constrained term: a cost critic and the multiplier-weighted cost policy gradient.

    Args:
        actor_network: the group's actor (a ``ProbabilisticActor``), shared with the A2C term.
        cost_critic: a ``TensorDictModule`` writing one value per cost (``[..., n]``) at ``cost_value``.
        multiplier: the costs' :class:`LagrangeMultiplier`.
        gamma, lmbda: the costs' GAE (the reward's, as a rule).
        critic_coeff: weight of ``loss_cost_critic``.

    ``estimate(batch)`` writes the cost advantages and value targets once per batch;
    ``forward(batch)`` returns ``loss_constraint``, ``loss_cost_critic`` and, for the logs,
    ``lambda`` (one per cost).
    """

    @dataclass
    class _AcceptedKeys:
        action: str | tuple = "action"
        cost: str | tuple = "cost"
        cost_value: str | tuple = "cost_value"
        cost_advantage: str | tuple = "cost_advantage"
        cost_value_target: str | tuple = "cost_value_target"
        done: str | tuple = "done"
        terminated: str | tuple = "terminated"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: nn.Module,
        cost_critic: nn.Module,
        multiplier: LagrangeMultiplier,
        *,
        gamma: float = 0.99,
        lmbda: float = 0.95,
        critic_coeff: float = 1.0,
    ) -> None:
        super().__init__()
        self._set_deprecated_ctor_keys()
        self.actor_network = actor_network  # shared with A2C's term: its parameters are not duplicated
        self.cost_critic = cost_critic
        self.multiplier = multiplier
        self.critic_coeff = float(critic_coeff)
        self.gamma, self.lmbda = float(gamma), float(lmbda)
        if not 0.0 < self.gamma <= 1.0 or not 0.0 <= self.lmbda <= 1.0:
            raise ValueError(f"gamma={gamma!r} must lie in (0, 1] and lmbda={lmbda!r} in [0, 1]")

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # the costs' GAE is computed in estimate() from the keys as they are

    def _cost_values(self, tensordict: TensorDictBase) -> torch.Tensor:
        inputs = tensordict.select(*self.cost_critic.in_keys, strict=False).copy()
        return self.cost_critic(inputs)[self.tensor_keys.cost_value]

    @torch.no_grad()
    def estimate(self, batch: TensorDictBase) -> None:
        """Write ``cost_advantage`` (centred per cost) and ``cost_value_target`` into ``batch``:
        TorchRL's GAE (``generalized_advantage_estimate``) per cost, over the batch's last dim
        (time), the done flags broadcast to every cost."""
        keys = self.tensor_keys
        cost = batch["next", keys.cost]
        value, next_value = self._cost_values(batch), self._cost_values(batch["next"])
        done = batch["next", keys.done].expand_as(cost)
        terminated = batch["next", keys.terminated].expand_as(cost)
        advantage, target = generalized_advantage_estimate(
            self.gamma, self.lmbda, value, next_value, cost, done, terminated, time_dim=batch.ndim - 1
        )
        batch.set(keys.cost_advantage, advantage - advantage.reshape(-1, advantage.shape[-1]).mean(0))
        batch.set(keys.cost_value_target, target)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        if keys.cost_advantage not in tensordict.keys(include_nested=True):
            self.estimate(tensordict)
        dist = self.actor_network.get_dist(tensordict.select(*self.actor_network.in_keys, strict=False))
        log_prob = dist.log_prob(tensordict[keys.action])
        advantage = tensordict[keys.cost_advantage]  # [..., n]
        lam = self.multiplier.value.to(advantage.dtype)
        weighted = (advantage * lam).sum(-1)
        loss_constraint = (weighted.reshape(log_prob.shape) * log_prob).mean()
        values = self._cost_values(tensordict)
        target = tensordict[keys.cost_value_target]
        loss_critic = self.critic_coeff * ((values - target) ** 2).mean()
        return TensorDict(
            {"loss_constraint": loss_constraint, "loss_cost_critic": loss_critic, "lambda": lam.detach().clone()},
            batch_size=[],
        )
