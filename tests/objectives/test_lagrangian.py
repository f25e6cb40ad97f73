"""The constrained term: the Lagrange multiplier's PID rule and the cost critic's loss (psvrl.objectives.lagrangian)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded

from psvrl.config import ModelConfig
from psvrl.modules import make_actor
from psvrl.objectives.lagrangian import ConstraintLoss, LagrangeMultiplier


def test_the_plain_rule_rises_while_over_budget_and_falls_back_under_it():
    """``kp = kd = 0``: lambda <- max(0, lambda + ki (J_c - d)), so with d = 1 and ki = 0.5 a cost
    of 3 adds 1 per update, a cost of 0 takes 0.5 away, and lambda stops at 0."""
    multiplier = LagrangeMultiplier([1.0], ki=0.5)
    over = [float(multiplier.update(torch.tensor([3.0]))[0]) for _ in range(3)]
    assert over == [1.0, 2.0, 3.0]
    under = [float(multiplier.update(torch.tensor([0.0]))[0]) for _ in range(8)]
    assert under == [2.5, 2.0, 1.5, 1.0, 0.5, 0.0, 0.0, 0.0]  # never below 0


def test_the_pid_rule_reacts_at_once_and_only_to_a_rising_cost():
    """Stooke et al. (2020), Algorithm 2: the proportional term acts on the first update, the
    derivative term only while the cost rises, each cost has its own multiplier."""
    multiplier = LagrangeMultiplier([1.0, 10.0], kp=1.0, ki=0.0, kd=2.0)
    assert multiplier.update(torch.tensor([2.0, 5.0])).tolist() == [1.0, 0.0]  # e = 1 | e = -5: clamped at 0
    assert multiplier.update(torch.tensor([3.0, 5.0])).tolist() == [2.0 + 2.0, 0.0]  # e = 2, rise 1 x kd 2
    assert multiplier.update(torch.tensor([2.5, 12.0])).tolist() == [1.5, 2.0 + 2 * 7.0]  # falling: no D


def test_the_multiplier_state_round_trips_through_a_state_dict():
    first = LagrangeMultiplier([0.5], kp=0.1, ki=0.2, kd=0.3)
    for cost in (1.0, 2.0, 0.7):
        first.update(torch.tensor([cost]))
    second = LagrangeMultiplier([0.5], kp=0.1, ki=0.2, kd=0.3)
    second.load_state_dict(first.state_dict())
    assert torch.equal(first.update(torch.tensor([0.9])), second.update(torch.tensor([0.9])))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"budgets": []}, "one budget per cost"),
        ({"budgets": [-1.0]}, "each >= 0"),
        ({"budgets": [1.0], "ki": -0.1}, "ki=-0.1 must be >= 0"),
    ],
)
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LagrangeMultiplier(**kwargs)


def test_a_non_finite_cost_is_refused():
    with pytest.raises(ValueError, match="must be finite"):
        LagrangeMultiplier([1.0]).update(torch.tensor([float("nan")]))


def _term(lam: float, n_costs: int = 1):
    torch.manual_seed(0)
    actor = make_actor(ModelConfig(actor_hidden=[8], init_std=0.3), 3, Bounded(-1.0, 1.0, (1,)))
    critic = TensorDictModule(nn.Linear(3, n_costs), in_keys=["observation"], out_keys=["cost_value"])
    multiplier = LagrangeMultiplier([0.0] * n_costs, initial=lam)
    return actor, ConstraintLoss(actor, critic, multiplier, gamma=0.9, lmbda=0.8)


def _batch(actor, n: int = 64, steps: int = 5) -> TensorDict:
    """``n`` envs x ``steps`` steps; the cost is the action's positive part (a costly action: a > 0)."""
    obs = torch.randn(n, steps, 3)
    with torch.no_grad():
        action = actor(TensorDict({"observation": obs}, [n, steps]))["action"]
    done = torch.zeros(n, steps, 1, dtype=torch.bool)
    done[:, -1] = True
    return TensorDict(
        {
            "observation": obs,
            "action": action,
            "next": {
                "observation": torch.randn(n, steps, 3),
                "cost": action.clamp_min(0.0),
                "done": done,
                "terminated": done.clone(),
            },
        },
        [n, steps],
    )


def test_the_constraint_term_pushes_the_policy_away_from_costly_actions():
    """With lambda > 0 a gradient step on loss_constraint lowers the likelihood of the actions
    whose cost advantage is positive; with lambda = 0 the term is zero and moves nothing."""
    actor, term = _term(lam=1.0)
    batch = _batch(actor)
    term.estimate(batch)
    costly = batch["cost_advantage"][..., 0] > 0
    before = actor.get_dist(batch.select("observation")).log_prob(batch["action"]).detach()
    optimiser = torch.optim.SGD(actor.parameters(), lr=0.05)
    out = term(batch)
    assert set(out.keys()) == {"loss_constraint", "loss_cost_critic", "lambda", "episode_cost", "budget"}
    assert float(out["lambda"][0]) == 1.0
    optimiser.zero_grad()
    out["loss_constraint"].backward()
    optimiser.step()
    after = actor.get_dist(batch.select("observation")).log_prob(batch["action"]).detach()
    change = after - before
    assert float(change[costly].mean()) < 0 < float(change[~costly].mean())
    zero_actor, zero = _term(lam=0.0)
    assert float(zero(_batch(zero_actor))["loss_constraint"]) == 0.0


def test_the_cost_critic_regresses_the_costs_gae_targets_one_head_per_cost():
    actor, term = _term(lam=0.5, n_costs=2)
    batch = _batch(actor)
    batch["next", "cost"] = torch.cat([batch["next", "cost"], 2.0 * batch["next", "cost"]], -1)
    term.estimate(batch)
    assert batch["cost_value_target"].shape == (64, 5, 2) and batch["cost_advantage"].shape == (64, 5, 2)
    torch.testing.assert_close(batch["cost_advantage"].reshape(-1, 2).mean(0), torch.zeros(2), atol=1e-5, rtol=0)
    values = term.cost_critic(batch.select("observation").copy())["cost_value"]
    first = float(term(batch)["loss_cost_critic"])
    assert first == pytest.approx(float(((values - batch["cost_value_target"]) ** 2).mean()), rel=1e-6)
    optimiser = torch.optim.Adam(term.cost_critic.parameters(), lr=0.05)
    for _ in range(200):
        optimiser.zero_grad()
        term(batch)["loss_cost_critic"].backward()
        optimiser.step()
    assert float(term(batch)["loss_cost_critic"]) < 0.75 * first  # a linear critic: as far as it fits
