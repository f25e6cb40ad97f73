"""The task's own transforms: tracking error and its clamped integral."""

from __future__ import annotations

import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from psvrl.envs.factory import OBSERVATIONS, make_qt_env
from psvrl.tasks.qt_servo_schema import QTTaskConfig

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


def test_schedule_preview_reads_the_coming_setpoints() -> None:
    from psvrl.envs.factory import PREVIEW_STEPS

    task = QTTaskConfig(observation="voltages_integral", episode_steps=400, critic_observation="preview")
    for n in (0, 3):
        env = make_qt_env(task, num_envs=n, seed=3)
        check_env_specs(env)
    env = make_qt_env(task, num_envs=3, seed=3)
    rollout = env.rollout(300, break_when_any_done=False)
    schedule = env.base_env.schedule  # [3, 400, 2], cm
    preview = rollout["next", "critic", "preview"]  # [3, 300, 11]
    steps = torch.arange(1, 301)  # index of the coming step after each transition
    for j, k in enumerate(PREVIEW_STEPS):
        idx = (steps + k).clamp_max(399)
        expected = (schedule[:, idx] - 10.0) / 5.0
        torch.testing.assert_close(preview[..., 2 * j : 2 * j + 2], expected)
    torch.testing.assert_close(preview[..., -1], (1.0 - steps / 400.0).expand(3, 300))
    # the critic's input is the actor's observation followed by the preview
    flat = rollout["next", "critic_observation"]
    torch.testing.assert_close(flat[..., : rollout["next", "observation"].shape[-1]], rollout["next", "observation"])
    # a schedule change inside the preview window shows before the setpoint moves
    change = (schedule[:, 1:] != schedule[:, :-1]).any(-1)
    assert change.any(), "the random schedules of this seed should change within 400 steps"


def test_schedule_preview_follows_partial_resets() -> None:
    task = QTTaskConfig(observation="voltages", episode_steps=100, critic_observation="preview")
    env = make_qt_env(task, num_envs=2, seed=5)
    td = env.reset()
    for _ in range(10):
        td = step_mdp(env.step(env.rand_action(td)))
    kept = td["critic", "preview"][1].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    after = env.reset(td)
    torch.testing.assert_close(after["critic", "preview"][1], kept)
    fresh = env.base_env.schedule[0]
    torch.testing.assert_close(after["critic", "preview"][0, :2], (fresh[6] - 10.0) / 5.0)
    assert float(after["critic", "preview"][0, -1]) == 1.0


def test_unknown_critic_observation_is_rejected() -> None:
    import pytest

    with pytest.raises(ValueError, match="task.critic_observation='oracle'.*allowed"):
        make_qt_env(QTTaskConfig(critic_observation="oracle"), num_envs=1)


def test_squared_reward_is_eq_3_18_with_the_error_squared() -> None:
    from psvrl.envs.factory import SquaredErrorReward

    thesis = make_qt_env(QTTaskConfig(episode_steps=60), num_envs=3, seed=2)
    torch.manual_seed(0)
    actions = 0.8 * torch.rand(60, 3, 2) - 0.4
    reference = _rollout_with(thesis, actions)
    # with the power 1 the transform reproduces the plant env's own eq 3.18 reward
    same = make_qt_env(QTTaskConfig(episode_steps=60), num_envs=3, seed=2)
    same = same.append_transform(SquaredErrorReward(0.25, 0.5, power=1.0))
    torch.testing.assert_close(_rollout_with(same, actions)["next", "reward"], reference["next", "reward"])
    squared = make_qt_env(QTTaskConfig(episode_steps=60, reward="squared"), num_envs=3, seed=2)
    got = _rollout_with(squared, actions)
    error = got["setpoint", "h"] - got["next", "plant", "h"][..., :2]
    expected = -((error**2).sum(-1, keepdim=True) + 0.25 * got["action"].clamp(-0.5, 0.5).abs().sum(-1, keepdim=True))
    torch.testing.assert_close(got["next", "reward"], expected)
    torch.testing.assert_close(got["next", "episode_reward"][:, -1], expected.sum(1))
    assert not torch.allclose(got["next", "reward"], reference["next", "reward"])


def _rollout_with(env, actions: torch.Tensor):
    from tests.envs.test_qt_env import _drive

    return _drive(env, list(actions))[0]


def test_unknown_reward_is_rejected() -> None:
    import pytest

    with pytest.raises(ValueError, match="task.reward='mse'.*allowed"):
        make_qt_env(QTTaskConfig(reward="mse"), num_envs=1)


def test_previous_error_lags_the_error_by_one_step_and_survives_partial_resets() -> None:
    env = make_qt_env(TASK, num_envs=2, seed=4)
    rollout = env.rollout(30, break_when_any_done=False)
    torch.testing.assert_close(rollout["next", "setpoint", "error_previous"], rollout["setpoint", "error"])
    torch.testing.assert_close(rollout["setpoint", "error_previous"][:, 0], rollout["setpoint", "error"][:, 0])
    td = step_mdp(rollout[:, -1])
    kept = td["setpoint", "error_previous"][1].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    after = env.reset(td)
    torch.testing.assert_close(after["setpoint", "error_previous"][1], kept)
    torch.testing.assert_close(after["setpoint", "error_previous"][0], after["setpoint", "error"][0])
