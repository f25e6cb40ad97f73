"""Agent groups on a real two-agent TorchRL env: trained together, one at a time, with loss_bc.

The env is two independent integrators ``x' = x + 0.5 a`` (agents ``a`` and ``b``, each
rewarded ``-x'^2`` under its own keys, one shared ``done``), small enough to learn in a
few batches, so the tests can check that what is trained learns and what is frozen stays.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from psvrl.checkpoint import checkpoint_groups
from psvrl.config import AlgoConfig, BCTermConfig, ModelConfig
from psvrl.groups import (
    AgentGroup,
    GroupLearner,
    compose_policy,
    rekey_actor,
    rekey_critic,
    trained_group_names,
)
from psvrl.modules import make_actor, make_state_value_critic

AGENTS = ("a", "b")
STEPS = 8


class TwoIntegrators(EnvBase):
    """Two agents, each steering its own integrator to 0 (observation ``[x, 1]``, action in [-1, 1])."""

    def __init__(self, num_envs: int = 4, seed: int = 0) -> None:
        super().__init__(batch_size=torch.Size([num_envs]))
        n = (num_envs,)
        self.observation_spec = Composite(
            {g: Composite(observation=Unbounded((*n, 2)), shape=n) for g in AGENTS}, shape=n
        )
        self.action_spec = Composite(
            {g: Composite(action=Bounded(-1.0, 1.0, (*n, 1)), shape=n) for g in AGENTS}, shape=n
        )
        self.reward_spec = Composite({g: Composite(reward=Unbounded((*n, 1)), shape=n) for g in AGENTS}, shape=n)
        self.x = torch.zeros(num_envs, 2)
        self.episode_steps = STEPS  # what an evaluation rolls out (psvrl.rollouts)
        self._set_seed(seed)

    def _set_seed(self, seed: int | None) -> None:
        self.rng = torch.Generator().manual_seed(int(seed or 0))

    def _obs(self) -> TensorDict:
        ones = torch.ones(self.batch_size[0], 1)
        return TensorDict(
            {g: {"observation": torch.cat([self.x[:, i : i + 1], ones], -1)} for i, g in enumerate(AGENTS)},
            batch_size=self.batch_size,
        )

    def _reset(self, tensordict=None) -> TensorDict:
        mask = torch.ones(self.batch_size, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(self.batch_size)
        fresh = 2.0 * torch.rand(self.batch_size[0], 2, generator=self.rng) - 1.0
        self.x = torch.where(mask.unsqueeze(-1), fresh, self.x)
        out = self._obs()
        out.set("done", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        out.set("terminated", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        return out

    def _step(self, tensordict) -> TensorDict:
        moves = torch.cat([tensordict[g, "action"] for g in AGENTS], -1)
        self.x = self.x + 0.5 * moves
        out = self._obs()
        for i, g in enumerate(AGENTS):
            out.set((g, "reward"), -(self.x[:, i : i + 1] ** 2))
        out.set("done", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        out.set("terminated", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        return out


def make_env(num_envs: int = 4, seed: int = 0) -> TransformedEnv:
    rewards = [(g, "reward") for g in AGENTS]
    sums = [(g, "episode_reward") for g in AGENTS]
    return TransformedEnv(TwoIntegrators(num_envs, seed), StepCounter(STEPS)).append_transform(
        RewardSum(in_keys=rewards, out_keys=sums)
    )


def group(name: str, **kwargs) -> AgentGroup:
    return AgentGroup(
        name,
        **kwargs,
        observation_key=(name, "observation"),
        action_key=(name, "action"),
        reward_key=(name, "reward"),
        episode_reward_key=(name, "episode_reward"),
    )


MODEL = ModelConfig(actor_hidden=[16], critic_hidden=[16], actor_activation="tanh", init_std=0.3)
ALGO = AlgoConfig(optimizer="adam", lr=3e-2, entropy_coeff=0.0, reward_scale=1.0, gamma=0.9)


def learners(algo: AlgoConfig, train: list[str], groups: list[AgentGroup] | None = None) -> dict[str, GroupLearner]:
    env = make_env(1)
    groups = groups or [group(g) for g in AGENTS]
    names = trained_group_names(groups, train)
    out = {}
    for g in groups:
        if g.controller is not None:
            continue
        actor = rekey_actor(make_actor(MODEL, 2, env.full_action_spec_unbatched[g.action_key]), g)
        critic = rekey_critic(make_state_value_critic(MODEL, 2, in_key=g.critic_in_key), g)
        out[g.name] = GroupLearner.create(algo, g, actor, critic, 2, trains=g.name in names)
    return out


def train(learners: dict[str, GroupLearner], batches: int, extra=()) -> list[dict[str, float]]:
    """Collect and learn group by group, as the experiment does; per batch each group's mean reward and losses."""
    policy = compose_policy([*extra, *(lr.actor for lr in learners.values())])
    collector = Collector(
        make_env, policy, frames_per_batch=256, total_frames=256 * batches, trust_policy=True,
        auto_register_policy_transforms=False,
    )  # fmt: skip
    log = []
    for batch in collector:
        row = {g: float(batch["next", g, "reward"].mean()) for g in AGENTS}
        for name, learner in learners.items():
            if learner.trains:
                losses, _ = learner.optimise(
                    batch, policy_version=0, frames=0, lr=None, minibatches=1, max_norm=1.0, critic_only=False
                )
                row.update({f"{name}/{k}": float(v) for k, v in losses.items()})
        collector.update_policy_weights_()
        log.append(row)
    collector.shutdown()
    return log


def test_two_group_env_is_a_real_torchrl_env() -> None:
    check_env_specs(make_env(4))
    check_env_specs(make_env(1))


def test_nested_group_keys() -> None:
    g = group("a")
    assert g.namespace == ("a",) and g.key("advantage") == ("a", "advantage")
    keys = g.loss_keys()
    assert keys["reward"] == ("a", "reward") and keys["value"] == ("a", "state_value") and keys["done"] == "done"
    assert AgentGroup().key("advantage") == "advantage" and AgentGroup().namespace == ()


def test_train_groups_is_checked() -> None:
    groups = [group("a"), group("b"), AgentGroup("pi", action_key=("pi", "action"), controller=lambda env: None)]
    assert trained_group_names(groups, []) == ["a", "b"]
    assert trained_group_names(groups, ["b"]) == ["b"]
    with pytest.raises(ValueError, match="'c'.*agent groups"):
        trained_group_names(groups, ["c"])
    with pytest.raises(ValueError, match="'pi'.*controller"):
        trained_group_names(groups, ["pi"])
    with pytest.raises(ValueError, match="unique"):
        trained_group_names([group("a"), group("a")], [])


def _params(learner: GroupLearner) -> list[torch.Tensor]:
    return [p.detach().clone() for p in learner.actor.parameters()]


def test_one_group_trains_while_the_other_is_frozen() -> None:
    torch.manual_seed(0)
    team = learners(ALGO, train=["a"])
    assert team["a"].trains and not team["b"].trains
    before = {name: _params(lr) for name, lr in team.items()}
    log = train(team, batches=12)
    assert all(torch.equal(x, y) for x, y in zip(before["b"], _params(team["b"])))  # frozen: untouched
    assert any(not torch.equal(x, y) for x, y in zip(before["a"], _params(team["a"])))
    first, last = log[0], log[-1]
    assert last["a"] > 0.3 * first["a"], log  # a learnt to hold its x near 0 (rewards are <= 0)
    assert "b/loss_objective" not in last and "a/loss_critic" in last
    # the checkpoint entries: each group's own, the frozen one without an optimiser
    state = {"groups": {name: lr.state() for name, lr in team.items()}}
    assert "optimizer" in state["groups"]["a"] and "optimizer" not in state["groups"]["b"]
    # group a's entry loads alone into a fresh a
    fresh = learners(ALGO, train=["a"])["a"]
    fresh.actor.load_state_dict(checkpoint_groups(state)["a"]["actor"])
    assert all(torch.equal(x, y) for x, y in zip(_params(team["a"]), _params(fresh)))


def test_groups_train_together_and_loss_bc_pulls_toward_the_expert() -> None:
    torch.manual_seed(1)
    # the expert of group a, a module on its own keys: a = -x (clamped), written at ("a", "expert", "action")
    expert = TensorDictModule(
        lambda obs: (-obs[..., :1]).clamp(-0.99, 0.99),
        in_keys=[("a", "observation")],
        out_keys=[("a", "expert", "action")],
    )
    algo = AlgoConfig(**{**vars(ALGO), "terms": ["bc"], "bc": BCTermConfig(weight=1.0)})
    # b has no expert: its own terms leave bc out
    team = learners(algo, train=[], groups=[group("a"), group("b", terms=())])
    assert team["a"].trains and team["b"].trains
    log = train(team, batches=10, extra=[expert])
    assert {"a/loss_bc", "a/bc_weight"} <= set(log[0]) and "b/loss_bc" not in log[0]
    assert log[-1]["a/loss_bc"] < log[0]["a/loss_bc"], [r["a/loss_bc"] for r in log]
    assert log[0]["a/bc_weight"] == 1.0
    assert log[-1]["a"] > 0.3 * log[0]["a"] and log[-1]["b"] > 0.3 * log[0]["b"], log
    # a group given bc without an expert in the batch: a clear error naming the key
    with pytest.raises(KeyError, match=r"no expert action at \('b', 'expert', 'action'\)"):
        train(learners(algo, train=["b"]), batches=1)


def test_a_group_replaced_by_a_controller_acts_and_the_other_learns() -> None:
    """Group b is held by a proportional controller on its own keys (as the PSV's interface by
    its PI); only a has an actor, critic and optimiser."""
    torch.manual_seed(2)

    def proportional(env):
        return TensorDictModule(
            lambda obs: (-2.0 * obs[..., :1]).clamp(-1, 1), [("b", "observation")], [("b", "action")]
        )

    groups = [group("a"), group("b", controller=proportional)]
    assert trained_group_names(groups, []) == ["a"]
    team = learners(ALGO, train=[], groups=groups)
    assert list(team) == ["a"]
    log = train(team, batches=10, extra=[proportional(None)])
    assert max(r["b"] for r in log[1:]) > -0.05  # the controller drives b's x to 0 at once
    assert log[-1]["a"] > 0.3 * log[0]["a"], log


# ---------------------------------------------------------------------- through the experiment
@dataclasses.dataclass
class ToyGroupsConfig:
    """The schema of the two-agent test task (registered for the test only)."""

    name: str = "toy_groups"
    setpoints: str = "random"
    eval_setpoints: str = "random"
    observation: str = "x"
    dt: float = 1.0
    episode_steps: int = STEPS


def _toy_env(task, *, num_envs: int = 0, seed: int = 0, setpoints=None, device="cpu") -> TransformedEnv:
    return make_env(max(1, num_envs), seed)  # the toy env is always batched


def _toy_metrics(rollout) -> dict:
    returns = sum(rollout["next", g, "reward"].sum(dim=(-2, -1)) for g in AGENTS)
    return {"episode_return": float(returns.mean())}


def test_the_experiment_trains_one_group_of_two_and_evaluates_both(monkeypatch, tmp_path) -> None:
    """``psvrl.experiment.Experiment`` on a task with two agent groups: only the group
    ``algo.train_groups`` names learns, the checkpoint holds both, and the final evaluation
    acts with both groups' stored actors (``psvrl.policies.policy_from_checkpoint``)."""
    from omegaconf import OmegaConf

    from psvrl.checkpoint import load_checkpoint
    from psvrl.experiment import Experiment
    from psvrl.policies import policy_from_checkpoint
    from psvrl.tasks import TASKS, TaskSpec

    spec = TaskSpec(
        name="toy_groups", schema=ToyGroupsConfig, make_env=_toy_env, metrics=_toy_metrics, format_table=str,
        groups=lambda env: (group("a"), group("b")), base_env_type=TwoIntegrators,
    )  # fmt: skip
    monkeypatch.setitem(TASKS._entries, "toy_groups", spec)
    cfg = {
        "seed": 0, "device": "cpu", "num_threads": 1, "eval_every": 2, "progress": False, "out": "",
        "init_policy": "", "resume": "", "task": dataclasses.asdict(ToyGroupsConfig()),
        "checkpoint": {"every": 0, "keep": 1}, "logger": "none", "recording": {"every": 0},
        "model": dataclasses.asdict(MODEL),
        "algo": {**dataclasses.asdict(ALGO), "train_groups": ["a"], "critic_warmup_batches": 0},
        "collector": {"kind": "single", "num_workers": 1, "envs_per_worker": 8, "frames_per_batch": 256,
                      "total_frames": 256 * 12},
    }  # fmt: skip
    experiment = Experiment(OmegaConf.create(cfg), tmp_path / "run", callbacks=[])
    start = {g: {k: v.clone() for k, v in experiment.learners[g].actor.state_dict().items()} for g in AGENTS}
    result = experiment.run()
    last = load_checkpoint(tmp_path / "run" / "last.pt")
    assert sorted(last["groups"]) == ["a", "b"]
    assert all(torch.equal(v, start["b"][k]) for k, v in last["groups"]["b"]["actor"].items())  # frozen
    assert any(not torch.equal(v, start["a"][k]) for k, v in last["groups"]["a"]["actor"].items())  # learnt
    policy = policy_from_checkpoint(load_checkpoint(tmp_path / "run" / "best.pt"), _toy_env({}, num_envs=4))
    td = policy(_toy_env({}, num_envs=4).reset())
    assert td["a", "action"].shape == td["b", "action"].shape == (4, 1)
    assert "heldout_random_16" in result and math.isfinite(result["episode_return"])
