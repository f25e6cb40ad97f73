"""CoercedAction (psvrl.envs.transforms): coerced learning's demultiplexer, eqs 4.52-4.53, on the PSV task env."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import check_env_specs

from psvrl.envs.psv_factory import make_psv_env, make_psv_train_env, make_psv_validation_env
from psvrl.envs.transforms import CoercedAction

# 5-min plant iterations (the thesis: 1 min) keep the tests fast; the transform does not depend on them
TASK = {"episode_hours": 30, "train_episode_hours": 12, "steps_per_hour": 12, "coerce": {"hours": 5}}


class _Policy(TensorDictModuleBase):
    """``action = scale x expert action + offset``."""

    in_keys, out_keys = [("expert", "action")], ["action"]

    def __init__(self, scale: float, offset: float = 0.0) -> None:
        super().__init__()
        self.scale, self.offset = scale, offset

    def forward(self, td):
        return td.set("action", td["expert", "action"] * self.scale + self.offset)


def test_band_and_penalty_against_hand_computed_values() -> None:
    t = CoercedAction(10, fraction=0.05, cc=-2.0, band="expert", outside="agent")
    expert = torch.tensor([[0.4], [0.4], [-0.4], [-0.4], [0.0], [0.9]])
    agent = torch.tensor([[0.41], [0.43], [-0.39], [-0.5], [0.0], [-1.5]])  # the last one beyond the bound
    applied, in_band, penalty = t.demultiplex(agent, expert)
    # band: |a - c| < 0.05 |c| = 0.02 (eq 4.52, mirrored for c < 0; empty at c = 0)
    assert in_band[:, 0].tolist() == [True, False, True, False, False, False]
    torch.testing.assert_close(applied[:, 0], torch.tensor([0.4, 0.43, -0.4, -0.5, 0.0, -1.0]))
    # eq 4.53: cc / (A - |c - a|), A = 2, with a clipped to [-1, 1]: 1.9 -> -2 / 0.1
    expected = torch.tensor([-2 / 1.99, -2 / 1.97, -2 / 1.99, -2 / 1.9, -2 / 2.0, -2 / 0.1])
    torch.testing.assert_close(penalty[:, 0], expected)
    # the penalty stays finite where the distance is the whole range: |d| clamped to 0.99 A
    _, _, worst = t.demultiplex(torch.tensor([[-1.0]]), torch.tensor([[1.0]]))
    torch.testing.assert_close(worst, torch.tensor([[-2.0 / 0.02]]))


def test_range_band_and_clip_outside() -> None:
    t = CoercedAction(10, fraction=0.05, band="range", outside="clip")  # b = 0.05 x 2 = 0.1
    expert = torch.tensor([[0.0], [0.2], [0.2]])
    agent = torch.tensor([[0.05], [0.5], [-0.3]])
    applied, in_band, _ = t.demultiplex(agent, expert)
    assert in_band[:, 0].tolist() == [True, False, False]
    torch.testing.assert_close(applied[:, 0], torch.tensor([0.0, 0.3, 0.1]))  # clipped into [c - b, c + b]


def test_bad_settings_are_refused() -> None:
    for kwargs in ({"band": "x"}, {"outside": "x"}, {"fraction": 0.0}, {"cc": float("inf")}):
        with pytest.raises(ValueError, match="CoercedAction"):
            CoercedAction(1, **kwargs)
    with pytest.raises(ValueError, match="CoercedAction: steps=-1"):
        CoercedAction(-1)
    with pytest.raises(ValueError, match=r"task.coerce: unknown key\(s\) \['bogus'\]"):
        make_psv_train_env({**TASK, "coerce": {"bogus": 1}}, num_envs=1)


def test_every_role_passes_the_spec_check() -> None:
    for make, n in ((make_psv_train_env, 2), (make_psv_train_env, 0), (make_psv_validation_env, 0), (make_psv_env, 2)):
        check_env_specs(make(TASK, num_envs=n, seed=1))


def test_phase_one_then_free_and_the_agent_action_is_kept() -> None:
    env = make_psv_train_env(TASK, num_envs=2, seed=3)
    coerce = next(t for t in env.transform if isinstance(t, CoercedAction))
    rollout = env.rollout(8, _Policy(1.01))  # inside the band (1 % off): the expert's move is applied
    active = rollout["next", "coerce", "active"][..., 0]
    assert active[:, :5].all() and not active[:, 5:].any()  # 5 hours of phase 1, then free for good
    assert int(coerce.steps_taken) == 8 and not coerce.active
    # the collected action is the agent's own sample, not the applied one
    torch.testing.assert_close(rollout["action"], rollout["expert", "action"] * 1.01)
    # phase 1, inside the band: the env's reward (eq 4.37) is kept, -|I - I_SP|
    in_band = rollout["next", "coerce", "in_band"][..., 0]
    error = (rollout["next", "measurement", "interface"] - rollout["setpoint", "interface"]).abs()
    inside = in_band & active
    assert inside.any()
    torch.testing.assert_close(rollout["next", "reward"][inside], -error[inside])


def test_outside_the_band_the_penalty_replaces_the_reward_and_the_agent_acts() -> None:
    env = make_psv_train_env(TASK, num_envs=2, seed=3)
    agent = 0.5
    rollout = env.rollout(7, _Policy(0.0, agent))
    phase1 = rollout[:, :5]
    assert not phase1["next", "coerce", "in_band"].any()
    expected = -2.0 / (2.0 - (phase1["expert", "action"] - agent).abs())
    torch.testing.assert_close(phase1["next", "reward"], expected)
    # eq 4.52 as printed: outside the band the agent's move is applied (F_m moves by 0.5 x 0.2 F_m-bar a step)
    f_m = rollout["next", "plant", "F_m"][0, :, 0]
    step = env.base_env.nominal_middlings_flow * 0.2 * agent
    torch.testing.assert_close(f_m[1] - f_m[0], torch.tensor(step, dtype=f_m.dtype), rtol=1e-4, atol=1e-6)
    # phase 2: the env's own reward again
    free = rollout[:, 5:]
    error = (free["next", "measurement", "interface"] - free["setpoint", "interface"]).abs()
    torch.testing.assert_close(free["next", "reward"], -error)


def test_validation_and_evaluation_envs_never_coerce() -> None:
    task = {**TASK, "episode_hours": 6, "train_episode_hours": 3}
    for make, hours in ((make_psv_validation_env, 3), (make_psv_env, 6)):
        env = make(task, num_envs=1, seed=0)
        rollout = env.rollout(10, break_when_any_done=True)
        assert not rollout["next", "coerce", "active"].any()
        assert rollout.shape[-1] == hours  # validation: train_episode_hours; evaluation: episode_hours
