"""The task's own transforms: tracking error and its clamped integral."""

from __future__ import annotations

import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from psvrl.config import QTTaskConfig
from psvrl.envs.factory import OBSERVATIONS, make_qt_env

TASK = QTTaskConfig(observation="voltages_integral", episode_steps=50)


def test_every_observation_layout_passes_specs() -> None:
    for name in OBSERVATIONS:
        for n in (0, 3):
            check_env_specs(make_qt_env(QTTaskConfig(observation=name, episode_steps=20), num_envs=n, seed=1))


def test_error_integral_accumulates_and_clamps() -> None:
    env = make_qt_env(TASK, num_envs=2, seed=0)
    rollout = env.rollout(40, break_when_any_done=False)  # zero moves: the error persists
    error = rollout["next", "setpoint", "error"]
    integral = rollout["next", "setpoint", "error_integral"]
    expected = (error * 5.0 / 100.0).cumsum(1)
    unclamped = expected.abs() < 5.0
    torch.testing.assert_close(integral[unclamped], expected[unclamped], rtol=1e-4, atol=1e-4)
    assert (integral.abs() <= 5.0 + 1e-6).all()


def test_error_integral_partial_reset() -> None:
    env = make_qt_env(TASK, num_envs=2, seed=0)
    td = env.reset()
    for _ in range(5):
        td = step_mdp(env.step(env.rand_action(td)))
    before = td["setpoint", "error_integral"].clone()
    assert (before.abs() > 0).all()
    td["_reset"] = torch.tensor([[True], [False]])
    after = env.reset(td)
    torch.testing.assert_close(after["setpoint", "error_integral"][0], torch.zeros(2))
    torch.testing.assert_close(after["setpoint", "error_integral"][1], before[1])


def test_tracking_error_is_setpoint_minus_measured_level() -> None:
    env = make_qt_env(QTTaskConfig(observation="voltages_error", noise_std=0.2), num_envs=3, seed=2)
    rollout = env.rollout(5)
    expected = rollout["next", "setpoint", "h"] - rollout["next", "measurement", "h"][..., :2]
    torch.testing.assert_close(rollout["next", "setpoint", "error"], expected)
