"""The quadruple-tank task's control metrics (Tables 3.3-3.4; psvrl.tasks.qt_servo) on hand-made data."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from psvrl.tasks.qt_servo import PAIRED_PUMP, tracking_metrics, transient_split


def _rollout(setpoint, levels, voltages, reward) -> TensorDict:
    """A rollout TensorDict with the keys tracking_metrics reads; batch shape = setpoint's [..., T]."""
    setpoint = torch.as_tensor(setpoint, dtype=torch.float32)
    batch = setpoint.shape[:-1]
    return TensorDict(
        {
            ("setpoint", "h"): setpoint,
            ("next", "plant", "h"): torch.as_tensor(levels, dtype=torch.float32),
            ("next", "plant", "v"): torch.as_tensor(voltages, dtype=torch.float32),
            ("next", "reward"): torch.as_tensor(reward, dtype=torch.float32),
        },
        batch_size=batch,
    )


def test_tracking_metrics_single_episode_by_hand():
    # Four samples. Errors sp - h: tank 1 (1, -1, 2, 0) cm, tank 2 (0.5, 0.5, -0.5, -0.5) cm.
    setpoint = [[10.0, 12.0]] * 4
    levels = [
        [9.0, 11.5, 5.0, 6.0],
        [11.0, 11.5, 5.0, 6.0],
        [8.0, 12.5, 5.0, 6.0],
        [10.0, 12.5, 5.0, 6.0],
    ]
    # Pump 1: (3, 3, 3, 3) V, variance 0; pump 2: (1, 2, 3, 4) V, sample variance 5/3.
    voltages = [[3.0, 1.0], [3.0, 2.0], [3.0, 3.0], [3.0, 4.0]]
    reward = [[-1.0], [-2.0], [-3.0], [-4.0]]
    m = tracking_metrics(_rollout(setpoint, levels, voltages, reward))
    assert m["h1"]["mse"] == pytest.approx((1 + 1 + 4 + 0) / 4)
    assert m["h2"]["mse"] == pytest.approx(0.25)
    # IAE is the plain sum of |e| over samples (not times dt): Table 3.3's scale.
    assert m["h1"]["iae"] == pytest.approx(4.0)
    assert m["h2"]["iae"] == pytest.approx(2.0)
    # VC pairs tank 1 with pump 2 and tank 2 with pump 1 (§3.4.4); sample variance (n - 1).
    assert PAIRED_PUMP == {"h1": 1, "h2": 0}
    assert m["h1"]["vc"] == pytest.approx(5.0 / 3.0)
    assert m["h2"]["vc"] == pytest.approx(0.0)
    assert m["episode_return"] == pytest.approx(-10.0)


def test_tracking_metrics_ignores_upper_tanks():
    setpoint = [[10.0, 12.0]] * 3
    voltages = [[3.0, 3.0]] * 3
    reward = [[0.0]] * 3
    a = tracking_metrics(_rollout(setpoint, [[10.0, 12.0, 1.0, 1.0]] * 3, voltages, reward))
    b = tracking_metrics(_rollout(setpoint, [[10.0, 12.0, 19.0, 0.0]] * 3, voltages, reward))
    assert a == b
    assert a["h1"]["mse"] == 0.0 and a["h2"]["iae"] == 0.0


def test_tracking_metrics_averages_over_episodes():
    # Two episodes of three samples: tank 1 errors (1, 1, 1) and (3, 3, 3); tank 2 none.
    setpoint = torch.full((2, 3, 2), 10.0)
    levels = torch.full((2, 3, 4), 10.0)
    levels[0, :, 0] = 9.0
    levels[1, :, 0] = 7.0
    voltages = torch.tensor([[[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]], [[1.0, 0.0], [1.0, 0.0], [1.0, 6.0]]])
    reward = torch.tensor([[[-1.0], [-1.0], [-1.0]], [[-2.0], [-2.0], [-2.0]]])
    m = tracking_metrics(_rollout(setpoint, levels, voltages, reward))
    assert m["h1"]["mse"] == pytest.approx((1 + 9) / 2)
    assert m["h1"]["iae"] == pytest.approx((3 + 9) / 2)  # per-episode sums, then their mean
    assert m["h2"]["iae"] == 0.0
    # Variance within each episode over time, then the mean: pump 2 (0, 0, 0) and (0, 0, 6) -> (0 + 12) / 2.
    assert m["h1"]["vc"] == pytest.approx(6.0)
    # Pump 1 (1, 2, 3) and (1, 1, 1) -> (1 + 0) / 2; not the variance of all six values.
    assert m["h2"]["vc"] == pytest.approx(0.5)
    assert m["episode_return"] == pytest.approx((-3.0 - 6.0) / 2)


def test_tracking_metrics_on_a_real_rollout_matches_reward():
    """On an env rollout the return is the sum of eq 3.18 penalties; with no moves it is -IAE."""
    from psvrl.envs.quadruple_tank import QuadrupleTankEnv
    from psvrl.envs.schedules import STANDARD_SCHEDULE

    env = QuadrupleTankEnv(batch_size=(2,), episode_steps=30, seed=0, schedule=STANDARD_SCHEDULE)
    rollout = env.rollout(30, lambda td: td.set("action", torch.zeros(2, 2)))
    m = tracking_metrics(rollout)
    assert m["episode_return"] == pytest.approx(-(m["h1"]["iae"] + m["h2"]["iae"]), rel=1e-5)
    assert m["h1"]["vc"] == 0.0 and m["h2"]["vc"] == 0.0  # voltages never moved


def test_transient_split_counts_the_window_after_each_change() -> None:
    T = 20
    setpoint = torch.full((T, 2), 10.0)
    setpoint[8:] = torch.tensor([12.0, 10.0])  # h1 setpoint moves at step 8
    level = torch.zeros(T, 4)
    level[:, :2] = setpoint
    level[0:3, 0] -= 1.0  # errors of 1 cm right after the start ...
    level[8:10, 0] -= 2.0  # ... and of 2 cm right after the move
    level[15, 1] -= 0.5  # an error outside both windows
    rollout = TensorDict({"setpoint": {"h": setpoint}, "next": {"plant": {"h": level}}}, batch_size=[T])
    split = transient_split(rollout, window=4)
    # transient samples: steps 0-3 and 8-11 (8 samples)
    assert abs(split["h1"]["transient"] - (3 * 1.0 + 2 * 4.0) / 8) < 1e-6
    assert split["h1"]["steady"] == 0.0
    assert abs(split["h2"]["steady"] - 0.25 / 12) < 1e-6 and split["h2"]["transient"] == 0.0
    with pytest.raises(ValueError, match="window=0"):
        transient_split(rollout, window=0)
