"""Gymnasium ids of psvrl: registration on import, the env checker, seeding, truncation (both ids)."""

from __future__ import annotations

import os
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import psvrl.gym

SHORT = {
    "psvrl/QuadrupleTank-v0": {"episode_steps": 6},
    "psvrl/PSVInterface-v0": {"episode_hours": 6, "ore": "noise", "initial": "random"},
}


def _roll(env, seed: int, steps: int, action_seed: int = 7):
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    trace = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        trace += [obs, np.array([reward, terminated, truncated], dtype=np.float64)]
    return trace


@pytest.mark.parametrize("env_id", sorted(SHORT))
def test_make_after_import_passes_check_env(env_id):
    env = gymnasium.make(env_id, task=SHORT[env_id])
    assert env.spec.id == env_id and env.render_mode is None
    assert env.observation_space.dtype == np.float32 and env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert not caught, [str(w.message) for w in caught]  # finite bounds: no complaint at all


@pytest.mark.parametrize("env_id", sorted(SHORT))
def test_same_seed_same_trajectory_and_episodes_end_truncated(env_id):
    steps = SHORT[env_id].get("episode_steps", SHORT[env_id].get("episode_hours"))
    a = _roll(gymnasium.make(env_id, task=SHORT[env_id]), seed=3, steps=steps)
    b = _roll(gymnasium.make(env_id, task=SHORT[env_id]), seed=3, steps=steps)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    flags = np.stack(a[2::2])  # (reward, terminated, truncated) per step
    assert not flags[:, 1].any()  # never terminated
    assert flags[:, 2].tolist() == [0.0] * (steps - 1) + [1.0]  # truncated at the task's length
    # reset(seed) is honoured after other episodes: the same start as a fresh env's
    env = gymnasium.make(env_id, task=SHORT[env_id])
    _roll(env, seed=11, steps=2)
    again = _roll(env, seed=3, steps=steps)
    assert all(np.array_equal(x, y) for x, y in zip(again, a))


def test_different_seeds_give_different_quadruple_tank_schedules():
    env = gymnasium.make("psvrl/QuadrupleTank-v0", task=SHORT["psvrl/QuadrupleTank-v0"])
    _, info_a = env.reset(seed=0)
    _, info_b = env.reset(seed=1)
    assert not np.array_equal(info_a["setpoint/h"], info_b["setpoint/h"])


def test_actions_are_mapped_onto_the_env_bounds():
    env = gymnasium.make("psvrl/QuadrupleTank-v0", task={"episode_steps": 6, "initial": "nominal"})
    _, info = env.reset(seed=0)
    _, _, _, _, after = env.step(np.array([1.0, -1.0], dtype=np.float32))
    np.testing.assert_allclose(after["plant/v"] - info["plant/v"], [0.5, -0.5], atol=1e-6)  # ±dv_max
    psv = gymnasium.make("psvrl/PSVInterface-v0", task={"episode_hours": 6})
    _, info = psv.reset(seed=0)
    _, _, _, _, after = psv.step(np.array([0.5], dtype=np.float32))
    np.testing.assert_allclose(after["plant/F_m"] / info["plant/F_m"], 1.1, rtol=1e-6)  # 0.5 * 20 % of F_m-bar


def test_module_prefixed_id_unknown_fields_and_render_mode():
    env = gymnasium.make("psvrl.gym:psvrl/PSVInterface-v0", task={"episode_hours": 2, "ore": "noise"})
    obs, info = env.reset(seed=0)
    assert obs.shape == (4,) and "expert/action" in info
    with pytest.raises(ValueError, match="unknown task field"):
        gymnasium.make("psvrl/PSVInterface-v0", task={"episode_length": 2})
    with pytest.raises(ValueError, match="render_mode"):
        psvrl.gym.QuadrupleTankGymEnv(render_mode="human")


@pytest.mark.parametrize("env_id", sorted(SHORT))
def test_constructor_mistakes_are_named(env_id, tmp_path):
    """A task name, a number or a list where the task's fields belong; a schedule out of range; a FIFO."""
    for task in ("qt_servo", 3, [("episode_steps", 5)]):
        with pytest.raises(ValueError, match=r"task=.*give a dict of the task's fields.*the env id chooses the task"):
            gymnasium.make(env_id, task=task)
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="FIFO"):
        gymnasium.make(env_id, task={**SHORT[env_id], "setpoints": str(fifo)})
    if "PSV" in env_id:
        high = tmp_path / "high.csv"
        high.write_text("time_h,interface_setpoint\n0,23.5\n1,500\n")
        with pytest.raises(ValueError, match=r"high.csv', time_h=1: setpoint 500 m is outside .* 18.8-28.2 m"):
            gymnasium.make(env_id, task={**SHORT[env_id], "setpoints": str(high)})


@pytest.mark.parametrize("env_id", sorted(SHORT))
def test_rgb_array_frames_feed_gymnasiums_render_wrappers(env_id):
    # RecordVideo (gymnasium's video recorder; needs moviepy) takes the same frames as this wrapper
    env = gymnasium.wrappers.RenderCollection(gymnasium.make(env_id, render_mode="rgb_array", task=SHORT[env_id]))
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.zeros(env.action_space.shape, np.float32))
    frames = env.render()
    assert len(frames) == 4 and all(f.dtype == np.uint8 and f.shape == (256, 256, 3) for f in frames)
    assert not np.array_equal(frames[0], np.zeros_like(frames[0]))
