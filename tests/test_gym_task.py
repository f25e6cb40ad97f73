"""The gymnasium ids of every registered task (``psvrl/<task>-v0``, :mod:`psvrl.gym_task`)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch

import psvrl.gym  # noqa: F401  (registers the ids)
from psvrl.gym import ENV_IDS, TASK_FAST_IDS
from psvrl.gym_task import TaskGymEnv, TaskVectorEnv, task_env_id
from psvrl.tasks import TASKS, get_task


def test_every_registered_task_has_an_id_and_the_fast_envs_keep_theirs() -> None:
    for name in TASKS:
        spec = gymnasium.spec(task_env_id(name))
        if name in TASK_FAST_IDS:
            assert spec.entry_point == ENV_IDS[TASK_FAST_IDS[name]][0]
        else:
            assert spec.entry_point is TaskGymEnv and spec.vector_entry_point is TaskVectorEnv
            assert spec.kwargs == {"task_name": name}
    assert "cstr_servo" not in TASK_FAST_IDS and "psv_hierarchy" not in TASK_FAST_IDS


def _torchrl_rollout(task: dict, seed: int, actions: torch.Tensor):
    """The task's TorchRL env, one copy, stepped with ``actions`` in the action spec's units."""
    spec = get_task("cstr_servo")
    env = spec.make_env({**_defaults(), **task}, num_envs=1, seed=seed)
    td = env.reset()
    obs, rewards = [td["observation"][0].clone()], []
    for a in actions:
        td.set("action", a.reshape(1, -1).to(env.action_spec.dtype))
        out = env.step(td)
        rewards.append(float(out["next", "reward"].sum()))
        obs.append(out["next", "observation"][0].clone())
        td = out["next"]
    return torch.stack(obs), rewards, env.action_spec


def _defaults() -> dict:
    import dataclasses

    return dataclasses.asdict(get_task("cstr_servo").schema())


def test_the_gym_env_is_the_task_env_under_the_same_actions() -> None:
    task = {"episode_steps": 12}
    env = gymnasium.make(task_env_id("cstr_servo"), task=task, seed=4)
    obs, _ = env.reset()
    rng = np.random.default_rng(0)
    normalised = rng.uniform(-1.2, 1.2, size=(12, 1)).astype(np.float32)  # some beyond the box: clipped
    got_obs, got_rewards, truncated = [obs], [], []
    for a in normalised:
        obs, reward, term, trunc, _ = env.step(np.clip(a, -1, 1))
        assert term is False
        got_obs.append(obs)
        got_rewards.append(reward)
        truncated.append(trunc)
    assert truncated == [False] * 11 + [True]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1, np.float32))
    probe = get_task("cstr_servo").make_env(_defaults(), num_envs=1, seed=0).action_spec
    low, high = probe.space.low.reshape(-1), probe.space.high.reshape(-1)
    actions = low + (torch.as_tensor(np.clip(normalised, -1, 1)) + 1) * 0.5 * (high - low)
    ref_obs, ref_rewards, _ = _torchrl_rollout(task, 4, actions)
    # the same float32 operations in the same order: equal to float32 rounding (1e-6 relative)
    np.testing.assert_allclose(np.stack(got_obs), ref_obs.numpy(), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(got_rewards, ref_rewards, rtol=1e-6, atol=1e-6)
    # reset(seed) gives the same episode again; another seed another one
    first, _ = env.reset(seed=9)
    again, _ = env.reset(seed=9)
    other, _ = env.reset(seed=10)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)


def test_the_vector_env_resets_the_copies_that_ended_on_the_next_step() -> None:
    env = gymnasium.make_vec(
        task_env_id("cstr_servo"), num_envs=3, vectorization_mode="vector_entry_point", task={"episode_steps": 3}
    )
    obs, _ = env.reset(seed=2)
    assert obs.shape == (3, 6) and env.single_action_space.shape == (1,)
    zeros = np.zeros((3, 1), np.float32)
    for step in range(3):
        obs, reward, term, trunc, _ = env.step(zeros)
        assert not term.any()
        assert trunc.all() == (step == 2)
    obs, reward, term, trunc, _ = env.step(zeros)  # NextStep: this step restarts them
    np.testing.assert_array_equal(reward, 0.0)
    assert not trunc.any()
    for step in range(3):  # a whole episode again from the restart
        obs, reward, term, trunc, _ = env.step(zeros)
        assert trunc.all() == (step == 2)
    with pytest.raises(ValueError, match="one int seed"):
        env.reset(seed=[1, 2, 3])


def test_the_hierarchy_gym_agent_moves_the_setpoint_with_the_costs_in_info() -> None:
    env = gymnasium.make(task_env_id("psv_hierarchy"), task={"episode_hours": 6, "supervisor_hours": 2})
    obs, _ = env.reset(seed=0)
    assert env.action_space.shape == (1,)  # the supervisor's setpoint move; the PIs act inside the step
    steps = 0
    while True:
        obs, reward, _, trunc, info = env.step(np.zeros(env.action_space.shape, np.float32))
        steps += 1
        assert np.isfinite(obs).all() and np.isfinite(reward)
        assert info["cost"].shape == (len(get_task("psv_hierarchy").costs),) and (info["cost"] >= 0).all()
        if trunc:
            break
    assert steps == 3  # 6 h of 2-hour supervisor moves


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"task": {"episode_step": 3}}, r"unknown task field\(s\) \['episode_step'\]"),
        ({"task": "cstr_servo"}, "give a dict of the task's fields"),
        ({"render_mode": "rgb_array"}, "psvrl.record"),
        ({"group": "nobody"}, r"group='nobody'; task 'cstr_servo' has the learnable group\(s\) \['agent'\]"),
        ({"task": {"episode_steps": -1}}, "episode_steps"),
    ],
)
@pytest.mark.filterwarnings("ignore:.*render_mode:UserWarning")  # gymnasium's own, before the env refuses
def test_bad_arguments_are_named(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        gymnasium.make(task_env_id("cstr_servo"), **kwargs)
