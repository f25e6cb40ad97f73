"""psvrl.rollouts: a long evaluation shows its progress in plant hours (or steps) per second; the
evaluation rollout equals TorchRL's."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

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


def _task(name: str, **changes):
    task = {**vars(get_task(name).schema()), **changes}
    task["plant"] = dict(vars(task["plant"])) if not isinstance(task["plant"], dict) else task["plant"]
    return task


def _same_tensordict(a, b) -> None:
    """The same keys, tensors, dtypes, batch sizes and dim names at every level."""
    assert a.batch_size == b.batch_size and a.names == b.names and type(a) is type(b)
    assert sorted(a.keys(True, True), key=str) == sorted(b.keys(True, True), key=str)
    for key in a.keys(True):
        x, y = a.get(key), b.get(key)
        if isinstance(x, torch.Tensor):
            assert x.dtype == y.dtype and torch.equal(x, y), key
        else:
            assert x.batch_size == y.batch_size, key


@pytest.mark.parametrize(
    ("name", "copies", "steps", "changes"),
    [
        ("psv_interface", 0, 30, {"episode_hours": 30}),  # batch size (): the float minute
        ("psv_interface", 3, 12, {"episode_hours": 12, "ore": "noise"}),
        ("qt_servo", 2, 40, {"episode_steps": 40}),
        ("psv_hierarchy", 2, 3, {"episode_hours": 6}),  # two agent groups' keys, nested
    ],
)
def test_deterministic_rollout_equals_torchrl_rollout(name, copies, steps, changes):
    """The evaluation rollout's own loop and stack give what TorchRL's env.rollout gives."""
    task = _task(name, **changes)
    spec = get_task(name)
    env = spec.make_env(task, num_envs=copies, seed=3)
    env, policy, _ = make_policy("pi" if name != "psv_hierarchy" else "regulated", task, env)
    env.set_seed(3)
    ours = rollouts.deterministic_rollout(env, policy, steps)
    env.set_seed(3)
    with torch.inference_mode(), set_exploration_type(ExplorationType.DETERMINISTIC):
        theirs = env.rollout(steps, policy, break_when_any_done=False)
    assert ours.batch_size[-1] == steps and ours.names[-1] == "time"
    _same_tensordict(ours, theirs)


def test_steps_that_differ_in_keys_are_stacked_by_tensordict():
    a = TensorDict({"x": torch.zeros(2), "n": {"y": torch.ones(2)}}, batch_size=[2])
    b = TensorDict({"x": torch.ones(2), "n": {"y": torch.ones(2), "z": torch.zeros(2)}}, batch_size=[2])
    stacked = rollouts.stack_steps([a, b], 1)  # exclusive keys: tensordict's lazy stack
    assert stacked.batch_size == (2, 2)
    assert torch.equal(stacked.get("x"), torch.tensor([[0.0, 1.0], [0.0, 1.0]]))
    same = rollouts.stack_steps([a, a.clone()], 1)
    assert type(same) is TensorDict and same.get(("n", "y")).shape == (2, 2)
    reordered = TensorDict({"n": {"y": torch.full((2,), 2.0)}, "x": torch.full((2,), 3.0)}, batch_size=[2])
    mixed = rollouts.stack_steps([a, reordered], 1)  # the same keys written in another order
    assert type(mixed) is TensorDict and torch.equal(mixed.get(("n", "y"))[:, 1], torch.full((2,), 2.0))


@pytest.mark.parametrize("enabled", [True, False])
def test_the_garbage_collector_pauses_for_the_episode_only(enabled):
    """An evaluation episode runs with Python's cyclic collector off (its full passes over every
    step kept alive cost about a tenth of a 4000 h PSV episode) and leaves it as it found it."""
    import gc

    task = _task("qt_servo", episode_steps=4)
    env = get_task("qt_servo").make_env(task)
    env, policy, _ = make_policy("pi", task, env)
    seen = []

    def watching(td):
        seen.append(gc.isenabled())
        return policy(td)

    was = gc.isenabled()
    try:
        (gc.enable if enabled else gc.disable)()
        rollouts.evaluate_policy(env, watching)
        assert seen == [False] * 4 and gc.isenabled() is enabled
        with pytest.raises(RuntimeError, match="boom"), rollouts.gc_paused():
            raise RuntimeError("boom")
        assert gc.isenabled() is enabled  # on again after a failure inside
    finally:
        (gc.enable if was else gc.disable)()
