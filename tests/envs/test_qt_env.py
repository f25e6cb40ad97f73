"""The batched TorchRL quadruple-tank env and its factory: specs, resets, seeds, reward, noise."""

from __future__ import annotations

import dataclasses
import functools
import pickle
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

from psvrl.envs.plants.quadruple_tank import (
    QuadrupleTankParams,
    euler_step,
    steady_state_levels,
    steady_state_voltages,
)
from psvrl.envs.qt_factory import OBSERVATIONS, make_qt_env, observation_norm
from psvrl.envs.quadruple_tank import QuadrupleTankEnv
from psvrl.envs.schedules import STANDARD_SCHEDULE, expand_schedule
from psvrl.tasks.qt_servo_schema import QTTaskConfig

STEPS = 50  # a short episode keeps the random schedules small and the tests fast


def _actions(n: int, batch: tuple[int, ...], gen: torch.Generator, dv_max: float = 0.5) -> list[torch.Tensor]:
    return [dv_max * (2 * torch.rand(*batch, 2, generator=gen) - 1) for _ in range(n)]


def _drive(env, actions: list[torch.Tensor], td: TensorDict | None = None) -> tuple[TensorDict, TensorDict]:
    """Step ``env`` through ``actions`` (no auto-reset); returns the stacked steps and the last state."""
    td = env.reset() if td is None else td
    steps = []
    for a in actions:
        td["action"] = a
        td = env.step(td)
        steps.append(td.clone())
        td = step_mdp(td)
    return torch.stack(steps, dim=-1), td


# --------------------------------------------------------------------------- specs
@pytest.mark.parametrize("batch", [(), (4,), (2, 3)], ids=["unbatched", "n4", "2x3"])
@pytest.mark.parametrize(
    "kwargs",
    [{}, {"noise_std": 0.3, "initial": "random"}, {"schedule": STANDARD_SCHEDULE, "substeps": 3}],
    ids=["default", "noisy_random_start", "fixed_schedule"],
)
def test_base_env_passes_check_env_specs(batch, kwargs):
    env = QuadrupleTankEnv(batch_size=batch, episode_steps=STEPS, seed=0, **kwargs)
    check_env_specs(env, seed=0)


@pytest.mark.parametrize("num_envs", [0, 4], ids=["unbatched", "n4"])
@pytest.mark.parametrize("observation", sorted(OBSERVATIONS))
def test_factory_env_passes_check_env_specs(small_task, num_envs, observation):
    small_task.observation = observation
    env = make_qt_env(small_task, num_envs=num_envs, seed=0)
    check_env_specs(env, seed=0)
    batch = (num_envs,) if num_envs else ()
    assert env.batch_size == batch
    td = env.reset()
    width = sum(td[key].shape[-1] for key in OBSERVATIONS[observation])
    assert width == {"thesis": 6, "voltages": 8}.get(observation, width)  # eq 3.12; eq 3.12 + v1, v2
    assert env.observation_spec["observation"].shape == (*batch, width)
    assert td["observation"].shape == (*batch, width)


def test_the_disturbance_estimate_is_zero_on_the_models_own_plant(small_task, action_generator):
    """``observation=voltages_integral_disturbance``: the observer's model is ``task.plant``, so
    on that plant its estimate stays at round-off under any moves; on spread copies it does not."""
    small_task.observation = "voltages_integral_disturbance"
    for spread, check in ((0.0, lambda w: w < 1e-5), (0.15, lambda w: w > 1e-3)):
        small_task.param_spread = spread
        env = make_qt_env(small_task, num_envs=4, seed=0, setpoints="random")

        def random_moves(td):  # two pump moves per copy (the shape from td: no loop variable)
            return td.set("action", 0.5 * (2.0 * torch.rand((*td.batch_size, 2), generator=action_generator) - 1.0))

        rollout = env.rollout(STEPS, random_moves, break_when_any_done=False)
        w = float(rollout["next", "estimate", "disturbance"].abs().max())
        assert check(w), (spread, w)


def test_per_copy_params_env_passes_check_env_specs():
    p = QuadrupleTankParams()
    plants = [p, p.replace(gamma1=0.45), p.replace(gamma2=0.25), p.replace(k1=3.0, tank_height=25.0)]
    check_env_specs(QuadrupleTankEnv(plants, batch_size=(4,), episode_steps=STEPS, seed=0), seed=0)


# --------------------------------------------------------------------------- partial resets
def test_partial_reset_keeps_other_rows(action_generator):
    def make():
        return make_qt_env(QTTaskConfig(episode_steps=STEPS), num_envs=4, seed=3)

    env_a, env_b = make(), make()  # env_b is never partially reset: the reference
    actions = _actions(10, (4,), action_generator)
    _, td_a = _drive(env_a, actions[:5])
    _, td_b = _drive(env_b, actions[:5])
    before = env_a.base_env.schedule.clone()
    assert torch.equal(before, env_b.base_env.schedule)

    td_a["_reset"] = torch.tensor([[False], [True], [False], [True]])
    td_a = env_a.reset(td_a)
    kept, reset = torch.tensor([0, 2]), torch.tensor([1, 3])
    for key in [("plant", "h"), ("plant", "v"), ("setpoint", "h"), "time_step", "step_count", "observation"]:
        assert torch.equal(td_a[key][kept], td_b[key][kept]), key
    assert (td_a["time_step"][kept] == 5).all()
    assert (td_a["time_step"][reset] == 0).all() and (td_a["step_count"][reset] == 0).all()
    # Reset rows got a new schedule (and start state); the others kept theirs.
    after = env_a.base_env.schedule
    assert torch.equal(after[kept], before[kept])
    assert not torch.equal(after[1], before[1]) and not torch.equal(after[3], before[3])
    assert torch.equal(td_a["setpoint", "h"][reset], after[reset, 0])
    assert not torch.equal(td_a["plant", "h"][reset], td_b["plant", "h"][reset])

    # The kept rows carry on exactly as if nothing had happened.
    steps_a, _ = _drive(env_a, actions[5:], td_a)
    steps_b, _ = _drive(env_b, actions[5:], td_b)
    for key in [("next", "plant", "h"), ("next", "plant", "v"), ("next", "reward"), ("next", "setpoint", "h")]:
        assert torch.equal(steps_a[key][kept], steps_b[key][kept]), key
    assert steps_a["next", "time_step"][reset, -1].flatten().tolist() == [5, 5]


def test_partial_reset_nominal_start_of_base_env(action_generator):
    env = QuadrupleTankEnv(batch_size=(4,), episode_steps=STEPS, seed=0, noise_std=0.3)
    _, td = _drive(env, _actions(3, (4,), action_generator))
    old = td.clone()
    td["_reset"] = torch.tensor([[True], [False], [False], [True]])
    out = env.reset(td)
    nominal_v = torch.full((2,), 3.15)
    nominal_h = steady_state_levels(nominal_v, QuadrupleTankParams().to_tensordict())
    for row in (0, 3):
        torch.testing.assert_close(out["plant", "v"][row], nominal_v)
        torch.testing.assert_close(out["plant", "h"][row], nominal_h)
        assert not torch.equal(out["measurement", "h"][row], out["plant", "h"][row])  # fresh noise
    for row in (1, 2):
        # Nothing of a kept row changes, its noisy measurement included.
        for key in [("plant", "h"), ("plant", "v"), ("measurement", "h"), ("setpoint", "h"), "time_step"]:
            assert torch.equal(out[key][row], old[key][row]), key
        assert int(out["time_step"][row]) == 3


# --------------------------------------------------------------------------- determinism
def test_same_seed_same_rollout_different_seed_different_schedules(action_generator):
    task = QTTaskConfig(episode_steps=STEPS, noise_std=0.1)
    actions = _actions(STEPS + 10, (3,), action_generator)  # crosses one truncation + reset

    def roll(seed):
        env = make_qt_env(task, num_envs=3, seed=seed)
        td = env.reset()
        out = []
        for a in actions:
            td["action"] = a
            step, td = env.step_and_maybe_reset(td)
            out.append(step.clone())
        return torch.stack(out, -1)

    a, b, c = roll(0), roll(0), roll(1)
    assert (a == b).all()
    assert a["next", "truncated"].any()  # the auto-reset (new random schedule) is covered
    assert not torch.equal(a["setpoint", "h"], c["setpoint", "h"])
    assert not torch.equal(a["next", "measurement", "h"], c["next", "measurement", "h"])


def test_set_seed_reproduces(action_generator):
    env = QuadrupleTankEnv(batch_size=(2,), episode_steps=STEPS, seed=None, initial="random")
    actions = _actions(5, (2,), action_generator)
    env.set_seed(11)
    first, _ = _drive(env, actions)
    env.set_seed(11)
    second, _ = _drive(env, actions)
    env.set_seed(12)
    third, _ = _drive(env, actions)
    assert (first == second).all()
    assert not torch.equal(first["plant", "h"], third["plant", "h"])


# --------------------------------------------------------------------------- episode end
def test_truncation_after_episode_steps(small_task):
    env = make_qt_env(small_task, num_envs=2, seed=0)
    zero = lambda td: td.set("action", torch.zeros(2, 2))
    rollout = env.rollout(100, zero, break_when_any_done=True)
    assert rollout.shape == (2, 20)
    truncated = rollout["next", "truncated"].squeeze(-1)
    assert truncated[:, -1].all() and not truncated[:, :-1].any()
    assert not rollout["next", "terminated"].any()
    assert torch.equal(rollout["next", "done"], rollout["next", "truncated"])

    long = env.rollout(45, zero, break_when_any_done=False)
    truncated = long["next", "truncated"].squeeze(-1)
    assert truncated.nonzero()[:, 1].unique().tolist() == [19, 39]
    # After each truncation the env restarts: step counter and time index go back to 0.
    assert (long["time_step"][:, 20] == 0).all() and (long["step_count"][:, 40] == 0).all()
    torch.testing.assert_close(long["next", "episode_reward"][:, 19], long["next", "reward"][:, :20].sum(1))


# --------------------------------------------------------------------------- reward and dynamics
def test_reward_is_eq_3_18_penalty_by_hand():
    env = QuadrupleTankEnv(batch_size=(2,), episode_steps=STEPS, seed=0, schedule=STANDARD_SCHEDULE)
    td = env.reset()
    action = torch.tensor([[0.3, -0.2], [-0.5, 0.1]])
    td["action"] = action
    out = env.step(td)
    params = QuadrupleTankParams().to_tensordict((2,))
    v_next = td["plant", "v"] + action
    h_next = euler_step(td["plant", "h"], v_next, params, 5.0, 1)
    sp = torch.tensor([12.0, 14.0])  # the standard schedule's first point
    by_hand = -((sp - h_next[:, :2]).abs().sum(-1) + 0.25 * action.abs().sum(-1))
    torch.testing.assert_close(out["next", "reward"].squeeze(-1), by_hand)
    torch.testing.assert_close(out["next", "plant", "h"], h_next)
    torch.testing.assert_close(out["next", "plant", "v"], v_next)
    assert (out["next", "reward"] < 0).all()


def test_reward_lambda_scales_the_effort_term():
    td_kwargs = {"batch_size": (1,), "episode_steps": STEPS, "seed": 0, "schedule": STANDARD_SCHEDULE}
    action = torch.tensor([[0.4, 0.4]])
    rewards = []
    for lam in (0.0, 1.0):
        env = QuadrupleTankEnv(reward_lambda=lam, **td_kwargs)
        rewards.append(float(env.step(env.reset().set("action", action))["next", "reward"]))
    assert rewards[0] - rewards[1] == pytest.approx(0.8, abs=1e-5)  # lambda * (|0.4| + |0.4|)


def test_voltage_is_clipped_to_pump_range_and_move_to_dv_max():
    env = QuadrupleTankEnv(batch_size=(2,), episode_steps=STEPS, seed=0)
    td = env.reset()
    td["plant", "v"] = torch.tensor([[5.9, 0.1], [3.0, 3.0]])
    td["action"] = torch.tensor([[0.5, -0.5], [2.0, -2.0]])  # row 1 beyond the action bound
    out = env.step(td)["next"]
    torch.testing.assert_close(out["plant", "v"], torch.tensor([[6.0, 0.0], [3.5, 2.5]]))
    # The effort term uses the move actually made (clamped to ±dv_max).
    h_next = out["plant", "h"]
    sp = td["setpoint", "h"]
    expected = -((sp[1] - h_next[1, :2]).abs().sum() + 0.25 * 1.0)
    torch.testing.assert_close(out["reward"][1, 0], expected)


def test_setpoint_follows_fixed_schedule_and_holds_after_its_end():
    rows = [(0.0, 10.0, 12.0), (15.0, 11.0, 13.0)]  # second row acts from step 3 (t = 15 s)
    env = QuadrupleTankEnv(schedule=rows, episode_steps=5, seed=0)
    td = env.reset()
    seen = [td["setpoint", "h"].tolist()]
    for _ in range(7):
        td = step_mdp(env.step(td.set("action", torch.zeros(2))))
        seen.append(td["setpoint", "h"].tolist())
    assert seen == [[10.0, 12.0]] * 3 + [[11.0, 13.0]] * 5
    per_copy = torch.stack([expand_schedule(rows, 5, 5.0), expand_schedule(rows[:1], 5, 5.0)])
    env2 = QuadrupleTankEnv(batch_size=(2,), schedule=per_copy, episode_steps=5, seed=0)
    assert torch.equal(env2.reset()["setpoint", "h"], torch.tensor([[10.0, 12.0], [10.0, 12.0]]))
    assert torch.equal(env2.schedule, per_copy)


def test_per_copy_plant_params_give_different_trajectories(action_generator):
    p = QuadrupleTankParams()
    plants = [p, p.replace(gamma1=0.45, gamma2=0.45), p, p.replace(gamma1=0.7, gamma2=0.6)]
    env = QuadrupleTankEnv(plants, batch_size=(4,), episode_steps=STEPS, seed=0, schedule=STANDARD_SCHEDULE)
    assert env.params["gamma1"].tolist() == pytest.approx([0.35, 0.45, 0.35, 0.7])
    actions = [a.expand(4, 2).clone() for a in _actions(20, (1,), action_generator)]
    steps, _ = _drive(env, actions)
    h = steps["next", "plant", "h"]
    assert torch.equal(h[0], h[2])  # same plant, same inputs
    assert not torch.allclose(h[0], h[1], atol=0.1) and not torch.allclose(h[0], h[3], atol=0.1)
    # Each row is its own plant: row 3 matches a single env of the minimum-phase plant.
    single = QuadrupleTankEnv(plants[3], batch_size=(1,), episode_steps=STEPS, seed=0, schedule=STANDARD_SCHEDULE)
    alone, _ = _drive(single, [a[3:] for a in actions])
    torch.testing.assert_close(alone["next", "plant", "h"][0], h[3])


def test_per_copy_params_count_must_match_batch():
    with pytest.raises(ValueError, match="3 plant parameter sets"):
        QuadrupleTankEnv([QuadrupleTankParams()] * 3, batch_size=(4,))


def test_measurement_noise_changes_measurement_not_plant(action_generator):
    actions = _actions(30, (4,), action_generator)
    clean_env = QuadrupleTankEnv(batch_size=(4,), episode_steps=STEPS, seed=5)
    noisy_env = QuadrupleTankEnv(batch_size=(4,), episode_steps=STEPS, seed=5, noise_std=0.5)
    clean, _ = _drive(clean_env, actions)
    noisy, _ = _drive(noisy_env, actions)
    assert torch.equal(clean["next", "plant", "h"], noisy["next", "plant", "h"])
    assert torch.equal(clean["next", "measurement", "h"], clean["next", "plant", "h"])
    residual = noisy["next", "measurement", "h"] - noisy["next", "plant", "h"]
    # 480 draws of N(0, 0.5^2): the sample std lies within ±15 % of 0.5 with overwhelming odds.
    assert 0.425 < float(residual.std()) < 0.575
    assert abs(float(residual.mean())) < 0.1


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"episode_steps": 0}, "episode_steps"),
        ({"dt": 0.0}, "dt"),
        ({"substeps": 0}, "substeps"),
        ({"dv_max": 0.0}, "dv_max"),
        ({"reward_lambda": -1.0}, "reward_lambda"),
        ({"noise_std": -0.1}, "noise_std"),
        ({"initial": "zero"}, "initial"),
        ({"schedule": "standard"}, "schedule"),
        ({"schedule": torch.zeros(7, 2)}, "schedule"),
    ],
)
def test_env_rejects_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        QuadrupleTankEnv(**{"episode_steps": STEPS, **kwargs})


def test_random_start_is_near_first_setpoint_steady_state():
    env = QuadrupleTankEnv(batch_size=(16,), episode_steps=STEPS, seed=4, initial="random")
    td = env.reset()
    params = QuadrupleTankParams().to_tensordict((16,))
    v_target = steady_state_voltages(env.schedule[:, 0], params)
    # Started at the steady state of the first setpoint's voltages moved by up to ±0.5 V.
    offset = td["plant", "v"] - v_target
    assert (offset.abs() <= 0.5 + 1e-5).all() and offset.abs().max() > 0.1
    expected_h = steady_state_levels(td["plant", "v"], params).clamp_max(20.0)
    torch.testing.assert_close(td["plant", "h"], expected_h)
    assert torch.equal(td["setpoint", "h"], env.schedule[:, 0])


def test_in_place_parameter_edit_takes_effect_next_step():
    kwargs = {"batch_size": (2,), "episode_steps": STEPS, "seed": 0, "schedule": STANDARD_SCHEDULE}
    env = QuadrupleTankEnv(**kwargs)
    td = env.reset().set("action", torch.zeros(2, 2))
    before = env.step(td.clone())["next", "plant", "h"]
    env.params["gamma1"].fill_(0.6)  # e.g. a process shift injected between steps
    after = env.step(td.clone())["next", "plant", "h"]
    shifted = QuadrupleTankEnv(QuadrupleTankParams(gamma1=0.6), **kwargs)
    expected = shifted.step(td.clone())["next", "plant", "h"]
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, expected)


# --------------------------------------------------------------------------- observation
def test_default_observation_adds_voltages(small_task):
    """eq 3.12 lacks the voltages the action changes; the default observation adds v1, v2,
    the tracking error and its integral (docs/design.md)."""
    assert small_task.observation == "voltages_integral"
    assert OBSERVATIONS["voltages_integral"][:3] == OBSERVATIONS["voltages"]
    assert OBSERVATIONS["voltages"] == [("measurement", "h"), ("setpoint", "h"), ("plant", "v")]
    assert OBSERVATIONS["thesis"] == [("measurement", "h"), ("setpoint", "h")]  # eq 3.12


@pytest.mark.parametrize("observation", sorted(OBSERVATIONS))
def test_observation_is_normalised_concatenation(small_task, action_generator, observation):
    small_task.observation = observation
    small_task.noise_std = 0.2  # measurement and plant levels differ: the right one must be used
    env = make_qt_env(small_task, num_envs=2, seed=0)
    loc, scale = observation_norm(dataclasses.asdict(small_task), QuadrupleTankParams())
    td = env.reset()
    for _ in range(3):
        raw = torch.cat([td[key] for key in OBSERVATIONS[observation]], -1)
        torch.testing.assert_close(td["observation"], (raw - loc) / scale)
        td = env.step(td.set("action", _actions(1, (2,), action_generator)[0]))["next"]
    # Levels 0..20 cm map to [-2, 2]; so do voltages 0..6 V where they are observed.
    torch.testing.assert_close(loc[:4], torch.full((4,), 10.0))
    torch.testing.assert_close(scale[:4], torch.full((4,), 5.0))
    if ("plant", "v") in OBSERVATIONS[observation]:
        torch.testing.assert_close(loc[6:8], torch.tensor([3.0, 3.0]))
        torch.testing.assert_close(scale[6:8], torch.tensor([1.5, 1.5]))
    if ("setpoint", "error") in OBSERVATIONS[observation]:
        torch.testing.assert_close(td["setpoint", "error"], td["setpoint", "h"] - td["measurement", "h"][..., :2])


def test_factory_rejects_unknown_observation(small_task):
    small_task.observation = "everything"
    with pytest.raises(ValueError, match="observation"):
        make_qt_env(small_task)


# --------------------------------------------------------------------------- pickling
def test_env_and_constructor_survive_pickling(small_task, action_generator):
    constructor = functools.partial(make_qt_env, small_task, num_envs=3, seed=5)
    rebuilt = pickle.loads(pickle.dumps(constructor))()
    original = constructor()
    copy = pickle.loads(pickle.dumps(original))
    actions = _actions(8, (3,), action_generator)
    ref, _ = _drive(original, actions)
    for env in (rebuilt, copy):
        out, _ = _drive(env, actions)
        assert (out == ref).all()


# --------------------------------------------------------------------------- properties
_ENV = QuadrupleTankEnv(batch_size=(3,), episode_steps=STEPS, seed=0, schedule=STANDARD_SCHEDULE)


@settings(max_examples=50, deadline=None)
@given(
    h0=st.lists(st.lists(st.floats(0.0, 20.0), min_size=4, max_size=4), min_size=3, max_size=3),
    v0=st.lists(st.lists(st.floats(0.0, 6.0), min_size=2, max_size=2), min_size=3, max_size=3),
    moves=st.lists(
        st.lists(st.lists(st.floats(-0.5, 0.5), min_size=2, max_size=2), min_size=3, max_size=3),
        min_size=1,
        max_size=40,
    ),
)
def test_env_states_stay_physical_under_admissible_actions(h0, v0, moves):
    td = _ENV.reset()
    td["plant", "h"] = torch.tensor(h0)
    td["plant", "v"] = torch.tensor(v0)
    for dv in torch.tensor(moves):
        td = step_mdp(_ENV.step(td.set("action", dv)))
        h, v = td["plant", "h"], td["plant", "v"]
        assert torch.isfinite(h).all() and torch.isfinite(td["measurement", "h"]).all()
        assert (h >= 0).all() and (h <= 20.0).all()
        assert (v >= 0).all() and (v <= 6.0).all()
        assert _ENV.observation_spec["plant"].is_in(td["plant"])


def test_schema_defaults_are_the_training_task():
    """QTTaskConfig() (and the gymnasium env built from it) is psvrl/conf/task/qt_servo.yaml's task."""
    import yaml

    yaml_task = yaml.safe_load(
        (Path(__file__).resolve().parents[2] / "psvrl" / "conf" / "task" / "qt_servo.yaml").read_text()
    )
    schema = dataclasses.asdict(QTTaskConfig())
    differing = {k: (v, schema[k]) for k, v in yaml_task.items() if k in schema and k != "plant" and v != schema[k]}
    assert differing == {}
