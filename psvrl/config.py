"""Typed config schemas for every Hydra group but the tasks', registered in Hydra's ConfigStore.

A task's schema is its own (``TaskSpec.schema``, beside the task in ``psvrl/tasks/``);
:func:`register_configs` stores every registered task's.

Each YAML under ``psvrl/conf/`` is validated against the dataclass of its group: a wrong type or
an unknown key fails at start-up with Hydra's message and exit code 1, before any work.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf

from psvrl.tasks import TASKS

__all__ = [
    "AlgoConfig",
    "BCTermConfig",
    "CheckpointConfig",
    "CohortConfig",
    "CollectorConfig",
    "ConstraintTermConfig",
    "EvaluateConfig",
    "MPCConfig",
    "ModelConfig",
    "RecordConfig",
    "RecordingConfig",
    "TrainConfig",
    "as_dict",
    "cfg_value",
    "check_choice",
    "check_spread",
    "register_configs",
]


@dataclass
class ModelConfig:
    """Actor and critic networks (§3.4.1)."""

    actor_hidden: list[int] = field(default_factory=lambda: [200, 200])
    actor_activation: str = "sigmoid"
    critic_hidden: list[int] = field(default_factory=lambda: [100])
    critic_activation: str = "sigmoid"
    critic: str = "state_value"  # state_value V(s) | action_value Q(s, a) (thesis eq 3.16)
    distribution: str = "tanh_normal"  # tanh_normal | normal (clipped by the env)
    head: str = "move"  # move (thesis: mu is the move) | target (mu moves toward a voltage target) | residual_pi (PI + correction) | scheduled_pi (PI with learned gains)
    init_std: float = 0.1  # initial policy std as a fraction of the action bound


@dataclass
class BCTermConfig:
    """The behavioural-cloning term ``loss_bc`` (``algo.terms=[bc]``; psvrl.objectives.bc)."""

    weight: float = 1.0  # the weight at frame 0
    schedule: str = "constant"  # constant | linear (to 0 at decay_frames: coerced learning's phase 1)
    decay_frames: int = 0  # frames of the linear decay
    loss: str = "nll"  # nll (-log pi(a_expert|s)) | mse (deterministic action to the expert's)
    expert_key: str = "expert.action"  # where the expert's action is, beside the group's own keys


@dataclass
class AnchorTermConfig:
    """The KL anchor ``loss_anchor`` to the starting policy (``algo.terms=[anchor]``; psvrl.objectives.anchor)."""

    weight: float = 1.0  # the weight at frame 0
    schedule: str = "constant"  # constant | linear (to 0 at decay_frames)
    decay_frames: int = 0  # frames of the linear decay


@dataclass
class ConstraintTermConfig:
    """The constrained term ``loss_constraint`` (``algo.terms=[constraint]``; psvrl.objectives.lagrangian):
    a cost critic and one Lagrange multiplier per cost, updated once per batch by the PID rule
    on the batch's cost per evaluation episode (docs/design.md, "Constrained learning")."""

    costs: list[str] = field(default_factory=list)  # the task's costs to keep; empty: the agent group's (all)
    budgets: dict[str, float] = field(default_factory=dict)  # per evaluation episode; missing: the task's
    # the PID gains (kp = kd = 0: gradient ascent on lambda at rate ki); chosen on the toy CMDP of
    # tests/objectives/test_constrained_bandit.py, where they settle at its known multiplier (docs/design.md)
    kp: float = 2.0
    ki: float = 0.1
    kd: float = 0.0
    initial: float = 0.0  # lambda before the first batch
    critic_coeff: float = 0.5  # weight of loss_cost_critic


@dataclass
class AlgoConfig:
    """A2C with entropy bonus (eqs 3.6-3.7, 4.27), plus the loss terms ``terms`` names."""

    name: str = "a2c"
    optimizer: str = "rmsprop"  # rmsprop (thesis §3.2.2) | adam
    lr: float = 3e-4
    gamma: float = 0.99
    estimator: str = "gae"  # gae | td_lambda | td0
    gae_lambda: float = 0.95
    entropy_coeff: float = 1e-3
    critic_coeff: float = 0.5
    loss_critic_type: str = "l2"  # l2 (eq 3.6) | smooth_l1 | l1
    max_grad_norm: float = 1.0
    normalize_advantage: bool = True
    anneal_lr: bool = False
    num_minibatches: int = 1  # minibatches per pass over a collected batch (1 = plain A2C)
    objective: str = "a2c"  # a2c (eq 3.7) | ppo (TorchRL's ClipPPOLoss in its place; conf/algo/ppo.yaml)
    clip_epsilon: float = 0.2  # ppo: the probability ratio clipped to 1 +- this
    epochs: int = 1  # passes over each collected batch (1 = plain A2C)
    reward_scale: float = 0.05  # rewards are multiplied by this before returns are estimated
    critic_warmup_batches: int = 0  # batches that train only the critic before the actor moves
    # the same warm-up in frames (null: by batches): every batch that starts before this many
    # frames trains only the critic, whatever the batch size (ceil(frames / frames_per_batch) batches)
    critic_warmup_frames: int | None = None
    bc_expert: str = ""  # "" (none) | pi | mpc (default options): clone this controller into the actor before A2C
    bc_envs: int = 32  # expert rollouts for cloning, one 1800-step episode each
    bc_epochs: int = 10
    # frames sampled by older weights (collector.kind=multi_async): none (A3C as published) |
    # truncated_is (advantage x min(is_rho_max, pi/mu), IMPALA's policy-gradient weight)
    stale_correction: str = "truncated_is"
    is_rho_max: float = 1.0
    terms: list[str] = field(
        default_factory=list
    )  # loss terms beside a2c (psvrl.objectives.LOSS_TERMS): bc, anchor, constraint
    bc: BCTermConfig = field(default_factory=BCTermConfig)
    anchor: AnchorTermConfig = field(default_factory=AnchorTermConfig)
    constraint: ConstraintTermConfig = field(default_factory=ConstraintTermConfig)
    # agent groups that learn (psvrl.groups); the others act frozen or by their controller.
    # Empty: every group with an actor
    train_groups: list[str] = field(default_factory=list)


@dataclass
class CollectorConfig:
    """How experience is gathered (§3.2.3 workers)."""

    kind: str = "single"  # single | multi_sync | multi_async | ray (pip install psvrl[ray])
    num_workers: int = 1
    envs_per_worker: int = 64
    frames_per_batch: int = 6400  # across all workers
    total_frames: int = 2_000_000
    # kind=ray only: "" starts a local Ray (num_cpus=num_workers) unless one is already up;
    # "auto" or "ray://head:10001" attaches to an existing cluster (docs/scale_out.md)
    ray_address: str = ""


@dataclass
class RecordingConfig:
    """Rerun recordings of validation episodes during training (psvrl.callbacks.RecordingCallback)."""

    every: int = 0  # record every N-th validation (0: never)
    keep: int = 3  # recordings kept in RUN_DIR/recordings (the oldest are deleted)
    episodes: int = 1  # validation episodes per recording (of the 16)
    compare: str = ""  # "" | pi: the PI baseline on the same schedules beside the policy


@dataclass
class CheckpointConfig:
    """Resumable checkpoints of a training run (psvrl.resume; ``resume=RUN_DIR`` continues one)."""

    every: int = 10  # write RUN_DIR/checkpoints/batch_N.pt every N collector batches (0: never)
    keep: int = 3  # newest checkpoints kept (older ones are deleted)


@dataclass
class CohortConfig:
    """How a worker-cohort sweep sizes each job's batch (psvrl/conf/sweep/cohort.yaml; thesis §3.4.2).

    ``batch=""`` (the default) leaves ``collector.envs_per_worker`` and ``frames_per_batch``
    as given. The cohort preset sets them from these keys instead:

    * ``total``: the batch is held fixed: ``envs`` env copies and ``envs * steps`` frames a
      batch, whatever the workers; each worker runs ``envs / num_workers`` copies.
    * ``per_worker``: each worker runs ``worker_envs`` copies (1, as each of the thesis's A3C
      workers runs one process), so the batch grows with the workers:
      ``worker_envs * num_workers * steps`` frames.

    With the defaults the two treatments meet at 16 workers (16 copies, one a worker). The
    preset validates and checkpoints every ``every_frames`` frames in every job
    (:func:`cohort_every`).
    """

    batch: str = ""  # "" (collector sizes as given) | total | per_worker
    envs: int = 16  # env copies of every job of the total treatment
    worker_envs: int = 1  # env copies of each worker in the per_worker treatment
    steps: int = 200  # env steps of each copy per batch (the A2C rollout length)
    every_frames: int = 32_000  # validation and checkpoint cadence of every cohort job, in frames


@dataclass
class TrainConfig:
    """Root config of ``python -m psvrl.train``."""

    task: Any = MISSING
    algo: AlgoConfig = MISSING
    model: ModelConfig = MISSING
    collector: CollectorConfig = MISSING
    seed: int = 0
    device: str = "cpu"
    num_threads: int = 0  # torch threads in the trainer; 0 = all cores
    eval_every: int = 10  # evaluate every N collector batches (0: only at the end)
    eval_background: bool = (
        True  # those validations in a second process, overlapped with training (the same numbers; psvrl.validation)
    )
    progress: bool = True
    out: str = ""  # extra path for the final evaluation JSON (besides the run directory)
    logger: str = "csv"  # csv (metrics.csv) | rerun (metrics.csv and training curves in training.rrd)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    cohort: CohortConfig = field(default_factory=CohortConfig)
    sweep: str = ""  # the sweep preset (psvrl/conf/sweep/) the run belongs to; set by the preset itself
    resume: str = ""  # RUN_DIR: continue that run from its newest checkpoint, with its own config
    init_policy: str = ""  # PATH of a checkpoint whose actor this run starts from (same model and observation)


@dataclass
class MPCConfig:
    """Options of ``policy=mpc``, the nonlinear MPC of :mod:`psvrl.controllers.mpc` (checked there)."""

    horizon: int = 80  # prediction steps (of dt): 80 = 400 s (40 leaves a steady offset: docs/mpc.md)
    track_weight: float = 1.0  # cost per cm^2 of bottom-level error and step
    # relative weights of the h1, h2 errors: [3, 1] chosen on training schedules, confirmed on
    # validation (docs/mpc.md, "Choosing the tank weights"); [1, 1] trades tank 1 for tank 2
    tank_weights: list[float] = field(default_factory=lambda: [3.0, 1.0])
    move_weight: float = 0.01  # cost per V^2 of voltage move
    preview: bool = False  # true: the MPC sees the coming setpoints (no RL actor does: unfair)
    estimator: str = "offset_free"  # offset_free (constant state disturbance: integral action) | none
    estimator_gain: float = 0.1  # share of the one-step prediction error taken into the estimate
    # task: the model is task.plant (the fair oracle: it does not know a process shift or a
    # copy's spread) | env: each env copy's own plant (a perfect-model oracle, and DAgger's
    # privileged expert on spread plants)
    model: str = "task"
    max_iter: int = 300  # IPOPT iterations a solve (100 failed 12 % of [3, 1]'s); one that does not converge falls back


@dataclass
class EvaluateConfig:
    """Root config of ``python -m psvrl.evaluate``."""

    task: Any = MISSING
    policy: str = "pretrained"  # pretrained | pi | mpc | PATH of a checkpoint
    out: str = ""  # JSON file to write (atomically); empty: print only
    mpc: MPCConfig = field(default_factory=MPCConfig)  # options of policy=mpc
    seed: int = 700_001  # seeds random schedules (task.setpoints=random): the held-out seed
    # episodes batched in one env, figures averaged over them (1: batch size (), as always);
    # task.setpoints=random episodes=16 is a training run's final "heldout_random_16"
    episodes: int = 1


@dataclass
class RecordConfig:
    """Root config of ``python -m psvrl.record``."""

    task: Any = MISSING
    policy: str = "pretrained"  # pretrained | pi | mpc | PATH of a checkpoint
    compare: str = ""  # "" | pi: also record the PI baseline on the same schedule
    mpc: MPCConfig = field(default_factory=MPCConfig)  # options of policy=mpc
    out: str = "episode.rrd"  # the .rrd file to write (atomically)
    episodes: int = 1  # episodes per controller (a batched env; distinct only for random schedules)
    seed: int = 700_001  # seeds random schedules (task.setpoints=random): the held-out seed
    drawing: bool = True  # also log the drawing of the plant (tank levels as boxes)


_REQUIRED = object()


def cfg_value(cfg: Any, key: str, default: Any = _REQUIRED) -> Any:
    """``cfg[key]`` for a mapping, ``cfg.key`` for a dataclass or DictConfig.

    With ``default``, a missing key (a config saved before the key existed) gives ``default``.
    """
    if default is _REQUIRED:
        return cfg[key] if isinstance(cfg, dict) else getattr(cfg, key)
    return cfg.get(key, default) if isinstance(cfg, dict) else getattr(cfg, key, default)


def as_dict(cfg: Any) -> dict:
    """A config node as a plain dict: a DictConfig resolved, a dataclass by its fields, a mapping copied."""
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    if dataclasses.is_dataclass(cfg):
        return dataclasses.asdict(cfg)
    return dict(cfg)


def plain(cfg: Any) -> Any:
    """A config as plain nested dicts and lists, all the way down (nested dataclasses and DictConfigs
    included, which :func:`as_dict` keeps as they are): what JSON and a cache key need."""
    if isinstance(cfg, (DictConfig, ListConfig)):
        return OmegaConf.to_container(cfg, resolve=True)
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: plain(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, dict):
        return {k: plain(v) for k, v in cfg.items()}
    if isinstance(cfg, (list, tuple)):
        return [plain(v) for v in cfg]
    return cfg


def check_choice(node: Any, key: str, allowed: Any, where: str = "task") -> Any:
    """``node[key]``, which must be one of ``allowed``; else a ValueError naming the value and the choices."""
    value = node[key]
    if value not in allowed:
        raise ValueError(f"{where}.{key}={value!r}; allowed: {sorted(allowed)}")
    return value


def check_spread(node: Any, where: str = "task") -> float:
    """``node["param_spread"]`` (0 if absent): the relative spread of per-copy plants, in [0, 1)."""
    spread = float(node.get("param_spread", 0.0))
    if not 0.0 <= spread < 1.0:
        raise ValueError(f"{where}.param_spread={spread!r} must lie in [0, 1)")
    return spread


def _resume_run_dir(resume: str, default: str) -> str:
    return resume or default


def _resume_output_subdir(resume: str, stamp: str) -> str:
    # a resume keeps the first start's .hydra files and adds its own beside them
    return f".hydra/resume-{stamp}" if resume else ".hydra"


COHORT_BATCHES = ("total", "per_worker")


def _cohort_check(batch: str, envs: int, workers: int) -> None:
    if batch not in COHORT_BATCHES:
        raise ValueError(f"cohort.batch={batch!r}; allowed: {list(COHORT_BATCHES)}")
    if batch == "total" and (workers < 1 or envs % workers):
        raise ValueError(
            f"cohort.batch=total shares cohort.envs={envs} env copies among collector.num_workers={workers}: "
            "the workers must divide the copies"
        )


def cohort_envs_per_worker(batch: str, envs: int, worker_envs: int, workers: int) -> int:
    """``collector.envs_per_worker`` of a cohort job (see :class:`CohortConfig`)."""
    _cohort_check(batch, int(envs), int(workers))
    if batch == "per_worker" and int(worker_envs) < 1:
        raise ValueError(f"cohort.worker_envs={worker_envs} must be >= 1")
    return int(envs) // int(workers) if batch == "total" else int(worker_envs)


def cohort_frames_per_batch(batch: str, envs: int, worker_envs: int, workers: int, steps: int) -> int:
    """``collector.frames_per_batch`` of a cohort job (see :class:`CohortConfig`)."""
    copies = cohort_envs_per_worker(batch, envs, worker_envs, workers) * int(workers)
    if int(steps) < 1:
        raise ValueError(f"cohort.steps={steps} must be >= 1")
    return copies * int(steps)


def cohort_every(every_frames: int, frames_per_batch: int, kind: str, workers: int) -> int:
    """``eval_every`` / ``checkpoint.every`` (counted in updates) of a cohort job.

    One update learns from ``frames_per_batch`` frames, or from one worker's share of them
    (``frames_per_batch / num_workers``) with ``multi_async``; validating every
    ``every_frames / that`` updates puts every job's validations at the same frame counts.
    """
    update = int(frames_per_batch) // (int(workers) if kind == "multi_async" else 1)
    if int(every_frames) < 1:
        raise ValueError(f"cohort.every_frames={every_frames} must be >= 1")
    return max(1, int(every_frames) // max(1, update))


def phase_frames(hours: Any, workers: Any, envs_per_worker: Any, step_minutes: Any = 60) -> int:
    """Frames of a first phase of ``hours`` in every env copy (``psvrl/conf/algo/coerced.yaml``), an
    env step being ``step_minutes`` long (60: an hour; a PSV plant floor's ``task.low_level_minutes``)."""
    return int(hours) * 60 // int(step_minutes) * int(workers) * int(envs_per_worker)


def register_configs() -> None:
    """Register the schemas under the names the YAML files' ``defaults`` refer to.

    The task schemas are the registered tasks' (``schema/task/NAME``, ``TaskSpec.schema``).
    Also registers the resolvers ``psvrl/conf/config.yaml`` uses to run a resumed job in the
    directory it resumes (``psvrl_run_dir``, ``psvrl_output_subdir``) and those the cohort
    sweep preset sizes its batches with (``psvrl_cohort_*``) and the one coerced learning's
    ``algo.bc.decay_frames`` follows its first phase with (``psvrl_phase_frames``).
    """
    from omegaconf import OmegaConf

    resolvers = (
        ("psvrl_run_dir", _resume_run_dir),
        ("psvrl_output_subdir", _resume_output_subdir),
        ("psvrl_cohort_envs_per_worker", cohort_envs_per_worker),
        ("psvrl_cohort_frames_per_batch", cohort_frames_per_batch),
        ("psvrl_cohort_every", cohort_every),
        ("psvrl_phase_frames", phase_frames),
    )
    for name, resolver in resolvers:
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, resolver)
    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConfig)
    cs.store(name="evaluate_schema", node=EvaluateConfig)
    cs.store(name="record_schema", node=RecordConfig)
    for task in TASKS.values():  # each task's schema, under the name its YAML's defaults give
        cs.store(group="schema/task", name=task.name, node=task.schema)
    cs.store(group="schema/algo", name="a2c", node=AlgoConfig)
    cs.store(group="schema/model", name="model", node=ModelConfig)
    cs.store(group="schema/collector", name="collector", node=CollectorConfig)
