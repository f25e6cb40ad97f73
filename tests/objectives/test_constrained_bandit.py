"""The constrained A2C objective on a toy CMDP whose answer is known (psvrl.objectives.lagrangian).

A one-step episode: the action ``a`` in [-1, 1] earns reward ``a`` and costs ``c = (a + 1) / 2``
with a budget of 0.25 per step. The constrained optimum spends the budget exactly (E[c] = 0.25,
E[a] = -0.5), and the Lagrangian ``E[a] - lambda (E[c] - 0.25)`` is stationary in the policy only
at ``lambda* = dr/dc = 2`` (reward per unit of cost, the units the term keeps): below it the policy
gains by spending more, above it by spending less. The whole pipeline is under test: A2C's
normalised advantage, the cost critic's GAE, the cost advantage in the reward's units, the
multiplier's rule and the optimiser over both critics.
"""

from __future__ import annotations

import statistics

import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ValueOperator

from psvrl.config import AlgoConfig, ConstraintTermConfig, ModelConfig
from psvrl.modules import make_actor, make_state_value_critic
from psvrl.objectives import make_objective, make_optimizer
from psvrl.tasks import CostSpec

BUDGET = 0.25
LAMBDA_STAR = 2.0  # dr/da = 1, dc/da = 1/2


def _train(kp: float, ki: float, updates: int, n: int = 256) -> list[tuple[float, float]]:
    """(batch mean cost, lambda used in that update) of each of ``updates`` A2C updates."""
    torch.manual_seed(0)
    model = ModelConfig(actor_hidden=[16], critic_hidden=[16], init_std=0.3)
    actor = make_actor(model, 1, Bounded(-1.0, 1.0, (1,)))
    critic = make_state_value_critic(model, 1)
    cost_critic = ValueOperator(
        make_state_value_critic(model, 1).module, in_keys=["observation"], out_keys=["cost_value"]
    )
    algo = AlgoConfig(
        optimizer="adam", lr=3e-3, gamma=0.99, entropy_coeff=0.0, reward_scale=1.0,
        terms=["constraint"], constraint=ConstraintTermConfig(kp=kp, ki=ki),
    )  # fmt: skip
    costs = [(0, CostSpec("c", "u", BUDGET))]
    objective = make_objective(
        algo, actor, critic, extra_terms=("constraint",),
        term_kwargs={"constraint": {"costs": costs, "cost_critic": cost_critic, "horizon": 1.0}},
    )  # fmt: skip
    optimizer = make_optimizer(algo, objective.parameters())
    history = []
    obs = torch.zeros(n, 1, 1)
    done = torch.ones(n, 1, 1, dtype=torch.bool)
    for _ in range(updates):
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            step = actor(TensorDict({"observation": obs}, [n, 1]))
        action = step["action"]
        batch = TensorDict(
            {
                "observation": obs, "action": action, "action_log_prob": step["action_log_prob"],
                "next": {"observation": obs.clone(), "reward": action.clone(), "cost": (action + 1) / 2,
                         "done": done, "terminated": done.clone()},
            },
            [n, 1],
        )  # fmt: skip
        objective.estimate(batch)
        losses = objective(batch)
        optimizer.zero_grad()
        objective.total(losses).backward()
        for params in objective.parameter_groups().values():
            torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        history.append((float(losses["episode_cost"][0]), float(losses["lambda"][0])))
    return history


def test_the_plain_rule_rises_while_over_budget_and_falls_back_under_it():
    """kp = kd = 0: lambda moves by ki (cost - budget) each update, up while the policy spends
    more than the budget, down once it spends less, and the policy follows it across lambda*."""
    history = _train(kp=0.0, ki=0.5, updates=200)
    lam = [0.0] + [h[1] for h in history]
    for (cost, _), before, after in zip(history, lam, lam[1:], strict=False):
        if after > 0 and before > 0:
            assert (after - before) * (cost - BUDGET) > 0 or abs(cost - BUDGET) < 1e-6  # sign of the excess
    assert max(lam) > LAMBDA_STAR  # it rose past lambda* while over budget ...
    peak = lam.index(max(lam))
    assert min(c for c, _ in history[peak:]) < BUDGET  # ... the policy came under the budget ...
    assert min(lam[peak:]) < 0.5 * max(lam)  # ... and lambda fell back


def test_the_pid_rule_settles_at_the_known_multiplier_and_spends_the_budget():
    """The PID rule (kp = 2, ki = 0.1, the gains docs/design.md reports for this CMDP) settles where
    the plain rule oscillates: over the last 150 of 400 updates lambda's mean is lambda* = 2 and the
    mean cost the budget. Tolerances: 10 % of lambda* and 0.04 of cost (the plain rule's mean cost
    there is 0.14, its lambda's spread 2.7; measured with the PID: 1.98 and 0.24, spread 0.07)."""
    history = _train(kp=2.0, ki=0.1, updates=400)[-150:]
    lam = [h[1] for h in history]
    cost = [h[0] for h in history]
    assert abs(statistics.mean(lam) - LAMBDA_STAR) < 0.2, statistics.mean(lam)
    assert abs(statistics.mean(cost) - BUDGET) < 0.04, statistics.mean(cost)
    assert statistics.pstdev(lam) < 0.5
