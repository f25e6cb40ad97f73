"""``algo.terms=[anchor]``: the KL anchor to the policy a run starts from (psvrl.objectives.anchor)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor, TanhNormal

from psvrl.config import AlgoConfig
from psvrl.objectives.anchor import AnchorLoss, make_anchor_loss


def _actor(seed: int = 0) -> ProbabilisticActor:
    torch.manual_seed(seed)
    net = TensorDictModule(
        nn.Sequential(nn.Linear(3, 4), NormalParamExtractor()), in_keys=["observation"], out_keys=["loc", "scale"]
    )
    return ProbabilisticActor(
        net, in_keys=["loc", "scale"], distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=True,
    )  # fmt: skip


def _batch(n: int = 64) -> TensorDict:
    return TensorDict({"observation": torch.randn(n, 3, generator=torch.Generator().manual_seed(1))}, [n])


def _perturb(actor: nn.Module, size: float = 0.3) -> None:
    gen = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(size * torch.randn(p.shape, generator=gen))


def test_the_kl_is_zero_at_the_start_and_the_exact_kl_of_the_squashed_policies():
    actor = _actor()
    term = AnchorLoss(actor)
    batch = _batch()
    assert float(term(batch)["anchor_kl"]) == 0.0  # the first forward takes the snapshot
    _perturb(actor)
    kl = term.kl(batch[:4])
    # Monte-Carlo KL of the squashed (TanhNormal) distributions themselves: E_p[log p(a) - log q(a)]
    p = actor.get_dist(batch[:4].select("observation"))
    q = term.reference.get_dist(batch[:4].select("observation"))
    torch.manual_seed(3)
    with torch.no_grad():
        a = p.sample((20000,)).clamp(-1 + 1e-6, 1 - 1e-6)
        mc = (p.log_prob(a) - q.log_prob(a)).mean(0)
    assert torch.allclose(kl.detach(), mc, rtol=0.05, atol=2e-3), (kl, mc)  # the KL is invariant under tanh
    assert (kl > 0).all()


def test_the_anchor_pulls_the_actor_back_to_its_start():
    actor = _actor()
    term = AnchorLoss(actor)
    batch = _batch()
    term.snapshot()
    _perturb(actor)
    start = float(term(batch)["anchor_kl"])
    opt = torch.optim.Adam(actor.parameters(), lr=1e-2)
    for _ in range(200):
        loss = term(batch)["loss_anchor"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(term(batch)["anchor_kl"]) < 0.01 * start
    assert not any(p.requires_grad for p in term.reference.parameters())
    assert all(id(p) not in {id(q) for q in term.parameters()} for p in term.reference.parameters())


def test_the_weight_decays_and_the_anchor_survives_a_checkpoint():
    algo = AlgoConfig(terms=["anchor"])
    algo.anchor.weight, algo.anchor.schedule, algo.anchor.decay_frames = 2.0, "linear", 100
    actor = _actor()
    term = make_anchor_loss(algo, actor, None)
    term.set_progress(25)
    assert term(_batch())["anchor_weight"] == pytest.approx(1.5)
    term.set_progress(200)
    assert float(term(_batch())["anchor_weight"]) == 0.0
    saved = term.state_dict_anchor()
    _perturb(actor)
    other = AnchorLoss(_actor(seed=5))
    other.load_anchor(saved)  # a resumed run: the saved starting policy, not its own actor
    batch = _batch().select("observation")
    assert torch.equal(other.reference.get_dist(batch).base_dist.mean, term.reference.get_dist(batch).base_dist.mean)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"schedule": "cosine"}, r"algo.anchor.schedule='cosine'; allowed: \['constant', 'linear'\]"),
        ({"weight": -1.0}, r"algo.anchor.weight=-1.0 is not allowed; allowed: a finite number >= 0"),
        ({"schedule": "linear"}, r"algo.anchor.schedule=linear needs algo.anchor.decay_frames > 0, got 0"),
    ],
)
def test_bad_anchor_settings_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        AnchorLoss(_actor(), **kwargs)
