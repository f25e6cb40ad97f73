"""psvrl.rollouts: a long evaluation shows its progress in plant hours (or steps) per second."""

from __future__ import annotations

from psvrl import rollouts
from psvrl.policies import make_policy
from psvrl.tasks import get_task


def test_progress_counts_plant_hours_of_every_copy(monkeypatch, capsys):
    monkeypatch.setattr(rollouts, "PROGRESS_DELAY_S", 0.0)  # shown at once (a real run waits a few seconds)
    task = {**vars(get_task("psv_interface").schema()), "episode_hours": 6}
    task["plant"] = dict(vars(task["plant"]))
    env = get_task("psv_interface").make_env(task, num_envs=2, seed=0, setpoints="standard")
    env, policy, _ = make_policy("pi", task, env)
    plain, _ = rollouts.evaluate_policy(env, policy)
    shown, _ = rollouts.evaluate_policy(env, policy, progress="evaluate pi")
    assert shown == plain  # the bar only counts
    err = capsys.readouterr().err
    assert "evaluate pi" in err and "12.0/12.0" in err and "h/s" in err  # 6 h x 2 copies


def test_no_progress_without_a_label(capsys):
    task = get_task("qt_servo").schema()
    env = get_task("qt_servo").make_env({**vars(task), "plant": dict(vars(task.plant)), "episode_steps": 5})
    env, policy, _ = make_policy("pi", {**vars(task), "plant": dict(vars(task.plant))}, env)
    rollouts.evaluate_policy(env, policy)
    assert capsys.readouterr().err == ""
