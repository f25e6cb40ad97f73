"""The plant-floor layering of the PSV task env: ``task.low_level_minutes`` and ``task.ore_analyser``.

docs/psv_model.md, "The plant-floor layering". The float comparisons between layerings are of
the same plant minutes stepped in float32 and rounded to float32 at each control step's end
(the batch-() float step keeps float64 within a step): 12 times more roundings in a 5-minute
layering than in the hourly one, so they agree to a few float32 ulps of each quantity, and the
bounds below (1e-5 relative) leave two orders of magnitude to another CPU's rounding.
"""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import step_mdp

from psvrl.controllers.psv_pi import PSVInterfacePIPolicy
from psvrl.envs.plants.psv_disturbances import OreProfile
from psvrl.envs.psv_factory import make_psv_env, psv_coercion, psv_expert, psv_task_pi_gains
from psvrl.psv_metrics import psv_metrics, step_hours

HOURS = 6


def _hold(td):
    """A policy that never moves F_m (action 0)."""
    td.set("action", torch.zeros_like(td["expert", "action"]))
    return td


def _rich_step(at_h: float = 1.0, mult: float = 1.3) -> OreProfile:
    return OreProfile(time_h=(0.0, at_h), bitumen_fraction=(0.11, 0.11 * mult))


def _rollout(task: dict, policy=_hold, seed: int = 0):
    env = make_psv_env(task, seed=seed)
    return env, env.rollout(env.base_env.episode_steps, policy, break_when_any_done=False)


def test_a_five_minute_layering_steps_the_same_plant_minutes_as_the_hour():
    task = {"episode_hours": HOURS, "density_control": "off", "ore": _rich_step(), "setpoints": "constant"}
    _, hourly = _rollout(task)
    _, floor = _rollout({**task, "low_level_minutes": 5})
    assert hourly.shape == (HOURS,) and floor.shape == (HOURS * 12,)
    assert step_hours(hourly) == 1.0 and step_hours(floor) == pytest.approx(5 / 60, abs=1e-9)
    for key in ("froth_volume", "middlings_volume", "froth", "tailings"):
        a, b = hourly["next", "plant", key][-1], floor["next", "plant", key][-1]
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-7)
    # every 12th step of the floor's ends an hour: the same interface as the hour's step
    torch.testing.assert_close(
        floor["next", "measurement", "interface"][11::12], hourly["next", "measurement", "interface"], rtol=1e-5, atol=0
    )
    # the costs are hours (or units x h) in either layering: the same minutes counted
    assert float(hourly["next", "cost"][..., 0].sum()) > 1.0  # the uncontrolled interface left the range
    torch.testing.assert_close(
        floor["next", "cost"].double().sum(0), hourly["next", "cost"].double().sum(0), rtol=1e-4, atol=1e-6
    )
    a, b = psv_metrics(hourly), psv_metrics(floor)
    assert a["hours"] == b["hours"] == HOURS
    # the economic objective and the RR come from the same minutes' sums
    assert b["economic_mean"] == pytest.approx(a["economic_mean"], rel=1e-5)
    assert b["rr_mean"] == pytest.approx(a["rr_mean"], rel=1e-5)
    assert b["rr_window"]["raw"]["mean"] == pytest.approx(a["rr_window"]["raw"]["mean"], rel=1e-5)
    # hours with a minute outside: counted by whole hours in one, by 5 minutes in the other
    high_a, high_b = a["violations"]["interface_high"], b["violations"]["interface_high"]
    assert 0 < high_b <= high_a <= high_b + 1.0


def test_the_analyser_reads_the_grade_its_delay_late_and_with_its_noise():
    task = {
        "episode_hours": 2,
        "low_level_minutes": 1,
        "ore": _rich_step(1.0),
        "ore_analyser": "nir",
        "pi_kp": 1.6,
        "pi_ti": 0.5,
    }
    _, r = _rollout({**task, "analyser_noise": 0.0, "analyser_delay_minutes": 3})
    true, read = r["next", "measurement", "ore_bitumen"][:, 0], r["next", "measurement", "ore_grade"][:, 0]
    assert int((true != true[0]).nonzero()[0]) == 60  # the grade steps in the 61st minute
    assert int((read != read[0]).nonzero()[0]) == 63  # and the analyser shows it 3 minutes later
    torch.testing.assert_close(read[3:], true[:-3])
    assert r["observation"].shape == (120, 5)  # the markov observation and the reading
    _, noisy = _rollout({**task, "ore": "constant", "analyser_noise": 0.015, "analyser_delay_minutes": 0})
    m = noisy["next", "measurement"]
    relative = (m["ore_grade"] / m["ore_bitumen"] - 1).double()
    assert 0.012 < float(relative.std()) < 0.018  # 120 draws: the std within about ±20 %


def test_the_analyser_noise_is_seeded_and_its_delay_line_resumes():
    task = {
        "episode_hours": 1,
        "low_level_minutes": 5,
        "ore": "noise",
        "ore_analyser": "nir",
        "analyser_delay_minutes": 4,
    }
    pi = PSVInterfacePIPolicy()

    def readings(r):
        return r["next", "measurement", "ore_grade"]

    first = make_psv_env(task, num_envs=3, seed=2)
    r = first.rollout(5, pi, break_when_any_done=False)
    saved, generator = first.base_env.resume_state(), first.base_env._analyser_generator.get_state()
    assert len(saved["grade_history"]) == 5  # the delay line: 4 minutes back and the present one
    carry = step_mdp(r[:, -1])
    on = first.rollout(3, pi, auto_reset=False, tensordict=carry.clone(), break_when_any_done=False)
    # a fresh env given the saved state goes on with the same readings (psvrl.resume saves the generator)
    resumed = make_psv_env(task, num_envs=3, seed=2)
    resumed.reset()
    resumed.base_env.load_resume_state(saved)
    resumed.base_env._analyser_generator.set_state(generator)
    again = resumed.rollout(3, pi, auto_reset=False, tensordict=carry.clone(), break_when_any_done=False)
    assert torch.equal(readings(again), readings(on))
    same = make_psv_env(task, num_envs=3, seed=2).rollout(5, pi, break_when_any_done=False)
    other = make_psv_env(task, num_envs=3, seed=3).rollout(5, pi, break_when_any_done=False)
    assert torch.equal(readings(same), readings(r))
    assert not torch.equal(readings(other), readings(r))


def test_the_feedforward_on_the_grade_cuts_a_grade_steps_excursion():
    """Physics, not a tuning result: with the same PI, the analyser's feedforward on a +30 %
    grade step keeps the interface nearer its setpoint than the PI alone (the minute-by-minute
    extremes); a wrong-signed gain does worse than none."""
    task = {"episode_hours": 12, "low_level_minutes": 5, "ore": _rich_step(2.0), "setpoints": "constant",
            "ore_analyser": "nir", "analyser_noise": 0.0, "pi_kp": 0.8, "pi_ti": 0.75}  # fmt: skip

    def excursion(gain: float) -> float:
        _, r = _rollout({**task, "pi_feedforward": gain}, policy=PSVInterfacePIPolicy())
        m = r["next", "measurement"]
        return float(torch.maximum(m["interface_max"] - 23.5, 23.5 - m["interface_min"]).max())

    none, right, wrong = excursion(0.0), excursion(-0.5), excursion(0.5)
    assert right < 0.6 * none
    assert wrong > none


def test_the_layerings_pi_gains_and_the_coercion_in_steps():
    floor = {"low_level_minutes": 5, "episode_hours": 4}
    env = make_psv_env(floor)
    expert = psv_expert(env)
    assert expert.dt_hours == pytest.approx(5 / 60)
    assert expert.gains == psv_task_pi_gains(floor)
    assert psv_task_pi_gains({}) == psv_task_pi_gains({"low_level_minutes": 60})
    assert psv_task_pi_gains(floor).interface_feedforward == 0.0  # no analyser: no feedforward
    given = psv_task_pi_gains({**floor, "pi_kp": 0.3, "pi_ti": 2.0, "pi_feedforward": -1.0, "ore_analyser": "nir"})
    assert (given.interface_kp, given.interface_ti, given.interface_feedforward) == (0.3, 2.0, -1.0)
    assert psv_coercion({"hours": 10}, training=True, steps_per_hour=12).steps == 120
    assert env.base_env.episode_steps == 48


@pytest.mark.parametrize(
    ("field", "value", "says"),
    [
        ("low_level_minutes", 7, "allowed: [1, 2, 3, 4, 5, 6, 10, 12, 15, 20, 30, 60]"),
        ("low_level_minutes", True, "task.low_level_minutes=True"),
        ("ore_analyser", "laser", "allowed: ['none', 'nir']"),
        ("analyser_noise", -0.1, "task.analyser_noise=-0.1"),
        ("analyser_delay_minutes", 1.5, "task.analyser_delay_minutes=1.5"),
        ("pi_kp", float("nan"), "task.pi_kp=nan"),
    ],
)
def test_bad_plant_floor_options_name_the_value_and_what_is_allowed(field, value, says):
    task = {"episode_hours": 2, "ore_analyser": "nir", field: value}
    with pytest.raises(ValueError) as caught:
        make_psv_env(task)
    assert says in str(caught.value)


def test_a_period_without_tuned_gains_asks_for_them():
    with pytest.raises(ValueError) as caught:
        make_psv_env({"episode_hours": 2, "low_level_minutes": 20})
    assert "task.pi_kp and task.pi_ti" in str(caught.value) and "--minutes 20" in str(caught.value)
    make_psv_env({"episode_hours": 2, "low_level_minutes": 20, "pi_kp": 0.4, "pi_ti": 1.0})


def test_the_hierarchy_runs_its_blocks_of_plant_floor_steps():
    from psvrl.tasks import get_task

    spec = get_task("psv_hierarchy")
    task = {"episode_hours": 12, "ore": "noise", "low_level_minutes": 5}
    env, policy, _ = spec.baseline("regulated")(task, spec.make_env(task, seed=1), None)
    assert env.base_env.steps == 24 and spec.step_hours(env) == 2.0  # a 2 h block of 5-minute steps
    r = env.rollout(env.base_env.episode_steps, policy, break_when_any_done=False)
    m = spec.metrics(r)
    assert r.shape == (6,) and m["hours"] == 12
    assert 30_000 < m["economic_mean"] < 60_000  # $/h, not $ per 5-minute step


def test_a_bad_period_on_the_command_line_exits_non_zero_and_names_it(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "result.json"
    done = subprocess.run(
        [sys.executable, "-m", "psvrl.evaluate", "task=psv_interface", "policy=pi", "task.low_level_minutes=7", f"out={out}"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode != 0 and not out.exists()
    assert "task.low_level_minutes=7" in done.stderr and "allowed" in done.stderr


def test_coerced_learnings_phase_is_counted_in_the_layerings_steps():
    """``algo.bc.decay_frames`` (phase 1's end) is ``task.coerce.hours`` of steps of every copy:
    12 steps an hour in a 5-minute layering, as the env's coercion counts them."""
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    from psvrl.config import register_configs
    from psvrl.train import with_task_overrides

    conf = Path(__file__).resolve().parents[2] / "psvrl" / "conf"
    register_configs()
    frames = {}
    for minutes in (60, 5):
        args = ["task=psv_interface", "task.coerce.hours=15", "collector.num_workers=1",
                "collector.envs_per_worker=4", f"task.low_level_minutes={minutes}"]  # fmt: skip
        with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
            cfg = compose(config_name="config", overrides=with_task_overrides(["train", *args])[1:])
        frames[minutes] = int(cfg.algo.bc.decay_frames)
    assert frames == {60: 15 * 4, 5: 15 * 12 * 4}
    assert psv_coercion({"hours": 15}, training=True, steps_per_hour=12).steps * 4 == frames[5]


def test_the_shipped_plant_floor_agent_acts_every_five_minutes_on_the_grade(tmp_path):
    """``psvrl/pretrained/psv_interface_plant_floor.pt`` fixes its layering when evaluated (the
    task keeps the thesis's defaults here) and is a working controller: on a day of hourly ore
    draws it keeps the range and tracks about as the plant-floor PI does (its held-out figures:
    docs/psv_model.md, "The plant-floor layering")."""
    import json
    import subprocess
    import sys
    from importlib import resources

    from psvrl.policies import checkpoint_task_overrides

    path = str(resources.files("psvrl") / "pretrained" / "psv_interface_plant_floor.pt")
    fixed = checkpoint_task_overrides(path, "psv_interface")
    assert (fixed["low_level_minutes"], fixed["ore_analyser"]) == (5, "nir")
    results = {}
    for name, policy, extra in (
        ("agent", path, []),
        ("pi", "pi", ["task.low_level_minutes=5", "task.ore_analyser=nir"]),
    ):
        out = tmp_path / f"{name}.json"
        args = [
            "task=psv_interface",
            f"policy={policy}",
            "task.ore=noise",
            "task.episode_hours=24",
            f"out={out}",
            *extra,
        ]
        subprocess.run([sys.executable, "-m", "psvrl.evaluate", *args], check=True, capture_output=True, timeout=300)
        results[name] = json.loads(out.read_text())
    agent, pi = results["agent"], results["pi"]
    assert agent["violations"] == pi["violations"] == {"interface_low": 0.0, "interface_high": 0.0, "sanding": 0.0}
    assert agent["interface"]["mse"] < 1.25 * pi["interface"]["mse"]
    assert agent["interface"]["iae"] < 1.25 * pi["interface"]["iae"]


def test_the_gymnasium_env_steps_the_plant_floor_to_its_own_length():
    """``psvrl/PSVInterface-v0`` with the plant-floor layering: the TorchRL step (its float fast
    path is the hourly one), the analyser's reading in the Box, truncation after the env's
    own 12 steps an hour (pass ``max_episode_steps`` to ``gymnasium.make`` above 4000 steps)."""
    import gymnasium as gym
    import numpy as np

    import psvrl.gym  # noqa: F401 (registers the ids)

    env = gym.make("psvrl/PSVInterface-v0", task={"low_level_minutes": 5, "ore_analyser": "nir", "episode_hours": 2})
    obs, _ = env.reset(seed=0)
    assert obs.shape == (5,) and env.observation_space.contains(obs)
    steps, done = 0, False
    while not done:
        obs, reward, terminated, truncated, _ = env.step(np.zeros(1, np.float32))
        steps, done = steps + 1, terminated or truncated
    assert steps == 24 and truncated and not terminated and np.isfinite(reward)


def test_the_shipped_plant_floor_sanding_agent_keeps_the_threshold_every_minute():
    """``psvrl/pretrained/psv_sanding_plant_floor.pt`` (the sanding agent trained at the 5-minute
    rate, the interface by its PI) fixes its layering and controls when evaluated, and on a day
    of hourly ore draws keeps the tailings under 1480 kg/m^3 in every minute and the interface in
    its range (its held-out figures: docs/psv_model.md, "The plant-floor layering")."""
    from importlib import resources

    from psvrl.policies import checkpoint_task_overrides, make_policy
    from psvrl.rollouts import evaluate_policy
    from psvrl.tasks import get_task

    path = str(resources.files("psvrl") / "pretrained" / "psv_sanding_plant_floor.pt")
    fixed = checkpoint_task_overrides(path, "psv_interface")
    assert (fixed["low_level_minutes"], fixed["ore_analyser"], fixed["density_control"]) == (5, "nir", "agent")
    spec = get_task("psv_interface")
    task = {"name": "psv_interface", "ore": "noise", "episode_hours": 24, **fixed}
    env = spec.make_env(task, num_envs=0, seed=700_001)
    env, actor, _ = make_policy(path, task, env)
    metrics, _ = evaluate_policy(env, actor, metrics=spec.metrics)
    assert metrics["violations"] == {"interface_low": 0.0, "interface_high": 0.0, "sanding": 0.0}
    assert metrics["rho_t_max"] < 1480.0
