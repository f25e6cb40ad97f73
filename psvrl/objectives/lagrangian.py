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
(``-A_r log pi``), the actor descends ``-L``. Where A2C's advantage is normalised (divided by
its batch std ``sigma_r``) or its rewards scaled (``algo.reward_scale``), the cost advantage is
multiplied by the same ``reward_scale / sigma_r`` (:meth:`psvrl.objectives.Objective.estimate`),
so that ``lambda`` stays in units of the task's own reward per unit of cost.

In training (``algo.terms=[constraint]``, :func:`make_constraint_loss`) the multiplier's
``J_c`` is the batch's mean cost per step times the task's evaluation episode (``horizon``
steps): the cost an evaluation episode would spend at the batch's rate, the quantity whose
budget ``psvrl.evaluate`` reports.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule
from torchrl.objectives.value.functional import generalized_advantage_estimate

from psvrl.config import cfg_value
from psvrl.objectives.a2c import apply_keys, register_loss_term

__all__ = ["ConstraintLoss", "LagrangeMultiplier", "make_constraint_loss"]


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
        cost_index: the entries of the env's cost vector that this term keeps (None: all).
        horizon: steps of the episode whose cost the multiplier compares with its budget
            (:meth:`update_multiplier`).
        names: the kept costs' names (the logs' ``lambda/<name>`` columns).

    ``update_multiplier(batch)`` takes one step of the multipliers' rule from the batch's
    costs and ``estimate(batch)`` writes the cost advantages and value targets, once per batch;
    ``forward(batch)`` returns ``loss_constraint``, ``loss_cost_critic`` and, for the logs,
    ``lambda`` and ``episode_cost`` (one per cost).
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
        cost_index: Sequence[int] | None = None,
        horizon: float = 1.0,
        names: Sequence[str] | None = None,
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
        n = multiplier.budget.numel()
        self.cost_index = None if cost_index is None else [int(i) for i in cost_index]
        if self.cost_index is not None and len(self.cost_index) != n:
            raise ValueError(f"cost_index={self.cost_index} keeps {len(self.cost_index)} costs; the multiplier has {n}")
        if not float(horizon) > 0:
            raise ValueError(f"horizon={horizon!r} must be > 0 (steps of an episode)")
        self.horizon = float(horizon)
        self.names = [str(x) for x in names] if names is not None else [str(i) for i in range(n)]
        self.register_buffer("episode_cost", torch.full((n,), float("nan"), dtype=torch.float64))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # the costs' GAE is computed in estimate() from the keys as they are

    def _cost_values(self, tensordict: TensorDictBase) -> torch.Tensor:
        inputs = tensordict.select(*self.cost_critic.in_keys, strict=False).copy()
        return self.cost_critic(inputs)[self.tensor_keys.cost_value]

    def _costs(self, tensordict: TensorDictBase) -> torch.Tensor:
        cost = tensordict["next", self.tensor_keys.cost]
        return cost if self.cost_index is None else cost[..., self.cost_index]

    @torch.no_grad()
    def update_multiplier(self, batch: TensorDictBase) -> torch.Tensor:
        """One step of the multipliers' rule from ``batch``: ``J_c`` is the batch's mean cost per
        step times ``horizon``; returns it (also kept as ``episode_cost`` for the logs)."""
        cost = self._costs(batch)
        per_episode = cost.reshape(-1, cost.shape[-1]).double().mean(0) * self.horizon
        self.multiplier.update(per_episode)
        self.episode_cost.copy_(per_episode)
        return per_episode

    @torch.no_grad()
    def estimate(self, batch: TensorDictBase, advantage_scale: float = 1.0, weight: torch.Tensor | None = None) -> None:
        """Write ``cost_advantage`` (centred per cost, times ``advantage_scale`` and the frames'
        ``weight`` where given) and ``cost_value_target`` into ``batch``: TorchRL's GAE
        (``generalized_advantage_estimate``) per cost, over the batch's last dim (time), the
        done flags broadcast to every cost."""
        keys = self.tensor_keys
        cost = self._costs(batch)
        value, next_value = self._cost_values(batch), self._cost_values(batch["next"])
        done = batch["next", keys.done].expand_as(cost)
        terminated = batch["next", keys.terminated].expand_as(cost)
        advantage, target = generalized_advantage_estimate(
            self.gamma, self.lmbda, value, next_value, cost, done, terminated, time_dim=batch.ndim - 1
        )
        advantage = (advantage - advantage.reshape(-1, advantage.shape[-1]).mean(0)) * float(advantage_scale)
        if weight is not None:
            advantage = advantage * weight.reshape(*advantage.shape[:-1], 1).to(advantage.dtype)
        batch.set(keys.cost_advantage, advantage)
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
            {
                "loss_constraint": loss_constraint,
                "loss_cost_critic": loss_critic,
                "lambda": self.multiplier.value.clone(),
                "episode_cost": self.episode_cost.clone(),
                "budget": self.multiplier.budget.clone(),
            },
            batch_size=[],
        )


def make_constraint_loss(
    algo: Any,
    actor: nn.Module,
    critic: nn.Module,
    keys: dict | None = None,
    *,
    costs: Sequence[tuple[int, Any]] = (),
    cost_critic: nn.Module | None = None,
    horizon: float = 1.0,
    step_hours: float = 1.0,
) -> ConstraintLoss:
    """The ``constraint`` term of ``algo.terms`` from ``algo.constraint`` (``keys``: its ``set_keys``).

    ``costs``: ``(index in the env's cost vector, CostSpec)`` of each cost kept; ``cost_critic``
    writes one value per kept cost; ``horizon``: the task's evaluation episode in steps. Each
    budget per episode is ``algo.constraint.budgets[name]`` or the task's ``budget_rate x horizon x
    step_hours`` (the task's ``cost_step_hours``: a budget rate is per hour).
    """
    if not costs or cost_critic is None:
        raise ValueError(
            "algo.terms=[constraint] needs a task that declares costs (TaskSpec.costs) and a cost critic; "
            "this agent group has none to keep"
        )
    conf = cfg_value(algo, "constraint", {})
    names = [spec.name for _, spec in costs]
    given = dict(cfg_value(conf, "budgets", {}) or {})
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise ValueError(f"algo.constraint.budgets names {unknown}; the costs this group keeps: {names}")
    budgets = []
    for name, (_, spec) in zip(names, costs, strict=True):
        value = given.get(name, float(spec.budget_rate) * float(horizon) * float(step_hours))
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not float(value) >= 0:
            raise ValueError(f"algo.constraint.budgets.{name}={value!r} must be a number >= 0 (per evaluation episode)")
        budgets.append(float(value))
    gains = {k: float(cfg_value(conf, k, d)) for k, d in (("kp", 2.0), ("ki", 0.1), ("kd", 0.0), ("initial", 0.0))}
    for name, value in gains.items():
        if not value >= 0:
            raise ValueError(f"algo.constraint.{name}={value!r} must be >= 0")
    multiplier = LagrangeMultiplier(budgets, **gains)
    gamma = float(cfg_value(algo, "gamma"))
    lmbda = float(cfg_value(algo, "gae_lambda", 0.95)) if cfg_value(algo, "estimator", "gae") != "td0" else 0.0
    coeff = float(cfg_value(conf, "critic_coeff", 0.5))
    if not coeff >= 0:
        raise ValueError(f"algo.constraint.critic_coeff={coeff!r} must be >= 0")
    term = ConstraintLoss(
        actor,
        cost_critic,
        multiplier,
        gamma=gamma,
        lmbda=lmbda,
        critic_coeff=coeff,
        cost_index=[i for i, _ in costs],
        horizon=horizon,
        names=names,
    )
    return apply_keys(term, keys)


register_loss_term("constraint", make_constraint_loss)
