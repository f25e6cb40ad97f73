"""``loss_anchor``: a KL anchor to the policy a run starts from (``algo.terms=[anchor]``).

Fine-tuning a policy that is already good (``init_policy=...``: a DAgger imitation, a
coerced-learning phase 1) by A2C or PPO can destroy it before the critic and the advantage are
any good. The anchor adds ``w KL(pi_theta(.|s) || pi_0(.|s))`` over the batch's states, where
``pi_0`` is a frozen copy of the actor as the first update finds it (the ``init_policy``'s
weights; a resumed run takes its saved copy), with a weight that may fall linearly to 0
(``algo.anchor.schedule=linear`` over ``algo.anchor.decay_frames``), so the run may leave the
starting policy once its learning signal is trustworthy.

The KL is exact for psvrl's actors: a TanhNormal is a Gaussian pushed through one bijection
(tanh and the affine map to the action bounds), and the KL divergence is invariant under a
bijection applied to both distributions, so it is the closed-form KL of the two diagonal
Gaussians before the tanh. Where an actor's distribution has no ``base_dist``, the
distributions' own ``kl_divergence`` is used.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torch.distributions import kl_divergence
from torchrl.objectives import LossModule

from psvrl.config import cfg_value
from psvrl.objectives.a2c import ScheduledWeight, apply_keys, register_loss_term

__all__ = ["ANCHOR_SCHEDULES", "AnchorLoss", "make_anchor_loss"]

ANCHOR_SCHEDULES = ("constant", "linear")


class AnchorLoss(ScheduledWeight, LossModule):
    """``loss_anchor`` = weight x mean over the batch of KL(pi_theta(.|s) || pi_0(.|s)).

    Args:
        actor: the probabilistic actor (shared with the policy-gradient term: same parameters).
        weight: the weight at frame 0 (>= 0).
        schedule: ``"constant"`` or ``"linear"`` (to 0 at ``decay_frames``, then 0).
        decay_frames: frames over which a linear weight falls to 0.

    Returns ``loss_anchor``, ``anchor_weight`` and ``anchor_kl`` (the mean KL, not weighted).
    ``pi_0`` (:attr:`reference`) is taken by :meth:`snapshot`, which the first forward calls if
    nothing took it before; :meth:`state_dict_anchor` / :meth:`load_anchor` carry it through a
    checkpoint.
    """

    out_keys = ["loss_anchor", "anchor_weight", "anchor_kl"]

    def __init__(self, actor: nn.Module, *, weight: float = 1.0, schedule: str = "constant", decay_frames: int = 0):
        super().__init__()
        if schedule not in ANCHOR_SCHEDULES:
            raise ValueError(f"algo.anchor.schedule={schedule!r}; allowed: {list(ANCHOR_SCHEDULES)}")
        if not 0 <= weight < float("inf"):
            raise ValueError(f"algo.anchor.weight={weight!r} is not allowed; allowed: a finite number >= 0")
        if schedule == "linear" and not int(decay_frames) > 0:
            raise ValueError(f"algo.anchor.schedule=linear needs algo.anchor.decay_frames > 0, got {decay_frames!r}")
        self.actor = actor
        self.weight, self.schedule, self.decay_frames = float(weight), schedule, int(decay_frames)
        self.frames = 0
        # kept out of the module tree: the optimiser must never see the frozen copy's parameters
        self.__dict__["reference"] = None

    def snapshot(self) -> None:
        """Freeze a copy of the actor as it is now: the policy the anchor pulls toward."""
        reference = copy.deepcopy(self.actor)
        for p in reference.parameters():
            p.requires_grad_(False)
        self.__dict__["reference"] = reference

    def state_dict_anchor(self) -> dict | None:
        reference = self.__dict__["reference"]
        return None if reference is None else reference.state_dict()

    def load_anchor(self, state: dict) -> None:
        self.snapshot()
        self.__dict__["reference"].load_state_dict(state)

    @staticmethod
    def _base(dist):
        return getattr(dist, "base_dist", dist)

    def kl(self, tensordict: TensorDictBase) -> torch.Tensor:
        """KL(pi_theta(.|s) || pi_0(.|s)) per state of ``tensordict``."""
        if self.__dict__["reference"] is None:
            self.snapshot()
        inputs = tensordict.select(*self.actor.in_keys)
        dist = self.actor.get_dist(inputs.clone(False))
        with torch.no_grad():
            ref = self.__dict__["reference"].get_dist(inputs.clone(False))
        return kl_divergence(self._base(dist), self._base(ref))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        value = self.kl(tensordict).mean()
        weight = self.current_weight()
        return TensorDict(
            {"loss_anchor": weight * value, "anchor_weight": torch.tensor(weight), "anchor_kl": value.detach()},
            batch_size=[],
        )


def make_anchor_loss(algo: Any, actor: nn.Module, critic: nn.Module, keys: dict | None = None) -> AnchorLoss:
    """The ``anchor`` term of ``algo.terms`` from ``algo.anchor`` (``keys``: its ``set_keys``)."""
    anchor = cfg_value(algo, "anchor", {})
    term = AnchorLoss(actor, **ScheduledWeight.settings(anchor))
    return apply_keys(term, keys)


register_loss_term("anchor", make_anchor_loss)
