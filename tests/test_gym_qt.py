"""The numpy quadruple-tank gymnasium envs: the TorchRL task env's trajectories, gymnasium's contract.

Each defect of issue 15 for ``psvrl/QuadrupleTank-v0`` has a test here: rendering,
finite observation bounds, ``max_episode_steps``, bad actions, stepping after the end, the
multiprocessing start method; and the single and vector envs give the TorchRL envs'
trajectories under the same seed and actions.
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from torchrl.envs.utils import step_mdp

import psvrl.gym  # noqa: F401  (registers the ids)
from psvrl.envs.qt_factory import make_qt_env
from psvrl.gym_qt import QuadrupleTankGymEnv, QuadrupleTankVectorEnv, task_dict
from psvrl.tasks.qt_servo_schema import QTTaskConfig

QT = "psvrl/QuadrupleTank-v0"
# float32 (TorchRL) against float64 (the single env's scalar path) and float32 numpy: after
# a few hundred steps of Euler at 5 s the normalised observations agree to ~1e-6; 1e-4 leaves
# room for the noise and squared-reward variants without hiding a wrong formula (a wrong
# constant or order moves them by 1e-2 or more)
ATOL = 1e-4
VARIANTS = [
    {},  # the default task: voltages_integral observation, eq 3.18 reward, random starts
    {"noise_std": 0.2, "substeps": 3, "reward": "squared", "observation": "voltages_error", "initial": "nominal"},
    {"setpoints": "standard", "observation": "thesis", "dv_max": 0.3},
]


def _actions(steps: int, n: int | None = None, seed: int = 0) -> np.ndarray:
    shape = (steps, 2) if n is None else (steps, n, 2)
    # beyond [-1, 1] on purpose: the clip, the pump range and the tank rims are all reached
    return np.random.default_rng(seed).uniform(-1.3, 1.3, shape).astype(np.float32)


@pytest.mark.parametrize("overrides", VARIANTS)
def test_single_env_follows_the_torchrl_task_env(overrides):
    task = task_dict(QTTaskConfig(), {**overrides, "episode_steps": 240})
    gym_env = QuadrupleTankGymEnv(task)
    ref = make_qt_env(task, num_envs=0, seed=0)
    dv_max = task["dv_max"]
    for seed in (3, 4):  # a second episode: reset(seed) of a used env
        obs, _ = gym_env.reset(seed=seed)
        ref.set_seed(seed)
        td = ref.reset()
        np.testing.assert_allclose(obs, td["observation"].numpy(), rtol=0, atol=ATOL)
        for k, a in enumerate(_actions(240, seed=seed)):
            obs, reward, terminated, truncated, info = gym_env.step(a)
            td["action"] = torch.from_numpy(np.clip(a, -1, 1) * dv_max)
            td = ref.step(td)
            nxt = td["next"]
            np.testing.assert_allclose(obs, nxt["observation"].numpy(), rtol=0, atol=ATOL, err_msg=f"step {k}")
            assert reward == pytest.approx(float(nxt["reward"]), rel=1e-6, abs=ATOL)  # squared rewards reach 1e2
            assert (terminated, truncated) == (False, bool(nxt["truncated"]))
            np.testing.assert_allclose(info["plant/v"], nxt["plant", "v"].numpy(), atol=ATOL)
            td = step_mdp(td)
        assert truncated  # at the task's length


def test_vector_env_follows_the_torchrl_batched_env_through_autoresets():
    # short episodes of different plants (param_spread) with noise: partial resets happen
    task = task_dict(QTTaskConfig(), {"episode_steps": 25, "noise_std": 0.1, "param_spread": 0.1})
    n, seed = 5, 2
    vec = QuadrupleTankVectorEnv(n, task, seed=seed, autoreset_mode="SameStep")
    ref = make_qt_env(task, num_envs=n, seed=seed)
    obs, _ = vec.reset(seed=seed)
    ref.set_seed(seed)
    td = ref.reset()
    np.testing.assert_allclose(obs, td["observation"].numpy(), atol=ATOL)
    ends = 0
    for k, a in enumerate(_actions(60, n, seed=1)):
        obs, reward, _terminated, truncated, info = vec.step(a)
        td["action"] = torch.from_numpy(np.clip(a, -1, 1) * task["dv_max"])
        td, nxt_root = ref.step_and_maybe_reset(td)
        nxt = td["next"]
        assert np.array_equal(truncated, nxt["truncated"].numpy().reshape(n)), k
        np.testing.assert_allclose(reward, nxt["reward"].numpy().reshape(n), atol=ATOL)
        if truncated.any():  # SameStep: the last observation in info, the reset one returned
            ends += 1
            final = np.stack([info["final_obs"][i] for i in np.flatnonzero(truncated)])
            np.testing.assert_allclose(final, nxt["observation"].numpy()[truncated], atol=ATOL)
        np.testing.assert_allclose(obs, nxt_root["observation"].numpy(), atol=ATOL, err_msg=f"step {k}")
        td = nxt_root
    assert ends == 2  # at steps 25 and 50


def test_vector_copies_with_their_own_seeds_start_as_single_envs():
    task = {"episode_steps": 30}
    vec = gymnasium.make_vec(QT, num_envs=3, vectorization_mode="vector_entry_point", task=task)
    assert isinstance(vec.unwrapped, QuadrupleTankVectorEnv)
    singles = [gymnasium.make(QT, task=task) for _ in range(3)]
    obs, _ = vec.reset(seed=[7, 8, 9])
    for i, env in enumerate(singles):
        np.testing.assert_allclose(obs[i], env.reset(seed=7 + i)[0], atol=ATOL)
    for a in _actions(30, 3):
        obs, reward, _, truncated, _ = vec.step(a)
        for i, env in enumerate(singles):
            o, r, _, t, _ = env.step(a[i])
            np.testing.assert_allclose(obs[i], o, atol=ATOL)
            assert reward[i] == pytest.approx(r, abs=ATOL) and truncated[i] == t
    assert truncated.all()


def test_vector_env_next_step_autoreset_ignores_the_action_and_restarts():
    vec = gymnasium.make_vec(QT, num_envs=2, vectorization_mode="vector_entry_point", task={"episode_steps": 3})
    assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP  # gymnasium 1.4's default mode
    vec.reset(seed=0)
    for _ in range(3):
        _, _, _, truncated, _ = vec.step(np.zeros((2, 2), np.float32))
    assert truncated.all()
    obs, reward, terminated, truncated, info = vec.step(np.ones((2, 2), np.float32))
    assert not truncated.any() and not terminated.any() and (reward == 0).all()
    first = QuadrupleTankVectorEnv(2, {"episode_steps": 3}, seed=0)
    first.reset(seed=0)
    for _ in range(3):
        first.step(np.zeros((2, 2), np.float32))
    # the restart ignores the action: the levels and voltages are a reset state's
    assert obs in vec.observation_space
    np.testing.assert_array_equal(info["plant/v"], vec.unwrapped._copies.v)
    assert (vec.unwrapped._copies.t == 0).all()


def test_gymnasiums_vector_wrappers_read_the_vector_env():
    vec = gymnasium.make_vec(QT, num_envs=2, vectorization_mode="vector_entry_point", task={"episode_steps": 3})
    vec = gymnasium.wrappers.vector.RecordEpisodeStatistics(vec)
    _, info = vec.reset(seed=0)
    assert info["_setpoint/h"].all() and info["setpoint/h"].shape == (2, 2)
    for _ in range(3):
        _, _, _, truncated, info = vec.step(np.zeros((2, 2), np.float32))
    assert truncated.all() and info["_episode"].all() and (info["episode"]["l"] == 3).all()


def test_make_vec_gets_the_registered_length_and_a_disabled_mode_needs_reset_mask():
    vec = gymnasium.make_vec(QT, num_envs=2, vectorization_mode="vector_entry_point", max_episode_steps=2)
    vec.reset(seed=0)
    vec.step(np.zeros((2, 2), np.float32))
    assert vec.step(np.zeros((2, 2), np.float32))[3].all()  # truncated at max_episode_steps
    off = QuadrupleTankVectorEnv(2, {"episode_steps": 1}, autoreset_mode="Disabled")
    off.reset(seed=0)
    off.step(np.zeros((2, 2), np.float32))
    with pytest.raises(RuntimeError, match="reset_mask"):
        off.step(np.zeros((2, 2), np.float32))
    off.reset(options={"reset_mask": np.array([True, True])})
    off.step(np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="autoreset_mode"):
        QuadrupleTankVectorEnv(2, autoreset_mode="later")


def test_checkers_pass_without_warnings_and_max_episode_steps_is_registered():
    env = gymnasium.make(QT, render_mode="rgb_array")
    assert env.spec.max_episode_steps == 1800 and gymnasium.spec(QT).max_episode_steps == 1800
    assert gymnasium.spec("psvrl/PSVInterface-v0").max_episode_steps == 4000
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert not caught, [str(w.message) for w in caught]


def test_rgb_array_render_draws_the_tanks():
    env = gymnasium.make(QT, render_mode="rgb_array", task={"initial": "nominal"})
    assert env.metadata["render_fps"] > 0 and "rgb_array" in env.metadata["render_modes"]
    env.reset(seed=0)
    first = env.render()
    assert first.dtype == np.uint8 and first.shape == (256, 256, 3)
    water = (first == np.array([60, 120, 220], np.uint8)).all(-1).sum()
    assert water > 1000  # the nominal tanks are partly full
    for _ in range(40):  # empty the tanks: both pumps down
        env.step(np.array([-1.0, -1.0], np.float32))
    later = env.render()
    assert (later == np.array([60, 120, 220], np.uint8)).all(-1).sum() < water
    plain = gymnasium.make(QT)
    plain.reset(seed=0)
    assert plain.render() is None  # render_mode None draws nothing
    frames = QuadrupleTankVectorEnv(2, render_mode="rgb_array")
    frames.reset(seed=0)
    assert len(frames.render()) == 2


def test_observations_stay_inside_finite_bounds_at_the_limits():
    for task in ({"episode_steps": 400}, {"episode_steps": 400, "noise_std": 3.0}):
        env = gymnasium.make(QT, task=task)
        space = env.observation_space
        assert np.isfinite(space.low).all() and np.isfinite(space.high).all()
        obs, _ = env.reset(seed=1)
        seen = [obs]
        for k in range(400):  # bang-bang: pumps at both ends, tanks full and empty, integral clamped
            sign = 1.0 if (k // 100) % 2 == 0 else -1.0
            seen.append(env.step(np.array([sign, sign], np.float32))[0])
        seen = np.stack(seen)
        assert all(o in space for o in seen)
        assert np.isclose(seen, space.high, atol=1e-6).any() and np.isclose(seen, space.low, atol=1e-6).any()


@pytest.mark.parametrize("bad", [np.array([0.1, 0.2, 0.3]), np.array([np.nan, 0.0]), [0.0, np.inf], "up"])
def test_bad_action_is_a_clear_error_that_leaves_the_state(bad):
    env = gymnasium.make(QT, task={"episode_steps": 10})
    twin = gymnasium.make(QT, task={"episode_steps": 10})
    env.reset(seed=5)
    twin.reset(seed=5)
    env.step(np.array([0.3, -0.2], np.float32))
    twin.step(np.array([0.3, -0.2], np.float32))
    with pytest.raises(ValueError, match="action"):
        env.step(bad)
    a = np.array([0.5, 0.5], np.float32)
    np.testing.assert_array_equal(env.step(a)[0], twin.step(a)[0])  # as if the bad call never was
    vec = QuadrupleTankVectorEnv(2)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"expected shape \(2, 2\)"):
        vec.step(np.zeros(2, np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        vec.step(np.array([[0.0, 0.0], [np.nan, 0.0]], np.float32))
    assert (vec._copies.t == 0).all()


def test_step_after_the_end_without_reset_is_an_error():
    env = QuadrupleTankGymEnv({"episode_steps": 2})
    with pytest.raises(RuntimeError, match="never reset"):
        env.step(np.zeros(2, np.float32))
    env.reset(seed=0)
    env.step(np.zeros(2, np.float32))
    assert env.step(np.zeros(2, np.float32))[3]  # truncated
    with pytest.raises(RuntimeError, match="episode ended"):
        env.step(np.zeros(2, np.float32))
    env.reset()
    env.step(np.zeros(2, np.float32))  # fine again after reset


def test_importing_psvrl_gym_and_sb3_keeps_the_multiprocessing_start_method():
    pytest.importorskip("stable_baselines3", reason="the optional extra `sb3` (make test installs it)")
    # a user's script with no __main__ guard: with the platform's start method (fork on
    # Linux) gymnasium's AsyncVectorEnv works; under the spawn TorchRL would set, it fails
    code = (
        "import multiprocessing as mp, numpy as np, psvrl.gym, psvrl.sb3, gymnasium\n"
        "print(mp.get_start_method(allow_none=True))\n"
        "env = gymnasium.make_vec('psvrl/QuadrupleTank-v0', num_envs=2, vectorization_mode='async')\n"
        "env.reset(seed=0)\n"
        "print(env.step(np.zeros((2, 2), np.float32))[0].shape)\n"
        "env.close()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["None", "(2,", "12)"]  # not set: the platform default applies
