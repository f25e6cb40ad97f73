"""``psvrl/PSVInterface-v0`` through the plant env's own ``_reset``/``_step``: the TorchRL env's
trajectories, and gymnasium's and SB3's contract (render, bounds, length, bad actions, order)."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import step_mdp

import psvrl.gym  # noqa: F401  (registers the ids)
from psvrl.envs.psv_factory import make_psv_env
from psvrl.gym_psv import PSVInterfaceGymEnv, PSVInterfaceVectorEnv
from psvrl.gym_qt import task_dict
from psvrl.tasks.psv_interface_schema import PSVTaskConfig

PSV = "psvrl/PSVInterface-v0"
SHORT = {"episode_hours": 5, "ore": "noise", "initial": "random"}
ATOL = 1e-5  # the same float32 plant calls on both sides; only the normalisation is redone in numpy


def _actions(steps: int, n: int | None = None, seed: int = 0) -> np.ndarray:
    shape = (steps, 1) if n is None else (steps, n, 1)
    return np.random.default_rng(seed).uniform(-1.2, 1.2, shape).astype(np.float32)


EXTENDED = {"stratified_draw": True, "froth_carryover": 0.7, "carryover_length": 0.35}


@pytest.mark.parametrize(
    "extra",
    [
        {},
        {"ore_hold": "minute"},
        {"observation": "thesis", "density_control": "off", "reward_lambda": 0.3},
        {"plant": EXTENDED, "steps_per_hour": 30, "substeps": 2},
        {"ore": "blocks"},
        {"ore": "mix", "ore_hold": "12h"},
    ],
    ids=["default", "ore-per-minute", "thesis-obs-no-sanding-penalty", "extended-30x2", "ore-blocks", "ore-mix"],
)
def test_single_env_steps_floats_and_follows_the_float64_torchrl_env(extra: dict) -> None:
    """The single env's hour on floats (gym_psv._PSVOneCopy) is the TorchRL task env's hour:
    the whole plant state to round-off over 120 h with ore noise and four setpoint moves, under
    the expert PI's moves perturbed by +-0.3 (random moves drive the vessel onto a floor,
    where the model itself amplifies round-off: docs/psv_model.md)."""
    task = task_dict(PSVTaskConfig(), {**SHORT, "episode_hours": 120, "setpoint_period_hours": 30, **extra})
    env, ref = PSVInterfaceGymEnv(task), make_psv_env(task, num_envs=0, seed=0, dtype=torch.float64)
    copies = env._copies
    assert copies.fast
    obs, info = env.reset(seed=4)
    ref.set_seed(4)
    td = ref.reset()
    np.testing.assert_allclose(obs, td["observation"].numpy(), atol=1e-6)
    rng = np.random.default_rng(0)
    names = ("froth_volume", "middlings_volume", "froth", "middlings", "tailings", "mixer")
    for _ in range(120):
        a = np.array([info["expert/action"] + rng.uniform(-0.3, 0.3)], np.float32)
        obs, reward, terminated, truncated, info = env.step(a)
        td["action"] = torch.from_numpy(np.clip(a, -1, 1)).double()
        td = ref.step(td)
        nxt = td["next"]
        for name, value in zip(names, copies.state):
            np.testing.assert_allclose(
                value, nxt["plant", name].numpy().reshape(np.shape(value)), rtol=1e-9, atol=1e-12
            )
        np.testing.assert_allclose(obs, nxt["observation"].numpy(), atol=1e-6)  # float32 observations
        assert reward == pytest.approx(float(nxt["reward"]), abs=1e-5)
        assert (terminated, truncated) == (False, bool(nxt["truncated"]))
        for key, value in info.items():
            assert value == pytest.approx(float(nxt[tuple(key.split("/"))]), rel=1e-6, abs=1e-6), key
        td = step_mdp(td)
    assert truncated


def test_single_env_follows_the_default_float32_torchrl_env():
    """Against the float32 env users train on: the same trajectory to float32 rounding."""
    task = task_dict(PSVTaskConfig(), SHORT)
    env, ref = PSVInterfaceGymEnv(task), make_psv_env(task, num_envs=0, seed=0)
    obs, _ = env.reset(seed=4)
    ref.set_seed(4)
    td = ref.reset()
    np.testing.assert_allclose(obs, td["observation"].numpy(), atol=ATOL)
    for a in _actions(5):
        obs, reward, _terminated, truncated, info = env.step(a)
        td["action"] = torch.from_numpy(np.clip(a, -1, 1))
        td = ref.step(td)
        nxt = td["next"]
        np.testing.assert_allclose(obs, nxt["observation"].numpy(), atol=1e-4)
        assert reward == pytest.approx(float(nxt["reward"]), abs=1e-4)
        assert info["plant/F_m"] == pytest.approx(float(nxt["plant", "F_m"]), rel=1e-6)
        td = step_mdp(td)
    assert truncated


def test_an_ore_profile_keeps_the_torchrl_step(tmp_path):
    profile = tmp_path / "ore.csv"
    profile.write_text("time_h,bitumen_fraction\n0,0.11\n1.5,0.09\n")
    task = task_dict(PSVTaskConfig(), {**SHORT, "ore": str(profile), "episode_hours": 3})
    env, ref = PSVInterfaceGymEnv(task), make_psv_env(task, num_envs=0, seed=0)
    assert not env._copies.fast
    obs, _ = env.reset(seed=2)
    ref.set_seed(2)
    td = ref.reset()
    for a in _actions(3):
        obs, reward, *_ = env.step(a)
        td["action"] = torch.from_numpy(np.clip(a, -1, 1))
        td = ref.step(td)
        np.testing.assert_allclose(obs, td["next", "observation"].numpy(), atol=ATOL)
        assert reward == pytest.approx(float(td["next", "reward"]), abs=ATOL)
        td = step_mdp(td)


def test_vector_env_follows_the_torchrl_batched_env_through_autoresets():
    task = task_dict(PSVTaskConfig(), {**SHORT, "episode_hours": 2})
    vec = PSVInterfaceVectorEnv(3, task, seed=1, autoreset_mode="SameStep")
    ref = make_psv_env(task, num_envs=3, seed=1)
    obs, _ = vec.reset(seed=1)
    ref.set_seed(1)
    td = ref.reset()
    np.testing.assert_allclose(obs, td["observation"].numpy(), atol=ATOL)
    for k, a in enumerate(_actions(5, 3)):
        obs, reward, _, truncated, _info = vec.step(a)
        td["action"] = torch.from_numpy(np.clip(a, -1, 1))
        td, root = ref.step_and_maybe_reset(td)
        assert np.array_equal(truncated, td["next", "truncated"].numpy().reshape(3)), k
        np.testing.assert_allclose(reward, td["next", "reward"].numpy().reshape(3), atol=ATOL)
        np.testing.assert_allclose(obs, root["observation"].numpy(), atol=ATOL, err_msg=f"step {k}")
        td = root
    with pytest.raises(ValueError, match="one seed"):
        vec.reset(seed=[1, 2, 3])


def test_checkers_pass_without_warnings_and_make_vec_env_runs():
    pytest.importorskip("stable_baselines3", reason="the optional extra `sb3` (make test installs it)")
    from stable_baselines3.common.env_checker import check_env as sb3_check_env
    from stable_baselines3.common.env_util import make_vec_env

    env = gymnasium.make(PSV, task=SHORT)
    assert env.spec.max_episode_steps == 4000
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
        sb3_check_env(gymnasium.make(PSV, task=SHORT).unwrapped)
    assert not caught, [str(w.message) for w in caught]
    venv = make_vec_env(PSV, n_envs=4)  # as the issue writes it: SB3 asks for rgb_array
    assert venv.reset().shape == (4, 4)
    vec = gymnasium.make_vec(PSV, num_envs=2, vectorization_mode="vector_entry_point")
    assert isinstance(vec.unwrapped, PSVInterfaceVectorEnv) and vec.reset(seed=0)[0].shape == (2, 4)


def test_render_bounds_bad_actions_and_order():
    env = gymnasium.make(PSV, render_mode="rgb_array", task={"episode_hours": 3})
    assert env.metadata["render_fps"] > 0
    space = env.observation_space
    assert np.isfinite(space.low).all() and np.isfinite(space.high).all()
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (256, 256, 3)
    froth = (frame == np.array([200, 160, 60], np.uint8)).all(-1).sum()
    assert 0 < froth < 0.5 * 112 * 184  # the nominal froth is a thin top layer of the zone
    for bad in (np.array([0.1, 0.2], np.float32), np.array([np.nan], np.float32)):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    unwrapped = env.unwrapped
    assert unwrapped._copies.count[0] == 0  # nothing stepped
    seen = [obs]
    for _ in range(3):  # full F_m: the interface runs away (issue 15 saw 28.4 normalised)
        obs, _, _, truncated, _ = env.step(np.array([1.0], np.float32))
        seen.append(obs)
    assert all(o in space for o in seen) and truncated
    with pytest.raises(RuntimeError, match="episode ended"):
        unwrapped.step(np.array([0.0], np.float32))


@pytest.mark.parametrize("task", [{"density_control": "agent"}, {"interface_control": "pi"}])
def test_the_gymnasium_env_refuses_other_agent_groups(task: dict) -> None:
    """The gymnasium env is the interface agent's alone: the sanding agent's groups (two
    actions, two rewards) or an interface held by its PI are the TorchRL env's, refused clearly."""
    with pytest.raises(ValueError, match="interface agent's alone"):
        PSVInterfaceGymEnv({**SHORT, **task})
