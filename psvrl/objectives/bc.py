"""Behavioural cloning of an expert: the ``loss_bc`` term, and the actor's warm start by it.

``loss_bc = w(frames) * (-log pi(a_expert | s))``: the negative log-likelihood of the
expert's action (read at ``("expert", "action")`` by default) under the policy's
distribution, or with ``loss="mse"`` the mean squared error of the actor's deterministic
action to it. The weight ``w`` is constant or decays linearly to 0 over ``decay_frames``
frames: the coerced learning of the thesis's chapter 4 (§4.3.5) pulls the agent toward its
expert during a first phase and lets it go after. The term is registered as ``"bc"`` in
:data:`psvrl.objectives.LOSS_TERMS` and added to a run's objective by ``algo.terms=[bc]``
(``algo.bc.*``), beside A2C; the batch must carry the expert's action.

The quadruple-tank warm start (``algo.bc_expert=pi|mpc``) is the same module minimised
alone before A2C: the expert is rolled out on random training schedules (never the
evaluation ones) and :func:`pretrain_actor` fits the actor's deterministic move to the
expert's (the ``mse`` form, in volts squared).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule

from psvrl.config import cfg_value
from psvrl.objectives.a2c import ScheduledWeight, apply_keys, register_loss_term

__all__ = ["BC_LOSSES", "BC_SCHEDULES", "BehaviourCloningLoss", "expert_key", "make_bc_loss", "pretrain_actor"]

BC_LOSSES = ("nll", "mse")
BC_SCHEDULES = ("constant", "linear")
# an expert action exactly at a TanhNormal's bound has an infinite log-likelihood: move it
# this fraction of the range inside
_BOUND_MARGIN = 1e-4


class BehaviourCloningLoss(ScheduledWeight, LossModule):
    """``loss_bc``: the weighted negative log-likelihood (or MSE) of an expert's action.

    Args:
        actor: the probabilistic actor (shared with the A2C term: same parameters).
        weight: the weight at frame 0.
        schedule: ``"constant"`` or ``"linear"`` (to 0 at ``decay_frames``, then 0).
        decay_frames: frames over which a linear weight falls to 0.
        loss: ``"nll"`` (under ``actor.get_dist``) or ``"mse"`` (deterministic action).

    Returns ``loss_bc`` and ``bc_weight`` (the weight used, not a loss). Keys (``set_keys``):
    ``action`` (where the actor writes its action), ``expert_action``.
    """

    @dataclass
    class _AcceptedKeys:
        action: NestedKey = "action"
        expert_action: NestedKey = ("expert", "action")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_bc", "bc_weight"]

    def __init__(
        self,
        actor: nn.Module,
        *,
        weight: float = 1.0,
        schedule: str = "constant",
        decay_frames: int = 0,
        loss: str = "nll",
    ) -> None:
        super().__init__()
        if loss not in BC_LOSSES:
            raise ValueError(f"algo.bc.loss={loss!r}; allowed: {list(BC_LOSSES)}")
        if schedule not in BC_SCHEDULES:
            raise ValueError(f"algo.bc.schedule={schedule!r}; allowed: {list(BC_SCHEDULES)}")
        if not weight >= 0:
            raise ValueError(f"algo.bc.weight={weight!r} must be >= 0")
        if schedule == "linear" and not int(decay_frames) > 0:
            raise ValueError(
                f"algo.bc.schedule=linear needs algo.bc.decay_frames > 0, got {decay_frames!r} (algo=coerced "
                "computes it from task.coerce.hours x the env copies: a task with coerced learning and hours > 0)"
            )
        self.actor = actor  # the A2C term's actor: its parameters are the same objects
        self.weight, self.schedule, self.decay_frames, self.loss = float(weight), schedule, int(decay_frames), loss
        self.frames = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        key = self.tensor_keys.expert_action
        expert = tensordict.get(key, None)
        if expert is None:
            raise KeyError(
                f"loss_bc: the batch has no expert action at {key!r} (algo.bc.expert_key); an expert module "
                "must write it beside the agent's action"
            )
        inputs = tensordict.select(*self.actor.in_keys)
        if self.loss == "mse":
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                predicted = self.actor(inputs)[self.tensor_keys.action]
            value = ((predicted - expert) ** 2).mean()
        else:
            dist = self.actor.get_dist(inputs)
            low, high = getattr(dist, "low", None), getattr(dist, "high", None)
            if low is not None and high is not None:
                margin = _BOUND_MARGIN * (high - low)
                expert = expert.clamp(low + margin, high - margin)
            value = -dist.log_prob(expert).mean()
        weight = self.current_weight()
        return TensorDict({"loss_bc": weight * value, "bc_weight": torch.tensor(weight)}, batch_size=[])


def expert_key(algo: Any) -> tuple[str, ...]:
    """``algo.bc.expert_key`` ("expert.action") as the key's parts."""
    text = str(cfg_value(cfg_value(algo, "bc", {}), "expert_key", "expert.action"))
    parts = tuple(text.split("."))
    if not all(parts):
        raise ValueError(f"algo.bc.expert_key={text!r}: give a key such as 'expert.action' (parts joined by dots)")
    return parts


def make_bc_loss(algo: Any, actor: nn.Module, critic: nn.Module, keys: dict | None = None) -> BehaviourCloningLoss:
    """The ``bc`` term of ``algo.terms`` from ``algo.bc`` (``keys``: its ``set_keys``, e.g. a group's)."""
    bc = cfg_value(algo, "bc", {})
    term = BehaviourCloningLoss(actor, **ScheduledWeight.settings(bc), loss=str(cfg_value(bc, "loss", "nll")))
    parts = expert_key(algo)
    term.set_keys(expert_action=parts[0] if len(parts) == 1 else parts)
    return apply_keys(term, keys)


register_loss_term("bc", make_bc_loss)


def pretrain_actor(
    actor: nn.Module,
    data: TensorDictBase,
    *,
    epochs: int = 20,
    batch_size: int = 4096,
    lr: float = 1e-3,
    seed: int = 0,
    loss: str = "mse",
) -> float:
    """Minimise :class:`BehaviourCloningLoss` (weight 1, the expert's action at ``data["action"]``)
    alone over ``data``; returns the last minibatch's ``loss_bc`` (V^2 for ``mse``)."""
    term = BehaviourCloningLoss(actor, loss=loss)
    term.set_keys(expert_action="action")
    gen = torch.Generator().manual_seed(seed)
    params = [p for p in actor.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    value = torch.tensor(float("nan"))
    for _ in range(epochs):
        for idx in torch.randperm(data.numel(), generator=gen).split(batch_size):
            value = term(data[idx].clone())["loss_bc"]
            opt.zero_grad(set_to_none=True)
            value.backward()
            opt.step()
    return float(value.detach())
