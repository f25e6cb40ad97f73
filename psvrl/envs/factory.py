"""One factory per task: the plant env plus every transform the task needs.

Nothing here is physics: step counting, flattening named keys into the actor's input,
normalisation and reward sums are TorchRL transforms around the plant env.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import CatTensors, Compose, ObservationNorm, RewardSum, StepCounter, Transform, TransformedEnv

from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams
from psvrl.envs.quadruple_tank import QuadrupleTankEnv
from psvrl.envs.schedules import STANDARD_SCHEDULE, expand_schedule, read_schedule_csv

__all__ = ["CRITIC_OBSERVATIONS", "OBSERVATIONS", "PreviousError", "REWARDS", "SchedulePreview", "SquaredErrorReward", "make_qt_env", "plant_params", "resolve_schedule"]

# Which named keys make up the flat actor input "observation".
OBSERVATIONS: dict[str, list] = {
    "thesis": [("measurement", "h"), ("setpoint", "h")],  # eq 3.12
    "voltages": [("measurement", "h"), ("setpoint", "h"), ("plant", "v")],  # eq 3.12 + v (Markov)
    "voltages_error": [("measurement", "h"), ("setpoint", "h"), ("plant", "v"), ("setpoint", "error")],
    "voltages_integral": [
        ("measurement", "h"),
        ("setpoint", "h"),
        ("plant", "v"),
        ("setpoint", "error"),
        ("setpoint", "error_integral"),
    ],
}


# What the critic sees (``task.critic_observation``): the actor's observation, or that plus
# a preview of the setpoint schedule (an asymmetric critic, see docs/design.md).
CRITIC_OBSERVATIONS = ("actor", "preview")
PREVIEW_STEPS = (6, 24, 60, 120, 240)  # 30 s .. 20 min ahead (5 s steps)


class SchedulePreview(Transform):
    """Privileged critic input: the setpoints ``PREVIEW_STEPS`` ahead and the time left.

    Writes ``("critic", "preview")`` = ``[(h_sp(t + k) - loc) / scale for k in steps]`` (two
    values per offset, normalised like the levels of the actor's observation) followed by
    ``1 - t / episode_steps``. The actor never sees it; it only lets the critic know when the
    schedule will jump and when the episode is truncated, which a baseline V(s) may depend
    on without biasing the policy gradient (asymmetric actor-critic, Pinto et al. 2018).
    The plant env is only read (its schedule buffer and clock), never changed.
    """

    def __init__(self, loc: float, scale: float, steps: tuple[int, ...] = PREVIEW_STEPS) -> None:
        super().__init__(in_keys=["time_step"], out_keys=[("critic", "preview")])
        self.loc, self.scale = float(loc), float(scale)
        self.offsets = tuple(int(k) for k in steps)

    def _preview(self, out: TensorDictBase) -> TensorDictBase:
        base = self.parent.base_env
        t = out["time_step"]  # index of the coming step, [..., 1]
        ahead = [base._setpoint_at(t + k) for k in self.offsets]  # each [..., 1, 2] -> [..., 2]
        ahead = [a.reshape(*t.shape[:-1], 2) for a in ahead]
        left = 1.0 - t.to(ahead[0].dtype) / float(base.episode_steps)
        out.set(("critic", "preview"), torch.cat([(a - self.loc) / self.scale for a in ahead] + [left], dim=-1))
        return out

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._preview(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._preview(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        t = observation_spec["time_step"]
        observation_spec["critic", "preview"] = Unbounded(
            shape=(*t.shape[:-1], 2 * len(self.offsets) + 1), device=t.device
        )
        return observation_spec


REWARDS = ("thesis", "squared")


class SquaredErrorReward(Transform):
    """Replaces eq 3.18's absolute tracking error by its square: ``-(sum e^2 + lambda sum |dv|)``.

    ``e = h_sp(t) - h(t + 1)`` and ``dv`` (clipped to the action bound) are exactly the terms
    the plant env's eq 3.18 reward uses, so with ``|e|`` in place of ``e^2`` this transform
    would give the env's reward bit for bit (tested). Squaring weighs the large errors of a
    setpoint transient over the small persistent ones, which is what the thesis's own figure
    of merit (Tables 3.3-3.4, MSE) measures; see docs/design.md.
    """

    def __init__(self, reward_lambda: float, dv_max: float, power: float = 2.0) -> None:
        super().__init__(in_keys=["reward"], out_keys=["reward"])
        self.reward_lambda, self.dv_max, self.power = float(reward_lambda), float(dv_max), float(power)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        error = tensordict["setpoint", "h"] - next_tensordict["plant", "h"][..., :2]
        move = tensordict["action"].clamp(-self.dv_max, self.dv_max)
        tracking = error.abs().pow(self.power).sum(-1, keepdim=True)
        effort = move.abs().sum(-1, keepdim=True)
        next_tensordict.set("reward", -(tracking + self.reward_lambda * effort))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


def _kept_on_partial_reset(tensordict: TensorDictBase | None, key: tuple, fresh: torch.Tensor) -> torch.Tensor:
    """``fresh`` for the rows a partial reset names, the present value of ``key`` for the others."""
    if tensordict is None or "_reset" not in tensordict.keys() or key not in tensordict.keys(True):
        return fresh
    keep = ~tensordict["_reset"].reshape(fresh.shape[:-1]).unsqueeze(-1)
    return torch.where(keep, tensordict[key], fresh)


class ErrorIntegral(Transform):
    """Clamped running integral of the tracking error, ``("setpoint", "error_integral")``.

    ``I_{k+1} = clip(I_k + e_{k+1} dt / tau, -limit, limit)``, zero at reset. It gives a
    static policy what a PI's integrator gives the PI: a state that keeps moving until the
    error is zero, so the steady state needs no exact inverse of the plant. The clamp is the
    anti-windup. Units: cm (an error of 1 cm held for ``tau`` seconds adds 1).
    """

    def __init__(self, dt: float, tau: float = 100.0, limit: float = 5.0) -> None:
        super().__init__(in_keys=[("setpoint", "error")], out_keys=[("setpoint", "error_integral")])
        self.dt, self.tau, self.limit = float(dt), float(tau), float(limit)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        previous = tensordict.get(("setpoint", "error_integral"))
        error = next_tensordict["setpoint", "error"]
        next_tensordict.set(
            ("setpoint", "error_integral"), (previous + error * self.dt / self.tau).clamp(-self.limit, self.limit)
        )
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        fresh = torch.zeros_like(tensordict_reset["setpoint", "error"])
        key = ("setpoint", "error_integral")
        tensordict_reset.set(key, _kept_on_partial_reset(tensordict, key, fresh))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        error = observation_spec["setpoint", "error"]
        observation_spec["setpoint", "error_integral"] = Bounded(
            -self.limit, self.limit, shape=error.shape, device=error.device
        )
        return observation_spec


class PreviousError(Transform):
    """``("setpoint", "error_previous")``: the tracking error one step earlier (cm).

    Equal to the present error at reset (so a velocity-form PI is not kicked by the jump from
    zero), kept across partial resets for the rows that go on. It is the state of the
    velocity-form PI (``psvrl/controllers/pi.py``) that ``model.head=residual_pi`` builds
    into the actor.
    """

    def __init__(self) -> None:
        super().__init__(in_keys=[("setpoint", "error")], out_keys=[("setpoint", "error_previous")])

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # TrackingError writes a new tensor every step and nothing edits it in place: no copy needed
        next_tensordict.set(("setpoint", "error_previous"), tensordict["setpoint", "error"])
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        fresh = tensordict_reset["setpoint", "error"]
        key = ("setpoint", "error_previous")
        tensordict_reset.set(key, _kept_on_partial_reset(tensordict, key, fresh))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        error = observation_spec["setpoint", "error"]
        observation_spec["setpoint", "error_previous"] = Unbounded(shape=error.shape, device=error.device)
        return observation_spec


class TrackingError(Transform):
    """Writes ``("setpoint", "error") = ("setpoint", "h") - ("measurement", "h")[..., :2]`` (cm)."""

    def __init__(self) -> None:
        super().__init__(in_keys=[("setpoint", "h"), ("measurement", "h")], out_keys=[("setpoint", "error")])

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        error = next_tensordict["setpoint", "h"] - next_tensordict["measurement", "h"][..., :2]
        next_tensordict.set(("setpoint", "error"), error)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        setpoint = observation_spec["setpoint", "h"]
        observation_spec["setpoint", "error"] = Unbounded(shape=setpoint.shape, device=setpoint.device)
        return observation_spec


def _as_dict(cfg: Any) -> dict:
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    if dataclasses.is_dataclass(cfg):
        return dataclasses.asdict(cfg)
    return dict(cfg)


def plant_params(task: Any) -> QuadrupleTankParams:
    """The plant of ``task.plant``, validated (raises ValueError naming the bad value)."""
    return QuadrupleTankParams(**_as_dict(task["plant"] if isinstance(task, Mapping) else task.plant))


def resolve_schedule(spec: str, task: Any, params: QuadrupleTankParams) -> str | torch.Tensor:
    """``"random"``, ``"standard"`` or a CSV path -> what :class:`QuadrupleTankEnv` takes."""
    if spec == "random":
        return "random"
    if spec == "standard":
        rows = STANDARD_SCHEDULE
    else:
        path = Path(spec).expanduser()
        if path.suffix.lower() != ".csv" and not path.exists():
            raise ValueError(f"setpoints={spec!r}: allowed are 'random', 'standard' or the path of a CSV file")
        rows = read_schedule_csv(path, params.to_tensordict())
    return expand_schedule(rows, int(task["episode_steps"]), float(task["dt"]))


def _spread_params(base: QuadrupleTankParams, n: int, spread: float, seed: int) -> list[QuadrupleTankParams]:
    """``n`` plants whose valve ratios, pump gains and outlet holes vary by ±``spread`` (§3.2.3)."""
    gen = torch.Generator().manual_seed(seed + 7919)
    names = ("gamma1", "gamma2", "k1", "k2", "a1", "a2", "a3", "a4")
    factors = 1.0 + spread * (2.0 * torch.rand(n, len(names), generator=gen) - 1.0)
    plants = []
    for row in factors.tolist():
        changes = {name: getattr(base, name) * f for name, f in zip(names, row)}
        changes["gamma1"] = min(max(changes["gamma1"], 0.01), 0.99)
        changes["gamma2"] = min(max(changes["gamma2"], 0.01), 0.99)
        plants.append(base.replace(**changes))
    return plants


def observation_norm(task: Any, params: QuadrupleTankParams) -> tuple[torch.Tensor, torch.Tensor]:
    """Fixed loc/scale from the physical ranges (levels 0..tank height, voltages v_min..v_max)."""
    keys = OBSERVATIONS[task["observation"]]
    loc, scale = [], []
    for key in keys:
        if key[-1] == "v":
            lo, hi = params.v_min, params.v_max
            width = 2
        elif key[-1] in ("error", "error_integral"):
            lo, hi = -params.tank_height / 4, params.tank_height / 4  # +-5 cm -> +-2
            width = 2
        else:
            lo, hi = 0.0, params.tank_height
            width = 4 if key[0] in ("measurement", "plant") else 2
        loc += [(lo + hi) / 2] * width
        scale += [(hi - lo) / 4] * width
    return torch.tensor(loc), torch.tensor(scale)


def make_qt_env(
    task: Any,
    *,
    num_envs: int = 0,
    seed: int = 0,
    setpoints: str | None = None,
    device: str | torch.device = "cpu",
) -> TransformedEnv:
    """The quadruple-tank env of ``task`` with its transforms.

    Args:
        task: a ``QTTaskConfig`` (dataclass, DictConfig or mapping).
        num_envs: env copies batched in the env; 0 gives batch size ``()``.
        seed: seeds the setpoint draws, the noise and the per-copy plant spread.
        setpoints: overrides ``task.setpoints`` (``"random"``, ``"standard"`` or a CSV path).
        device: where the env's tensors live.
    """
    task = _as_dict(task)
    if task["observation"] not in OBSERVATIONS:
        raise ValueError(f"task.observation={task['observation']!r}; allowed: {sorted(OBSERVATIONS)}")
    if task["initial"] not in ("nominal", "random"):  # checked on every schedule, not only where it is used
        raise ValueError(f"task.initial={task['initial']!r}; allowed: 'nominal', 'random'")
    params = plant_params(task)
    spread = float(task.get("param_spread", 0.0))
    if not 0.0 <= spread < 1.0:
        raise ValueError(f"task.param_spread={spread!r} must lie in [0, 1)")
    batch = (num_envs,) if num_envs else ()
    plants: Any = params
    if spread > 0 and num_envs:
        plants = _spread_params(params, num_envs, spread, seed)
    schedule = resolve_schedule(setpoints or task["setpoints"], task, params)
    env = QuadrupleTankEnv(
        plants,
        batch_size=batch,
        schedule=schedule,
        episode_steps=int(task["episode_steps"]),
        dt=float(task["dt"]),
        substeps=int(task["substeps"]),
        dv_max=float(task["dv_max"]),
        reward_lambda=float(task["reward_lambda"]),
        noise_std=float(task["noise_std"]),
        initial=task["initial"] if schedule == "random" else "nominal",
        seed=seed,
        device=device,
    )
    loc, scale = observation_norm(task, params)
    critic_obs = task.get("critic_observation", "actor")
    if critic_obs not in CRITIC_OBSERVATIONS:
        raise ValueError(f"task.critic_observation={critic_obs!r}; allowed: {list(CRITIC_OBSERVATIONS)}")
    extra = []  # reward shaping and the critic's privileged input, when configured
    if critic_obs == "preview":
        height = params.tank_height
        extra += [
            SchedulePreview(loc=height / 2, scale=height / 4),
            CatTensors(in_keys=["observation", ("critic", "preview")], out_key="critic_observation", del_keys=False, sort=False),
        ]
    reward = task.get("reward", "thesis")
    if reward not in REWARDS:
        raise ValueError(f"task.reward={reward!r}; allowed: {list(REWARDS)}")
    if reward == "squared":
        extra.insert(0, SquaredErrorReward(float(task["reward_lambda"]), float(task["dv_max"])))
    transforms = Compose(
        StepCounter(max_steps=int(task["episode_steps"])),  # truncation at 2.5 h (§3.4)
        TrackingError(),
        ErrorIntegral(dt=float(task["dt"])),
        PreviousError(),
        CatTensors(in_keys=OBSERVATIONS[task["observation"]], out_key="observation", del_keys=False, sort=False),
        ObservationNorm(loc=loc.to(device), scale=scale.to(device), in_keys=["observation"], standard_normal=True),
        *extra,
        RewardSum(),
    )
    return TransformedEnv(env, transforms)
