"""psvrl.envs.transforms: the QT task's tracking terms, and the generic rate and controller transforms."""

from __future__ import annotations

import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from psvrl.envs.qt_factory import OBSERVATIONS, make_qt_env
from psvrl.tasks.qt_servo_schema import QTTaskConfig

TASK = QTTaskConfig(observation="voltages_integral", episode_steps=50)


def test_every_observation_layout_passes_specs() -> None:
    for name in OBSERVATIONS:
        for n in (0, 3):
            check_env_specs(make_qt_env(QTTaskConfig(observation=name, episode_steps=20), num_envs=n, seed=1))


def test_error_integral_accumulates_and_clamps() -> None:
    env = make_qt_env(TASK, num_envs=2, seed=0)
    rollout = env.rollout(40, break_when_any_done=False)  # zero moves: the error persists
    error = rollout["next", "setpoint", "error"]
    integral = rollout["next", "setpoint", "error_integral"]
    expected = (error * 5.0 / 100.0).cumsum(1)
    unclamped = expected.abs() < 5.0
    torch.testing.assert_close(integral[unclamped], expected[unclamped], rtol=1e-4, atol=1e-4)
    assert (integral.abs() <= 5.0 + 1e-6).all()


def test_error_integral_partial_reset() -> None:
    env = make_qt_env(TASK, num_envs=2, seed=0)
    td = env.reset()
    for _ in range(5):
        td = step_mdp(env.step(env.rand_action(td)))
    before = td["setpoint", "error_integral"].clone()
    assert (before.abs() > 0).all()
    td["_reset"] = torch.tensor([[True], [False]])
    after = env.reset(td)
    torch.testing.assert_close(after["setpoint", "error_integral"][0], torch.zeros(2))
    torch.testing.assert_close(after["setpoint", "error_integral"][1], before[1])


def test_tracking_error_is_setpoint_minus_measured_level() -> None:
    env = make_qt_env(QTTaskConfig(observation="voltages_error", noise_std=0.2), num_envs=3, seed=2)
    rollout = env.rollout(5)
    expected = rollout["next", "setpoint", "h"] - rollout["next", "measurement", "h"][..., :2]
    torch.testing.assert_close(rollout["next", "setpoint", "error"], expected)


def test_schedule_preview_reads_the_coming_setpoints() -> None:
    from psvrl.envs.qt_factory import PREVIEW_STEPS

    task = QTTaskConfig(observation="voltages_integral", episode_steps=400, critic_observation="preview")
    for n in (0, 3):
        env = make_qt_env(task, num_envs=n, seed=3)
        check_env_specs(env)
    env = make_qt_env(task, num_envs=3, seed=3)
    rollout = env.rollout(300, break_when_any_done=False)
    schedule = env.base_env.schedule  # [3, 400, 2], cm
    preview = rollout["next", "critic", "preview"]  # [3, 300, 11]
    steps = torch.arange(1, 301)  # index of the coming step after each transition
    for j, k in enumerate(PREVIEW_STEPS):
        idx = (steps + k).clamp_max(399)
        expected = (schedule[:, idx] - 10.0) / 5.0
        torch.testing.assert_close(preview[..., 2 * j : 2 * j + 2], expected)
    torch.testing.assert_close(preview[..., -1], (1.0 - steps / 400.0).expand(3, 300))
    # the critic's input is the actor's observation followed by the preview
    flat = rollout["next", "critic_observation"]
    torch.testing.assert_close(flat[..., : rollout["next", "observation"].shape[-1]], rollout["next", "observation"])
    # a schedule change inside the preview window shows before the setpoint moves
    change = (schedule[:, 1:] != schedule[:, :-1]).any(-1)
    assert change.any(), "the random schedules of this seed should change within 400 steps"


def test_schedule_preview_follows_partial_resets() -> None:
    task = QTTaskConfig(observation="voltages", episode_steps=100, critic_observation="preview")
    env = make_qt_env(task, num_envs=2, seed=5)
    td = env.reset()
    for _ in range(10):
        td = step_mdp(env.step(env.rand_action(td)))
    kept = td["critic", "preview"][1].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    after = env.reset(td)
    torch.testing.assert_close(after["critic", "preview"][1], kept)
    fresh = env.base_env.schedule[0]
    torch.testing.assert_close(after["critic", "preview"][0, :2], (fresh[6] - 10.0) / 5.0)
    assert float(after["critic", "preview"][0, -1]) == 1.0


def test_unknown_critic_observation_is_rejected() -> None:
    import pytest

    with pytest.raises(ValueError, match="task.critic_observation='oracle'.*allowed"):
        make_qt_env(QTTaskConfig(critic_observation="oracle"), num_envs=1)


def test_squared_reward_is_eq_3_18_with_the_error_squared() -> None:
    from psvrl.envs.qt_factory import QT_REWARD_KEYS, SquaredErrorReward

    thesis = make_qt_env(QTTaskConfig(episode_steps=60), num_envs=3, seed=2)
    torch.manual_seed(0)
    actions = 0.8 * torch.rand(60, 3, 2) - 0.4
    reference = _rollout_with(thesis, actions)
    # with the power 1 the transform reproduces the plant env's own eq 3.18 reward
    same = make_qt_env(QTTaskConfig(episode_steps=60), num_envs=3, seed=2)
    same = same.append_transform(SquaredErrorReward(0.25, 0.5, power=1.0, **QT_REWARD_KEYS))
    torch.testing.assert_close(_rollout_with(same, actions)["next", "reward"], reference["next", "reward"])
    squared = make_qt_env(QTTaskConfig(episode_steps=60, reward="squared"), num_envs=3, seed=2)
    got = _rollout_with(squared, actions)
    error = got["setpoint", "h"] - got["next", "plant", "h"][..., :2]
    expected = -((error**2).sum(-1, keepdim=True) + 0.25 * got["action"].clamp(-0.5, 0.5).abs().sum(-1, keepdim=True))
    torch.testing.assert_close(got["next", "reward"], expected)
    torch.testing.assert_close(got["next", "episode_reward"][:, -1], expected.sum(1))
    assert not torch.allclose(got["next", "reward"], reference["next", "reward"])


def _rollout_with(env, actions: torch.Tensor):
    from tests.envs.test_qt_env import _drive

    return _drive(env, list(actions))[0]


def test_unknown_reward_is_rejected() -> None:
    import pytest

    with pytest.raises(ValueError, match="task.reward='mse'.*allowed"):
        make_qt_env(QTTaskConfig(reward="mse"), num_envs=1)


def test_previous_error_lags_the_error_by_one_step_and_survives_partial_resets() -> None:
    env = make_qt_env(TASK, num_envs=2, seed=4)
    rollout = env.rollout(30, break_when_any_done=False)
    torch.testing.assert_close(rollout["next", "setpoint", "error_previous"], rollout["setpoint", "error"])
    torch.testing.assert_close(rollout["setpoint", "error_previous"][:, 0], rollout["setpoint", "error"][:, 0])
    td = step_mdp(rollout[:, -1])
    kept = td["setpoint", "error_previous"][1].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    after = env.reset(td)
    torch.testing.assert_close(after["setpoint", "error_previous"][1], kept)
    torch.testing.assert_close(after["setpoint", "error_previous"][0], after["setpoint", "error"][0])


# --------------------------------------------------------------------------- generic transforms
# A toy stateless env at its own rate: x <- x + u + w with a disturbance w drawn from the env's
# generator, observed as x, "doubled" = 2 x (observe-only), the step's "inflow" u + w.
import pytest
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, TransformedEnv

from psvrl.envs.transforms import (
    Aggregate,
    ControllerInLoop,
    IncrementalAction,
    InnerStepper,
    MultiRateHold,
    StepChange,
)


class _Toy(EnvBase):
    batch_locked = True

    def __init__(self, batch_size=()) -> None:
        super().__init__(batch_size=torch.Size(batch_size))
        scalar = lambda: Unbounded(shape=(*self.batch_size, 1))
        self.observation_spec = Composite(x=scalar(), doubled=scalar(), inflow=scalar(), shape=self.batch_size)
        self.action_spec = Composite(
            command=Composite(u=Bounded(-1.0, 1.0, shape=(*self.batch_size, 1)), shape=self.batch_size),
            shape=self.batch_size,
        )
        self.reward_spec = scalar()
        self.done_spec = Composite(
            done=Categorical(2, shape=(*self.batch_size, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(*self.batch_size, 1), dtype=torch.bool),
            shape=self.batch_size,
        )
        self.gen = torch.Generator().manual_seed(0)
        self.observed = 0  # how often observe ran

    def _noise(self):
        return 0.1 * torch.rand(*self.batch_size, 1, generator=self.gen)

    def advance(self, values: dict) -> dict:
        inflow = values["command", "u"] + self._noise()
        values["x"] = values["x"] + inflow
        values["inflow"] = inflow
        return values

    def sync(self, values: dict) -> dict:
        return values  # advance keeps nothing private

    def observe(self, values: dict) -> dict:
        self.observed += 1
        values["doubled"] = 2 * values["x"]
        values["reward"] = -values["x"].abs()
        values["done"] = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        values["terminated"] = values["done"].clone()
        return values

    def _step(self, td):
        values = self.observe(self.advance({"x": td["x"], ("command", "u"): td["command", "u"]}))
        del values["command", "u"]
        return TensorDict({k: v for k, v in values.items() if not isinstance(k, tuple)}, batch_size=self.batch_size)

    def _reset(self, td, **kwargs):
        x = torch.zeros(*self.batch_size, 1)
        zero = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            {"x": x, "doubled": 2 * x, "inflow": torch.zeros_like(x), "done": zero, "terminated": zero.clone()},
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed):
        self.gen.manual_seed(int(seed or 0))


class _ToyPlain(_Toy):
    """The same env without the fast path (no InnerStepper)."""

    advance = sync = observe = None

    def _step(self, td):
        inflow = td["command", "u"] + self._noise()
        x = td["x"] + inflow
        zero = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            {"x": x, "doubled": 2 * x, "inflow": inflow, "reward": -x.abs(), "done": zero, "terminated": zero.clone()},
            batch_size=self.batch_size,
        )


AGG = {
    "inflow": "sum",
    ("block", "inflow_mean"): Aggregate("mean", "inflow"),
    ("block", "x_max"): Aggregate("max", "x", include_start=True),
    ("block", "x_min"): Aggregate("min", "x"),
    # a mapped source, as the PSV's costs: the share of inner steps with x below -5
    ("block", "x_below"): Aggregate("mean", "x", map=lambda x: (x < -5).to(x.dtype)),
}


def _held(env_cls, batch, steps=4, hook=None):
    return TransformedEnv(
        env_cls(batch),
        Compose(
            MultiRateHold(steps, AGG, step_hook=hook),
            IncrementalAction("action", ("command", "u"), "x", scale=0.5, low=-1.0, high=1.0),
        ),
    )


@pytest.mark.parametrize("batch", [(), (3,)], ids=["unbatched", "n3"])
def test_multi_rate_hold_aggregates_and_matches_the_parent_path(batch) -> None:
    fast, plain = _held(_Toy, batch), _held(_ToyPlain, batch)
    assert isinstance(fast.base_env, InnerStepper) and not isinstance(plain.base_env, InnerStepper)
    check_env_specs(fast)
    gen = torch.Generator().manual_seed(3)
    actions = [2 * torch.rand(*batch, 1, generator=gen) - 1 for _ in range(5)]
    runs = []
    for env in (fast, plain):
        env.set_seed(0)
        td, out = env.reset(), []
        for a in actions:
            td = env.step(td.set("action", a))
            out.append(td["next"].clone())
            td = step_mdp(td)
        runs.append(torch.stack(out))
    assert (runs[0] == runs[1]).all()  # the dict path is the TensorDict path, bit for bit
    assert 0 < float(runs[0]["block", "x_below"].sum()) < runs[0]["block", "x_below"].numel()  # the map acts
    # by hand: the command u = clip(x + 0.5 a) is held for 4 inner steps with their noise
    env = _ToyPlain(batch)
    env.set_seed(0)
    x = torch.zeros(*batch, 1)
    for k, a in enumerate(actions):
        u = (x + 0.5 * a.clamp(-1, 1)).clamp(-1, 1)
        xs, inflows = [], []
        for _ in range(4):
            inflow = u + env._noise()
            x = x + inflow
            xs.append(x)
            inflows.append(inflow)
        step = runs[0][k]
        torch.testing.assert_close(step["inflow"], sum(inflows[1:], inflows[0]))
        torch.testing.assert_close(step["block", "inflow_mean"], sum(inflows[1:], inflows[0]) / 4)
        start = runs[0][k - 1]["x"] if k else torch.zeros(*batch, 1)
        torch.testing.assert_close(step["block", "x_max"], torch.stack([start, *xs]).amax(0))
        torch.testing.assert_close(step["block", "x_min"], torch.stack(xs).amin(0))
        torch.testing.assert_close(step["block", "x_below"], (torch.stack(xs) < -5).float().mean(0))
        torch.testing.assert_close(step["x"], x)
        torch.testing.assert_close(step["doubled"], 2 * x)
        torch.testing.assert_close(step["reward"], -x.abs())  # "last": the last inner step's


def test_multi_rate_hold_observes_once_per_block_and_calls_the_hook_every_inner_step() -> None:
    calls = []
    env = _held(_Toy, (2,), steps=5, hook=lambda k, values: calls.append((k, type(values).__name__)))
    env.reset()
    env.base_env.observed = 0
    env.rollout(3, break_when_any_done=False, auto_reset=False, tensordict=env.reset())
    assert env.base_env.observed == 3  # the last inner step, by TorchRL's base._step: once a block
    assert [k for k, _ in calls[-5:]] == [0, 1, 2, 3, 4]
    assert all(kind == "dict" for _, kind in calls)
    td = env.reset().set("action", torch.ones(2, 1))
    x = td["x"].clone()
    out = env.step(td)
    assert torch.equal(td["x"], x) and (out["next", "x"] > x).all()  # the input is the block's start


def test_multi_rate_hold_nests_and_keeps_rows_on_partial_reset() -> None:
    # a "supervisor" block of 2 over blocks of 3 inner steps: 6 plant steps per outer step
    base = _Toy((2,))
    inner = Compose(
        MultiRateHold(3, {"inflow": "sum"}),
        IncrementalAction("action", ("command", "u"), "x", scale=0.5, low=-1.0, high=1.0),
    )
    # (TorchRL flattens the nesting into one Compose: the outer hold then steps its parent)
    env = TransformedEnv(
        TransformedEnv(base, inner, auto_unwrap=True),
        MultiRateHold(2, {"inflow": "sum", ("outer", "x_max"): Aggregate("max", "x")}),
        auto_unwrap=True,
    )
    check_env_specs(env)
    td = env.reset()
    td = step_mdp(env.step(td.set("action", torch.ones(2, 1))))
    held = torch.ones(2, 1) * 0.5  # u = clip(0 + 0.5)
    assert float(td["x"].min()) >= float(6 * held.min())  # six inner steps of u plus noise >= 0
    assert (td["inflow"] - td["x"]).abs().max() < 1e-5  # the sum of all six inflows from x = 0
    td.set("_reset", torch.tensor([[True], [False]]))
    kept = td["outer", "x_max"][1].clone()
    out = env.reset(td)
    assert float(out["x"][0]) == 0.0 and float(out["outer", "x_max"][0]) == 0.0
    assert torch.equal(out["outer", "x_max"][1], kept)


class _Hold(TensorDictModuleBase):
    """A 'controller' that commands u = -0.5 x and remembers how often it acted."""

    in_keys = ["x", ("memory", "count")]
    out_keys = [("command", "u"), ("memory", "count")]

    def forward(self, td):
        td.set(("command", "u"), -0.5 * td["x"])
        td.set(("memory", "count"), td["memory", "count"] + 1)
        return td


class _Zero(TensorDictModuleBase):
    in_keys = ["x"]
    out_keys = [("memory", "count")]

    def forward(self, td):
        td.set(("memory", "count"), torch.zeros_like(td["x"]))
        return td


class _Change(TensorDictModuleBase):
    in_keys = ["x", ("previous", "x")]
    out_keys = [("expert", "change")]

    def forward(self, td):
        td.set(("expert", "change"), td["x"] - td["previous", "x"])
        return td


@pytest.mark.parametrize("batch", [(), (2,)], ids=["unbatched", "n2"])
def test_controller_in_loop_supplies_the_action_and_carries_its_memory(batch) -> None:
    env = TransformedEnv(
        _Toy(batch),
        Compose(
            MultiRateHold(2),
            ControllerInLoop(_Hold(), memory=[("memory", "count")], init=_Zero()),
            ControllerInLoop(_Change(), when="after_step", previous=["x"]),
            StepChange(["x"], [("change", "x")]),
        ),
    )
    assert list(env.full_action_spec.keys(True, True)) == []  # the controller supplies u
    check_env_specs(env)
    rollout = env.rollout(4, break_when_any_done=False)
    assert rollout["next", "memory", "count"].flatten().tolist()[-1] == 4.0
    torch.testing.assert_close(rollout["next", "expert", "change"], rollout["next", "change", "x"])
    assert float(rollout["expert", "change"][..., 0, :].abs().max()) == 0.0  # at reset: previous = present
    assert "previous" not in rollout["next"]
