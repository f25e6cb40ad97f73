"""Actor and critics of §3.4.1, sizes and activations from config.

* Actor: eq 3.12's observation (or its Markov extension) -> two hidden layers of 200 sigmoid
  units -> eq 3.13's ``(mu, sigma)`` per action -> a Gaussian over the voltage moves
  (eqs 3.14-3.15), squashed by tanh into the action bounds by default.
* Critics: the thesis's action-value critic Q(s, a) (eq 3.16: actor input plus action, one
  hidden layer of 100) and the state-value critic V(s) of the same shape without the action.
  The A2C objective uses V(s): an advantage ``R_t - Q(s_t, a_t)`` subtracts a baseline that
  depends on the action taken, which biases the policy gradient; ``R_t - V(s_t)`` does not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, IndependentNormal, NormalParamExtractor, ProbabilisticActor, TanhNormal, ValueOperator

from psvrl.config import cfg_value

__all__ = [
    "ACTIVATIONS",
    "DeterministicActor",
    "LoopGains",
    "deterministic_module",
    "make_action_value_critic",
    "make_actor",
    "make_state_value_critic",
]

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "sigmoid": nn.Sigmoid,  # §3.4.1
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
    "elu": nn.ELU,
}


def _activation(name: str) -> type[nn.Module]:
    if name not in ACTIVATIONS:
        raise ValueError(f"activation {name!r} is not known; allowed: {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]


@dataclass(frozen=True)
class LoopGains:
    """A task's velocity-form PI, as the PI heads (``residual_pi``, ``scheduled_pi``) start from it.

    Loop ``i`` moves actuator ``actuator_of_loop[i]`` by ``kp[i] (e_i - e_i_prev) + kp[i] dt /
    ti[i] e_i`` per step, ``e`` and ``e_prev`` read at ``error_key`` and ``error_previous_key``
    (by default the tracking transforms' ``("setpoint", "error")`` and ``("setpoint",
    "error_previous")``; a PI with setpoint weighting gives an ``e_prev`` whose difference to
    ``e`` is its proportional term's change). Each task says its own loops in
    :attr:`psvrl.tasks.TaskSpec.actor_kwargs` (the quadruple tank: two loops on two pumps,
    crossed for its non-minimum-phase plant; the CSTR: one loop on the coolant; the PSV: the
    interface loop on F_m, its errors from the expert).

    Attributes:
        kp: proportional gain of each loop (actuator units per error unit; any sign).
        ti: integral time of each loop in s (> 0).
        actuator_of_loop: the actuator index each loop drives, each actuator at most once.
        error_key, error_previous_key: where the env writes ``e`` and ``e_prev`` (one entry per loop).
    """

    kp: tuple[float, ...]
    ti: tuple[float, ...]
    actuator_of_loop: tuple[int, ...]
    error_key: Any = ("setpoint", "error")
    error_previous_key: Any = ("setpoint", "error_previous")

    def __post_init__(self) -> None:
        n = len(self.kp)
        if n == 0 or len(self.ti) != n or len(self.actuator_of_loop) != n:
            raise ValueError(
                f"LoopGains: kp={self.kp!r}, ti={self.ti!r}, actuator_of_loop={self.actuator_of_loop!r} "
                "must have the same non-zero length (one entry per loop)"
            )
        if not all(float(t) > 0 for t in self.ti):
            raise ValueError(f"LoopGains.ti={self.ti!r}: every integral time must be > 0 s")
        if len(set(self.actuator_of_loop)) != n or min(self.actuator_of_loop) < 0:
            raise ValueError(
                f"LoopGains.actuator_of_loop={self.actuator_of_loop!r}: distinct actuator indices >= 0, one per loop"
            )

    def pairing(self, actuators: int) -> torch.Tensor:
        """``[actuator, loop]`` 0/1 matrix: which actuator each loop's move goes to."""
        if max(self.actuator_of_loop) >= actuators:
            raise ValueError(
                f"LoopGains.actuator_of_loop={self.actuator_of_loop!r} names an actuator the action "
                f"does not have (it has {actuators}: 0..{actuators - 1})"
            )
        matrix = torch.zeros(actuators, len(self.kp))
        for loop, actuator in enumerate(self.actuator_of_loop):
            matrix[actuator, loop] = 1.0
        return matrix

    def integral(self, dt: float) -> torch.Tensor:
        """Per-step integral gains ``kp dt / ti`` of the loops."""
        return torch.tensor([float(k) * float(dt) / float(t) for k, t in zip(self.kp, self.ti)])


def make_actor(
    model: Any,
    obs_dim: int,
    action_spec: Bounded,
    actuator_key: Any = None,
    actuator_spec: Bounded | None = None,
    loop_gains: LoopGains | None = None,
    dt: float = 5.0,
) -> ProbabilisticActor:
    """The Gaussian actor of eqs 3.12-3.15.

    Args:
        model: a ``ModelConfig``. ``model.head="move"`` is the thesis's head: the network's
            ``mu`` is the mean voltage move. ``model.head="target"``: the network outputs a
            voltage *target* inside the pump range and the mean move is the step toward it,
            ``mu = dv_max tanh((target - v) / dv_max)``; the action is still the move of
            eqs 3.14-3.15, but the policy holds its voltage where the target is instead of
            integrating every bias of its mean (see docs/design.md).
        obs_dim: size of the flat ``"observation"``.
        action_spec: the env's (unbatched) bounded action spec.
        actuator_key: where the env keeps the actuator value the moves act on (``head="target"``).
        actuator_spec: its bounded spec (the pump range), needed for ``head="target"``.
        loop_gains: the task's PI (:class:`LoopGains`), needed for ``head="residual_pi"`` and
            ``"scheduled_pi"``. ``head="residual_pi"``: the mean move is the velocity-form
            PI's move plus the network's correction, which starts at zero, so the untrained
            actor *is* the PI (coerced learning, §4.3.4; see docs/design.md).
            ``head="scheduled_pi"``: the network schedules the PI's gain matrices.
        dt: sample time in s (the PI's integral gain).

    The task supplies ``actuator_key``, ``actuator_spec``, ``loop_gains`` and ``dt``
    (:attr:`psvrl.tasks.TaskSpec.actor_kwargs`).
    """
    act_dim = action_spec.shape[-1]
    hidden = list(cfg_value(model, "actor_hidden"))
    if not hidden or any(int(h) < 1 for h in hidden):
        raise ValueError(f"model.actor_hidden={hidden!r} must be a non-empty list of positive sizes")
    head = cfg_value(model, "head")
    scheduled = head == "scheduled_pi"
    if head in ("residual_pi", "scheduled_pi") and loop_gains is None:
        raise ValueError(f"model.head={head!r} needs the task's PI loops (loop_gains); this task gives none")
    # scheduled_pi: a proportional and an integral gain matrix [actuator, loop]
    gain_outputs = 2 * act_dim * len(loop_gains.kp) if scheduled else 0
    net = MLP(
        in_features=obs_dim,
        # eq 3.13: mu and sigma per action (scheduled_pi: the gain changes first, then mu and sigma)
        out_features=2 * act_dim + gain_outputs,
        num_cells=hidden,
        activation_class=_activation(cfg_value(model, "actor_activation")),
    )
    init_std = float(cfg_value(model, "init_std"))
    if not 0.0 < init_std:
        raise ValueError(f"model.init_std={init_std!r} must be > 0")
    # Start with mean ~0 (no voltage move) and std = init_std (in units of the action bound).
    last = net[-1]
    with torch.no_grad():
        last.weight.mul_(0.01)
        last.bias.zero_()
    bias = math.log(math.expm1(init_std))  # softplus^-1
    module = nn.Sequential(net, NormalParamExtractor(scale_mapping="softplus", scale_lb=1e-3))
    with torch.no_grad():
        last.bias[-act_dim:] = bias
    low, high = action_spec.space.low, action_spec.space.high
    half = (high - low) / 2
    in_keys: list = ["observation"]
    if head == "target":
        if actuator_spec is None or actuator_key is None:
            raise ValueError("model.head='target' needs the actuator's key and bounded spec (the pump range)")
        with torch.no_grad():
            last.bias[:act_dim] = 0.0  # target starts mid-range
        module = _TargetHead(module, actuator_spec.space.low, actuator_spec.space.high, half)
        in_keys = ["observation", actuator_key]
    elif head == "residual_pi":
        with torch.no_grad():
            last.weight[:act_dim] = 0.0  # the correction starts at exactly zero
            last.bias[:act_dim] = 0.0
        squashed = cfg_value(model, "distribution") == "tanh_normal"
        module = _ResidualPIHead(module, loop_gains, float(dt), half, squashed)
        in_keys = ["observation", loop_gains.error_key, loop_gains.error_previous_key]
    elif scheduled:
        with torch.no_grad():
            last.weight[:-act_dim] = 0.0  # gain changes and the unused mu start at exactly zero
            last.bias[:-act_dim] = 0.0
        squashed = cfg_value(model, "distribution") == "tanh_normal"
        module = _ScheduledPIHead(net, loop_gains, float(dt), half, squashed)
        in_keys = ["observation", loop_gains.error_key, loop_gains.error_previous_key]
    elif head != "move":
        raise ValueError(f"model.head={head!r}; allowed: 'move', 'target', 'residual_pi', 'scheduled_pi'")
    distribution = cfg_value(model, "distribution")
    if distribution == "tanh_normal":
        # loc/scale act on the pre-tanh variable, in units of the action bound.
        dist_class, dist_kwargs = TanhNormal, {"low": low, "high": high}
    elif distribution == "normal":
        dist_class, dist_kwargs = IndependentNormal, {}
        module = _Chain(module, _Scale(half))
    else:
        raise ValueError(f"model.distribution={distribution!r}; allowed: 'tanh_normal', 'normal'")
    td_module = TensorDictModule(module, in_keys=in_keys, out_keys=["loc", "scale"])
    return ProbabilisticActor(
        td_module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=dist_class,
        distribution_kwargs=dist_kwargs,
        return_log_prob=True,
    )


class _TargetHead(nn.Module):
    """(observation, v) -> (loc, scale) of a move toward a network-chosen voltage target.

    ``loc`` is in units of the action bound (pre-tanh for TanhNormal): ``(target - v) / bound``,
    so the mean move is ``bound * tanh((target - v) / bound)`` and the policy settles where
    its target equals the present voltage.
    """

    def __init__(self, body: nn.Module, v_low: torch.Tensor, v_high: torch.Tensor, bound: torch.Tensor) -> None:
        super().__init__()
        self.body = body
        self.register_buffer("v_low", v_low.clone())
        self.register_buffer("v_span", (v_high - v_low).clone())
        self.register_buffer("bound", bound.clone())

    def forward(self, observation: torch.Tensor, voltage: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raw, scale = self.body(observation)
        target = self.v_low + self.v_span * torch.sigmoid(raw)
        return (target - voltage) / self.bound, scale


class _ResidualPIHead(nn.Module):
    """(observation, e, e_prev) -> (loc, scale) of the PI's move plus a learned correction.

    The PI is the task's velocity-form PI (:class:`LoopGains`),
    ``dv = P (Kp (e - e_prev) + Kp dt / Ti e)`` with its pairing ``P``, written in the units of ``loc``:
    pre-tanh (``atanh(dv / bound)``) for the tanh-squashed Gaussian, so that its deterministic
    action ``bound tanh(loc)`` is the PI's move exactly, or ``dv / bound`` for the plain one.
    """

    def __init__(self, body: nn.Module, gains: LoopGains, dt: float, bound: torch.Tensor, squashed: bool) -> None:
        super().__init__()
        self.body, self.squashed = body, bool(squashed)
        self.register_buffer("kp", torch.tensor([float(k) for k in gains.kp]))
        self.register_buffer("ki", gains.integral(dt))
        self.register_buffer("pairing", gains.pairing(bound.shape[-1]))  # [actuator, loop]
        self.register_buffer("bound", bound.clone())

    def _load_from_state_dict(self, state_dict: dict, prefix: str, *args: Any, **kwargs: Any) -> None:
        # checkpoints before LoopGains stored the two-loop pairing as a flag, "crossed"
        crossed = state_dict.pop(prefix + "crossed", None)
        if crossed is not None and prefix + "pairing" not in state_dict:
            eye = torch.eye(2, dtype=self.pairing.dtype)
            state_dict[prefix + "pairing"] = eye.flip(-1) if bool(crossed.reshape(-1)[0]) else eye
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(
        self, observation: torch.Tensor, error: torch.Tensor, error_previous: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        raw, scale = self.body(observation)
        move = self.kp * (error - error_previous) + self.ki * error  # per loop
        move = (self.pairing @ move.unsqueeze(-1)).squeeze(-1)  # per actuator
        unit = move / self.bound
        base = torch.atanh(unit.clamp(-0.999, 0.999)) if self.squashed else unit.clamp(-1.0, 1.0)
        return base + raw, scale


class _ScheduledPIHead(nn.Module):
    """(observation, e, e_prev) -> (loc, scale) of a PI whose gains the network schedules.

    The mean move is ``dv = Kp(s) (e - e_prev) + Ki(s) e`` with gain matrices (actuator x
    loop) that start at the task's PI (:class:`LoopGains`: its gains where its pairing puts
    them, zero cross terms) and change by the network's outputs: ``Kp(s) = Kp0 + kp_scale D_p(s)``,
    ``Ki(s) = Ki0 + ki_scale D_i(s)``. The off-pairing terms make it a decoupling MIMO PI.
    Because the move is linear in the error and its change, it is zero wherever the error is
    steady at zero: whatever the network learns, the closed loop keeps the PI's integral
    action and so has no steady-state offset, which a free additive correction
    (``residual_pi``) does not guarantee (docs/design.md).
    """

    def __init__(self, net: nn.Module, gains: LoopGains, dt: float, bound: torch.Tensor, squashed: bool) -> None:
        super().__init__()
        self.net, self.squashed = net, bool(squashed)
        self.extract = NormalParamExtractor(scale_mapping="softplus", scale_lb=1e-3)
        kp = torch.tensor([float(k) for k in gains.kp])  # per loop
        ki = gains.integral(dt)
        pairing = gains.pairing(bound.shape[-1])  # rows: actuators, columns: loops
        self.shape = tuple(pairing.shape)
        self.gain_outputs = 2 * self.shape[0] * self.shape[1]  # the net's first outputs: Kp and Ki changes
        self.register_buffer("kp0", pairing * kp)
        self.register_buffer("ki0", pairing * ki)
        self.register_buffer("kp_scale", kp.abs().mean())
        self.register_buffer("ki_scale", ki.abs().mean())
        self.register_buffer("bound", bound.clone())

    def gains(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(Kp, Ki, raw)``: the scheduled gain matrices ``[..., actuator, loop]`` and the net's output."""
        raw = self.net(observation)
        d = raw[..., : self.gain_outputs].unflatten(-1, (2, *self.shape))
        return self.kp0 + self.kp_scale * d[..., 0, :, :], self.ki0 + self.ki_scale * d[..., 1, :, :], raw

    def forward(
        self, observation: torch.Tensor, error: torch.Tensor, error_previous: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        kp, ki, raw = self.gains(observation)
        move = (kp @ (error - error_previous).unsqueeze(-1) + ki @ error.unsqueeze(-1)).squeeze(-1)
        _, scale = self.extract(raw[..., self.gain_outputs :])
        unit = move / self.bound
        loc = torch.atanh(unit.clamp(-0.999, 0.999)) if self.squashed else unit.clamp(-1.0, 1.0)
        return loc, scale


class _Scale(nn.Module):
    """Scale (loc, scale) from units of the action bound to volts."""

    def __init__(self, half: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("bound", half.clone())

    def forward(self, loc_scale: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        loc, scale = loc_scale  # nn.Sequential hands the previous module's tuple over as one value
        return loc * self.bound, scale * self.bound


def _critic_mlp(model: Any, in_features: int, out_features: int = 1) -> MLP:
    hidden = list(cfg_value(model, "critic_hidden"))
    if not hidden or any(int(h) < 1 for h in hidden):
        raise ValueError(f"model.critic_hidden={hidden!r} must be a non-empty list of positive sizes")
    return MLP(
        in_features=in_features,
        out_features=int(out_features),
        num_cells=hidden,
        activation_class=_activation(cfg_value(model, "critic_activation")),
    )


def make_state_value_critic(model: Any, obs_dim: int, in_key: str = "observation", outputs: int = 1) -> ValueOperator:
    """V(s): the thesis's critic shape (one hidden layer of 100) without the action input.

    ``in_key`` is ``"observation"`` (the actor's input) or ``"critic_observation"`` (the
    actor's input plus privileged features, ``task.critic_observation=preview``); ``outputs``
    values per state (the constrained term's cost critic: one per cost).
    """
    return ValueOperator(_critic_mlp(model, obs_dim, outputs), in_keys=[in_key], out_keys=["state_value"])


def make_action_value_critic(model: Any, obs_dim: int, act_dim: int) -> ValueOperator:
    """Q(s, a) of eq 3.16: the actor's input augmented with the action."""
    return ValueOperator(
        _CatInputs(_critic_mlp(model, obs_dim + act_dim)),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    )


class _Chain(nn.Module):
    """``second(first(*inputs))`` for a first module with several inputs."""

    def __init__(self, first: nn.Module, second: nn.Module) -> None:
        super().__init__()
        self.first, self.second = first, second

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.second(self.first(*inputs))


class _CatInputs(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([observation, action], dim=-1))


class DeterministicActor(nn.Module):
    """The actor's deterministic action from its inputs (the ProbabilisticActor's DETERMINISTIC
    output): ``mid + half clamp(tanh(loc), -1 + eps, 1 - eps)`` for ``TanhNormal`` (TorchRL's
    safe tanh and affine map onto ``[low, high]``), ``loc`` for a plain Gaussian."""

    def __init__(self, actor: nn.Module) -> None:
        super().__init__()
        params, dist = actor.module[0], actor.module[1]
        self.net, self.in_keys = params.module, list(params.in_keys)
        name = dist.distribution_class.__name__
        if name not in ("TanhNormal", "IndependentNormal"):
            raise ValueError(
                f"the actor's distribution {name} has no deterministic module; allowed: TanhNormal, IndependentNormal"
            )
        self.squashed = name == "TanhNormal"
        kwargs = dist.distribution_kwargs
        low = torch.as_tensor(kwargs.get("low", -1.0), dtype=torch.float32)
        high = torch.as_tensor(kwargs.get("high", 1.0), dtype=torch.float32)
        self.register_buffer("mid", (high + low) / 2)
        self.register_buffer("span", (high - low) / 2)
        self.low, self.high = low, high
        self.limit = 1.0 - torch.finfo(torch.float32).resolution

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        loc = self.net(*inputs)[0]
        if not self.squashed:
            return loc
        return self.mid + self.span * torch.tanh(loc).clamp(-self.limit, self.limit)


def deterministic_module(actor: nn.Module) -> TensorDictModule:
    """``actor``'s DETERMINISTIC action as a TensorDict module that builds no distribution: the
    same numbers as the ProbabilisticActor under ``ExplorationType.DETERMINISTIC`` (the same
    operations in the same order; the same networks, so it follows the actor's training), written
    to the actor's action key. Validation rollouts use it (docs/design.md, "Where the default
    training's time goes")."""
    det = DeterministicActor(actor)
    out_key = actor.module[1].out_keys[0]
    return TensorDictModule(det, in_keys=det.in_keys, out_keys=[out_key])
