"""Behavioural cloning of the PI into the actor (the warm start of algo.bc_expert=pi)."""

from __future__ import annotations

import functools

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from psvrl.config import ModelConfig
from psvrl.envs.factory import make_qt_env
from psvrl.modules import make_actor
from psvrl.objectives.bc import collect_expert, pretrain_actor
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
        actuator_spec=env.observation_spec_unbatched["plant", "v"],
    )  # fmt: skip
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        before = float(((actor(data.exclude("action").clone())["action"] - data["action"]) ** 2).mean())
    after = pretrain_actor(actor, data, epochs=10, batch_size=512)
    assert after < 0.2 * before, (before, after)
