"""Agent groups: which keys each agent reads and writes, and what it learns with.

A task's agents are groups (BenchMARL's ``group_map``). Each :class:`AgentGroup` names the
TensorDict keys its actor reads (``observation_key``) and writes (``action_key``), what its
critic reads and which reward and done entries score it. Its own entries (``loc``,
``scale``, ``action_log_prob``, ``state_value``, ``advantage``, ``value_target``) go beside
its action: ``("interface", "action")`` puts them under ``"interface"``. A single-agent task
is the one-group case with root keys (``"observation"``, ``"action"``), named ``"agent"``,
and is computed exactly as before groups existed.

Each trained group has a :class:`GroupLearner`: its actor, critic, objective (A2C plus its
loss terms) and optimiser; :meth:`GroupLearner.optimise` is one group's update on a batch
(BenchMARL's ``_optimizer_loop(group)``). Groups not trained act with their actor frozen
(e.g. loaded from a checkpoint) or with a controller module on their own keys. The
collector's policy is :func:`compose_policy` of every group's acting module.

Example:
    >>> interface = AgentGroup("interface", observation_key=("interface", "observation"),
    ...                        action_key=("interface", "action"), reward_key=("interface", "reward"))
    >>> interface.key("state_value")
    ('interface', 'state_value')
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import ProbabilisticActor, ValueOperator

from psvrl.config import as_dict, cfg_value
from psvrl.modules import make_actor, make_state_value_critic
from psvrl.objectives import Objective, make_objective, make_optimizer
from psvrl.objectives.bc import expert_key
from psvrl.tasks import TASKS, get_task

__all__ = [
    "ROOT_GROUP",
    "AgentGroup",
    "GroupLearner",
    "compose_policy",
    "default_groups",
    "rekey_actor",
    "rekey_critic",
    "task_groups",
    "trained_group_names",
]


@dataclass(frozen=True)
class AgentGroup:
    """One agent (or a set of agents sharing a policy) and the keys it owns.

    Args:
        name: the group's name: checkpoint entry ``groups.<name>``, ``algo.train_groups``.
        observation_key: what the actor reads (its flat observation).
        action_key: what the actor writes; the group's own entries go beside it.
        critic_key: what the critic reads; None: ``observation_key``.
        reward_key, done_key, terminated_key: the entries (under ``"next"``) that score it;
            done keys may be shared by groups, reward keys may not (rewards are scaled in place).
        episode_reward_key: the running episode return a ``RewardSum`` writes for it.
        controller: ``controller(env) -> module`` writing ``action_key``: the group acts by
            it (a PI, a loaded policy) and is never trained; None: the group has an actor.
        terms: its loss terms beside A2C (names in ``psvrl.objectives.LOSS_TERMS``); None:
            those of ``algo.terms`` (e.g. only the group that has an expert takes ``bc``).
        model: ``model`` settings of this group's actor that replace the run's (e.g.
            ``{"head": "move"}`` for a group without a PI in the PI heads' form).
        actor_kwargs: ``actor_kwargs(env) -> dict``, this group's task arguments of
            :func:`psvrl.modules.make_actor`; None: the task's (``TaskSpec.actor_kwargs``).
        costs: the task's costs (``TaskSpec.costs`` names) this group's constrained term keeps
            (``algo.terms=[constraint]``) unless ``algo.constraint.costs`` names others; None: all.
    """

    name: str = "agent"
    observation_key: NestedKey = "observation"
    action_key: NestedKey = "action"
    critic_key: NestedKey | None = None
    reward_key: NestedKey = "reward"
    done_key: NestedKey = "done"
    terminated_key: NestedKey = "terminated"
    episode_reward_key: NestedKey = "episode_reward"
    controller: Callable[[Any], nn.Module] | None = field(default=None, compare=False)
    terms: tuple[str, ...] | None = None
    model: tuple[tuple[str, Any], ...] = ()
    actor_kwargs: Callable[[Any], dict] | None = field(default=None, compare=False)
    costs: tuple[str, ...] | None = None

    def actor_model(self, model: Any) -> Any:
        """The run's ``model`` settings with this group's replacements (a ``ModelConfig``-like mapping)."""
        if not self.model:
            return model
        return {**as_dict(model), **dict(self.model)}

    def build_actor(self, model: Any, env: Any, obs_dim: int, task_actor_kwargs: Callable[[Any], dict]) -> nn.Module:
        """This group's actor on root keys (:func:`rekey_actor` moves it to its keys): the run's
        ``model`` with the group's replacements, the group's or else the task's actor extras."""
        kwargs = (self.actor_kwargs or task_actor_kwargs)(env)
        return make_actor(self.actor_model(model), obs_dim, env.full_action_spec_unbatched[self.action_key], **kwargs)

    @property
    def namespace(self) -> tuple[str, ...]:
        """The keys' prefix of the group's own entries: ``()`` for a root-keyed group."""
        return tuple(self.action_key[:-1]) if isinstance(self.action_key, tuple) else ()

    def key(self, *leaf: str) -> NestedKey:
        """Where the group's own entry ``leaf`` lives: beside its action."""
        full = (*self.namespace, *leaf)
        return full[0] if len(full) == 1 else full

    @property
    def critic_in_key(self) -> NestedKey:
        return self.observation_key if self.critic_key is None else self.critic_key

    def kept_costs(self, algo: Any, costs: Sequence[Any]) -> list[tuple[int, Any]]:
        """``(index, CostSpec)`` of the task's costs this group's constrained term keeps:
        ``algo.constraint.costs`` where it names some, else the group's ``costs`` (None: all)."""
        names = [spec.name for spec in costs]
        chosen = list(cfg_value(cfg_value(algo, "constraint", {}), "costs", []) or [])
        if not costs:
            raise ValueError(
                f"algo.terms=[constraint] for agent group {self.name!r}: the task declares no costs (TaskSpec.costs); "
                f"tasks with costs: {', '.join(sorted(n for n, t in TASKS.items() if t.costs))}"
            )
        unknown = [c for c in chosen if c not in names]
        if unknown:
            raise ValueError(f"algo.constraint.costs names {unknown}; the task's costs: {names}")
        if not chosen:
            chosen = names if self.costs is None else [c for c in names if c in self.costs]
        return [(names.index(c), costs[names.index(c)]) for c in chosen]

    def constraint_kwargs(self, algo: Any, costs: Sequence[Any], horizon: float, model: Any, critic_dim: int) -> dict:
        """:func:`psvrl.objectives.lagrangian.make_constraint_loss`'s task arguments for this group:
        the costs it keeps and a cost critic (the critic's shape, one output per cost) on its keys."""
        kept = self.kept_costs(algo, costs)
        critic = make_state_value_critic(model, critic_dim, in_key=self.critic_in_key, outputs=len(kept))
        cost_critic = ValueOperator(critic.module, in_keys=[self.critic_in_key], out_keys=[self.key("cost_value")])
        return {"costs": kept, "cost_critic": cost_critic, "horizon": float(horizon)}

    def loss_keys(self) -> dict[str, NestedKey]:
        """The ``set_keys`` of its A2C loss (TorchRL's ``_AcceptedKeys`` names)."""
        return {
            "action": self.action_key,
            "sample_log_prob": self.key("action_log_prob"),
            "value": self.key("state_value"),
            "advantage": self.key("advantage"),
            "value_target": self.key("value_target"),
            "reward": self.reward_key,
            "done": self.done_key,
            "terminated": self.terminated_key,
        }


ROOT_GROUP = AgentGroup()


def default_groups(env: Any) -> tuple[AgentGroup, ...]:
    """The one root group of a single-agent task; its critic reads ``critic_observation`` where
    the env has it (``task.critic_observation=preview``), else the actor's observation."""
    keys = env.observation_spec.keys()
    return (AgentGroup(critic_key="critic_observation" if "critic_observation" in keys else "observation"),)


def task_groups(task_name: str, env: Any) -> tuple[AgentGroup, ...]:
    """The agent groups of task ``task_name`` on ``env``: its ``TaskSpec.groups`` (None: the
    single-agent case, :func:`default_groups`)."""
    spec = get_task(task_name)
    return tuple(spec.groups(env)) if spec.groups is not None else default_groups(env)


def trained_group_names(groups: Sequence[AgentGroup], train_groups: Sequence[str]) -> list[str]:
    """The groups ``algo.train_groups`` trains (empty: every group that has an actor)."""
    names = [g.name for g in groups]
    if len(set(names)) != len(names):
        raise ValueError(f"agent group names must be unique, got {names}")
    learnable = [g.name for g in groups if g.controller is None]
    if not train_groups:
        return learnable
    for name in train_groups:
        if name not in names:
            raise ValueError(f"algo.train_groups names {name!r}; this task's agent groups: {names}")
        if name not in learnable:
            raise ValueError(
                f"algo.train_groups names {name!r}, which the task runs by a controller; trainable: {learnable}"
            )
    return [n for n in learnable if n in set(train_groups)]


def rekey_actor(actor: ProbabilisticActor, group: AgentGroup) -> ProbabilisticActor:
    """The root-keyed actor of :func:`psvrl.modules.make_actor` on ``group``'s keys (same networks).

    ``"observation"`` becomes ``group.observation_key``; ``loc``, ``scale``, the action and its
    log-probability go to the group's own keys. The root group gets ``actor`` itself.
    """
    if group.observation_key == "observation" and group.action_key == "action":
        return actor
    params_module, dist_module = actor.module[0], actor.module[1]
    in_keys = [group.observation_key if k == "observation" else k for k in params_module.in_keys]
    loc, scale = group.key("loc"), group.key("scale")
    return ProbabilisticActor(
        TensorDictModule(params_module.module, in_keys=in_keys, out_keys=[loc, scale]),
        in_keys={"loc": loc, "scale": scale},
        out_keys=[group.action_key],
        spec=actor.spec["action"],
        distribution_class=dist_module.distribution_class,
        distribution_kwargs=dist_module.distribution_kwargs,
        return_log_prob=True,
        log_prob_key=group.key("action_log_prob"),
    )


def rekey_critic(critic: ValueOperator, group: AgentGroup) -> ValueOperator:
    """The critic reading ``group.critic_in_key`` and writing the group's ``state_value``."""
    if list(critic.in_keys) == [group.critic_in_key] and group.key("state_value") == "state_value":
        return critic
    return ValueOperator(critic.module, in_keys=[group.critic_in_key], out_keys=[group.key("state_value")])


@dataclass
class GroupLearner:
    """A group's actor and, when it trains, its critic, objective and optimiser."""

    group: AgentGroup
    actor: nn.Module
    critic: nn.Module
    obs_dim: int
    objective: Objective | None = None
    optimizer: torch.optim.Optimizer | None = None

    @classmethod
    def create(
        cls,
        algo: Any,
        group: AgentGroup,
        actor: nn.Module,
        critic: nn.Module,
        obs_dim: int,
        trains: bool,
        *,
        costs: Sequence[Any] = (),
        horizon: float = 1.0,
        step_hours: float = 1.0,
        model: Any = None,
        critic_dim: int | None = None,
    ):
        """Build the objective (A2C plus ``algo.terms``) and optimiser of a trained group.

        ``costs``: the task's ``CostSpec``s (the env's cost vector, in order), ``horizon`` its
        evaluation episode in steps, ``step_hours`` the hours of a step (``TaskSpec.cost_step_hours``), ``model`` and ``critic_dim`` the critic's settings and input
        size: what the constrained term (``algo.terms=[constraint]``) builds its cost critic from.
        """
        learner = cls(group, actor, critic, int(obs_dim))
        if trains:
            terms = tuple(cfg_value(algo, "terms", ()) or ()) if group.terms is None else tuple(group.terms)
            keys = group.loss_keys()
            term_kwargs: dict[str, dict] = {}
            if "bc" in terms:  # the expert's action beside the group's own keys
                keys["expert_action"] = group.key(*expert_key(algo))
            if "constraint" in terms:
                for leaf in ("cost_value", "cost_advantage", "cost_value_target"):
                    keys[leaf] = group.key(leaf)
                term_kwargs["constraint"] = {
                    **group.constraint_kwargs(algo, costs, horizon, model, critic_dim or obs_dim),
                    "step_hours": float(step_hours),
                }
            learner.objective = make_objective(
                algo, actor, critic, extra_terms=terms, keys=keys, term_kwargs=term_kwargs
            )
            learner.optimizer = make_optimizer(algo, learner.objective.parameters())
        return learner

    @property
    def trains(self) -> bool:
        return self.objective is not None

    def optimise(
        self,
        batch: TensorDictBase,
        *,
        policy_version: int,
        frames: int,
        lr: float | None,
        minibatches: int,
        max_norm: float,
        critic_only: bool,
        epochs: int = 1,
    ) -> tuple[TensorDictBase, dict[str, float]]:
        """One update of this group on ``batch``: ``epochs`` passes of ``minibatches`` gradient
        steps (the advantage estimated once, before them); returns its last minibatch's losses
        and the batch's staleness statistics. ``lr``: the annealed learning rate (None: unchanged)."""
        if lr is not None:
            for group in self.optimizer.param_groups:
                group["lr"] = lr
        self.objective.set_progress(frames)
        stale = self.objective.estimate(batch, policy_version=policy_version)
        flat = batch.reshape(-1)
        param_groups = self.objective.parameter_groups()
        losses = None
        for _ in range(epochs):
            order = torch.randperm(flat.numel()) if minibatches > 1 else torch.arange(flat.numel())
            for chunk in order.chunk(minibatches):
                losses = self.objective(flat[chunk])
                loss = self.objective.total(losses, critic_only=critic_only)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                for params in param_groups.values():
                    torch.nn.utils.clip_grad_norm_(params, max_norm)
                self.optimizer.step()
        return losses, stale

    def state(self) -> dict[str, Any]:
        """The group's checkpoint entry (``groups.<name>``)."""
        entry: dict[str, Any] = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "obs_dim": self.obs_dim,
        }
        if self.optimizer is not None:
            entry["optimizer"] = self.optimizer.state_dict()
        anchor = self.anchor
        if anchor is not None and anchor.state_dict_anchor() is not None:  # the frozen starting policy
            entry["anchor"] = anchor.state_dict_anchor()
        constraint = self.constraint
        if constraint is not None:  # its cost critic and multipliers (resume=, psvrl.objectives.lagrangian)
            entry["constraint"] = {
                "cost_critic": constraint.cost_critic.state_dict(),
                "multiplier": constraint.multiplier.state_dict(),
                "episode_cost": constraint.episode_cost.clone(),
            }
        return entry

    @property
    def constraint(self) -> Any:
        """The group's constrained term (``algo.terms=[constraint]``), or None."""
        if self.objective is None or "constraint" not in self.objective.terms:
            return None
        return self.objective.terms["constraint"]

    @property
    def anchor(self) -> Any:
        """The group's KL anchor to its starting policy (``algo.terms=[anchor]``), or None."""
        if self.objective is None or "anchor" not in self.objective.terms:
            return None
        return self.objective.terms["anchor"]

    def load_anchor(self, entry: dict) -> None:
        """Restore the anchor's frozen starting policy from a checkpoint entry (``groups.<name>``);
        an entry without one (its run had not updated yet) leaves the anchor to take the actor."""
        anchor = self.anchor
        if anchor is not None and entry.get("anchor") is not None:
            anchor.load_anchor(entry["anchor"])

    def load_constraint(self, entry: dict, where: str) -> None:
        """Restore the constrained term's state from a checkpoint entry (``groups.<name>``)."""
        constraint = self.constraint
        if constraint is None:
            return
        saved = entry.get("constraint")
        if saved is None:
            raise ValueError(
                f"{where}: agent group {self.group.name!r} trains with algo.terms=[constraint], but the checkpoint "
                "holds no constrained term's state (its run trained without it)"
            )
        constraint.cost_critic.load_state_dict(saved["cost_critic"])
        constraint.multiplier.load_state_dict(saved["multiplier"])
        constraint.episode_cost.copy_(saved["episode_cost"])


def compose_policy(modules: Sequence[nn.Module]) -> nn.Module:
    """The collector's policy: every group's acting module, one after the other (the one
    module itself for a single group, so single-agent runs act exactly as before)."""
    if len(modules) == 1:
        return modules[0]
    return TensorDictSequential(*modules)
