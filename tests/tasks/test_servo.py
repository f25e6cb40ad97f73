"""The declared servo task (psvrl.tasks.servo): a declaration in, a whole task out.

A toy two-input, two-output linear plant is declared here and registered for each test only
(the registry and the declarations are patched back), then driven through its env, PI, actor
and metrics. ``tests/test_external_task.py`` runs a declared task from an installed package
through every entry point.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from psvrl.tasks import TASKS, servo
from psvrl.tasks.servo import Loop, ServoPI, ServoTask, Tracked, Variable, servo_task_spec


@dataclass(frozen=True)
class Toy:
    a1: float = 0.05  # 1/s
    a2: float = 0.1
    b: float = 0.05  # cross coupling of u1 into x2


def _step(x, u, p, dt):
    dx1 = -p.a1 * x[..., 0] + u[..., 0]
    dx2 = -p.a2 * x[..., 1] + u[..., 1] + p.b * u[..., 0]
    return torch.stack([x[..., 0] + dt * dx1, x[..., 1] + dt * dx2], -1)


def _steady(y, p):
    u1 = p.a1 * y[..., 0]
    return y.clone(), torch.stack([u1, p.a2 * y[..., 1] - p.b * u1], -1)


def _decl(**changes) -> ServoTask:
    fields = dict(  # noqa: C408 (keyword arguments read as the declaration's fields)
        name="toy_2x2",
        states=(Variable("x1", "m", 0.0, 10.0), Variable("x2", "m", 0.0, 10.0)),
        inputs=(Variable("u1", "m/s", -1.0, 1.0), Variable("u2", "m/s", -1.0, 1.0)),
        outputs=(Tracked("x1", 3.0, 7.0, 0.1, ((0, 5.0), (30, 6.0))), Tracked("x2", 3.0, 7.0, 0.1, ((0, 5.0), (60, 4.0)))),
        loops=(Loop("x1", "u1", kp=0.05, ti=20.0), Loop("x2", "u2", kp=0.05, ti=10.0)),
        params=Toy, step=_step, steady_state=_steady, du_max=(0.05, 0.05), dt=1.0, episode_steps=150,
        hold_steps=(20, 40),
    )  # fmt: skip
    return ServoTask(**{**fields, **changes})


@pytest.fixture
def toy(monkeypatch):
    decl = _decl()
    monkeypatch.setattr(servo, "_DECLARED", dict(servo._DECLARED))
    spec = servo_task_spec(decl)
    monkeypatch.setitem(TASKS._entries, decl.name, spec)
    return spec


def _task(spec, **changes) -> dict:
    return {**dataclasses.asdict(spec.schema()), **changes}


@pytest.mark.parametrize(
    ("changes", "words"),
    [
        ({"du_max": (0.1,)}, "one entry per input"),
        ({"outputs": (Tracked("x3", 3.0, 7.0, 0.1, ((0, 5.0),)),)}, r"outputs \['x3'\] are not states"),
        ({"loops": (Loop("x2", "u2", 0.1, 1.0), Loop("x1", "u1", 0.1, 1.0))}, "must pair each output"),
        ({"loops": (Loop("x1", "u9", 0.1, 1.0), Loop("x2", "u2", 0.1, 1.0))}, "must pair each output"),
    ],
)
def test_a_declaration_that_does_not_hold_together_is_refused(changes: dict, words: str) -> None:
    with pytest.raises(ValueError, match=words):
        _decl(**changes)


def test_the_schema_carries_the_declared_defaults_and_the_plant(toy) -> None:
    task = toy.schema()
    assert task.name == "toy_2x2" and task.episode_steps == 150 and task.dt == 1.0
    assert task.setpoint_low == [3.0, 3.0] and task.setpoint_high == [7.0, 7.0]
    assert dataclasses.asdict(task.plant) == {"a1": 0.05, "a2": 0.1, "b": 0.05}
    with pytest.raises(ValueError, match=r"task.setpoint_low=\[3.0, -1.0\] is not allowed"):
        toy.make_env(_task(toy, setpoint_low=[3.0, -1.0]))
    with pytest.raises(ValueError, match="setpoints='sine'; allowed"):
        toy.make_env(_task(toy), setpoints="sine")


def test_episodes_start_at_the_steady_state_and_the_reward_is_the_declared_one(toy) -> None:
    env = toy.make_env(_task(toy, setpoints="standard"), num_envs=3, seed=1)
    td = env.reset()
    torch.testing.assert_close(td["plant", "y"], torch.full((3, 2), 5.0))
    torch.testing.assert_close(td["setpoint", "error"], torch.zeros(3, 2))
    moves = torch.tensor([[0.2, -0.01], [0.0, 0.0], [-0.03, 0.04]])
    td["action"] = moves
    out = env.step(td)["next"]
    applied = moves.clamp(-0.05, 0.05)
    u = td["plant", "u"] + applied
    x = _step(td["plant", "x"], u, Toy(), 1.0)
    torch.testing.assert_close(out["plant", "x"], x)
    error = (td["setpoint", "y"] - x) / 0.1
    expected = -(error**2).sum(-1, keepdim=True) - (0.1 * applied.abs() / 0.05).sum(-1, keepdim=True)
    torch.testing.assert_close(out["reward"], expected)
    # the observation: the declared variables, setpoints, errors and integrals, normalised
    assert env.observation_spec["observation"].shape == (3, 2 + 2 + 2 + 2 + 2)


def test_a_partial_reset_restarts_only_the_rows_it_names(toy) -> None:
    env = toy.make_env(_task(toy), num_envs=4, seed=3)
    td = env.reset()
    td["action"] = torch.full((4, 2), 0.05)
    td = env.step(td)["next"]
    before = td.clone()
    td.set("_reset", torch.tensor([[True], [False], [True], [False]]))
    after = env.reset(td)
    for row in (1, 3):
        torch.testing.assert_close(after["plant", "x"][row], before["plant", "x"][row])
        assert int(after["time_step"][row]) == 1
    for row in (0, 2):
        assert int(after["time_step"][row]) == 0
        torch.testing.assert_close(after["plant", "y"][row], after["setpoint", "y"][row])  # its steady state


def test_the_pi_tracks_the_standard_schedule_and_the_actor_starts_as_it(toy) -> None:
    from psvrl.config import ModelConfig
    from psvrl.modules import make_actor
    from psvrl.rollouts import evaluate_policy

    task = _task(toy, setpoints="standard")
    env = toy.make_env(task)
    env, pi, info = toy.baseline("pi")(task, env, None)
    assert isinstance(pi, ServoPI) and "x1<-u1: Kp=0.05, Ti=20 s" in info["gains"]
    metrics, rollout = evaluate_policy(env, pi, metrics=toy.metrics)
    assert metrics["x1"]["mse"] < 0.5 and metrics["x2"]["mse"] < 0.5  # steps of 1 m, settled in the episode
    error = rollout["setpoint", "y"] - rollout["next", "plant", "y"]
    assert float(error[-10:].abs().max()) < 0.05  # no offset: the integral action
    # model=scheduled_pi starts as the declared PI (the same loops through actor_kwargs' LoopGains)
    model = ModelConfig(head="scheduled_pi", actor_hidden=[16], actor_activation="tanh")
    actor = make_actor(model, env.observation_spec["observation"].shape[-1], env.action_spec, **toy.actor_kwargs(env))
    states = rollout[:40].exclude("action").clone()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        acted = actor(states.clone())["action"]
    # equal to float rounding away from the bound; at the bound (a setpoint step saturates the
    # move) the head's smooth squash gives 0.1 % less than the PI's hard clip
    torch.testing.assert_close(acted, pi(states.clone())["action"], atol=1e-4, rtol=1e-4)


def test_metrics_from_a_rollout_and_from_its_recorded_series_agree(toy) -> None:
    from psvrl.rollouts import evaluate_policy

    task = _task(toy, setpoints="standard")
    env, pi, _ = toy.baseline("pi")(task, toy.make_env(task), None)
    metrics, rollout = evaluate_policy(env, pi, metrics=toy.metrics)
    r = rollout.to(torch.float64)
    series = {"reward": r["next", "reward"][..., 0].numpy()}
    for j, name in enumerate(("x1", "x2")):
        series[f"setpoint/{name}"] = r["setpoint", "y"][..., j].numpy()
        series[f"state/{name}"] = np.concatenate(
            [r["plant", "x"][:1, j].numpy(), r["next", "plant", "x"][:, j].numpy()]
        )
    for i, name in enumerate(("u1", "u2")):
        series[f"input/{name}"] = np.concatenate(
            [r["plant", "u"][:1, i].numpy(), r["next", "plant", "u"][:, i].numpy()]
        )
    from_series = toy.report.series_metrics(series)
    for name in ("x1", "x2"):
        for key in ("mse", "iae"):
            assert from_series[name][key] == pytest.approx(metrics[name][key], rel=1e-5)
    for name in ("u1_var", "u2_var"):
        assert from_series[name] == pytest.approx(metrics[name], rel=1e-4, abs=1e-12)
    assert from_series["episode_return"] == pytest.approx(metrics["episode_return"], rel=1e-5)
    recorded = {s.path for s in toy.recording.series}
    assert set(series) <= recorded and {"move/u1", "return"} <= recorded


def test_the_env_factory_pickles_by_name(toy) -> None:
    import pickle

    factory = pickle.loads(pickle.dumps(toy.make_env))
    env = factory(_task(toy), num_envs=2)
    assert type(env.base_env) is toy.base_env_type and env.base_env.decl.name == "toy_2x2"


def test_the_tuner_searches_the_declared_loops_on_training_schedules(toy) -> None:
    """``psvrl.controllers.tune --task NAME`` for a declared task: the declared gains' score is the
    PI's own on the same training schedules, and the search ends no worse than it began."""
    from psvrl.rollouts import deterministic_rollout
    from psvrl.tasks.servo import TUNE_SEED, tune_loops

    result = tune_loops("toy_2x2", schedules=3, factors=(0.5, 1.0, 2.0), rounds=1)
    assert result["candidates"] == 9 and result["best"]["score"] <= result["declared"]["score"]
    assert [g["kp"] for g in result["declared"]["gains"]] == pytest.approx([0.05, 0.05], rel=1e-6)  # float32
    for g, loop in zip(result["best"]["gains"], _decl().loops):
        assert min(abs(g["kp"] / loop.kp - f) for f in (0.5, 1.0, 2.0)) < 1e-6
        assert min(abs(g["ti"] / loop.ti - f) for f in (0.5, 1.0, 2.0)) < 1e-6
    # the declared row is the PI on the tuner's schedules (drawn as an env of 3 copies draws them)
    env = toy.make_env(_task(toy), num_envs=3, seed=TUNE_SEED)
    env, pi, _ = toy.baseline("pi")(_task(toy), env, None)
    rollout = deterministic_rollout(env, pi)
    mse = (rollout["setpoint", "y"] - rollout["next", "plant", "y"]).pow(2).mean(-2).mean(0)
    assert result["declared"]["mse"]["x1"] == pytest.approx(float(mse[0]), rel=1e-5)
    assert result["declared"]["mse"]["x2"] == pytest.approx(float(mse[1]), rel=1e-5)
    assert result["declared"]["score"] == pytest.approx(float((mse / 0.01).sum()), rel=1e-5)
