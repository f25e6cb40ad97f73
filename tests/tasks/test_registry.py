"""The task registry (psvrl.tasks): each task owns its facts, and the entry points find them through it.

The last test plays a third task (a toy, registered for the test only) through the generic
paths of ``psvrl.policies``, ``psvrl.rollouts`` and ``psvrl.evaluate``: what a new task
module must provide, and nothing the generic modules would have to learn of it.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass

import pytest
import torch
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf
from tensordict.nn import TensorDictModuleBase

from psvrl.config import register_configs
from psvrl.envs.qt_factory import make_qt_env
from psvrl.policies import make_policy, policy_path
from psvrl.rollouts import evaluate_policy
from psvrl.tasks import TASK_MODULES, TASKS, TaskSpec, get_task, register_task, task_of_env
from psvrl.tasks.qt_servo_schema import QTTaskConfig


def test_every_task_module_registers_one_task_with_its_schema_in_the_config_store():
    assert len(TASKS) == len(TASK_MODULES) and {"qt_servo", "psv_interface"} <= set(TASKS)
    register_configs()
    stored = ConfigStore.instance().repo["schema"]["task"]
    for name, spec in TASKS.items():
        assert spec.name == name and dataclasses.is_dataclass(spec.schema)
        assert spec.schema().name == name  # the schema's default name is the task's
        assert f"{name}.yaml" in stored
        assert "episode_return" in spec.summary_keys and "pi" in spec.baselines
        assert spec.recording is None or spec.recording.task == name


def _differences(schema: dict, yaml: dict, path: str = "") -> list[tuple]:
    out = []
    for key in sorted(set(schema) | set(yaml)):
        a, b = schema.get(key, "<missing>"), yaml.get(key, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{path}{key}.")
        elif a != b:
            out.append((f"{path}{key}", a, b))
    return out


@pytest.mark.parametrize("name", sorted(TASKS))
def test_a_tasks_yaml_and_its_schema_give_the_same_defaults(name: str) -> None:
    """One source per fact: ``python -m psvrl.train task=NAME`` composes the YAML, while the
    gymnasium envs, ``psvrl.compare --set`` and ``psvrl.dagger`` start from the schema's
    defaults; they must be the same task (two of psv_interface's were not: coerce.hours 0 and
    train_episode_hours null in the schema against 1000 and 800 in the YAML)."""
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    register_configs()
    conf = Path(__file__).resolve().parents[2] / "psvrl" / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        composed = compose(config_name="config", overrides=[f"task={name}"]).task
    yaml = OmegaConf.to_container(composed, resolve=False)
    schema = OmegaConf.to_container(OmegaConf.structured(get_task(name).schema()), resolve=False)
    assert _differences(schema, yaml) == []


def test_a_duplicate_task_is_an_error_and_an_unknown_one_names_the_registered():
    with pytest.raises(KeyError, match="task 'qt_servo' is already registered"):
        register_task(get_task("qt_servo"))
    with pytest.raises(
        ValueError, match=re.escape(f"task 'no_such_task' is not known; registered tasks: {sorted(TASKS)}")
    ):
        get_task("no_such_task")


def test_baselines_are_the_tasks_own():
    qt, psv = get_task("qt_servo"), get_task("psv_interface")
    assert list(qt.baselines) == ["pi", "mpc"] and list(psv.baselines) == ["pi"]
    with pytest.raises(
        ValueError, match=r"policy='lqr' is not a baseline of task 'qt_servo'; its baselines: \['mpc', 'pi'\]"
    ):
        qt.baseline("lqr")
    env = make_qt_env(QTTaskConfig(episode_steps=4))
    assert task_of_env(env) is qt
    kwargs = qt.actor_kwargs(env)
    assert (
        kwargs["actuator_key"] == ("plant", "v")
        and kwargs["dt"] == 5.0
        and kwargs["loop_gains"].actuator_of_loop == (1, 0)
    )


@pytest.mark.parametrize("name", sorted(TASKS))
def test_every_tasks_tables_read_numbers_its_metrics_have(name):
    """The columns of compare, report and cohort name keys of the task's metrics; the report's
    figure names series of its recording; the report's series metrics agree with the task's."""
    import numpy as np

    from psvrl.recording import series_values
    from psvrl.rollouts import with_costs
    from psvrl.tables import metric_at

    spec = get_task(name)
    task = vars(spec.schema())
    env = spec.make_env(spec.schema(), seed=0, setpoints="random")
    env, policy, _ = make_policy("pi", task, env)
    rollout = env.rollout(4, policy, break_when_any_done=False)  # a few steps: the keys, not the figures
    metrics = with_costs(spec.metrics(rollout), rollout, env)  # as evaluate's: the declared costs too
    columns = []
    if spec.comparison is not None:
        columns += spec.comparison.columns
        for output in spec.comparison.outputs:
            assert isinstance(metric_at(metrics, output.mse), float)
        for row in spec.comparison.references:
            assert all(c.cell(row.metrics) for c in spec.comparison.columns)
        for analysis in spec.comparison.analyses:
            assert isinstance(analysis.compute(rollout, analysis.window), dict)
        for key in spec.comparison.shift:
            assert key in task["plant"].__dataclass_fields__
    if spec.cohort is not None:
        columns += [*spec.cohort.summary, *(c for table in spec.cohort.tables for c in table.columns)]
    if spec.report is not None:
        columns += list(spec.report.columns)
        recording = spec.recording
        known = {s.path for s in recording.series}
        for plot in spec.report.plots or recording.columns[0]:
            assert set(plot.series) <= known, plot
        if spec.report.series_metrics is not None:
            recorded = spec.report.series_metrics({s.path: series_values(rollout, s)[0] for s in recording.series})
            for column in spec.report.columns:
                np.testing.assert_allclose(
                    metric_at(recorded, column.path), metric_at(metrics, column.path), rtol=1e-4, atol=1e-9
                )
    for column in columns:
        column.cell(metrics)  # the path exists and its value takes the format


# ---------------------------------------------------------------------- a third task
@dataclass
class ToyTaskConfig:
    name: str = "toy_servo"
    setpoints: str = "standard"


class _Hold(TensorDictModuleBase):
    """A baseline that never moves the actuator."""

    in_keys = ["observation"]
    out_keys = ["action"]

    def forward(self, td):
        td.set("action", torch.zeros(*td.batch_size, 2))
        return td


def _toy_env(task, *, num_envs=0, seed=0, setpoints=None):
    return make_qt_env(
        QTTaskConfig(episode_steps=6, initial="nominal"), num_envs=num_envs, seed=seed, setpoints=setpoints
    )


def _toy_metrics(rollout):
    return {"episode_return": float(rollout["next", "reward"].sum()), "steps": int(rollout.shape[-1])}


def test_a_third_task_runs_through_the_generic_entry_points(monkeypatch):
    toy = TaskSpec(
        name="toy_servo",
        schema=ToyTaskConfig,
        make_env=_toy_env,
        metrics=_toy_metrics,
        format_table=lambda m: f"return {m['episode_return']:.2f}",
        baselines={"hold": lambda task, env, options: (env, _Hold(), {"policy": "hold"})},
    )
    monkeypatch.setitem(TASKS._entries, "toy_servo", toy)
    task = dataclasses.asdict(ToyTaskConfig())
    env = toy.make_env(task)
    env, policy, info = make_policy("hold", task, env)
    assert info == {"policy": "hold"}
    metrics, rollout = evaluate_policy(env, policy, metrics=toy.metrics)
    assert metrics["steps"] == 6 and (rollout["action"] == 0).all()
    with pytest.raises(
        ValueError, match=r"policy='pi' is not a baseline of task 'toy_servo'; its baselines: \['hold'\]"
    ):
        make_policy("pi", task, env)
    with pytest.raises(ValueError, match=r"allowed are 'pretrained', 'hold' or the path of a checkpoint file"):
        policy_path("bogus", "toy_servo")

    from psvrl.evaluate import evaluate

    result = evaluate(OmegaConf.create({"task": task, "policy": "hold", "out": "", "seed": 0}))
    assert result["steps"] == 6 and result["policy"] == "hold" and "observation" not in result

    from psvrl.recording import get_recording_spec

    with pytest.raises(ValueError, match=r"task 'toy_servo' has no recording spec; tasks with one: \[.*'qt_servo'"):
        get_recording_spec("toy_servo")
