"""Decentralised PI control of the quadruple tank, usable wherever a policy is.

Pairing: with the thesis's gamma1 = gamma2 = 0.35 (non-minimum-phase, gamma1 + gamma2 < 1)
each bottom level is fed mostly by the *opposite* pump through the upper tank: h1 gets
(1 - gamma2) k2 v2 = 2.14 cm^3/(V s) from pump 2 against gamma1 k1 v1 = 1.10 from pump 1. The
relative gain array of the steady-state gains then favours the crossed pairing, so
v1 is driven by the h2 error and v2 by the h1 error (the pairing of thesis §3.4.4, "tank 1
with pump 2, tank 2 with pump 1"). For a minimum-phase plant (gamma1 + gamma2 > 1) the
diagonal pairing (v1 <- h1, v2 <- h2) is used.

The controller is written in velocity form, ``dv_k = Kp (e_k - e_{k-1}) + Kp dt / Ti e_k``,
so it emits the same action as the RL agent (a voltage move, bounded like the agent's) and
needs no separate anti-windup: the integral lives in the pump voltage itself, which the env
clips to the pump range. The previous error is carried in the TensorDict under
``("controller", "error")`` like a recurrent state: a :class:`TensorDictPrimer` puts it in
at reset, and on the first step after a reset (``is_init``) the proportional term is not
kicked by the jump from zero.

Gains come from :func:`psvrl.controllers.tune.tune_pi` (a grid search on random training
schedules, never on the evaluation schedule); the defaults below are its result before the
tuner kept the overflow budget. They fill a tank to its brim for 10 s and 35 s on 2 of its 8
training schedules (none of the 16 held-out ones); within the budget it now returns Kp1 = 3.0,
Ti1 = 60, Kp2 = 0.3, Ti2 = 100 (training MSE 0.3568 / 1.0828 cm² against 0.3272 / 1.1041). The
defaults stay, as every quadruple-tank figure of docs/results/ is measured with them (docs/results/quadruple_tank.md, "PI
baseline").
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv

__all__ = ["PIGains", "PIPolicy", "attach_pi"]


@dataclass(frozen=True)
class PIGains:
    """Gains of the two loops, loop 1 controlling h1 and loop 2 controlling h2.

    Kp in V/cm, Ti in s. The defaults are tuned by ``python -m psvrl.controllers.tune`` (before
    its overflow budget: module docstring).
    """

    kp1: float = 1.2
    ti1: float = 45.0
    kp2: float = 0.2
    ti2: float = 80.0
    crossed: bool = True  # True: v2 <- e1, v1 <- e2 (non-minimum-phase pairing)

    def __post_init__(self) -> None:
        for name in ("kp1", "ti1", "kp2", "ti2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PIGains.{name}={getattr(self, name)!r} must be > 0")


class PIPolicy(TensorDictModuleBase):
    """Velocity-form decentralised PI as a TensorDict policy (writes ``"action"``).

    Args:
        gains: loop gains and pairing.
        dt: sample time in s.
        dv_max: bound of the voltage move (the env's action bound).
    """

    in_keys = [("measurement", "h"), ("setpoint", "h"), ("controller", "error"), "is_init"]
    out_keys = ["action", ("next", "controller", "error")]

    def __init__(self, gains: PIGains, dt: float = 5.0, dv_max: float = 0.5) -> None:
        super().__init__()
        self.gains, self.dt, self.dv_max = gains, float(dt), float(dv_max)
        g = gains
        self.register_buffer("kp", torch.tensor([g.kp1, g.kp2]))
        self.register_buffer("ki", torch.tensor([g.kp1 * dt / g.ti1, g.kp2 * dt / g.ti2]))
        self.register_buffer("crossed", torch.tensor([g.crossed]))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        error = tensordict["setpoint", "h"] - tensordict["measurement", "h"][..., :2]
        previous = tensordict.get(("controller", "error"), None)
        if previous is None:
            previous = error
        first = tensordict.get("is_init", None)
        if first is not None:
            previous = torch.where(first.expand_as(error), error, previous)
        move = self.kp * (error - previous) + self.ki * error  # [loop1, loop2]
        # crossed: loop 1 (h1) drives pump 2, loop 2 (h2) drives pump 1
        move = torch.where(self.crossed, move.flip(-1), move)
        tensordict.set("action", move.clamp(-self.dv_max, self.dv_max))
        tensordict.set(("next", "controller", "error"), error)
        return tensordict


def attach_pi(env: TransformedEnv, gains: PIGains) -> tuple[TransformedEnv, PIPolicy]:
    """Add the transforms the PI needs (init flag, error primer) and build the policy."""
    base = env.base_env
    primer = TensorDictPrimer(
        Composite(controller=Composite(error=Unbounded(shape=(*base.batch_size, 2)), shape=base.batch_size)),
        expand_specs=False,
    )
    env = env.append_transform(Compose(InitTracker(), primer)) if not _has_init(env) else env.append_transform(primer)
    return env, PIPolicy(gains, dt=base.dt, dv_max=base.dv_max)


def _has_init(env: TransformedEnv) -> bool:
    return any(isinstance(t, InitTracker) for t in env.transform)
