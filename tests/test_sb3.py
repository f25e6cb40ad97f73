"""Stable-Baselines3 on psvrl's ids: the string id, make_vec_env, and the batched adapter."""

from __future__ import annotations

import dataclasses
import tempfile
import warnings

import gymnasium
import numpy as np
import pytest

pytest.importorskip(
    "stable_baselines3", reason="the optional extra `sb3` (pip install -e '.[sb3]'; make test installs it)"
)

from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.env_util import make_vec_env

from psvrl.sb3 import SB3VecEnv, make_sb3_vec_env

QT = "psvrl/QuadrupleTank-v0"


@pytest.fixture(autouse=True)
def _sb3_log_folder_in_tmp_path(tmp_path, monkeypatch):
    """SB3's default logger makes a folder ``SB3-<date>`` in the temp dir at every ``learn``:
    here in the test's own tmp_path, not left behind in the machine's temp dir."""
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))


def test_sb3_env_checker_passes_without_warnings():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(gymnasium.make(QT).unwrapped)
    assert not caught, [str(w.message) for w in caught]


def test_ppo_on_the_string_id_runs_as_written():
    # the line: SB3 asks for render_mode="rgb_array" and a single env behind DummyVecEnv
    model = PPO("MlpPolicy", QT).learn(2048)
    assert model.num_timesteps == 2048
    venv = make_vec_env(QT, n_envs=2, env_kwargs={"task": {"episode_steps": 4}})
    assert venv.reset().shape == (2, 12)


def test_adapter_reports_ends_as_sb3_expects_and_trains():
    venv = make_sb3_vec_env(QT, n_envs=3, seed=1, task={"episode_steps": 4})
    obs = venv.reset()
    assert obs.shape == (3, 12) and obs.dtype == np.float32
    for step in range(1, 5):
        obs, _reward, dones, infos = venv.step(np.zeros((3, 2), np.float32))
    assert dones.all() and step == 4
    for info in infos:
        assert info["TimeLimit.truncated"] and info["terminal_observation"].shape == (12,)
        assert info["episode"]["l"] == 4  # VecMonitor's episode record
    assert not np.allclose(obs, infos[0]["terminal_observation"])  # obs is the next episode's first
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=24, n_epochs=1, seed=0, device="cpu").learn(48)
    assert model.num_timesteps == 48


def test_adapter_seeding_is_deterministic_and_needs_same_step_autoreset():
    a = make_sb3_vec_env(QT, n_envs=2, seed=5).reset()
    b = make_sb3_vec_env(QT, n_envs=2, seed=5).reset()
    c = make_sb3_vec_env(QT, n_envs=2, seed=6).reset()
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    with pytest.raises(ValueError, match="SameStep"):
        SB3VecEnv(gymnasium.make_vec(QT, num_envs=2, vectorization_mode="vector_entry_point"))


def test_an_sb3_model_is_scored_by_psvrls_own_evaluation():
    from tensordict import TensorDict

    from psvrl.envs.qt_factory import make_qt_env
    from psvrl.experiment import evaluate_policy
    from psvrl.sb3 import as_torchrl_policy
    from psvrl.tasks.qt_servo_schema import QTTaskConfig

    task = {"episode_steps": 6}
    model = PPO(
        "MlpPolicy", make_sb3_vec_env(QT, n_envs=2, seed=0, task=task), n_steps=8, batch_size=16, seed=0, device="cpu"
    )
    env = make_qt_env({**dataclasses.asdict(QTTaskConfig()), **task})
    policy = as_torchrl_policy(model, env)
    obs = env.reset()["observation"]
    expected, _ = model.predict(obs.numpy(), deterministic=True)
    action = policy(TensorDict({"observation": obs}, []))["action"]
    np.testing.assert_allclose(action.numpy(), np.clip(expected, -1, 1) * 0.5, atol=1e-6)  # onto ±dv_max
    metrics, rollout = evaluate_policy(env, policy)
    assert rollout.shape == (6,) and set(metrics) >= {"h1", "h2", "episode_return"}
