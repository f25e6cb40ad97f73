"""Behavioural cloning of an expert controller: a warm start for the actor.

The thesis's chapter 4 coerces its interface agent with an expert PI; here the same idea
gives the quadruple-tank actor a start near the tuned PI before A2C takes over. The expert
is rolled out on random training schedules (never the evaluation ones) and the actor's
deterministic move is regressed onto the expert's move (mean squared error in volts).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["collect_expert", "pretrain_actor"]


@torch.no_grad()
def collect_expert(make_env: Callable[..., object], expert: str, num_envs: int, steps: int, seed: int) -> TensorDictBase:
    """Roll the expert out on ``num_envs`` random schedules for ``steps`` steps each."""
    from psvrl.policies import make_policy

    env = make_env(num_envs=num_envs, seed=seed, setpoints="random")
    env, policy, _ = make_policy(expert, {}, env)
    rollout = env.rollout(steps, policy, break_when_any_done=False)
    return rollout.select("observation", "action", ("plant", "v")).reshape(-1)


def pretrain_actor(
    actor: nn.Module, data: TensorDictBase, *, epochs: int = 20, batch_size: int = 4096, lr: float = 1e-3, seed: int = 0
) -> float:
    """Fit the actor's deterministic action to ``data["action"]``; returns the final MSE (V^2)."""
    gen = torch.Generator().manual_seed(seed)
    params = [p for p in actor.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    loss = torch.tensor(float("nan"))
    for _ in range(epochs):
        for idx in torch.randperm(data.numel(), generator=gen).split(batch_size):
            batch = data[idx].clone()
            target = batch["action"]
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                predicted = actor(batch.exclude("action"))["action"]
            loss = ((predicted - target) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    return float(loss.detach())
