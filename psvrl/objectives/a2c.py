"""The A2C objective on TorchRL's :class:`~torchrl.objectives.A2CLoss`, or PPO's clipped surrogate.

eq 3.6 (critic regression on returns), eq 3.7 (policy gradient weighted by the advantage)
and the entropy bonus of eq 4.27. Returns come from a TorchRL value estimator: GAE,
TD(lambda) or one-step TD. ``algo.objective=ppo`` (``algo=ppo``) puts TorchRL's
:class:`~torchrl.objectives.ClipPPOLoss` in eq 3.7's place (Schulman et al. 2017: the
probability ratio to the policy that collected the batch clipped to ``1 ± algo.clip_epsilon``,
a trust region for a policy that starts near an optimum), over ``algo.epochs`` passes of
``algo.num_minibatches`` minibatches per batch; the rest of the pipeline (the advantage
estimate and its normalisation, the further terms, groups, collectors, resume) is shared. Further terms (behavioural cloning of chapter 4 comes next) are
separate loss modules registered in :data:`LOSS_TERMS`, each returning its own ``loss_*``
keys; the trainer sums every key that starts with ``loss_``.

Stale frames (A3C-like asynchronous collection, :mod:`psvrl.collectors`): a frame tagged
with a ``policy_version`` older than the learner's was sampled by older weights ``mu``. With
``algo.stale_correction=truncated_is`` its advantage is weighted by the truncated importance
ratio ``min(rho_max, pi(a|s) / mu(a|s))`` (Espeholt et al. 2018, IMPALA's policy-gradient
weight), which makes the policy gradient on-policy again up to the truncation; frames of the
current version keep weight 1 exactly, so synchronous runs are unchanged.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import A2CLoss, ClipPPOLoss, LossModule, ValueEstimators

from psvrl.config import cfg_value

__all__ = [
    "LOSS_TERMS",
    "OBJECTIVES",
    "Objective",
    "make_a2c_loss",
    "make_objective",
    "make_optimizer",
    "register_loss_term",
]

ESTIMATORS = {"gae": ValueEstimators.GAE, "td_lambda": ValueEstimators.TDLambda, "td0": ValueEstimators.TD0}
STALE_CORRECTIONS = ("none", "truncated_is")
OBJECTIVES = ("a2c", "ppo")  # algo.objective: the policy-gradient term


def apply_keys(term: LossModule, keys: dict | None) -> LossModule:
    """``term.set_keys`` with those of ``keys`` that ``term`` accepts and that differ from its own."""
    current = dataclasses.asdict(term.tensor_keys) if hasattr(term, "tensor_keys") else {}
    given = {k: v for k, v in (keys or {}).items() if k in current and current[k] != v}
    if given:
        term.set_keys(**given)
    return term


# the numbers of ``algo`` with a meaning in a range: (field, test, what is allowed)
_ALGO_RANGES = (
    ("lr", lambda x: 0 < x < math.inf, "a finite number > 0"),
    ("gae_lambda", lambda x: 0 <= x <= 1, "in [0, 1]"),
    ("entropy_coeff", lambda x: 0 <= x < math.inf, "a finite number >= 0"),
    ("critic_coeff", lambda x: 0 < x < math.inf, "a finite number > 0"),
    ("max_grad_norm", lambda x: 0 < x <= math.inf, "> 0 (inf: no clipping)"),
    ("reward_scale", lambda x: 0 < x < math.inf, "a finite number > 0"),
    ("is_rho_max", lambda x: 0 < x <= math.inf, "> 0"),
    ("num_minibatches", lambda x: x >= 1 and x == int(x), "an integer >= 1"),
    ("critic_warmup_batches", lambda x: x >= 0 and x == int(x), "an integer >= 0"),
    ("critic_warmup_frames", lambda x: x >= 0 and x == int(x), "an integer >= 0 (or null: the warm-up by batches)"),
    ("bc_envs", lambda x: x >= 1 and x == int(x), "an integer >= 1"),
    ("bc_epochs", lambda x: x >= 1 and x == int(x), "an integer >= 1"),
    ("epochs", lambda x: x >= 1 and x == int(x), "an integer >= 1"),
    ("clip_epsilon", lambda x: 0 < x < 1, "in (0, 1)"),
)


def check_algo_numbers(algo: Any) -> None:
    """Refuse an ``algo`` number outside its range (NaN included), naming the field and what is allowed."""
    for name, ok, allowed in _ALGO_RANGES:
        value = cfg_value(algo, name, None)
        if value is None:
            continue
        if not ok(float(value)) or math.isnan(float(value)):
            raise ValueError(f"algo.{name}={value!r} is not allowed; allowed: {allowed}")


def make_a2c_loss(algo: Any, actor: nn.Module, critic: nn.Module, keys: dict | None = None) -> A2CLoss | ClipPPOLoss:
    """The policy-gradient term of ``algo.objective``: A2CLoss (``a2c``) or ClipPPOLoss (``ppo``,
    clipped at ``algo.clip_epsilon``), with entropy bonus and the configured value estimator
    (``keys``: its ``set_keys``). The advantage is normalised by :meth:`Objective.estimate`,
    not by the loss, for both."""
    check_algo_numbers(algo)
    objective = cfg_value(algo, "objective", "a2c")
    if objective not in OBJECTIVES:
        raise ValueError(f"algo.objective={objective!r}; allowed: {list(OBJECTIVES)}")
    if cfg_value(algo, "loss_critic_type") not in ("l2", "smooth_l1", "l1"):
        raise ValueError(f"algo.loss_critic_type={cfg_value(algo, 'loss_critic_type')!r}; allowed: l2, smooth_l1, l1")
    estimator = cfg_value(algo, "estimator")
    if estimator not in ESTIMATORS:
        raise ValueError(f"algo.estimator={estimator!r}; allowed: {sorted(ESTIMATORS)}")
    gamma = float(cfg_value(algo, "gamma"))
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"algo.gamma={gamma!r} must lie in (0, 1]")
    common = {
        "actor_network": actor,
        "critic_network": critic,
        "entropy_bonus": float(cfg_value(algo, "entropy_coeff")) > 0,
        "entropy_coeff": float(cfg_value(algo, "entropy_coeff")),
        "critic_coeff": float(cfg_value(algo, "critic_coeff")),
        "loss_critic_type": cfg_value(algo, "loss_critic_type"),
    }
    if objective == "ppo":
        loss = ClipPPOLoss(
            **common, clip_epsilon=float(cfg_value(algo, "clip_epsilon", 0.2)), normalize_advantage=False
        )
    else:
        loss = A2CLoss(**common)
    apply_keys(loss, keys)  # before the value estimator, which takes them from the loss
    hyper: dict[str, float] = {"gamma": gamma}
    if estimator in ("gae", "td_lambda"):
        lmbda = float(cfg_value(algo, "gae_lambda"))
        if not 0.0 <= lmbda <= 1.0:
            raise ValueError(f"algo.gae_lambda={lmbda!r} must lie in [0, 1]")
        hyper["lmbda"] = lmbda
    loss.make_value_estimator(ESTIMATORS[estimator], **hyper)
    return loss


class ScheduledWeight:
    """A loss term's weight: ``weight``, constant or falling linearly to 0 at ``decay_frames``
    (``schedule="linear"``), by the frames :meth:`set_progress` was told; and no value estimator.
    Mixed in before :class:`~torchrl.objectives.LossModule` by the ``bc`` and ``anchor`` terms."""

    weight: float
    schedule: str
    decay_frames: int
    frames: int = 0

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator

    def set_progress(self, frames: int) -> None:
        self.frames = int(frames)

    def current_weight(self) -> float:
        if self.schedule == "linear":
            return self.weight * max(0.0, 1.0 - self.frames / self.decay_frames)
        return self.weight

    @staticmethod
    def settings(node: Any) -> dict:
        """``weight``, ``schedule`` and ``decay_frames`` of a term's config node (``algo.bc``, ``algo.anchor``)."""
        return {
            "weight": float(cfg_value(node, "weight", 1.0)),
            "schedule": str(cfg_value(node, "schedule", "constant")),
            "decay_frames": int(cfg_value(node, "decay_frames", 0)),
        }


# name -> factory(algo_cfg, actor, critic, keys=None) -> LossModule; one entry per loss term.
# ``keys``: TorchRL ``_AcceptedKeys`` names -> the agent group's nested keys (apply_keys).
LOSS_TERMS: dict[str, Callable[..., LossModule]] = {}


def register_loss_term(name: str, factory: Callable[..., LossModule]) -> None:
    """Add a loss term; its module must return only keys of its own (``loss_<name>``, ...)."""
    if name in LOSS_TERMS:
        raise KeyError(f"loss term {name!r} is already registered")
    LOSS_TERMS[name] = factory


register_loss_term("a2c", make_a2c_loss)


class Objective(nn.Module):
    """The sum of registered loss terms, the policy-gradient term first (``"a2c"``: A2C's, or
    PPO's clipped surrogate with ``algo.objective=ppo``).

    ``estimate(batch)`` writes ``advantage`` and ``value_target`` once per batch (with the
    advantage normalised if asked); ``forward(batch)`` returns a TensorDict with every term's
    outputs (``loss_objective``, ``loss_critic``, ``loss_entropy``, ``entropy``, ...).
    """

    def __init__(
        self,
        terms: dict[str, LossModule],
        normalize_advantage: bool = True,
        reward_scale: float = 1.0,
        stale_correction: str = "none",
        rho_max: float = 1.0,
    ) -> None:
        super().__init__()
        if "a2c" not in terms:
            raise ValueError("an Objective needs the 'a2c' term")
        if not reward_scale > 0:
            raise ValueError(f"algo.reward_scale={reward_scale!r} must be > 0")
        if stale_correction not in STALE_CORRECTIONS:
            raise ValueError(f"algo.stale_correction={stale_correction!r}; allowed: {list(STALE_CORRECTIONS)}")
        if not rho_max > 0:
            raise ValueError(f"algo.is_rho_max={rho_max!r} must be > 0")
        self.terms = nn.ModuleDict(terms)
        self.normalize_advantage = normalize_advantage
        self.reward_scale = float(reward_scale)
        self.stale_correction = stale_correction
        self.rho_max = float(rho_max)

    @property
    def a2c(self) -> A2CLoss | ClipPPOLoss:
        """The policy-gradient term (A2C's or PPO's): its keys, actor, critic and value estimator."""
        return self.terms["a2c"]

    @torch.no_grad()
    def estimate(self, batch: TensorDictBase, policy_version: int | None = None) -> dict[str, float]:
        """Write ``advantage`` and ``value_target`` into ``batch``; return staleness statistics.

        ``policy_version`` is the learner's version (weight updates sent to the workers so
        far); with it, frames tagged with an older ``policy_version`` are stale. Returns
        ``staleness`` (mean versions behind over the batch's frames), ``stale_frac`` and,
        with ``truncated_is``, ``is_weight`` (mean weight over the stale frames).
        """
        keys = self.a2c.tensor_keys
        if self.reward_scale != 1.0:
            # The critic regresses scaled returns; the logged episode rewards stay unscaled.
            batch.set(("next", keys.reward), batch["next", keys.reward] * self.reward_scale)
        self.a2c.value_estimator(batch)
        # what turns a cost advantage into the reward advantage's units (psvrl.objectives.lagrangian)
        advantage_scale = self.reward_scale
        if self.normalize_advantage:
            adv = batch[keys.advantage]
            std = adv.std().clamp_min(1e-8)
            batch.set(keys.advantage, (adv - adv.mean()) / std)
            advantage_scale = self.reward_scale / float(std)
        stats = {"staleness": 0.0, "stale_frac": 0.0}
        rho = None
        if policy_version is not None and "policy_version" in batch.keys():
            behind = (int(policy_version) - batch["policy_version"]).clamp_min(0)  # shape: the batch's
            stale = behind > 0
            stats["staleness"] = float(behind.float().mean())
            stats["stale_frac"] = float(stale.float().mean())
            if self.stale_correction == "truncated_is" and bool(stale.any()):
                rho = self.importance_weights(batch).clamp(max=self.rho_max)
                rho = torch.where(stale, rho, torch.ones_like(rho))  # fresh frames: weight 1 exactly
                batch.set(keys.advantage, batch[keys.advantage] * rho.unsqueeze(-1))
                stats["is_weight"] = float(rho[stale].mean())
        for term in self.terms.values():  # the constrained term: its multipliers, then its advantages
            if hasattr(term, "update_multiplier"):
                term.update_multiplier(batch)
                term.estimate(batch, advantage_scale=advantage_scale, weight=rho)
        return stats

    def importance_weights(self, batch: TensorDictBase) -> torch.Tensor:
        """``pi(a|s) / mu(a|s)`` of each frame: the current actor over the behaviour policy's
        ``action_log_prob``, in the batch's shape."""
        actor = self.a2c.actor_network
        with self.a2c.actor_network_params.to_module(actor):
            dist = actor.get_dist(batch.select(*actor.in_keys, strict=False))
        log_prob = dist.log_prob(batch[self.a2c.tensor_keys.action])
        old = batch[self.a2c.tensor_keys.sample_log_prob]
        return (log_prob.reshape(old.shape) - old).clamp(max=20.0).exp()

    def set_progress(self, frames: int) -> None:
        """Tell scheduled terms (a decaying ``loss_bc`` weight) how many frames the run has seen."""
        for term in self.terms.values():
            if hasattr(term, "set_progress"):
                term.set_progress(frames)

    def forward(self, batch: TensorDictBase) -> TensorDictBase:
        out = TensorDict({}, batch_size=[])
        for name, term in self.terms.items():
            values = term(batch)
            clash = set(values.keys()) & set(out.keys())
            if clash:
                raise KeyError(f"loss term {name!r} returns keys already set by another term: {sorted(clash)}")
            out.update(values)
        return out

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Parameters by network (``actor``, ``critic``), for per-network gradient clipping.

        Clipping the sum would let the critic's gradient, which is orders of magnitude larger
        early on, scale the actor's step down to nothing.
        """
        groups: dict[str, list[nn.Parameter]] = {"actor": [], "critic": []}
        for name, param in self.named_parameters():
            if "cost_critic" in name:  # the constrained term's critic, clipped on its own
                groups.setdefault("cost_critic", []).append(param)
            else:
                groups["critic" if "critic_network_params" in name else "actor"].append(param)
        return groups

    @staticmethod
    def total(losses: TensorDictBase, critic_only: bool = False) -> torch.Tensor:
        """Sum of every ``loss_*`` entry (only the critics' while they warm up)."""
        if critic_only:
            if "loss_cost_critic" in losses.keys():  # the constrained term's critic warms up too
                return losses["loss_critic"] + losses["loss_cost_critic"]
            return losses["loss_critic"]
        return sum(v for k, v in losses.items() if k.startswith("loss_"))


def make_objective(
    algo: Any,
    actor: nn.Module,
    critic: nn.Module,
    extra_terms: tuple[str, ...] = (),
    keys: dict | None = None,
    term_kwargs: dict[str, dict] | None = None,
) -> Objective:
    """The A2C objective plus any registered ``extra_terms`` (``algo.terms``).

    ``keys``: the terms' ``set_keys`` (TorchRL ``_AcceptedKeys`` names: ``action``,
    ``reward``, ``advantage``, ...) for an agent group on nested keys
    (:meth:`psvrl.groups.AgentGroup.loss_keys`); each term takes the keys it accepts.
    ``term_kwargs``: a term's further arguments by name (the constrained term's costs).
    """
    terms = {"a2c": LOSS_TERMS["a2c"](algo, actor, critic, keys=keys)}
    for name in extra_terms:
        if name not in LOSS_TERMS:
            raise ValueError(f"algo.terms: loss term {name!r} is not registered; known: {sorted(LOSS_TERMS)}")
        if name in terms:
            raise ValueError(f"algo.terms names {name!r} twice (a2c is always there)")
        terms[name] = LOSS_TERMS[name](algo, actor, critic, keys=keys, **(term_kwargs or {}).get(name, {}))
    return Objective(
        terms,
        normalize_advantage=bool(cfg_value(algo, "normalize_advantage")),
        reward_scale=float(cfg_value(algo, "reward_scale")),
        stale_correction=str(cfg_value(algo, "stale_correction", "none")),
        rho_max=float(cfg_value(algo, "is_rho_max", 1.0)),
    )


def make_optimizer(algo: Any, parameters) -> torch.optim.Optimizer:
    """RMSprop (the thesis's optimiser, §3.2.2) or Adam."""
    lr = float(cfg_value(algo, "lr"))
    if not 0 < lr < math.inf:
        raise ValueError(f"algo.lr={lr!r} must be > 0 and finite")
    name = cfg_value(algo, "optimizer")
    if name == "rmsprop":
        return torch.optim.RMSprop(parameters, lr=lr, alpha=0.99, eps=1e-5)
    if name == "adam":
        return torch.optim.Adam(parameters, lr=lr, eps=1e-5)
    raise ValueError(f"algo.optimizer={name!r}; allowed: 'rmsprop', 'adam'")
