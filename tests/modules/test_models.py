"""Actor and critics of §3.4.1."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from psvrl.config import ModelConfig
from psvrl.envs.qt_factory import make_qt_env
from psvrl.modules import make_action_value_critic, make_actor, make_state_value_critic
from psvrl.tasks.qt_servo import actor_kwargs
from psvrl.tasks.qt_servo_schema import QTTaskConfig


@pytest.fixture(scope="module")
def env():
    # the 8-input layout (eq 3.12 + v) the network shapes below are written for
    return make_qt_env(QTTaskConfig(observation="voltages", critic_observation="actor"), num_envs=8, seed=0)


def test_thesis_actor_shape(env) -> None:
    actor = make_actor(ModelConfig(), 8, env.action_spec_unbatched)
    linears = [m for m in actor.modules() if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(8, 200), (200, 200), (200, 4)]  # eq 3.13
    assert sum(isinstance(m, nn.Sigmoid) for m in actor.modules()) == 2


@pytest.mark.parametrize("distribution", ["tanh_normal", "normal"])
def test_actor_samples_and_deterministic_mode(env, distribution: str) -> None:
    actor = make_actor(ModelConfig(distribution=distribution, init_std=0.2), 8, env.action_spec_unbatched)
    td = env.reset()
    with set_exploration_type(ExplorationType.RANDOM):
        a1 = actor(td.clone())["action"]
        a2 = actor(td.clone())["action"]
    assert a1.shape == (8, 2) and not torch.equal(a1, a2)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        d1 = actor(td.clone())["action"]
        d2 = actor(td.clone())["action"]
    torch.testing.assert_close(d1, d2)
    # initial std is init_std in units of the action bound (0.5 V)
    out = actor(td.clone())
    torch.testing.assert_close(
        out["scale"], torch.full((8, 2), 0.2 * (0.5 if distribution == "normal" else 1.0)), atol=2e-3, rtol=0
    )
    if distribution == "tanh_normal":
        assert (a1.abs() <= 0.5).all()


def test_critics_shapes(env) -> None:
    td = env.reset()
    v = make_state_value_critic(ModelConfig(), 8)
    q = make_action_value_critic(ModelConfig(), 8, 2)
    td["action"] = torch.zeros(8, 2)
    assert v(td)["state_value"].shape == (8, 1)
    assert q(td)["state_action_value"].shape == (8, 1)
    first = next(m for m in q.modules() if isinstance(m, nn.Linear))
    assert first.in_features == 10  # eq 3.16: actor input plus both actions
    td2 = td.clone()
    td2["action"] = torch.ones(8, 2)
    assert not torch.allclose(q(td2)["state_action_value"], q(td)["state_action_value"])


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("actor_activation", "swish", "activation 'swish'"),
        ("actor_hidden", [], "actor_hidden"),
        ("distribution", "beta", "distribution"),
    ],
)
def test_bad_model_config(env, field: str, value, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_actor(ModelConfig(**{field: value}), 8, env.action_spec_unbatched)


@pytest.mark.parametrize("distribution", ["tanh_normal", "normal"])
def test_target_head_moves_toward_its_target(env, distribution: str) -> None:
    actuator = env.observation_spec_unbatched["plant", "v"]
    actor = make_actor(
        ModelConfig(head="target", distribution=distribution),
        8,
        env.action_spec_unbatched,
        actuator_key=("plant", "v"),
        actuator_spec=actuator,
    )
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        low = td.clone()
        low["plant", "v"] = torch.zeros(8, 2)  # far below any target: move up at the bound
        high = td.clone()
        high["plant", "v"] = torch.full((8, 2), 6.0)  # far above: move down at the bound
        up, down = actor(low)["action"], actor(high)["action"]
    assert (up > 0.45).all() and (down < -0.45).all()
    # the target is the same for both (it depends on the observation only), and lies in the pump range
    head = next(m for m in actor.modules() if type(m).__name__ == "_TargetHead")
    raw, _ = head.body(td["observation"])
    target = head.v_low + head.v_span * torch.sigmoid(raw)
    assert ((target >= 0) & (target <= 6)).all()


def test_target_head_needs_the_pump_range(env) -> None:
    with pytest.raises(ValueError, match="pump range"):
        make_actor(ModelConfig(head="target"), 8, env.action_spec_unbatched)


@pytest.mark.parametrize("head", ["residual_pi", "scheduled_pi"])
@pytest.mark.parametrize("distribution", ["tanh_normal", "normal"])
def test_pi_heads_start_as_the_pi(distribution: str, head: str) -> None:
    """Untrained, ``head=residual_pi|scheduled_pi`` acts exactly as the velocity-form PI."""
    from psvrl.controllers.pi import attach_pi
    from psvrl.tasks.qt_servo import loop_gains, pi_gains_for

    task = QTTaskConfig(observation="voltages_integral", episode_steps=200)
    env = make_qt_env(task, num_envs=4, seed=11)
    gains = pi_gains_for(env)
    env, pi = attach_pi(env, gains)
    actor = make_actor(
        ModelConfig(head=head, distribution=distribution, init_std=0.1),
        env.observation_spec["observation"].shape[-1],
        env.action_spec_unbatched,
        loop_gains=loop_gains(gains),
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        rollout = env.rollout(200, pi, break_when_any_done=False)  # the PI drives the plant
        replay = actor(rollout.exclude("action", "loc", "scale", "sample_log_prob").clone())
    moving = rollout["action"].abs() < 0.499  # away from the bound the atanh round trip is exact
    assert moving.float().mean() > 0.9
    torch.testing.assert_close(replay["action"][moving], rollout["action"][moving], atol=2e-5, rtol=1e-4)
    # the PI really moves the pumps in this episode, so the comparison is not of zeros
    assert rollout["action"].abs().max() > 0.05


def test_residual_pi_head_is_trainable() -> None:
    task = QTTaskConfig(observation="voltages_integral", episode_steps=50)
    env = make_qt_env(task, num_envs=4, seed=1)
    actor = make_actor(
        ModelConfig(head="residual_pi"),
        env.observation_spec["observation"].shape[-1],
        env.action_spec_unbatched,
        **actor_kwargs(env),
    )
    td = env.rollout(20, actor, break_when_any_done=False)
    dist = actor.get_dist(td)
    dist.log_prob(td["action"]).sum().backward()
    last = [m for m in actor.modules() if isinstance(m, nn.Linear)][-1]
    assert last.weight.grad is not None and last.weight.grad[:2].abs().sum() > 0


def test_scheduled_pi_head_has_no_move_at_zero_error_whatever_its_weights() -> None:
    """The structural guarantee of ``scheduled_pi``: trained or not, a steady zero error means no move."""
    task = QTTaskConfig(observation="voltages_integral", episode_steps=50)
    env = make_qt_env(task, num_envs=6, seed=2)
    obs_dim = env.observation_spec["observation"].shape[-1]
    actor = make_actor(ModelConfig(head="scheduled_pi"), obs_dim, env.action_spec_unbatched, **actor_kwargs(env))
    torch.manual_seed(0)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(torch.randn_like(p))  # far from the PI
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td["setpoint", "error"] = torch.zeros(6, 2)
        td["setpoint", "error_previous"] = torch.zeros(6, 2)
        assert actor(td.clone())["action"].abs().max() < 1e-6
        td["setpoint", "error"] = torch.full((6, 2), 0.5)
        td["setpoint", "error_previous"] = torch.full((6, 2), 0.5)
        assert actor(td.clone())["action"].abs().max() > 1e-3  # but it does act on an error


def test_pi_heads_need_the_tasks_loops(env) -> None:
    for head in ("residual_pi", "scheduled_pi"):
        with pytest.raises(ValueError, match=f"model.head='{head}' needs the task's PI loops"):
            make_actor(ModelConfig(head=head), 8, env.action_spec_unbatched)


def test_loop_gains_refuse_inconsistent_loops() -> None:
    from psvrl.modules.models import LoopGains

    with pytest.raises(ValueError, match="same non-zero length"):
        LoopGains(kp=(1.0, 2.0), ti=(10.0,), actuator_of_loop=(0, 1))
    with pytest.raises(ValueError, match=r"ti=\(10.0, -1.0\)"):
        LoopGains(kp=(1.0, 2.0), ti=(10.0, -1.0), actuator_of_loop=(0, 1))
    with pytest.raises(ValueError, match="distinct actuator indices"):
        LoopGains(kp=(1.0, 2.0), ti=(10.0, 20.0), actuator_of_loop=(0, 0))
    with pytest.raises(ValueError, match="it has 1: 0..0"):
        LoopGains(kp=(1.0,), ti=(10.0,), actuator_of_loop=(1,)).pairing(1)
    pairing = LoopGains(kp=(1.0, 2.0), ti=(10.0, 20.0), actuator_of_loop=(1, 0)).pairing(2)
    assert pairing.tolist() == [[0.0, 1.0], [1.0, 0.0]]


def test_a_residual_pi_checkpoint_of_the_crossed_flag_loads(env) -> None:
    """Checkpoints written before LoopGains hold the pairing as a ``crossed`` flag."""
    kwargs = actor_kwargs(env)
    actor = make_actor(ModelConfig(head="residual_pi"), 8, env.action_spec_unbatched, **kwargs)
    state = actor.state_dict()
    key = next(k for k in state if k.endswith("pairing"))
    legacy = {k: v for k, v in state.items() if k != key}
    legacy[key.replace("pairing", "crossed")] = torch.tensor([False])
    actor.load_state_dict(legacy)
    assert torch.equal(dict(actor.state_dict())[key], torch.eye(2))  # uncrossed: loop i on pump i


@pytest.mark.parametrize("head", ["residual_pi", "scheduled_pi"])
def test_pi_heads_start_as_the_cstr_pi(head: str) -> None:
    """The PI heads are the task's: on the CSTR's one loop the untrained actor is its SIMC PI."""
    from psvrl.tasks import get_task

    spec = get_task("cstr_servo")
    task = spec.schema(episode_steps=120)
    env = spec.make_env(task, num_envs=4, seed=3)
    env, pi, _ = spec.baseline("pi")(task, env, None)
    actor = make_actor(
        ModelConfig(head=head, init_std=0.1),
        env.observation_spec["observation"].shape[-1],
        env.action_spec_unbatched,
        **spec.actor_kwargs(env),
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        rollout = env.rollout(120, pi, break_when_any_done=False)
        replay = actor(rollout.exclude("action", "loc", "scale", "sample_log_prob").clone())
    bound = env.action_spec_unbatched.space.high
    moving = rollout["action"].abs() < 0.999 * bound
    assert moving.float().mean() > 0.5 and rollout["action"].abs().max() > 0.05
    torch.testing.assert_close(replay["action"][moving], rollout["action"][moving], atol=2e-5, rtol=1e-4)


@pytest.mark.parametrize("distribution", ["tanh_normal", "normal"])
@pytest.mark.parametrize("head", ["move", "scheduled_pi"])
def test_the_deterministic_module_is_the_actors_deterministic_action_bit_for_bit(distribution: str, head: str):
    """``deterministic_module`` (what validations step) gives the ProbabilisticActor's
    DETERMINISTIC action exactly, after the weights move too (it shares the actor's networks)."""
    from psvrl.modules import deterministic_module

    env = make_qt_env(QTTaskConfig(), num_envs=64, seed=1)
    model = ModelConfig(distribution=distribution, head=head, init_std=0.2)
    actor = make_actor(
        model, env.observation_spec["observation"].shape[-1], env.action_spec_unbatched, **actor_kwargs(env)
    )
    fast = deterministic_module(actor)
    td = env.rollout(20, actor, break_when_any_done=False).reshape(-1)
    for _ in range(2):
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            expected = actor(td.select(*actor.in_keys).clone())["action"]
            got = fast(td.select(*actor.in_keys).clone())["action"]
        assert torch.equal(got, expected)
        with torch.no_grad():  # the weights move: the module follows
            for p in actor.parameters():
                p.add_(0.05 * torch.randn_like(p))
