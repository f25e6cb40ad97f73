"""The training experiment: set-up in a fixed order, then a loop that reads top to bottom.

Set-up order: seed -> task -> models -> loss -> collector -> logger and callbacks. Side
effects (metrics CSV, checkpoints, evaluation) hang on callbacks, never inside the env.

The task's agents are groups (:mod:`psvrl.groups`): each trained group has its own actor,
critic, objective and optimiser, and a batch is learnt group by group
(``for learner in trained: learner.optimise(batch)``); the collector acts with every
group's actor (or controller) in turn. A single-agent task is the one group ``agent`` on
root keys, computed exactly as before groups.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import functools
import json
import logging
import math
import os
import pickle
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from torchrl.modules import ProbabilisticActor

from psvrl.callbacks import Callback, make_callbacks
from psvrl.checkpoint import checkpoint_groups, load_weights, save_checkpoint
from psvrl.collectors import make_collector
from psvrl.config import ModelConfig, cfg_value
from psvrl.files import atomic_write, check_output_path, metrics_json, remove_interrupted_writes
from psvrl.groups import (
    AgentGroup,
    GroupLearner,
    compose_policy,
    rekey_actor,
    rekey_critic,
    task_groups,
    trained_group_names,
)
from psvrl.modules import deterministic_module, make_state_value_critic
from psvrl.rollouts import HELDOUT_SEED, VALIDATION_SEED, evaluate_policy
from psvrl.tasks import TASKS, get_task
from psvrl.validation import BackgroundValidator

log = logging.getLogger(__name__)

# HELDOUT_SEED, VALIDATION_SEED and evaluate_policy live in psvrl.rollouts; named here too
__all__ = ["HELDOUT_SEED", "VALIDATION_SEED", "Experiment", "evaluate_policy"]

CSV_FIELDS = [
    "episode", "frames", "batch", "return", "loss_objective", "loss_critic", "loss_entropy",
    "entropy", "frames_per_s", "wall_s", "staleness", "loss_bc", "bc_weight",
]  # fmt: skip
# the loss columns; a task with several agent groups logs them per group as "<group>/<name>"
LOSS_FIELDS = ["loss_objective", "loss_critic", "loss_entropy", "entropy", "loss_bc", "bc_weight"]
# algo.objective=ppo's further columns (ClipPPOLoss): the share of frames whose ratio was clipped,
# and the approximate KL divergence from the policy that collected the batch
PPO_FIELDS = ["clip_fraction", "kl_approx"]
# algo.terms=[anchor]'s columns (psvrl.objectives.anchor)
ANCHOR_FIELDS = ["loss_anchor", "anchor_weight", "anchor_kl"]
# a constrained group's columns per cost ("<column>/<cost>"), from its term's outputs
CONSTRAINT_FIELDS = {"lambda": "lambda", "cost": "episode_cost", "budget": "budget"}


def check_run_counts(cfg: Any) -> None:
    """The run's counts, before any work: a negative ``collector.total_frames`` would train
    forever (TorchRL reads a negative total as endless) and a negative ``checkpoint.every``
    checkpoint every batch; each refusal names the value and what is allowed."""
    counts = (
        ("collector.total_frames", cfg_value(cfg.collector, "total_frames"), 1),
        ("checkpoint.every", cfg_value(cfg.checkpoint, "every", 0), 0),
        ("checkpoint.keep", cfg_value(cfg.checkpoint, "keep", 1), 1),
        ("eval_every", cfg_value(cfg, "eval_every", 0), 0),
    )
    for name, value, least in counts:
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            meaning = " (0: never)" if least == 0 else ""
            raise ValueError(f"{name}={value!r}: allowed is an integer >= {least}{meaning}")


def make_task_env(task: dict, role: str = "evaluate", **kwargs):
    """Module-level (picklable) env constructor for collectors. ``role``: ``"train"`` (the
    task's ``train_env``, e.g. coerced), ``"validate"`` (its ``validation_env``) or
    ``"evaluate"`` (``make_env``); a role the task has no env for gets ``make_env``."""
    spec = get_task(task["name"])
    make = {"train": spec.train_env, "validate": spec.validation_env}.get(role) or spec.make_env
    return make(task, **kwargs)


def critic_warmup(algo: Any, batch: int, frames_before: int) -> bool:
    """Whether batch number ``batch`` (1-based), collected after ``frames_before`` frames, trains
    only the critic: ``algo.critic_warmup_frames`` where it is set (the batches that start before
    that many frames, so the warm-up is the same length whatever the batch size), else the first
    ``algo.critic_warmup_batches`` batches."""
    frames = cfg_value(algo, "critic_warmup_frames", None)
    if frames is not None:  # set, it replaces the count of batches (each algo preset sets one)
        return frames_before < int(frames)
    return batch <= int(cfg_value(algo, "critic_warmup_batches", 0))


BACKGROUND_MIN_VALIDATIONS = 8  # eval_background: fewer validations in a run are validated in the trainer


class Experiment:
    """A2C training of one task, configured by a resolved ``TrainConfig``.

    Args:
        cfg: the Hydra config (``TrainConfig`` schema).
        run_dir: where the config, metrics CSV, checkpoints and evaluation go.
        callbacks: hooks of the loop (:mod:`psvrl.callbacks`); default: those ``cfg`` asks for.
        resume: continue the run in ``run_dir`` from its newest resumable checkpoint
            (:mod:`psvrl.resume`; ``cfg`` must be the run's own config).
    """

    def __init__(
        self, cfg: Any, run_dir: str | Path, callbacks: Sequence[Callback] | None = None, *, resume: bool = False
    ) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        container = OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)
        self.config = container
        self.resumed: dict | None = None
        if resume:
            from psvrl.resume import load_resumable

            self.resumed = load_resumable(self.run_dir, container)
        else:
            existing = [n for n in ("best.pt", "last.pt", "metrics.csv", "checkpoints") if (self.run_dir / n).exists()]
            if existing:
                raise ValueError(
                    f"run directory {str(self.run_dir)!r} already holds a training run ({', '.join(existing)}); "
                    "it is left untouched: choose a new hydra.run.dir, or continue it with resume=RUN_DIR"
                )
        if cfg_value(cfg, "out", ""):
            check_output_path(str(cfg.out))
        check_run_counts(cfg)
        # 1. seed and threads
        torch.manual_seed(int(cfg.seed))
        if int(cfg.num_threads) > 0:
            torch.set_num_threads(int(cfg.num_threads))
        # 2. task
        self.task = dict(container["task"])
        if not get_task(self.task["name"]).trainable:  # fails early on an unknown task too
            raise ValueError(
                f"task={self.task['name']!r} has an env but no trainer yet; trainable tasks: "
                f"{sorted(n for n, t in TASKS.items() if t.trainable)}"
            )
        self.task_spec = get_task(self.task["name"])
        # the controller's own model (qt_servo: task.model_plant), resolved and so saved with every
        # checkpoint: a resumed run's from its checkpoint, a fine-tuned policy's from its start
        from psvrl.policies import controller_model, load_task_checkpoint

        init_policy = str(cfg_value(cfg, "init_policy", "") or "")
        initial = None  # the init_policy checkpoint, loaded once (its actor is loaded in 4a)
        model_source = None
        if self.resumed is not None:
            model_source = self.resumed.get("task")
        elif init_policy:
            initial = load_task_checkpoint(init_policy, self.task["name"], what="init_policy")
            model_source = initial["task"]
        self.task.update(controller_model(self.task_spec, self.task, model_source))
        self.make_env = functools.partial(make_task_env, self.task)
        probe = self.make_env(num_envs=1, seed=int(cfg.seed))
        # the agent groups (psvrl.groups): which keys each actor reads and writes
        self.groups: tuple[AgentGroup, ...] = task_groups(self.task["name"], probe)
        train_names = trained_group_names(self.groups, list(cfg_value(cfg.algo, "train_groups", []) or []))
        self.validation_env = make_task_env(
            self.task, "validate", num_envs=16, seed=VALIDATION_SEED, setpoints="random"
        )
        # 3. models, 3b. loss and optimiser per group (before any expensive work: their settings are checked here)
        self.learners: dict[str, GroupLearner] = {}
        acting: list[torch.nn.Module] = []
        for group in self.groups:
            if group.controller is not None:  # the group acts by a controller (PI, loaded policy)
                acting.append(group.controller(probe))
                continue
            obs_dim = probe.observation_spec[group.observation_key].shape[-1]
            actor = rekey_actor(self._build_actor(group, probe, obs_dim), group)
            critic_dim = probe.observation_spec[group.critic_in_key].shape[-1]
            critic = rekey_critic(make_state_value_critic(cfg.model, critic_dim, in_key=group.critic_in_key), group)
            self.learners[group.name] = GroupLearner.create(
                cfg.algo, group, actor, critic, obs_dim, trains=group.name in train_names,
                costs=self.task_spec.costs, horizon=self._cost_horizon(), step_hours=self._cost_step_hours(probe),
                model=cfg.model, critic_dim=critic_dim,
            )  # fmt: skip
            acting.append(actor)
        if not self.learners:
            raise ValueError(f"task={self.task['name']!r}: every agent group runs by a controller; nothing to train")
        self.trained = [learner for learner in self.learners.values() if learner.trains]
        self.obs_dim = next(iter(self.learners.values())).obs_dim  # the first group's (checkpoint "obs_dim")
        # the collector's policy: every group's actor or controller, one after the other
        self.policy = compose_policy(acting)
        # the validations' policy: the same actors' deterministic actions without building their
        # distributions (the same numbers, about a third less time a validation step)
        self.validation_policy = compose_policy(
            [deterministic_module(a) if isinstance(a, ProbabilisticActor) else a for a in acting]
        )
        self._check_expert_keys(probe, acting)
        # 4a. optional start from a trained actor (init_policy=PATH), e.g. A2C fine-tuning of a
        # DAgger or BC policy; checked against this run's model and observation before any work
        self.init_report: dict | None = None
        if cfg.algo.bc_expert and len(self.learners) != 1:
            raise ValueError(
                f"algo.bc_expert={cfg.algo.bc_expert!r} warm-starts the one actor of a single-agent task; this task "
                f"has the agent groups {sorted(self.learners)}: use algo.terms=[bc] per group instead"
            )
        if init_policy and cfg.algo.bc_expert:
            raise ValueError(
                f"init_policy={init_policy!r} and algo.bc_expert={cfg.algo.bc_expert!r} both set the starting actor: "
                "give one of them"
            )
        if init_policy and self.resumed is None:  # a resumed actor comes from its checkpoint
            self.init_report = self._load_initial_actor(init_policy, initial)
        # 4b. optional warm start: clone an expert controller into the actor (coerced learning); in place,
        # so the objective, which shares the actor's parameters, trains the clone
        self.bc_report: dict | None = None
        if cfg.algo.bc_expert and cfg.model.head == "residual_pi":
            raise ValueError(
                f"model.head=residual_pi starts as the PI already; algo.bc_expert={cfg.algo.bc_expert!r} "
                "would clone the PI on top of it: set algo.bc_expert=''"
            )
        if cfg.algo.bc_expert and self.resumed is None:  # a resumed actor comes from its checkpoint
            from psvrl.objectives.bc import pretrain_actor
            from psvrl.policies import collect_expert

            if cfg.algo.bc_expert not in ("pi", "mpc"):
                raise ValueError(f"algo.bc_expert={cfg.algo.bc_expert!r}; allowed: '' (none), 'pi' or 'mpc'")
            data = collect_expert(
                self.make_env,
                cfg.algo.bc_expert,
                int(cfg.algo.bc_envs),
                int(self.task["episode_steps"]),
                seed=int(cfg.seed) + 424_242,
            )
            mse = pretrain_actor(self.actor, data, epochs=int(cfg.algo.bc_epochs), seed=int(cfg.seed))
            self.bc_report = {"expert": cfg.algo.bc_expert, "frames": int(data.numel()), "action_mse": mse}
        # 5. collector
        seed, total = int(cfg.seed), None
        if self.resumed is not None and self.resumed["collector"] is None:
            # multi-process workers restart with fresh episodes, on seeds no earlier start used
            from psvrl.resume import RESUME_SEED_STRIDE

            seed += RESUME_SEED_STRIDE * (int(self.resumed["resumes"]) + 1)
            total = int(cfg.collector.total_frames) - int(self.resumed["frames"])
        train_env = functools.partial(make_task_env, self.task, "train")  # the task's training env
        self.collector = make_collector(cfg.collector, train_env, self.policy, seed=seed, total_frames=total)
        # 6. logger and bookkeeping
        self.frames = 0
        self.batches = 0
        self.episodes = 0
        self.best_return = -math.inf
        self.best_over = -math.inf  # minus the budgets best.pt's validation broke (constrained runs)
        self.returns: list[float] = []
        self.resumes = 0
        self.wall_before = 0.0  # training seconds of the runs this one resumes
        # weight updates sent to this collector's workers: the learner's policy version, which
        # frames tagged by multi_async workers are compared with (psvrl.objectives, stale frames)
        self.weight_updates = 0
        self.stale = {"frames": 0, "behind": 0.0, "stale_frames": 0.0, "is_weight": 0.0, "weighted_frames": 0.0}
        if self.resumed is not None:
            self._restore(self.resumed)
            self._check_run_files(self.resumed)
            rrd = self.run_dir / "training.rrd"
            if rrd.exists():  # the Rerun logger starts its file anew: keep the earlier curves beside it
                os.replace(rrd, rrd.with_name(f"training.until-resume-{self.resumes}.rrd"))
        self.callbacks = list(callbacks) if callbacks is not None else make_callbacks(cfg, self.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)

    def _cost_horizon(self) -> float:
        """The task's evaluation episode in steps: the episode whose budget the constrained term
        keeps (its multipliers compare the batch's cost per step times this with the budget)."""
        recording = self.task_spec.recording
        steps = getattr(recording, "episode_steps", None)
        if callable(steps):
            return float(steps(self.task))
        return float(self.task.get("episode_steps") or 1)

    def _cost_step_hours(self, probe: Any) -> float:
        """The hours of one step of the task's env (``TaskSpec.cost_step_hours``; budgets are per hour)."""
        return self.task_spec.step_hours(probe)

    def _build_actor(self, group: AgentGroup, probe: Any, obs_dim: int) -> torch.nn.Module:
        """The actor of ``group`` on root keys (``rekey_actor`` moves it to the group's keys).

        The one place where the task's actor is built: model settings, action bounds, and the
        task facts some heads need (the actuator's range, the expert PI's gains, the sample time).
        """
        return group.build_actor(self.cfg.model, probe, obs_dim, self.task_spec.actor_kwargs)

    def _check_expert_keys(self, probe: Any, acting: list[torch.nn.Module]) -> None:
        """A group with ``loss_bc`` needs its expert's action in every batch: from the env or a module."""
        written = set(probe.observation_spec.keys(True)) | {k for m in acting for k in getattr(m, "out_keys", ())}
        for learner in self.trained:
            if "bc" not in learner.objective.terms:
                continue
            key = learner.objective.terms["bc"].tensor_keys.expert_action
            if key not in written:
                raise ValueError(
                    f"algo.terms=[bc] for agent group {learner.group.name!r} needs the expert's action at {key!r} "
                    f"(algo.bc.expert_key={cfg_value(self.cfg.algo.bc, 'expert_key', '')!r}), which neither task="
                    f"{self.task['name']!r}'s env nor a group's module writes; the algo.bc_expert warm start clones "
                    "an expert before training instead"
                )

    @property
    def _first(self) -> GroupLearner:
        """The first trained group (the only one of a single-agent task)."""
        return self.trained[0] if self.trained else next(iter(self.learners.values()))

    @property
    def actor(self) -> torch.nn.Module:
        return self._first.actor

    @property
    def critic(self) -> torch.nn.Module:
        return self._first.critic

    @property
    def objective(self):
        return self._first.objective

    @property
    def optimizer(self) -> torch.optim.Optimizer | None:
        return self._first.optimizer

    def _load_initial_actor(self, spec: str, checkpoint: dict) -> dict:
        """Load the actor of ``checkpoint`` (``init_policy=spec``) into this run's actor; its model
        and observation must match."""
        # fields a checkpoint predates take their defaults, as when the policy is evaluated
        saved = dataclasses.asdict(ModelConfig(**(checkpoint.get("model") or {})))
        differs = [
            f"{key}={saved.get(key)!r} there, {value!r} here"
            for key, value in self.config["model"].items()
            if saved.get(key) != value
        ]
        if differs:
            raise ValueError(
                f"init_policy={spec!r}: its actor was built with other model settings ({'; '.join(differs)}); "
                "pass the checkpoint's model settings (model=NAME, model.KEY=VALUE)"
            )
        entries = checkpoint_groups(checkpoint)
        # one agent of a one-group task: whatever its group is called; where the task has several
        # groups (some acting by a controller), by name only, or the interface agent of a PSV
        # checkpoint would load into the sanding agent
        if len(entries) == 1 and len(self.learners) == 1 and len(self.groups) == 1:
            pairs = [(next(iter(self.learners.values())), next(iter(entries.values())))]
        else:  # each group takes the entry of its name (a group's checkpoint loads alone)
            pairs = [(self.learners[name], entry) for name, entry in entries.items() if name in self.learners]
            if not pairs:
                raise ValueError(
                    f"init_policy={spec!r} holds the agent groups {sorted(entries)}; this run's are {sorted(self.learners)}"
                )
        for learner, entry in pairs:  # every size checked before any weight is loaded
            if int(entry.get("obs_dim", -1)) != int(learner.obs_dim):
                raise ValueError(
                    f"init_policy={spec!r}: its actor reads a {entry.get('obs_dim')}-value observation "
                    f"(task.observation={checkpoint['task'].get('observation')!r}), this run's is {learner.obs_dim}-value: "
                    f"set task.observation={checkpoint['task'].get('observation')}"
                )
        for learner, entry in pairs:
            load_weights(learner.actor, entry["actor"], f"init_policy={spec!r} (agent group {learner.group.name!r})")
        return {"init_policy": spec, "frames": checkpoint.get("frames")}

    # ------------------------------------------------------------------ callbacks
    def _payload(self) -> dict:
        """What every checkpoint holds: the networks, the optimiser, the configs and the counters."""
        return {
            "groups": {name: learner.state() for name, learner in self.learners.items()},
            "model": dict(self.config["model"]),
            "task": dict(self.task),
            "obs_dim": int(self.obs_dim),
            "frames": int(self.frames),
            "batches": int(self.batches),
            "stale": json.dumps(self.stale),
        }

    def _save(self, name: str, extra: dict | None = None) -> Path:
        return save_checkpoint(self.run_dir / name, {**self._payload(), **(extra or {})})

    def _save_resumable(self, eval_rows: list[dict], wall: float, metrics_bytes: int) -> Path:
        from psvrl.resume import collector_state, file_bytes, save_resumable

        payload = {
            **self._payload(),
            "config": json.dumps(self.config),
            "episodes": int(self.episodes),
            "best_return": float(self.best_return),
            "best_over": float(self.best_over),
            "wall_s": float(wall),
            "resumes": int(self.resumes),
            "eval_rows": json.dumps(eval_rows),
            "metrics_bytes": int(metrics_bytes),
            "best_pt": file_bytes(self.run_dir / "best.pt"),
            "rng_torch": torch.get_rng_state(),
            "collector": collector_state(self.collector),
        }
        return save_resumable(self.run_dir, payload, self.batches, int(self.cfg.checkpoint.keep))

    def _restore(self, state: dict) -> None:
        """Take up a resumable checkpoint (after set-up, which it overrides)."""
        from psvrl.resume import CheckpointError, restore_collector_state

        entries = checkpoint_groups(state)  # a run started before agent groups: the one group "agent"
        if sorted(entries) != sorted(self.learners):
            raise CheckpointError(
                f"checkpoint {state['path']!r} holds the agent groups {sorted(entries)}, this run has {sorted(self.learners)}"
            )
        for name, learner in self.learners.items():
            learner.actor.load_state_dict(entries[name]["actor"])
            learner.critic.load_state_dict(entries[name]["critic"])
            if learner.optimizer is not None:
                learner.optimizer.load_state_dict(entries[name]["optimizer"])
            learner.load_constraint(entries[name], where=f"resume from {state['path']!r}")
            learner.load_anchor(entries[name])
        self.frames, self.batches, self.episodes = int(state["frames"]), int(state["batches"]), int(state["episodes"])
        self.best_return = float(state["best_return"])
        self.best_over = float(state.get("best_over", -math.inf if math.isinf(self.best_return) else 0.0))
        if "stale" in state:  # checkpoints from before the staleness totals start them at zero
            self.stale.update(json.loads(state["stale"]))
        self.resumes = int(state["resumes"]) + 1
        self.wall_before = float(state["wall_s"])
        if state["collector"] is not None:
            restore_collector_state(self.collector, state["collector"])
        self.collector.update_policy_weights_()
        torch.set_rng_state(state["rng_torch"])

    def _count_stale(self, frames: int, stale: dict) -> None:
        """Add a batch's staleness statistics to the run's frame-weighted totals."""
        self.stale["frames"] += frames
        self.stale["behind"] += stale["staleness"] * frames
        stale_frames = stale["stale_frac"] * frames
        self.stale["stale_frames"] += stale_frames
        if "is_weight" in stale:  # only where the correction weighed them
            self.stale["is_weight"] += stale["is_weight"] * stale_frames
            self.stale["weighted_frames"] += stale_frames

    def staleness_summary(self) -> dict:
        """Mean versions behind per frame, the stale share, the mean IS weight of stale frames."""
        frames = max(1, int(self.stale["frames"]))
        weighted = self.stale["weighted_frames"]
        return {
            "mean_versions_behind": round(self.stale["behind"] / frames, 4),
            "stale_fraction": round(self.stale["stale_frames"] / frames, 4),
            # None where no stale frame was weighed (none of them, or stale_correction=none)
            "mean_is_weight": round(self.stale["is_weight"] / weighted, 4) if weighted else None,
            "correction": str(cfg_value(self.cfg.algo, "stale_correction", "none")),
        }

    def budgets_over(self, metrics: dict) -> list[str]:
        """The costs a constrained group keeps (``algo.terms=[constraint]``) whose validation total
        exceeds its training budget, scaled from the evaluation episode to the validation's length."""
        over = []
        report = metrics.get("costs") or {}
        for learner in self.trained:
            term = learner.constraint
            if term is None:
                continue
            for name, budget in zip(term.names, term.multiplier.budget.tolist(), strict=True):
                entry = report.get(name)
                if entry is None:
                    continue
                limit = budget / term.horizon * float(entry["steps"])
                if entry["total"] > limit * (1 + 1e-9) + 1e-12:
                    over.append(f"{learner.group.name}/{name}" if len(self.trained) > 1 else name)
        return over

    def _validate(self) -> dict:
        """A validation in the trainer: the 16 validation schedules, then :meth:`_accept_validation`."""
        self.policy.eval()
        self.validation_env.set_seed(VALIDATION_SEED)  # same schedules every time
        metrics, rollout = evaluate_policy(self.validation_env, self.validation_policy, metrics=self.task_spec.metrics)
        self.policy.train()
        return self._accept_validation(metrics, rollout, self._payload(), self.frames, self.batches)

    def _accept_validation(self, metrics: dict, rollout: Any, payload: dict, frames: int, batches: int) -> dict:
        """A validation's result, of the weights in ``payload`` at ``frames``/``batches``: best.pt
        (from ``payload``) where it improves, the log line, the callbacks."""
        score_fn = self.task_spec.validation_score
        score = float(metrics["episode_return"] if score_fn is None else score_fn(metrics))
        over = self.budgets_over(metrics)
        # a constrained run ranks by the budgets kept first, then by the score (without the term: the score)
        improved = (-len(over), score) > (self.best_over, self.best_return)
        if improved:
            self.best_return, self.best_over = score, -len(over)
            save_checkpoint(self.run_dir / "best.pt", {**payload, "validation": metrics})
        log.info(
            "validation at %d frames (%d updates): return %.2f%s%s%s",
            frames, batches, metrics["episode_return"],
            "" if score_fn is None else f", score {score:.2f}",
            f", over budget: {', '.join(over)}" if over else "", ", new best.pt" if improved else "",
        )  # fmt: skip
        for callback in self.callbacks:
            callback.on_validation(self, metrics, rollout)
        return metrics

    def _start_background_validation(self) -> BackgroundValidator | None:
        """The second process for the loop's validations (``eval_background``), or None: validations
        then run in the trainer. Not where a callback reads the validations' rollouts (a recording),
        nor for a policy that cannot be pickled (said in the log)."""
        if not (cfg_value(self.cfg, "eval_background", False) and int(self.cfg.eval_every)):
            return None
        planned = int(self.cfg.collector.total_frames) // (
            int(self.cfg.collector.frames_per_batch) * int(self.cfg.eval_every)
        )
        if planned < BACKGROUND_MIN_VALIDATIONS:  # a process's start-up costs seconds of a core: not worth it
            return None
        hooked = [type(c).__name__ for c in self.callbacks if type(c).on_validation is not Callback.on_validation]
        if hooked:
            log.info("validations in the trainer: the callbacks %s read their rollouts", hooked)
            return None
        import multiprocessing

        if multiprocessing.current_process().daemon:  # a pool's worker (a sweep's job) may not start processes
            log.info("validations in the trainer: this run is a daemonic process's, which may not start one")
            return None
        try:
            return BackgroundValidator(
                self.task, self.validation_policy, threads=torch.get_num_threads(), seed=VALIDATION_SEED
            )
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            log.info("validations in the trainer: the validation policy cannot be sent to a process (%s)", exc)
            return None
        except OSError as exc:  # no process could be started (limits of the machine)
            log.warning("validations in the trainer: no second process could be started (%s)", exc)
            return None

    def _take_validations(self, eval_rows: list, results: list) -> None:
        """Accept background validations' ``results`` in order; validation.json where any came."""
        for (payload, frames, batches), metrics in results:
            eval_rows.append({"frames": frames, **self._accept_validation(metrics, None, payload, frames, batches)})
        if results:
            atomic_write(self.run_dir / "validation.json", json.dumps(eval_rows, indent=1))

    # ------------------------------------------------------------------ loop
    def run(self) -> dict:
        cfg = self.cfg
        from psvrl.provenance import run_provenance

        log.info(
            "%s task=%s in %s: %d frames, collector %s",
            "resuming" if self.resumed is not None else "training", self.task["name"], self.run_dir,
            int(cfg.collector.total_frames), cfg_value(cfg.collector, "kind", "single"),
        )  # fmt: skip
        if self.resumed is None:
            atomic_write(self.run_dir / "config.yaml", OmegaConf.to_yaml(OmegaConf.create(self.config)))
            atomic_write(self.run_dir / "provenance.json", json.dumps(run_provenance(), indent=1))
        else:  # the first start's provenance stays; each resume adds its own
            name = f"provenance.resume-{self.resumes}.json"
            atomic_write(self.run_dir / name, json.dumps(run_provenance(), indent=1))
            # a write the kill interrupted left its temporary file (the file it was to replace is whole)
            for folder in (self.run_dir, self.run_dir / "checkpoints"):
                for path in remove_interrupted_writes(folder):
                    log.warning("removed %s, left by a write the interrupted run did not finish", path)
        checkpoint_every = int(cfg.checkpoint.every)
        total = int(cfg.collector.total_frames)
        csv_path = self.run_dir / "metrics.csv"
        stale: dict = {}
        progress = None
        if cfg.progress:
            from tqdm import tqdm

            progress = tqdm(total=total, unit="frame", unit_scale=True, dynamic_ncols=True)
        start = time.perf_counter() - self.wall_before
        eval_rows = []
        if self.resumed is not None:
            eval_rows = self._take_up_files(self.resumed)
            if progress is not None:
                progress.update(self.frames)
        elif self.init_report is not None:
            log.info("actor initialised from %s (%s frames of training)", *self.init_report.values())
            # the loaded policy is the first candidate for best.pt
            eval_rows.append({"frames": 0, **self._validate()})
        elif self.bc_report is not None:
            # the cloned policy is the first candidate for best.pt
            atomic_write(self.run_dir / "bc.json", json.dumps(self.bc_report, indent=1))
            eval_rows.append({"frames": 0, **self._validate()})
        fields = self.csv_fields()
        if self.resumed is not None:  # keep the header of the file being continued
            with csv_path.open(newline="") as existing:
                fields = next(csv.reader(existing), None) or self.csv_fields()
        validator = self._start_background_validation()
        closing = contextlib.closing(validator) if validator is not None else contextlib.nullcontext()
        with csv_path.open("a" if self.resumed is not None else "w", newline="") as handle, closing:
            writer = csv.DictWriter(handle, fieldnames=fields, extrasaction="ignore")
            if self.resumed is None:
                writer.writeheader()
            for batch in self.collector:
                n = batch.numel()
                group_losses, stale = self.learn(batch, stale)
                # --- log finished episodes
                wall = time.perf_counter() - start
                fps = self.frames / wall
                finished = self._finished_returns(batch)
                logged = self._logged_losses(group_losses)
                logged["staleness"] = round(stale["staleness"], 3)
                for name, stat in self.task_spec.train_stats:
                    logged[name] = round(float(stat(batch)), 6)
                for ret in finished:
                    self.episodes += 1
                    self.returns.append(ret)
                    writer.writerow(
                        {"episode": self.episodes, "frames": self.frames, "batch": self.batches, "return": ret,
                         **logged, "frames_per_s": round(fps, 1), "wall_s": round(wall, 2)}
                    )  # fmt: skip
                handle.flush()
                for callback in self.callbacks:
                    callback.on_batch(self, batch, logged, finished)
                # --- evaluate and checkpoint
                if validator is not None:
                    self._take_validations(eval_rows, validator.take(block=False))
                if cfg.eval_every and self.batches % int(cfg.eval_every) == 0:
                    if validator is not None:  # the weights go now; the result is taken up in order
                        context = (copy.deepcopy(self._payload()), self.frames, self.batches)
                        self._take_validations(eval_rows, validator.submit(context))
                    else:
                        val = self._validate()
                        eval_rows.append({"frames": self.frames, **val})
                        atomic_write(self.run_dir / "validation.json", json.dumps(eval_rows, indent=1))
                if checkpoint_every and self.batches % checkpoint_every == 0:
                    if validator is not None:  # a checkpoint holds every validation before it
                        self._take_validations(eval_rows, validator.take(block=True))
                    path = self._save_resumable(eval_rows, time.perf_counter() - start, handle.tell())
                    log.info("checkpoint %s (%d frames, %d episodes)", path.name, self.frames, self.episodes)
                if progress is not None:
                    progress.update(n)
                    recent = self.returns[-16:]
                    progress.set_postfix(
                        fps=f"{fps:,.0f}",
                        ret=f"{sum(recent) / len(recent):.0f}" if recent else "-",
                        best_val=f"{self.best_return:.0f}",
                    )
            if validator is not None:  # the loop's last validations, before the final one
                self._take_validations(eval_rows, validator.take(block=True))
        if progress is not None:
            progress.close()
        self.collector.shutdown()
        train_wall = time.perf_counter() - start
        val = self._validate()
        eval_rows.append({"frames": self.frames, **val})
        self._save("last.pt")
        atomic_write(self.run_dir / "validation.json", json.dumps(eval_rows, indent=1))
        result = self.final_evaluation(train_wall)
        for callback in self.callbacks:
            callback.on_end(self, result)
        return result

    def learn(self, batch: Any, stale: dict) -> tuple[dict, dict]:
        """One collected ``batch`` counted and learnt from, group by group (the frozen groups and
        the controllers act only), and the new weights sent to the collector: the training
        step of :meth:`run` (``benchmarks.psv_throughput`` times it too). Returns each trained
        group's losses and the batch's staleness statistics (``stale`` where no group trains)."""
        cfg = self.cfg
        n = batch.numel()
        self.frames += n
        self.batches += 1
        total = int(cfg.collector.total_frames)
        lr = float(cfg.algo.lr) * max(0.0, 1.0 - self.frames / total) if cfg.algo.anneal_lr else None
        warmup = critic_warmup(cfg.algo, self.batches, self.frames - n)
        group_losses = {}
        for learner in self.trained:
            group_losses[learner.group.name], stale = learner.optimise(
                batch, policy_version=self.weight_updates, frames=self.frames, lr=lr,
                minibatches=int(cfg.algo.num_minibatches), max_norm=float(cfg.algo.max_grad_norm), critic_only=warmup,
                epochs=int(cfg_value(cfg.algo, "epochs", 1)),
            )  # fmt: skip
        self._count_stale(n, stale)  # the same for every group: one policy version
        self.collector.update_policy_weights_()
        self.weight_updates += 1
        return group_losses, stale

    def csv_fields(self) -> list[str]:
        """metrics.csv's columns: :data:`CSV_FIELDS`, with several groups each group's losses, then
        the task's ``train_stats``, then the constrained terms' columns (:meth:`_constraint_fields`)."""
        stats = [name for name, _ in self.task_spec.train_stats]
        constrained = [f for learner in self.trained for f in self._constraint_fields(learner)]
        extra = PPO_FIELDS if cfg_value(self.cfg.algo, "objective", "a2c") == "ppo" else []
        if "anchor" in list(cfg_value(self.cfg.algo, "terms", []) or []):
            extra = extra + ANCHOR_FIELDS
        if len(self.trained) <= 1:
            return CSV_FIELDS + stats + constrained + extra
        groups = [f"{learner.group.name}/{k}" for learner in self.trained for k in (*LOSS_FIELDS, *extra)]
        return CSV_FIELDS + groups + stats + constrained

    def _constraint_fields(self, learner: GroupLearner) -> list[str]:
        """A constrained group's columns: its two losses, then per cost its multiplier, the batch's
        cost per evaluation episode and the budget (``<group>/`` first where several groups train)."""
        term = learner.constraint
        if term is None:
            return []
        prefix = "" if len(self.trained) <= 1 else f"{learner.group.name}/"
        per_cost = [f"{prefix}{k}/{name}" for name in term.names for k in CONSTRAINT_FIELDS]
        return [f"{prefix}loss_constraint", f"{prefix}loss_cost_critic", *per_cost]

    def _logged_losses(self, group_losses: dict) -> dict[str, float]:
        """The loss columns of a batch: plain names for one trained group, ``<group>/<name>`` for several."""
        single = len(group_losses) == 1
        logged = {}
        for name, losses in group_losses.items():
            prefix = "" if single else f"{name}/"
            for k in (*LOSS_FIELDS, *PPO_FIELDS, *ANCHOR_FIELDS):
                if k in losses.keys():
                    logged[prefix + k] = float(losses[k].detach())
            term = self.learners[name].constraint
            if term is None:
                continue
            for k in ("loss_constraint", "loss_cost_critic"):
                logged[prefix + k] = float(losses[k].detach())
            for k, key in CONSTRAINT_FIELDS.items():
                for i, cost in enumerate(term.names):
                    logged[f"{prefix}{k}/{cost}"] = float(losses[key][i])
        return logged

    def _finished_returns(self, batch) -> list[float]:
        """The returns of the episodes that ended in ``batch``: each group's episode reward, summed
        over groups with a reward of their own (one group: its ``episode_reward``)."""
        first = self.groups[0]
        done = batch["next", first.done_key].squeeze(-1)
        keys = list(dict.fromkeys(learner.group.episode_reward_key for learner in self.learners.values()))
        total = batch["next", keys[0]]
        for key in keys[1:]:
            total = total + batch["next", key]
        return total[done].flatten().tolist()

    def _check_run_files(self, state: dict) -> None:
        """On resume, before anything is written: metrics.csv must hold what the checkpoint counted."""
        from psvrl.resume import CheckpointError

        csv_path = self.run_dir / "metrics.csv"
        if not csv_path.is_file():
            raise CheckpointError(f"resume: {str(csv_path)!r} is missing; the run directory is incomplete")
        # the file as it was at the checkpoint: its first metrics_bytes bytes (flushed before it)
        data = csv_path.read_bytes()
        size = int(state["metrics_bytes"])
        kept = list(csv.DictReader(data[:size].decode().splitlines()))
        if len(data) < size or len(kept) != self.episodes or (kept and int(kept[-1]["batch"]) > self.batches):
            raise CheckpointError(
                f"resume: {str(csv_path)!r} does not hold the {self.episodes} episodes up to batch {self.batches} "
                f"that the checkpoint {state['path']!r} counted: they do not belong together"
            )
        self._kept_metrics = (data[:size], kept)  # what _take_up_files writes back, read once

    def _take_up_files(self, state: dict) -> list[dict]:
        """On resume: cut metrics.csv, validation.json and best.pt back to the checkpoint's moment.

        The killed run may have gone on past its last checkpoint; what it wrote after it is
        replaced by what this run writes when it gets there again. Returns the validation
        rows so far.
        """
        head, kept = self._kept_metrics  # checked against the checkpoint in __init__
        atomic_write(self.run_dir / "metrics.csv", head)
        self.returns = [float(r["return"]) for r in kept]
        eval_rows = json.loads(state["eval_rows"])
        atomic_write(self.run_dir / "validation.json", json.dumps(eval_rows, indent=1))
        best = state["best_pt"]
        if best is not None:
            atomic_write(self.run_dir / "best.pt", best.numpy().tobytes())
        return eval_rows

    def final_evaluation(self, train_wall: float) -> dict:
        """Evaluate the best checkpoint on the task's evaluation and held-out schedules."""
        from psvrl.checkpoint import load_checkpoint
        from psvrl.policies import policy_from_checkpoint

        best_path = self.run_dir / "best.pt"
        checkpoint = load_checkpoint(best_path)
        eval_env = self.make_env(num_envs=0, seed=HELDOUT_SEED, setpoints=self.task["eval_setpoints"])
        actor = policy_from_checkpoint(checkpoint, eval_env)  # every agent group's
        metrics, _ = evaluate_policy(eval_env, actor, metrics=self.task_spec.metrics)
        heldout_env = self.make_env(num_envs=16, seed=HELDOUT_SEED, setpoints="random")
        heldout, _ = evaluate_policy(heldout_env, actor, metrics=self.task_spec.metrics)
        result = {
            **metrics,
            "schedule": self.task["eval_setpoints"],
            "heldout_random_16": heldout,
            "checkpoint": "best.pt",
            "frames": self.frames,
            "updates": self.batches,
            "train_wall_s": round(train_wall, 1),
            "peak_rss_mb": _peak_rss_mb(),
            "staleness": self.staleness_summary(),
        }
        text = metrics_json(result)  # NaN as null, listed under non_finite (bare NaN is not JSON)
        atomic_write(self.run_dir / "eval.json", text)
        log.info("finished after %d frames in %.1f s: eval.json written", self.frames, train_wall)
        if self.cfg.out:
            atomic_write(Path(self.cfg.out), text)
        return result


def _peak_rss_mb() -> float:
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
