"""The A2C objective and its extension point for further loss terms."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule

from psvrl.config import AlgoConfig, ModelConfig
from psvrl.envs.qt_factory import make_qt_env
from psvrl.modules import make_actor, make_state_value_critic
from psvrl.objectives import LOSS_TERMS, make_objective, make_optimizer, register_loss_term
from psvrl.tasks.qt_servo_schema import QTTaskConfig


@pytest.fixture()
def setup():
    torch.manual_seed(0)
    # the 8-input layout (eq 3.12 + v); the critic reads the actor's observation
    env = make_qt_env(
        QTTaskConfig(episode_steps=50, observation="voltages", critic_observation="actor"), num_envs=4, seed=0
    )
    actor = make_actor(ModelConfig(), 8, env.action_spec_unbatched)
    critic = make_state_value_critic(ModelConfig(), 8)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        batch = env.rollout(20, actor, break_when_any_done=False)
    return env, actor, critic, batch


def test_a2c_returns_separate_terms(setup) -> None:
    _, actor, critic, batch = setup
    objective = make_objective(AlgoConfig(), actor, critic)
    objective.estimate(batch)
    assert {"advantage", "value_target"} <= set(batch.keys())
    assert abs(float(batch["advantage"].mean())) < 1e-5  # normalised
    losses = objective(batch.reshape(-1))
    assert {"loss_objective", "loss_critic", "loss_entropy"} <= set(losses.keys())
    total = objective.total(losses)
    expected = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
    torch.testing.assert_close(total, expected)
    assert objective.total(losses, critic_only=True) is losses["loss_critic"]


def test_reward_scale_scales_targets(setup) -> None:
    _, actor, critic, batch = setup
    raw = batch["next", "reward"].clone()
    objective = make_objective(AlgoConfig(reward_scale=0.1), actor, critic)
    objective.estimate(batch)
    torch.testing.assert_close(batch["next", "reward"], raw * 0.1)


def test_a2c_step_moves_both_networks(setup) -> None:
    _, actor, critic, batch = setup
    objective = make_objective(AlgoConfig(), actor, critic)
    opt = make_optimizer(AlgoConfig(optimizer="adam", lr=1e-2), objective.parameters())
    before_a = [p.clone() for p in actor.parameters()]
    before_c = [p.clone() for p in critic.parameters()]
    objective.estimate(batch)
    objective.total(objective(batch.reshape(-1))).backward()
    opt.step()
    assert any(not torch.equal(a, b) for a, b in zip(before_a, actor.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(before_c, critic.parameters()))
    groups = objective.parameter_groups()
    assert len(groups["actor"]) == len(list(actor.parameters()))
    assert len(groups["critic"]) == len(list(critic.parameters()))


class ActionL2(LossModule):
    """A real extra term: penalises large mean voltage moves (keys of its own)."""

    def __init__(self, actor) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, tensordict):
        td = self.actor(tensordict.select("observation").clone())
        return TensorDict({"loss_action_l2": (td["loc"] ** 2).mean()}, batch_size=[])


def test_extra_loss_terms_are_added_not_edited(setup) -> None:
    _, actor, critic, batch = setup
    name = "action_l2_test"
    if name not in LOSS_TERMS:
        register_loss_term(name, lambda algo, a, c, keys=None: ActionL2(a))
    objective = make_objective(AlgoConfig(), actor, critic, extra_terms=(name,))
    objective.estimate(batch)
    losses = objective(batch.reshape(-1))
    assert "loss_action_l2" in losses.keys()
    total = objective.total(losses)
    torch.testing.assert_close(
        total, losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"] + losses["loss_action_l2"]
    )
    with pytest.raises(KeyError, match="already registered"):
        register_loss_term(name, lambda algo, a, c, keys=None: ActionL2(a))
    with pytest.raises(ValueError, match="not registered"):
        make_objective(AlgoConfig(), actor, critic, extra_terms=("nope",))


def _perturbed(actor, scale: float = 0.02) -> None:
    with torch.no_grad():
        for param in actor.parameters():
            param.add_(scale * torch.randn_like(param))


def test_fresh_frames_are_untouched_by_the_stale_correction(setup) -> None:
    _, actor, critic, batch = setup
    plain = batch.clone()
    make_objective(AlgoConfig(stale_correction="none"), actor, critic).estimate(plain)
    tagged = batch.clone()
    tagged.set("policy_version", torch.full(batch.batch_size, 3, dtype=torch.long))
    stats = make_objective(AlgoConfig(stale_correction="truncated_is"), actor, critic).estimate(
        tagged, policy_version=3
    )
    assert torch.equal(tagged["advantage"], plain["advantage"])  # bit for bit
    assert stats == {"staleness": 0.0, "stale_frac": 0.0}


def test_stale_frames_get_the_truncated_importance_weight(setup) -> None:
    _, actor, critic, batch = setup
    version = torch.zeros(batch.batch_size, dtype=torch.long)
    version[:, 10:] = 2  # the second half of each copy's rollout is from the current weights
    batch.set("policy_version", version)
    _perturbed(actor)  # the learner moved on after the first half was sampled
    plain = batch.clone()
    make_objective(AlgoConfig(stale_correction="none"), actor, critic).estimate(plain)
    objective = make_objective(AlgoConfig(stale_correction="truncated_is"), actor, critic)
    corrected = batch.clone()
    stats = objective.estimate(corrected, policy_version=2)
    with torch.no_grad():
        dist = actor.get_dist(batch.select("observation"))
        ratio = (dist.log_prob(batch["action"]) - batch["action_log_prob"]).exp()
    rho = torch.where(version < 2, ratio.clamp(max=1.0), torch.ones_like(ratio))
    torch.testing.assert_close(corrected["advantage"], plain["advantage"] * rho.unsqueeze(-1))
    assert torch.equal(corrected["advantage"][:, 10:], plain["advantage"][:, 10:])
    assert stats["stale_frac"] == 0.5 and stats["staleness"] == 1.0
    assert 0 < stats["is_weight"] < 1  # the perturbation makes some stale actions less likely
    torch.testing.assert_close(torch.tensor(stats["is_weight"]), rho[:, :10].mean(), rtol=1e-5, atol=1e-6)
    # without the correction the staleness is still measured
    assert (
        make_objective(AlgoConfig(stale_correction="none"), actor, critic).estimate(batch.clone(), policy_version=2)[
            "stale_frac"
        ]
        == 0.5
    )


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("stale_correction", "vtrace", "stale_correction='vtrace'"),
        ("is_rho_max", 0.0, "is_rho_max"),
        ("optimizer", "sgd2", "optimizer"),
        ("estimator", "mc", "estimator"),
        ("gamma", 1.5, "gamma"),
        ("lr", -1.0, "lr"),
    ],
)
def test_bad_algo_config(setup, field: str, value, match: str) -> None:
    _, actor, critic, _ = setup
    algo = AlgoConfig(**{field: value})
    with pytest.raises(ValueError, match=match):
        objective = make_objective(algo, actor, critic)
        make_optimizer(algo, objective.parameters())
