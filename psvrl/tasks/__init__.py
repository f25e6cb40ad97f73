"""Tasks: each owns everything task-specific, in one module of this package.

A task module (``qt_servo.py``, ``psv_interface.py``) defines its config schema, env
factory, metrics and their table, baseline controllers, actor-construction extras,
recording spec and shipped policy, and ends with one ``register_task(TaskSpec(...))``.
The entry points (train, evaluate, compare, record, report, cohort) and the experiment
read a task's facts from its :class:`TaskSpec` (``get_task(cfg.task.name)``), never by
naming its variables. :data:`TASKS` imports the modules of :data:`TASK_MODULES` on its
first lookup: importing this package (or a task's schema module, which the env factories
do) imports no task.

Adding a task is a new module here, its ``psvrl/conf/task/NAME.yaml`` and one line in
:data:`TASK_MODULES` (``docs/adding_a_plant.md``), or a package of one's own that names its
task module under the entry-point group ``psvrl.tasks`` and keeps its YAML in ``conf/task/``
beside it (:data:`ENTRY_POINT_GROUP`; ``examples/external_task``).
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from psvrl.registry import Registry

__all__ = [
    "ENTRY_POINT_GROUP",
    "TASKS",
    "TASK_MODULES",
    "CostSpec",
    "TaskSpec",
    "config_package",
    "controller_plant",
    "explicit_fields",
    "get_task",
    "model_plant_model",
    "register_task",
    "task_entry_points",
    "task_of_env",
    "task_part",
    "task_yaml",
]


def controller_plant(task: Any) -> dict:
    """The plant a controller's inputs are computed with: ``task.plant`` with the fields that
    ``task.model_plant`` sets (a checkpoint's, once loaded: :func:`psvrl.policies.checkpoint_task_overrides`)."""
    get = task.get if isinstance(task, Mapping) else lambda key, default=None: getattr(task, key, default)
    plant = get("plant")
    plant = dataclasses.asdict(plant) if dataclasses.is_dataclass(plant) else dict(plant)
    return {**plant, **explicit_fields(get("model_plant"))}


def model_plant_model(task: Any) -> dict:
    """``TaskSpec.controller_model`` of a task whose controllers' model is ``task.model_plant``
    over ``task.plant`` (the quadruple tank, the PSV tasks): that key, resolved."""
    return {"model_plant": controller_plant(task)}


def explicit_fields(node: Any) -> dict:
    """The fields of a config node (None, a mapping, a dataclass or a DictConfig) that are not null."""
    if node is None:
        return {}
    if dataclasses.is_dataclass(node):
        node = dataclasses.asdict(node)
    return {key: value for key, value in dict(node).items() if value is not None}


# The modules that register a task, one line each.
TASK_MODULES = (
    "psvrl.tasks.qt_servo",
    "psvrl.tasks.psv_interface",
    "psvrl.tasks.psv_hierarchy",
    "psvrl.tasks.cstr_servo",
)

Baseline = Callable[[Mapping[str, Any], Any, Any], tuple]


def _no_actor_kwargs(env: Any) -> dict:
    return {}


@dataclass(frozen=True)
class CostSpec:
    """One constraint of a task, a cost with a budget (a constrained MDP, docs/design.md "Costs
    and budgets"): the task's env writes every cost of a step, in :attr:`TaskSpec.costs`'
    order, as the vector ``("next", "cost")``, never folded into the reward.

    Attributes:
        name: the cost's name (a key of the ``costs`` of evaluate's JSON).
        unit: the unit of one step's cost (e.g. ``h`` for hours outside, ``m h`` for the
            integral of a distance outside a band).
        budget_rate: the budget per hour (``TaskSpec.cost_step_hours`` of them a step; per step
            where the task's steps are not in hours, ``cost_step_hours = 1``): an episode of ``T``
            steps may spend ``budget_rate x T x cost_step_hours``.
        description: what is counted, with its source.
    """

    name: str
    unit: str
    budget_rate: float
    description: str = ""


@dataclass(frozen=True)
class TaskSpec:
    """What the entry points and the experiment know of a task.

    Attributes:
        name: the Hydra ``task.name``; also the schema's ConfigStore name
            (``schema/task/NAME``, what ``psvrl/conf/task/NAME.yaml``'s defaults name).
        schema: the task's config dataclass (every key of its YAML, typed).
        make_env: ``make_env(task_cfg, *, num_envs=0, seed=0, setpoints=None, device="cpu")``
            -> ``TransformedEnv``: ``task_cfg`` the task's schema (dataclass, DictConfig or
            mapping); ``num_envs`` env copies batched in the env (0: batch size ``()``);
            ``seed`` seeds everything random in the env; ``setpoints`` overrides
            ``task.setpoints``; ``device`` is where its tensors live.
        metrics: ``metrics(rollout) -> dict``, the task's evaluation figures; the dict holds
            ``"episode_return"`` (validation picks ``best.pt`` by it).
        format_table: ``format_table(metrics_dict) -> str``, how ``psvrl.evaluate`` prints them.
        summary_keys: the keys of a result that ``psvrl.train`` prints at the end.
        baselines: controllers by name (``policy=pi``, ``policy=mpc``):
            ``fn(task_cfg, env, options) -> (env, policy, info)``, ``options`` the root
            config's options of that baseline (``mpc``) or None.
        actor_kwargs: ``actor_kwargs(env) -> dict``, the task's extra arguments of
            :func:`psvrl.modules.make_actor` (actuator key and spec, PI gains, dt).
        recording: what ``psvrl.record`` logs (a :class:`psvrl.recording.RecordingSpec`) or None.
        pretrained: file name of the shipped policy under ``psvrl/pretrained/`` (or None).
        trainable: whether ``psvrl.train`` can train it yet.
        base_env_type: the class of its envs' base env (:func:`task_of_env` finds a task
            from an env built without a task config, e.g. a BC expert's).
        train_env: the env the collector trains on, called like ``make_env`` (picklable: a
            module-level function), e.g. one with coerced learning's first phase; None:
            ``make_env``.
        validation_env: the env of the run's validations (every ``eval_every`` batches), called
            like ``make_env``, e.g. one with shorter episodes; None: ``make_env``. The final
            evaluation and ``psvrl.evaluate`` always use ``make_env``.
        train_overrides: the Hydra overrides ``python -m psvrl.train task=NAME`` adds for
            the keys the command line does not set (config-group choices such as
            ``{"model": "psv"}`` or values such as ``{"eval_every": "10"}``); the root
            config's defaults otherwise.
        groups: ``groups(env) -> tuple[psvrl.groups.AgentGroup, ...]``, its agents: which keys
            each actor reads and writes, which run by a controller; None: one root-keyed
            group (:func:`psvrl.groups.default_groups`), the single-agent case.
        group_keys: the task keys that decide its agent groups (e.g. who moves which input);
            a checkpoint whose groups are not the single default one fixes them when it is
            evaluated (:func:`psvrl.policies.checkpoint_task_overrides`), as it fixes
            ``task.observation``.
        validation_score: ``validation_score(metrics) -> float``, what a run's validations rank
            policies by for ``best.pt`` (higher is better); None: ``metrics["episode_return"]``.
            E.g. the PSV's: hours outside the constraints first, then the return.
        checkpoint_keys: the task keys a checkpoint fixes when it is evaluated (its actor reads
            and acts by them: the observation layout, an action's meaning), taken from the
            checkpoint's saved task (:func:`psvrl.policies.checkpoint_task_overrides`).
        controller_model: ``controller_model(task) -> {key: value}``, the task keys that say
            the controller's own model of the plant (what its observation is computed with: a
            normalisation, an observer's model; ``qt_servo``: ``model_plant``), resolved from
            ``task`` (a run's, or a checkpoint's saved task). A run saves them resolved in its
            checkpoints; loading a checkpoint restores them, each field under the one the user
            sets explicitly (:func:`psvrl.policies.checkpoint_task_overrides`), so that
            ``task.plant.*`` moves only the plant. None: the task's controllers have no model.
        costs: the task's constraints (:class:`CostSpec`), in the order of the env's
            ``("next", "cost")`` vector; empty: none. ``psvrl.evaluate`` and ``psvrl.compare``
            report each cost's total, hours, worst step and whether its budget held.
        cost_step_hours: the hours of one env step (for the costs' ``hours`` and budgets), or a
            function of the env giving them.
        train_stats: extra columns of ``metrics.csv``, ``(name, fn)`` pairs with
            ``fn(batch) -> float`` of each collected batch (e.g. the share of its steps in
            coerced learning's first phase); written on every row of the batch's episodes.
        comparison: what ``psvrl.compare`` tabulates (a :class:`psvrl.tables.ComparisonSpec`:
            its columns, tracked outputs, published rows, default process shift, extra
            per-rollout analyses); None: the task cannot be compared.
        report: what ``psvrl.report`` draws and tabulates (a :class:`psvrl.tables.ReportSpec`:
            the servo figure's panels of ``recording``, the metrics table's columns, the
            metrics of recorded series); None: the task cannot be reported.
        cohort: what ``psvrl.cohort`` tabulates besides the training figures (a
            :class:`psvrl.tables.CohortSpec`); None: the training figures alone.
    """

    name: str
    schema: type
    make_env: Callable[..., Any]
    metrics: Callable[[Any], dict]
    format_table: Callable[[dict], str]
    summary_keys: tuple[str, ...] = ("episode_return",)
    baselines: Mapping[str, Baseline] = field(default_factory=dict)
    actor_kwargs: Callable[[Any], dict] = _no_actor_kwargs
    recording: Any = None
    pretrained: str | None = None
    trainable: bool = True
    base_env_type: type | None = None
    groups: Callable[[Any], tuple] | None = None
    group_keys: tuple[str, ...] = ()
    checkpoint_keys: tuple[str, ...] = ("observation",)
    controller_model: Callable[[Any], dict] | None = None
    costs: tuple[CostSpec, ...] = ()
    cost_step_hours: float | Callable[[Any], float] = 1.0
    validation_score: Callable[[dict], float] | None = None
    train_env: Callable[..., Any] | None = None
    validation_env: Callable[..., Any] | None = None
    train_overrides: Mapping[str, str] = field(default_factory=dict)
    train_stats: tuple[tuple[str, Callable[[Any], float]], ...] = ()
    comparison: Any = None
    report: Any = None
    cohort: Any = None

    def step_hours(self, env: Any) -> float:
        """The hours of one step of ``env`` (``cost_step_hours``, a number or a function of the env)."""
        hours = self.cost_step_hours
        return float(hours(env) if callable(hours) else hours)

    def baseline(self, name: str) -> Baseline:
        """The baseline controller ``name``; a ValueError names this task's baselines."""
        if name not in self.baselines:
            raise ValueError(
                f"policy={name!r} is not a baseline of task {self.name!r}; its baselines: {sorted(self.baselines)}"
            )
        return self.baselines[name]


# Tasks from outside the repository: a distribution declares its task module under this entry-point
# group (``[project.entry-points."psvrl.tasks"] NAME = "package.module"``); the module registers
# its TaskSpec when imported, and its Hydra configs lie in ``package/conf`` (the search path
# plugin ``hydra_plugins/psvrl_tasks``). docs/adding_a_plant.md, "A task from outside the repository".
ENTRY_POINT_GROUP = "psvrl.tasks"


def task_entry_points() -> list:
    """The installed entry points of group :data:`ENTRY_POINT_GROUP`, sorted by name."""
    from importlib.metadata import entry_points

    return sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda ep: ep.name)


def config_package(entry_point: Any) -> str:
    """The package whose ``task/NAME.yaml`` holds an entry point's task config: ``conf`` beside its module."""
    module = entry_point.module
    return f"{module.rpartition('.')[0] or module}.conf"


def task_yaml(choice: str) -> Any:
    """The file of ``task=CHOICE``: ``psvrl/conf/task/CHOICE.yaml``, else an installed task package's
    ``conf/task/CHOICE.yaml`` (what Hydra's search path finds, in the same order); None if none."""
    from importlib.resources import files

    own = files("psvrl.conf") / "task" / f"{choice}.yaml"
    if own.is_file():
        return own
    for ep in task_entry_points():
        try:
            candidate = files(config_package(ep)) / "task" / f"{choice}.yaml"
        except (ImportError, ValueError, TypeError):
            continue
        if candidate.is_file():
            return candidate
    return None


def _import_task_modules() -> None:
    for module in TASK_MODULES:
        importlib.import_module(module)
    for ep in task_entry_points():
        try:
            importlib.import_module(ep.module)
        except Exception as exc:  # a broken task package is named, never skipped in silence
            from psvrl.errors import TaskPackageError

            dist = getattr(ep.dist, "name", "?")
            raise TaskPackageError(
                f"the task module {ep.value!r} (entry point {ep.name!r} of group {ENTRY_POINT_GROUP!r}, "
                f"distribution {dist!r}) failed to import: {type(exc).__name__}: {exc}. Fix or uninstall {dist!r}"
            ) from exc


TASKS: Registry[TaskSpec] = Registry("task", _import_task_modules)


def register_task(spec: TaskSpec) -> None:
    """Add ``spec`` to :data:`TASKS`; a name already taken raises ``KeyError``."""
    TASKS.register(spec.name, spec)


def get_task(name: str) -> TaskSpec:
    """The task ``name``; a ValueError names the registered tasks."""
    return TASKS.get_entry(name)


def task_part(task_name: str, part: str, what: str) -> Any:
    """``get_task(task_name).<part>`` (``"recording"``, ``"comparison"``, ...); where the task
    declares none, a ValueError names ``what`` it lacks and the tasks that have one."""
    value = getattr(get_task(task_name), part)
    if value is None:
        with_one = sorted(name for name, t in TASKS.items() if getattr(t, part) is not None)
        raise ValueError(f"task {task_name!r} has no {what}; tasks with one: {with_one}")
    return value


def task_of_env(env: Any) -> TaskSpec:
    """The task whose envs have ``env``'s base env class, exactly (an env built without its task config)."""
    base = getattr(env, "base_env", env)
    found = [spec for spec in TASKS.values() if spec.base_env_type is type(base)]
    if len(found) != 1:
        raise ValueError(
            f"no single task has envs of type {type(base).__name__} (tasks: {sorted(TASKS)}); pass the task config"
        )
    return found[0]
