"""PSV validations rank by hours outside the constraints first (psv_validation_score), and a reseeded env repeats its ore."""

from __future__ import annotations

import torch

from psvrl.envs.psv_factory import make_psv_env
from psvrl.psv_metrics import psv_validation_score
from psvrl.tasks import get_task


def test_fewer_hours_outside_the_constraints_beat_a_higher_return() -> None:
    within = {"episode_return": -1500.0, "violations": {"interface_low": 0.0, "interface_high": 0.0, "sanding": 0.0}}
    outside = {"episode_return": -900.0, "violations": {"interface_low": 0.0, "interface_high": 0.0, "sanding": 0.25}}
    assert psv_validation_score(within) > psv_validation_score(outside)
    better = {**within, "episode_return": -1400.0}
    assert psv_validation_score(better) > psv_validation_score(within)
    # sanding before the interface: 0.25 h over 1480 is worse than 12 more hours outside 18.8-28.2 m
    interface = {
        "episode_return": -1500.0,
        "violations": {"interface_low": 12.0, "interface_high": 0.0, "sanding": 0.0},
    }
    assert psv_validation_score(interface) > psv_validation_score(outside)
    assert get_task("psv_interface").validation_score is psv_validation_score


def test_a_reseeded_noisy_env_draws_the_same_ore_again() -> None:
    env = make_psv_env({"episode_hours": 6, "steps_per_hour": 6, "ore": "noise", "ore_hold": "2h"}, num_envs=2, seed=3)
    first = env.rollout(6, break_when_any_done=False)["next", "measurement", "ore_bitumen"]
    env.rollout(3, break_when_any_done=False)  # the clock moves on, to the middle of a 2 h draw
    env.set_seed(3)
    again = env.rollout(6, break_when_any_done=False)["next", "measurement", "ore_bitumen"]
    torch.testing.assert_close(first, again, rtol=0, atol=0)
