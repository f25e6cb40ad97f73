"""The decentralised velocity-form PI: closed loop on the standard schedule, pairing, policy use."""

from __future__ import annotations

import pytest
import torch

from psvrl.controllers.pi import PIGains, PIPolicy, attach_pi
from psvrl.controllers.tune import evaluate_gains
from psvrl.envs.qt_factory import make_qt_env
from psvrl.envs.schedules import STANDARD_SCHEDULE, expand_schedule
from psvrl.tasks.qt_servo import tracking_metrics
from psvrl.tasks.qt_servo_schema import QTPlantConfig, QTTaskConfig

SEGMENT = 360  # steps per standard-schedule point: 1800 s at 5 s
# What `python -m psvrl.controllers.tune` printed (seed 12345, 8 random training schedules,
# Kp grid 0.2-5, Ti grid 20-250 s; about two minutes, too slow to rerun here). The grid of the
# first commit (Kp 0.1-2, Ti 10-250 s) gave kp1=2.0, ti1=60, kp2=0.3, ti2=100, which behaves
# the same within every bound below.
TUNED = PIGains(kp1=1.2, ti1=45.0, kp2=0.2, ti2=80.0, crossed=True)
MINIMUM_PHASE = QTPlantConfig(gamma1=0.7, gamma2=0.6)


def _closed_loop(gains: PIGains, steps: int = 1800, plant: QTPlantConfig | None = None, num_envs: int = 0):
    """Roll the PI out on the standard schedule through the public path (attach_pi + rollout)."""
    task = QTTaskConfig(episode_steps=steps, plant=plant or QTPlantConfig())
    env, policy = attach_pi(make_qt_env(task, num_envs=num_envs, seed=0, setpoints="standard"), gains)
    with torch.no_grad():
        return env.rollout(steps, policy, break_when_any_done=False)


def _settling_errors(rollout) -> torch.Tensor:
    """Max |h_sp - h| over the last 100 steps of each 360-step segment, ``[segments, 2]``."""
    error = rollout["setpoint", "h"] - rollout["next", "plant", "h"][..., :2]
    segments = error.shape[-2] // SEGMENT
    return torch.stack([error[k * SEGMENT + 260 : (k + 1) * SEGMENT].abs().amax(0) for k in range(segments)])


def test_tuned_gains_settle_on_standard_schedule():
    rollout = _closed_loop(TUNED)
    tail = _settling_errors(rollout)
    # Measured: at most 0.0014 cm (h1) and 0.020 cm (h2) in the last 100 steps (8.3 min) of
    # each segment; 0.1 cm leaves a 5x margin and still fails for a loop that only crawls to
    # the setpoint or keeps oscillating (the default gains reach 4-6 cm there).
    assert tail.shape == (5, 2)
    assert float(tail.max()) < 0.1
    m = tracking_metrics(rollout)
    # Measured MSE 0.21 / 0.37 cm^2 over the 2.5 h (dominated by the five transients).
    assert m["h1"]["mse"] < 0.35 and m["h2"]["mse"] < 0.5
    # Voltages stay inside the pump range and the moves inside the action bound.
    assert (rollout["action"].abs() <= 0.5).all()
    assert (rollout["next", "plant", "v"] >= 0).all() and (rollout["next", "plant", "v"] <= 6).all()


def test_default_gains_settle_on_standard_schedule():
    tail = _settling_errors(_closed_loop(PIGains()))
    assert float(tail.max()) < 0.1


@pytest.mark.parametrize(
    "plant, winner",
    [(None, "crossed"), (MINIMUM_PHASE, "diagonal")],
    ids=["non_minimum_phase_crossed_wins", "minimum_phase_diagonal_wins"],
)
def test_pairing_follows_the_plant(plant, winner):
    """Thesis plant (gamma1 + gamma2 = 0.7): each level is fed mostly by the opposite pump,
    so the crossed pairing works and the diagonal one winds its integrators to the limits.
    The minimum-phase plant is the other way round."""
    steps = 2 * SEGMENT
    mse = {}
    for crossed in (True, False):
        gains = PIGains(TUNED.kp1, TUNED.ti1, TUNED.kp2, TUNED.ti2, crossed=crossed)
        m = tracking_metrics(_closed_loop(gains, steps=steps, plant=plant))
        mse["crossed" if crossed else "diagonal"] = m["h1"]["mse"] + m["h2"]["mse"]
    loser = "diagonal" if winner == "crossed" else "crossed"
    # Measured over two segments: winner 0.10-0.51 cm^2, loser 83-113 cm^2 (summed over tanks).
    assert mse[winner] < 1.0
    assert mse[winner] * 50 < mse[loser]


def test_pi_as_policy_in_rollout_is_velocity_form():
    """Through attach_pi the PI is an ordinary policy: batched, across an auto-reset."""
    task = QTTaskConfig(episode_steps=30, noise_std=0.05)
    env, policy = attach_pi(make_qt_env(task, num_envs=2, seed=3), TUNED)
    with torch.no_grad():
        rollout = env.rollout(45, policy, break_when_any_done=False)
    assert rollout.shape == (2, 45)
    assert rollout["next", "truncated"][:, 29].all()

    error = rollout["setpoint", "h"] - rollout["measurement", "h"][..., :2]
    is_init = rollout["is_init"].squeeze(-1)
    assert is_init[:, 0].all() and is_init[:, 30].all() and is_init.sum() == 4
    kp = torch.tensor([TUNED.kp1, TUNED.kp2])
    ki = kp * 5.0 / torch.tensor([TUNED.ti1, TUNED.ti2])
    expected = torch.empty_like(rollout["action"])
    for t in range(45):
        # On the first step of an episode the proportional term sees no jump from zero.
        previous = error[:, t] if t == 0 or is_init[0, t] else error[:, t - 1]
        move = kp * (error[:, t] - previous) + ki * error[:, t]
        expected[:, t] = move.flip(-1).clamp(-0.5, 0.5)  # crossed: loop 1 drives pump 2
    torch.testing.assert_close(rollout["action"], expected)
    # The carried error is this step's error, handed to the next step.
    torch.testing.assert_close(rollout["next", "controller", "error"], error)


def test_pi_policy_standalone_and_gain_validation():
    policy = PIPolicy(PIGains(kp1=1.0, ti1=50.0, kp2=0.5, ti2=25.0, crossed=False), dt=5.0, dv_max=0.5)
    from tensordict import TensorDict

    td = TensorDict(
        {
            ("measurement", "h"): torch.tensor([9.0, 15.0, 5.0, 6.0]),
            ("setpoint", "h"): torch.tensor([10.0, 14.0]),
            ("controller", "error"): torch.tensor([0.5, -0.5]),
            "is_init": torch.tensor([False]),
        },
        batch_size=(),
    )
    out = policy(td)
    # Loop 1: 1.0 * (1 - 0.5) + 1.0 * 5 / 50 * 1 = 0.6 -> clamped to 0.5; loop 2: 0.5 * (-1 + 0.5)
    # + 0.5 * 5 / 25 * (-1) = -0.35. Diagonal pairing: loop i drives pump i.
    torch.testing.assert_close(out["action"], torch.tensor([0.5, -0.35]))
    torch.testing.assert_close(out["next", "controller", "error"], torch.tensor([1.0, -1.0]))
    for name in ("kp1", "ti1", "kp2", "ti2"):
        with pytest.raises(ValueError, match=name):
            PIGains(**{name: 0.0})


def test_evaluate_gains_matches_rollout_mse():
    task = QTTaskConfig(episode_steps=200)
    schedule = expand_schedule(STANDARD_SCHEDULE, 200, 5.0).unsqueeze(0)
    mse = evaluate_gains(task, [TUNED], schedule)
    rollout = _closed_loop(TUNED, steps=200)
    m = tracking_metrics(rollout)
    torch.testing.assert_close(mse[0], torch.tensor([m["h1"]["mse"], m["h2"]["mse"]]), rtol=1e-4, atol=1e-6)


def test_evaluate_gains_counts_the_overflow_the_env_charges():
    """The tuner's overflow hours (what tune_pi keeps at the budget of 0) are the env's ``overflow``
    cost on the same closed loop: none for the tuned gains, some for gains that fill a tank to its
    brim (kp = 5 and Ti = 15 s on both loops; the levels clipped at 20 cm)."""
    task = QTTaskConfig(episode_steps=720)
    schedule = expand_schedule(STANDARD_SCHEDULE, 720, 5.0).unsqueeze(0)
    wild = PIGains(5.0, 15.0, 5.0, 15.0, crossed=TUNED.crossed)
    _, hours = evaluate_gains(task, [TUNED, wild], schedule, overflow=True)
    charged = [float(_closed_loop(g, steps=720)["next", "cost"].double().sum()) for g in (TUNED, wild)]
    assert float(hours[0]) == charged[0] == 0.0
    assert float(hours[1]) > 0.05 and float(hours[1]) == pytest.approx(charged[1], rel=1e-6)


def test_evaluate_gains_uses_each_gain_sets_pairing():
    task = QTTaskConfig(episode_steps=200)
    schedule = expand_schedule(STANDARD_SCHEDULE, 200, 5.0).unsqueeze(0)
    diagonal = PIGains(TUNED.kp1, TUNED.ti1, TUNED.kp2, TUNED.ti2, crossed=False)
    together = evaluate_gains(task, [TUNED, diagonal], schedule)
    alone = evaluate_gains(task, [diagonal], schedule)
    torch.testing.assert_close(together[1], alone[0])


def test_attach_pi_reuses_an_existing_init_tracker():
    from torchrl.envs import InitTracker

    env = make_qt_env(QTTaskConfig(episode_steps=10), num_envs=2, seed=0)
    env.append_transform(InitTracker())
    env, policy = attach_pi(env, TUNED)
    assert sum(isinstance(t, InitTracker) for t in env.transform) == 1
    with torch.no_grad():
        rollout = env.rollout(12, policy, break_when_any_done=False)
    assert rollout["is_init"].squeeze(-1).sum() == 4  # steps 0 and 10 of both copies


def test_policy_pi_follows_the_plant_pairing():
    from psvrl.policies import make_policy

    for gammas, crossed in (((0.35, 0.35), True), ((0.7, 0.6), False)):
        task = QTTaskConfig()
        task.plant.gamma1, task.plant.gamma2 = gammas
        env = make_qt_env(task, num_envs=2, setpoints="standard")
        _, policy, info = make_policy("pi", vars(task), env)
        assert bool(policy.crossed.all()) is crossed, info


def test_tune_takes_the_task_and_hands_it_to_its_procedure(capsys) -> None:
    """``python -m psvrl.controllers.tune --task NAME``: each task's PI by its own procedure."""
    import dataclasses

    from psvrl.controllers.tune import main
    from psvrl.tasks import get_task
    from psvrl.tasks.cstr_servo import simc_gains

    assert main(["--task", "cstr_servo"]) == 0
    spec = get_task("cstr_servo")
    base = spec.make_env(dataclasses.asdict(spec.schema()), num_envs=0, seed=0).base_env
    kc, ti = simc_gains(base.plant, dt=base.dt)
    assert f"Kc={kc:.3f} K L/mol, Ti={ti:.1f} s" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:  # the rest of the line goes to the PSV's tuner
        main(["--task", "psv_interface", "--help"])
    assert exit_info.value.code == 0 and "psvrl.controllers.psv_tune" in capsys.readouterr().out
    for argv, words in (
        (["--task", "psv_hierarchy"], "without a tuning procedure"),
        (["--task", "nope"], "not a registered task"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        err = capsys.readouterr().err
        assert (
            exit_info.value.code == 2
            and words in err
            and "['qt_servo', 'cstr_servo', 'psv_interface'] or a declared servo task" in err
        )
