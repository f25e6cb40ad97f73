"""``algo=ppo``: PPO's clipped surrogate (TorchRL's ClipPPOLoss) in A2C's place, on the same pipeline.

What it is for (issue: phase 2 that pays): a policy that starts near an optimum must not be
moved far by one batch. The test that matters here holds PPO to that against A2C on the same
batch, the same weights and the same optimiser: ten passes at a learning rate large enough to
wreck the policy move A2C's policy far from the one that collected the batch, while PPO's
clipped ratio stops its gradient once the ratio leaves 1 +- clip_epsilon.
"""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from torchrl.objectives import A2CLoss, ClipPPOLoss

from psvrl.config import AlgoConfig, register_configs
from psvrl.experiment import Experiment
from psvrl.objectives import make_a2c_loss
from psvrl.train import with_task_overrides

CONF = Path(__file__).resolve().parents[2] / "psvrl" / "conf"
LR = 1e-3
TINY = [
    "progress=false",
    "checkpoint.every=0",
    "eval_every=0",
    "collector.envs_per_worker=8",
    "collector.frames_per_batch=512",
    "collector.total_frames=512",
    "task.episode_steps=64",
    "algo.critic_warmup_batches=0",
    "algo.anneal_lr=false",
]


def _experiment(tmp_path: Path, *overrides: str) -> Experiment:
    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=with_task_overrides(["train", *TINY, *overrides])[1:])
    return Experiment(cfg, tmp_path / "run", callbacks=[])


def _policy_move(tmp_path: Path, objective: str, epochs: int) -> tuple[float, float, int]:
    """The median |log pi_new/pi_old| over the batch after ``epochs`` passes (a few frames near
    the action bound go to infinity under A2C: the median is robust to them), the last clip
    fraction, and the optimiser steps taken."""
    torch.manual_seed(0)
    exp = _experiment(tmp_path / objective, f"algo.objective={objective}", f"algo.lr={LR}", f"algo.epochs={epochs}")
    try:
        batch = next(iter(exp.collector))
        learner = exp.trained[0]
        before = copy.deepcopy(batch)
        losses, _ = learner.optimise(
            batch, policy_version=0, frames=batch.numel(), lr=None, minibatches=1, max_norm=float("inf"),
            critic_only=False, epochs=epochs,
        )  # fmt: skip
        ratio = learner.objective.importance_weights(before)
        steps = max(int(s["step"]) for s in learner.optimizer.state.values())
        clip = float(losses["clip_fraction"]) if "clip_fraction" in losses.keys() else 0.0
        return float(ratio.detach().log().abs().median()), clip, steps
    finally:
        exp.collector.shutdown()


def test_ppo_keeps_the_policy_near_the_one_that_collected_the_batch(tmp_path):
    a2c, _, a2c_steps = _policy_move(tmp_path, "a2c", epochs=10)
    ppo, clipped, ppo_steps = _policy_move(tmp_path, "ppo", epochs=10)
    assert a2c_steps == ppo_steps == 10  # the same optimiser steps on the same batch
    assert clipped > 0  # the trust region acted
    # measured: A2C 0.66, PPO 0.12 (median |log ratio|; clip_epsilon 0.2 is |log ratio| 0.18-0.22)
    assert ppo < 0.5 * a2c, f"PPO moved the policy by {ppo:.3g} (median |log ratio|), A2C by {a2c:.3g}"


def test_epochs_and_minibatches_count_the_gradient_steps(tmp_path):
    exp = _experiment(tmp_path, "algo=ppo")
    try:
        assert exp.cfg.algo.objective == "ppo" and exp.cfg.algo.epochs == 4 and exp.cfg.algo.num_minibatches == 4
        batch = next(iter(exp.collector))
        exp.learn(batch, {})
        learner = exp.trained[0]
        assert isinstance(learner.objective.a2c, ClipPPOLoss)
        assert max(int(s["step"]) for s in learner.optimizer.state.values()) == 4 * 4
        assert {"clip_fraction", "kl_approx"} <= set(exp.csv_fields())
    finally:
        exp.collector.shutdown()


def test_a2c_is_unchanged_by_the_option():
    """The default objective is A2C's loss, one pass, no PPO columns."""
    algo = AlgoConfig()
    assert algo.objective == "a2c" and algo.epochs == 1
    actor_critic = _tiny_actor_critic()
    assert type(make_a2c_loss(algo, *actor_critic)) is A2CLoss


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("objective", "trpo", r"algo.objective='trpo'; allowed: \['a2c', 'ppo'\]"),
        ("clip_epsilon", 0.0, r"algo.clip_epsilon=0.0 is not allowed; allowed: in \(0, 1\)"),
        ("epochs", 0, r"algo.epochs=0 is not allowed; allowed: an integer >= 1"),
    ],
)
def test_bad_ppo_settings_are_refused(field, value, message):
    algo = AlgoConfig(objective="ppo")
    setattr(algo, field, value)
    with pytest.raises(ValueError, match=message):
        make_a2c_loss(algo, *_tiny_actor_critic())


def _tiny_actor_critic():
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torch import nn
    from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

    net = TensorDictModule(
        nn.Sequential(nn.Linear(3, 2), NormalParamExtractor()), in_keys=["observation"], out_keys=["loc", "scale"]
    )
    actor = ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=True)
    critic = ValueOperator(nn.Linear(3, 1), in_keys=["observation"])
    return actor, critic
