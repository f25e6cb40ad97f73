"""Level tracking of one gravity-drained tank: a psvrl task in a package of its own.

The plant (Torricelli's law): ``A dh/dt = q - k sqrt(h)``, ``A`` = 1 m^2, ``k`` = 0.1
m^2.5/s, the level ``h`` in [0, 2] m, the inflow ``q`` in [0, 0.3] m^3/s (0.1 m^3/s holds 1 m).
The agent moves ``q`` by at most ``dq_max`` a step; the reward is ``-((h_sp - h') / 0.05)^2 -
0.1 |dq| / dq_max``. The baseline ``policy=pi`` is a velocity-form PI tuned by the SIMC rules
on the linearised plant at 1 m (gain 20 m per m^3/s, time constant 20 s, delay dt / 2).

This module is what ``psvrl.tasks`` finds through the entry point of group ``psvrl.tasks``
in this package's ``pyproject.toml``; importing it registers the task. Its YAML lies in
``conf/task/tank_level.yaml`` of this package, which psvrl adds to Hydra's search path.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import CatTensors, Compose, EnvBase, ObservationNorm, RewardSum, StepCounter, TransformedEnv

from psvrl.envs.transforms import ErrorIntegral, PreviousError, TrackingError, merge_reset_rows, reset_rows
from psvrl.modules.models import LoopGains
from psvrl.tasks import TaskSpec, register_task

AREA, OUTLET, HEIGHT, Q_MAX = 1.0, 0.1, 2.0, 0.3  # m^2, m^2.5/s, m, m^3/s
KC, TI = (
    0.2,
    20.0,
)  # the PI: (m^3/s) per m, s (SIMC: tau / (K (tau_c + theta)) = 20 / (20 x 5), min(tau, 4 (tau_c + theta)))
STANDARD = ((0, 1.0), (60, 1.3), (120, 0.7), (180, 1.1))  # (step, setpoint m), each holding from its step


@dataclass
class TankTaskConfig:
    """Every key of ``conf/task/tank_level.yaml``."""

    name: str = "tank_level"
    episode_steps: int = 240
    dt: float = 5.0
    substeps: int = 5
    dq_max: float = 0.02
    setpoint_low: float = 0.5
    setpoint_high: float = 1.5
    setpoints: str = "random"
    eval_setpoints: str = "standard"


def _config(task: Any) -> dict:
    if dataclasses.is_dataclass(task):
        return dataclasses.asdict(task)
    return dict(task)


class TankEnv(EnvBase):
    """One tank per batch entry; observations ``("plant", "h")``, ``("plant", "q")``, ``("setpoint", "h")``."""

    batch_locked = True

    def __init__(self, task: Mapping, *, batch_size=(), setpoints: str = "random", seed: int = 0) -> None:
        super().__init__(batch_size=torch.Size(batch_size))
        self.episode_steps, self.dt, self.substeps = (
            int(task["episode_steps"]),
            float(task["dt"]),
            int(task["substeps"]),
        )
        self.dq_max, self.range = float(task["dq_max"]), (float(task["setpoint_low"]), float(task["setpoint_high"]))
        for name, ok in (("episode_steps", self.episode_steps >= 1), ("dt", self.dt > 0), ("substeps", self.substeps >= 1),
                         ("dq_max", self.dq_max > 0), ("setpoint_low", 0 < self.range[0] < self.range[1] < HEIGHT)):  # fmt: skip
            if not ok:
                raise ValueError(f"task.{name}={task[name]!r} is not allowed (see conf/task/tank_level.yaml)")
        if setpoints not in ("random", "standard"):
            raise ValueError(f"setpoints={setpoints!r}; allowed: 'random', 'standard'")
        self.setpoints = setpoints
        self._generator = torch.Generator().manual_seed(int(seed))
        shape, one = self.batch_size, (*self.batch_size, 1)
        self.observation_spec = Composite(
            plant=Composite(h=Bounded(0.0, HEIGHT, shape=one), q=Bounded(0.0, Q_MAX, shape=one), shape=shape),
            setpoint=Composite(h=Bounded(0.0, HEIGHT, shape=one), shape=shape),
            time_step=Unbounded(shape=one, dtype=torch.int64),
            shape=shape,
        )
        self.action_spec = Bounded(-self.dq_max, self.dq_max, shape=one)
        self.reward_spec = Unbounded(shape=one)
        self.done_spec = Composite(done=Categorical(2, shape=one, dtype=torch.bool),
                                   terminated=Categorical(2, shape=one, dtype=torch.bool), shape=shape)  # fmt: skip
        self.schedule = torch.zeros(*shape, self.episode_steps, 1)

    def _schedules(self, n: int) -> torch.Tensor:
        if self.setpoints == "standard":
            t = torch.arange(self.episode_steps)
            values = torch.zeros(self.episode_steps)
            for start, level in STANDARD:
                values[t >= start] = level
            return values.expand(n, -1).unsqueeze(-1).clone()
        low, high = self.range  # a new uniform setpoint every 60 steps
        draws = low + (high - low) * torch.rand(n, self.episode_steps // 60 + 1, generator=self._generator)
        return draws.repeat_interleave(60, dim=1)[:, : self.episode_steps].unsqueeze(-1)

    def _setpoint_at(self, t: torch.Tensor) -> torch.Tensor:
        return torch.gather(self.schedule, -2, t.clamp_max(self.episode_steps - 1).unsqueeze(-1)).squeeze(-2)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        shape = self.batch_size
        mask, n = reset_rows(tensordict, shape)  # the rows reset (all without "_reset"), their number
        schedule = self._schedules(n)
        h0 = schedule[:, 0]  # from the steady state of the first setpoint
        fresh = {
            ("plant", "h"): h0,
            ("plant", "q"): OUTLET * h0.sqrt(),
            "time_step": torch.zeros(n, 1, dtype=torch.int64),
        }
        values = merge_reset_rows(tensordict, fresh, mask, shape)  # the other rows go on as they are
        if shape:
            self.schedule[mask] = schedule
        else:
            self.schedule = schedule[0].clone()
        out = TensorDict(values, batch_size=shape)
        out["setpoint", "h"] = self._setpoint_at(out["time_step"])
        out["done"] = torch.zeros(*shape, 1, dtype=torch.bool)
        out["terminated"] = torch.zeros(*shape, 1, dtype=torch.bool)
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        move = tensordict["action"].clamp(-self.dq_max, self.dq_max)
        q = (tensordict["plant", "q"] + move).clamp(0.0, Q_MAX)
        h = tensordict["plant", "h"]
        for _ in range(self.substeps):  # explicit Euler: dt / substeps = 1 s against a 20 s time constant
            h = (h + (q - OUTLET * h.clamp_min(0).sqrt()) / AREA * (self.dt / self.substeps)).clamp(0.0, HEIGHT)
        reward = -(((tensordict["setpoint", "h"] - h) / 0.05) ** 2) - 0.1 * move.abs() / self.dq_max
        t = tensordict["time_step"] + 1
        done = torch.zeros_like(reward, dtype=torch.bool)
        return TensorDict({"plant": {"h": h, "q": q}, "setpoint": {"h": self._setpoint_at(t)}, "time_step": t,
                           "reward": reward, "done": done, "terminated": done.clone()}, batch_size=self.batch_size)  # fmt: skip

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))


KEYS = (("plant", "h"), ("plant", "q"), ("setpoint", "h"), ("setpoint", "error"), ("setpoint", "error_integral"))
NORM = ((1.0, 0.5), (0.1, 0.1), (1.0, 0.5), (0.0, 0.2), (0.0, 0.5))  # (loc, scale) of each key


def make_tank_env(task: Any, *, num_envs: int = 0, seed: int = 0, setpoints: str | None = None, device="cpu"):
    """The task's env: the plant, its tracking terms (psvrl's generic transforms on its keys), the actor's input."""
    task = _config(task)
    env = TankEnv(task, batch_size=(num_envs,) if num_envs else (), setpoints=setpoints or task["setpoints"], seed=seed)
    loc, scale = (torch.tensor(v) for v in zip(*NORM))
    return TransformedEnv(env, Compose(
        StepCounter(max_steps=int(task["episode_steps"])),
        TrackingError(("setpoint", "h"), ("plant", "h")),
        ErrorIntegral(dt=float(task["dt"]), tau=60.0, limit=1.0),
        PreviousError(),
        CatTensors(in_keys=list(KEYS), out_key="observation", del_keys=False, sort=False),
        ObservationNorm(loc=loc, scale=scale, in_keys=["observation"], standard_normal=True),
        RewardSum(),
    ))  # fmt: skip


def tank_metrics(rollout: TensorDictBase) -> dict:
    """MSE (m^2) and IAE (m, the sum of |e| over the samples) of the level, the episode return."""
    error = rollout["setpoint", "h"][..., 0] - rollout["next", "plant", "h"][..., 0]
    return {"mse": float((error**2).mean()), "iae": float(error.abs().sum(-1).mean()),
            "episode_return": float(rollout["next", "reward"].sum(dim=(-2, -1)).mean())}  # fmt: skip


def format_tank_table(result: dict) -> str:
    return f"| level | MSE [m²] {result['mse']:.3e} | IAE [m] {result['iae']:.3f} |\nepisode return: {result['episode_return']:.2f}"


class TankPI(TensorDictModuleBase):
    """Velocity-form PI: ``dq = Kc (e - e_prev) + Kc dt / Ti e``, clipped to ``dq_max``."""

    in_keys = [("setpoint", "error"), ("setpoint", "error_previous")]
    out_keys = ["action"]

    def __init__(self, dt: float, bound: float, kc: float = KC, ti: float = TI) -> None:
        super().__init__()
        self.kc, self.ki, self.bound = kc, kc * dt / ti, bound

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        e = td["setpoint", "error"]
        td.set(
            "action", (self.kc * (e - td["setpoint", "error_previous"]) + self.ki * e).clamp(-self.bound, self.bound)
        )
        return td


def _pi(task: Mapping, env: Any, options: Any = None) -> tuple:
    base = env.base_env
    return env, TankPI(base.dt, base.dq_max), {"policy": "pi", "gains": f"Kc={KC} m^2/s, Ti={TI} s (SIMC)"}


def actor_kwargs(env: Any) -> dict:
    """The actor's task arguments: the inflow as the actuator and the PI's one loop on it, so that
    psvrl's default ``model=scheduled_pi`` starts as the PI above (the network schedules its gains)."""
    return {
        "actuator_key": ("plant", "q"),
        "actuator_spec": env.observation_spec_unbatched["plant", "q"],
        "loop_gains": LoopGains(kp=(KC,), ti=(TI,), actuator_of_loop=(0,)),
        "dt": float(env.base_env.dt),
    }


register_task(
    TaskSpec(
        name="tank_level",
        schema=TankTaskConfig,
        make_env=make_tank_env,
        metrics=tank_metrics,
        format_table=format_tank_table,
        summary_keys=("mse", "iae", "episode_return"),
        baselines={"pi": _pi},
        actor_kwargs=actor_kwargs,
        base_env_type=TankEnv,
    )
)
