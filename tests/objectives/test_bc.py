"""Behavioural cloning: the loss_bc term, and the warm start of algo.bc_expert=pi by it."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from psvrl.config import AlgoConfig, BCTermConfig, ModelConfig
from psvrl.envs.qt_factory import make_qt_env
from psvrl.modules import make_actor, make_state_value_critic
from psvrl.objectives import make_objective
from psvrl.objectives.bc import BehaviourCloningLoss, make_bc_loss, pretrain_actor
from psvrl.policies import collect_expert
from psvrl.tasks.qt_servo_schema import QTTaskConfig

TASK = QTTaskConfig(observation="voltages_integral", episode_steps=300)


def test_cloning_brings_the_actor_to_the_expert() -> None:
    torch.manual_seed(0)
    make_env = functools.partial(make_qt_env, TASK)
    data = collect_expert(make_env, "pi", num_envs=8, steps=300, seed=5)
    assert data.numel() == 8 * 300 and {"observation", "action"} <= set(data.keys())
    env = make_env(num_envs=1)
    actor = make_actor(
        ModelConfig(actor_activation="tanh", head="target"), 12, env.action_spec_unbatched,
        actuator_key=("plant", "v"), actuator_spec=env.observation_spec_unbatched["plant", "v"],
    )  # fmt: skip
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        before = float(((actor(data.exclude("action").clone())["action"] - data["action"]) ** 2).mean())
    after = pretrain_actor(actor, data, epochs=10, batch_size=512)
    assert after < 0.2 * before, (before, after)


def test_warm_start_is_the_loss_bc_mse_and_matches_the_code_before() -> None:
    """The warm start minimises BehaviourCloningLoss(loss="mse"); on this setup the code from
    before loss terms (its own MSE loop) ended at the two numbers below (same seeds).

    They were stored on one machine; float32 round-off differs between CPUs in the last bits,
    and the 12 Adam steps carry it along: another x86-64 CPU (AMD EPYC) ended 5e-7 (relative)
    from them. A relative 1e-4 is 200 times that, while another loss, batch order or seed
    moves the final loss by percent."""
    torch.manual_seed(0)
    make_env = functools.partial(make_qt_env, QTTaskConfig(observation="voltages_integral", episode_steps=60))
    data = collect_expert(make_env, "pi", num_envs=2, steps=60, seed=5)
    env = make_env(num_envs=1)
    actor = make_actor(
        ModelConfig(actor_activation="tanh", head="target"), 12, env.action_spec_unbatched,
        actuator_key=("plant", "v"), actuator_spec=env.observation_spec_unbatched["plant", "v"],
    )  # fmt: skip
    assert pretrain_actor(actor, data, epochs=3, batch_size=32, seed=2) == pytest.approx(0.08786537498235703, rel=1e-4)
    assert float(sum(p.sum() for p in actor.parameters())) == pytest.approx(2.1560211181640625, rel=1e-4)


def _actor_and_batch(distribution: str = "tanh_normal", n: int = 64):
    torch.manual_seed(3)
    spec = Bounded(-0.5, 0.5, (2,))
    actor = make_actor(ModelConfig(actor_hidden=[8], distribution=distribution), 3, spec)
    batch = TensorDict({"observation": torch.randn(n, 3), "expert": {"action": 0.4 * torch.rand(n, 2) - 0.2}}, [n])
    return actor, batch


@pytest.mark.parametrize("distribution", ["tanh_normal", "normal"])
def test_loss_bc_is_the_weighted_nll_of_the_expert_action(distribution: str) -> None:
    actor, batch = _actor_and_batch(distribution)
    term = BehaviourCloningLoss(actor, weight=0.3)
    out = term(batch)
    nll = -actor.get_dist(batch.select("observation")).log_prob(batch["expert", "action"]).mean()
    torch.testing.assert_close(out["loss_bc"], 0.3 * nll)
    assert float(out["bc_weight"]) == pytest.approx(0.3)
    out["loss_bc"].backward()  # the gradient reaches the actor's own parameters
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())


def test_expert_action_at_the_bound_has_a_finite_nll() -> None:
    actor, batch = _actor_and_batch()
    batch["expert", "action"][:] = 0.5  # exactly the TanhNormal's upper bound
    assert torch.isfinite(BehaviourCloningLoss(actor)(batch)["loss_bc"])


def test_linear_weight_decays_to_zero_and_stays() -> None:
    actor, batch = _actor_and_batch()
    term = BehaviourCloningLoss(actor, weight=2.0, schedule="linear", decay_frames=1000)
    weights = []
    for frames in (0, 250, 1000, 5000):
        term.set_progress(frames)
        weights.append(float(term(batch)["bc_weight"]))
    assert weights == [2.0, 1.5, 0.0, 0.0]
    assert float(term(batch)["loss_bc"]) == 0.0


def test_mse_form_is_the_deterministic_action_error() -> None:
    actor, batch = _actor_and_batch()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        expected = ((actor(batch.select("observation"))["action"] - batch["expert", "action"]) ** 2).mean()
    torch.testing.assert_close(BehaviourCloningLoss(actor, loss="mse")(batch)["loss_bc"], expected)


def test_bc_term_from_algo_config_and_bad_settings() -> None:
    actor, batch = _actor_and_batch()
    algo = AlgoConfig(terms=["bc"], bc=BCTermConfig(weight=0.5, expert_key="teacher.move"))
    objective = make_objective(
        algo, actor, make_state_value_critic(ModelConfig(critic_hidden=[8]), 3), extra_terms=("bc",)
    )
    assert objective.terms["bc"].tensor_keys.expert_action == ("teacher", "move")
    with pytest.raises(KeyError, match=r"no expert action at \('teacher', 'move'\)"):
        objective.terms["bc"](batch)
    for bad, match in [
        ({"loss": "l7"}, "algo.bc.loss='l7'"),
        ({"schedule": "cosine"}, "algo.bc.schedule='cosine'"),
        ({"schedule": "linear", "decay_frames": 0}, "decay_frames > 0"),
        ({"weight": -1.0}, "algo.bc.weight=-1.0"),
        ({"expert_key": "expert..action"}, "algo.bc.expert_key"),
    ]:
        with pytest.raises(ValueError, match=match):
            make_bc_loss(AlgoConfig(bc=BCTermConfig(**bad)), actor, None)
