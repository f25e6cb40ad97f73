"""The CSTR concentration-tracking task ``cstr_servo``: everything task-specific in one place.

The plant is :mod:`psvrl.envs.plants.cstr` (Seborg et al.'s exothermic CSTR). The agent moves
the coolant temperature ``T_c`` to make the reactor's concentration ``C_A`` follow a
setpoint schedule on the low-conversion branch, ``C_A`` in 0.85-0.92 mol/L (``T_c`` about
296-301.4 K at steady state), with ``T_c`` held in ``[295, 302] K``, below the branch's fold
(docs/adding_a_plant.md walks through this module).

* schema: :class:`CSTRTaskConfig` (``psvrl/conf/task/cstr_servo.yaml``);
* env: :class:`CSTREnv` (a control step of 15 s = 0.25 min, two RK4 sub-steps, ``T_c`` held)
  and :func:`make_cstr_env` (the generic tracking transforms of :mod:`psvrl.envs.transforms`);
* metrics: MSE and IAE of ``C_A`` and the variance of ``T_c``, :func:`cstr_metrics`;
* baselines: ``pi``, a velocity-form PI tuned by the SIMC rules from a step response of the
  plant at the nominal point (:func:`simc_gains`);
* actor extras: ``T_c`` as the actuator (``model.head=target``) and the PI's one loop (``residual_pi``, ``scheduled_pi``);
* recording: ``C_A`` against its setpoint, ``T``, ``T_c``, moves and rewards;
* tables: the columns of ``psvrl.compare``, ``psvrl.report`` and ``psvrl.cohort``
  (:data:`CSTR_COMPARISON`, :data:`CSTR_REPORT`, :data:`CSTR_COHORT`), no published
  numbers, no default process shift.

It ships no policy.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import CatTensors, Compose, EnvBase, ObservationNorm, RewardSum, StepCounter, TransformedEnv

from psvrl.envs.plants.cstr import CSTRParams, rk4_step, steady_state_of_concentration
from psvrl.envs.transforms import ErrorIntegral, PreviousError, TrackingError, merge_reset_rows, reset_rows
from psvrl.limits import check_size
from psvrl.modules.models import LoopGains
from psvrl.recording import Constraint, Plot, RecordingSpec, Series
from psvrl.tables import CohortSpec, Column, ComparisonSpec, ReportSpec, TrackedOutput
from psvrl.tasks import TaskSpec, register_task

__all__ = [
    "CSTR_COHORT",
    "CSTR_COMPARISON",
    "CSTR_RECORDING",
    "CSTR_REPORT",
    "STANDARD_CSTR_SCHEDULE",
    "CSTREnv",
    "CSTRPIPolicy",
    "CSTRTaskConfig",
    "cstr_metrics",
    "make_cstr_env",
    "simc_gains",
]

# ---------------------------------------------------------------------- schema
# The plant's fields as a mutable Hydra schema (task.plant.UA=4.5e4 works); the frozen
# CSTRParams built from it validates the values.
CSTRPlantConfig = dataclasses.make_dataclass(
    "CSTRPlantConfig", [(f.name, float, f.default) for f in dataclasses.fields(CSTRParams)]
)


@dataclass
class CSTRTaskConfig:
    """The CSTR servo task; every key of ``psvrl/conf/task/cstr_servo.yaml``."""

    name: str = "cstr_servo"
    plant: Any = field(default_factory=CSTRPlantConfig)
    episode_steps: int = 240  # 60 min at 15 s
    dt: float = 15.0  # s per control step (0.25 min)
    substeps: int = 2  # RK4 sub-steps per control step
    dtc_max: float = 1.0  # K, largest move of T_c per step (the action bound)
    error_scale: float = 0.01  # mol/L: the reward's error unit
    reward_lambda: float = 0.1  # weight of |dT_c| / dtc_max in the reward
    setpoint_low: float = 0.85  # mol/L, random setpoints' range (low branch)
    setpoint_high: float = 0.92  # mol/L
    hold_min_steps: int = 40  # a random setpoint holds 10-20 min
    hold_max_steps: int = 80
    initial: str = "random"  # nominal (the first setpoint's steady state) | random (a random C_A's)
    setpoints: str = "random"  # random | standard
    eval_setpoints: str = "standard"
    observation: str = "error_integral"  # see OBSERVATIONS


# ---------------------------------------------------------------------- env
# (time_min, C_A setpoint mol/L), each holding from its time on; starts at the nominal 0.88.
STANDARD_CSTR_SCHEDULE: tuple[tuple[float, float], ...] = (
    (0.0, 0.88),
    (10.0, 0.85),
    (25.0, 0.91),
    (40.0, 0.87),
    (50.0, 0.90),
)


def _as_dict(cfg: Any) -> dict:
    """A task config (dataclass, DictConfig or mapping) as plain nested dicts."""
    return OmegaConf.to_container(OmegaConf.create(cfg), resolve=True)


class CSTREnv(EnvBase):
    """Concentration tracking of the CSTR by moves of the coolant temperature.

    Observations: ``("plant", "c_a")`` (mol/L), ``("plant", "T")`` (K), ``("plant", "tc")``
    (K, the coolant temperature in force), ``("setpoint", "c_a")`` for the coming step,
    ``"time_step"``. Action: the move of ``T_c`` (K), bounded by ``dtc_max``; ``T_c`` stays in
    the plant's ``[Tc_min, Tc_max]``. Reward: ``-((C_A_sp - C_A') / error_scale)^2 -
    lambda |dT_c| / dtc_max`` with the concentration after the step. Never terminates (a
    ``StepCounter`` truncates).
    """

    batch_locked = True

    def __init__(
        self,
        config: Any = None,
        *,
        batch_size: Any = (),
        schedule: str | torch.Tensor = "random",
        seed: int | None = None,
    ) -> None:
        super().__init__(batch_size=torch.Size(batch_size))
        cfg = _as_dict(config if config is not None else CSTRTaskConfig())
        steps, substeps, holds = cfg["episode_steps"], cfg["substeps"], (cfg["hold_min_steps"], cfg["hold_max_steps"])
        low, high = float(cfg["setpoint_low"]), float(cfg["setpoint_high"])
        for name, ok in (
            ("episode_steps", isinstance(steps, int) and steps >= 1),
            ("dt", cfg["dt"] > 0),
            ("substeps", isinstance(substeps, int) and substeps >= 1),
            ("dtc_max", cfg["dtc_max"] > 0),
            ("error_scale", cfg["error_scale"] > 0),
            ("reward_lambda", cfg["reward_lambda"] >= 0),
            ("setpoint_low", 0 < low < high < cfg["plant"]["C_Af"]),
            ("hold_min_steps", 1 <= holds[0] <= holds[1]),
            ("initial", cfg["initial"] in ("nominal", "random")),
        ):
            if not ok:
                raise ValueError(
                    f"CSTREnv: task.{name}={cfg[name]!r} is not allowed (see psvrl/conf/task/cstr_servo.yaml)"
                )
        check_size("episode_steps", steps, option="task.episode_steps")
        self.plant = CSTRParams(**cfg["plant"])
        self.params = self.plant.to_tensordict(self.batch_size)
        self.episode_steps, self.dt, self.substeps = int(steps), float(cfg["dt"]), int(substeps)
        self.dtc_max, self.error_scale = float(cfg["dtc_max"]), float(cfg["error_scale"])
        self.reward_lambda = float(cfg["reward_lambda"])
        self.setpoint_range, self.hold_steps = (low, high), holds
        # a fixed schedule starts at the steady state of its first setpoint
        self.initial = cfg["initial"] if isinstance(schedule, str) else "nominal"
        episode_steps = self.episode_steps
        if isinstance(schedule, str):
            if schedule != "random":
                raise ValueError(f"CSTREnv: schedule={schedule!r}; allowed: 'random' or a tensor")
            self._fixed_schedule = None
        else:
            if tuple(schedule.shape) != (episode_steps, 1):
                raise ValueError(f"CSTREnv: schedule must have shape ({episode_steps}, 1), got {tuple(schedule.shape)}")
            self._fixed_schedule = schedule.float()
        self.schedule = torch.zeros(*self.batch_size, episode_steps, 1)
        self._generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        shape = self.batch_size
        one = (*shape, 1)
        self.observation_spec = Composite(
            plant=Composite(
                c_a=Bounded(0.0, self.plant.C_Af, shape=one),
                T=Unbounded(shape=one),
                tc=Bounded(self.plant.Tc_min, self.plant.Tc_max, shape=one),
                shape=shape,
            ),
            setpoint=Composite(c_a=Bounded(0.0, self.plant.C_Af, shape=one), shape=shape),
            time_step=Unbounded(shape=one, dtype=torch.int64),
            shape=shape,
        )
        self.action_spec = Bounded(-self.dtc_max, self.dtc_max, shape=one)
        self.reward_spec = Unbounded(shape=one)
        self.done_spec = Composite(
            done=Categorical(2, shape=one, dtype=torch.bool),
            terminated=Categorical(2, shape=one, dtype=torch.bool),
            shape=shape,
        )

    def _random_schedules(self, n: int) -> torch.Tensor:
        """``n`` piecewise-constant schedules ``[n, steps, 1]``: uniform setpoints, uniform holds."""
        low, high = self.setpoint_range
        segments = self.episode_steps // self.hold_steps[0] + 1
        values = low + (high - low) * torch.rand(n, segments, generator=self._generator)
        holds = torch.randint(self.hold_steps[0], self.hold_steps[1] + 1, (n, segments), generator=self._generator)
        t = torch.arange(self.episode_steps).expand(n, -1).contiguous()
        segment = torch.searchsorted(holds.cumsum(-1), t, right=True).clamp_max(segments - 1)
        return values.gather(1, segment).unsqueeze(-1)

    def _setpoint_at(self, t: torch.Tensor) -> torch.Tensor:
        idx = t.clamp_max(self.episode_steps - 1)  # past the schedule's end the last value holds
        return torch.gather(self.schedule, -2, idx.unsqueeze(-1)).squeeze(-2)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        shape = self.batch_size
        mask, n = reset_rows(tensordict, shape)
        if self._fixed_schedule is not None:
            schedule = self._fixed_schedule.expand(n, -1, -1)
        else:
            schedule = self._random_schedules(n)
        ca0 = schedule[:, 0, 0]
        if self.initial == "random":
            low, high = self.setpoint_range
            ca0 = low + (high - low) * torch.rand(n, generator=self._generator)
        params = self.params[mask] if shape else self.params.unsqueeze(0)
        temp0, tc0 = steady_state_of_concentration(ca0, params)
        fresh = {
            ("plant", "c_a"): ca0.unsqueeze(-1),
            ("plant", "T"): temp0.unsqueeze(-1),
            ("plant", "tc"): tc0.clamp(self.plant.Tc_min, self.plant.Tc_max).unsqueeze(-1),
            "time_step": torch.zeros(n, 1, dtype=torch.int64),
        }
        values = merge_reset_rows(tensordict, fresh, mask, shape)
        if shape:
            self.schedule[mask] = schedule
        else:
            self.schedule = schedule[0].clone()
        out = TensorDict(values, batch_size=shape)
        out["setpoint", "c_a"] = self._setpoint_at(out["time_step"])
        out["done"] = torch.zeros(*shape, 1, dtype=torch.bool)
        out["terminated"] = torch.zeros(*shape, 1, dtype=torch.bool)
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        move = tensordict["action"].clamp(-self.dtc_max, self.dtc_max)
        tc = (tensordict["plant", "tc"] + move).clamp(self.plant.Tc_min, self.plant.Tc_max)
        x = torch.cat([tensordict["plant", "c_a"], tensordict["plant", "T"]], -1)
        x = rk4_step(x, tc, self.params, self.dt / 60.0, self.substeps)  # the plant's time is in minutes
        ca = x[..., :1]
        error = (tensordict["setpoint", "c_a"] - ca) / self.error_scale
        reward = -(error**2) - self.reward_lambda * move.abs() / self.dtc_max
        t = tensordict["time_step"] + 1
        done = torch.zeros_like(reward, dtype=torch.bool)
        return TensorDict(
            {
                "plant": {"c_a": ca, "T": x[..., 1:], "tc": tc},
                "setpoint": {"c_a": self._setpoint_at(t)},
                "time_step": t,
                "reward": reward,
                "done": done,
                "terminated": done.clone(),
            },
            batch_size=self.batch_size,
        )

    def command_map(self) -> dict:
        """How the action becomes the coolant command, for a controller outside psvrl (a
        :mod:`psvrl.export` card's ``increment``): ``T_c <- clip(T_c + clip(a, -dtc_max, dtc_max), Tc_min, Tc_max)``."""
        return {"op": "increment", "action": "action", "held": "plant.tc", "command": "plant.tc",
                "action_low": [-self.dtc_max], "action_high": [self.dtc_max], "scale": [1.0],
                "low": [float(self.plant.Tc_min)], "high": [float(self.plant.Tc_max)]}  # fmt: skip

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))


# Which named keys make up the flat actor input, and the (loc, scale) each is normalised by
# (functions of the task config: the setpoint range, the coolant range).
OBSERVATIONS: dict[str, tuple] = {
    "error": (("plant", "c_a"), ("plant", "T"), ("plant", "tc"), ("setpoint", "c_a"), ("setpoint", "error")),
    "error_integral": (
        ("plant", "c_a"),
        ("plant", "T"),
        ("plant", "tc"),
        ("setpoint", "c_a"),
        ("setpoint", "error"),
        ("setpoint", "error_integral"),
    ),
}
INTEGRAL_TAU = 60.0  # s: an error held for a minute adds itself to the integral
INTEGRAL_LIMIT = 0.1  # mol/L, the integral's clamp (anti-windup)


def _norm(key: tuple, task: Mapping[str, Any], plant: CSTRParams) -> tuple[float, float]:
    mid = (task["setpoint_low"] + task["setpoint_high"]) / 2
    return {
        "c_a": (mid, 0.05),
        "T": (323.0, 10.0),  # K: the low branch's temperatures, about 317-329 K
        "tc": ((plant.Tc_min + plant.Tc_max) / 2, (plant.Tc_max - plant.Tc_min) / 4),
        "error": (0.0, 0.02),
        "error_integral": (0.0, INTEGRAL_LIMIT / 2),
    }[key[-1]]


def _schedule(spec: str, task: Mapping[str, Any]) -> str | torch.Tensor:
    if spec == "random":
        return "random"
    if spec != "standard":
        raise ValueError(f"setpoints={spec!r}: allowed are 'random' or 'standard'")
    rows = torch.tensor(STANDARD_CSTR_SCHEDULE, dtype=torch.float64)
    t = torch.arange(int(task["episode_steps"]), dtype=torch.float64) * float(task["dt"]) / 60.0
    idx = torch.searchsorted(rows[:, 0].contiguous(), t, right=True) - 1
    return rows[idx.clamp_min(0), 1:].float()


def make_cstr_env(task: Any, *, num_envs: int = 0, seed: int = 0, setpoints: str | None = None) -> TransformedEnv:
    """The CSTR env of ``task`` with its transforms (``setpoints`` overrides ``task.setpoints``)."""
    task = _as_dict(task)
    if task["observation"] not in OBSERVATIONS:
        raise ValueError(f"task.observation={task['observation']!r}; allowed: {sorted(OBSERVATIONS)}")
    env = CSTREnv(
        task,
        batch_size=(num_envs,) if num_envs else (),
        schedule=_schedule(setpoints or task["setpoints"], task),
        seed=seed,
    )
    plant = env.plant
    keys = list(OBSERVATIONS[task["observation"]])
    loc, scale = zip(*(_norm(key, task, plant) for key in keys))
    return TransformedEnv(
        env,
        Compose(
            StepCounter(max_steps=int(task["episode_steps"])),
            TrackingError(("setpoint", "c_a"), ("plant", "c_a"), components=None),
            ErrorIntegral(dt=float(task["dt"]), tau=INTEGRAL_TAU, limit=INTEGRAL_LIMIT),
            PreviousError(),
            CatTensors(in_keys=keys, out_key="observation", del_keys=False, sort=False),
            ObservationNorm(
                loc=torch.tensor(loc), scale=torch.tensor(scale), in_keys=["observation"], standard_normal=True
            ),
            RewardSum(),
        ),
    )


# ---------------------------------------------------------------------- metrics
def cstr_metrics(rollout: TensorDictBase) -> dict:
    """MSE (mol²/L²) and IAE (mol/L) of ``C_A``, the variance of ``T_c`` (K²), the return.

    ``e = C_A_sp(t) - C_A(t + 1)``, the error the reward scores. IAE is the sum of ``|e|`` over
    the samples (the quadruple tank's Table 3.3 scale; times 0.25 min it is the time
    integral). Means over leading episodes.
    """
    error = rollout["setpoint", "c_a"][..., 0] - rollout["next", "plant", "c_a"][..., 0]
    return {
        "mse": float((error**2).mean()),
        "iae": float(error.abs().sum(-1).mean()),
        "tc_var": float(rollout["next", "plant", "tc"][..., 0].var(dim=-1).mean()),
        "episode_return": float(rollout["next", "reward"].sum(dim=(-2, -1)).mean()),
    }


def format_cstr_table(result: dict) -> str:
    """The figures of :func:`cstr_metrics` as a Markdown table."""
    return "\n".join(
        [
            "| variable | MSE [mol²/L²] | IAE [mol/L] | T_c variance [K²] |",
            "|---|---|---|---|",
            f"| C_A | {result['mse']:.3e} | {result['iae']:.4f} | {result['tc_var']:.4f} |",
            f"episode return: {result['episode_return']:.2f}",
        ]
    )


# ---------------------------------------------------------------------- baseline
def simc_gains(plant: CSTRParams, ca: float = 0.88, dt: float = 15.0, step_k: float = 0.5) -> tuple[float, float]:
    """PI gains ``(Kc K/(mol/L), Ti s)`` by Skogestad's SIMC rules, from the plant's step response at ``ca``.

    The procedure: start at the steady state of ``ca``; step ``T_c`` by ``step_k`` K; fit a first
    order model, gain ``K`` (the settled change of ``C_A`` per K) and time constant ``tau`` (the
    time to 63 % of it); take the sample-and-hold's half step as the delay ``theta = dt/2``
    and the closed-loop time constant ``tau_c = tau / 2``; then ``Kc = tau / (K (tau_c +
    theta))``, ``Ti = min(tau, 4 (tau_c + theta))``. ``Kc`` is negative: a warmer coolant
    lowers ``C_A``.
    """
    params = plant.to_tensordict(dtype=torch.float64)
    temp, tc = steady_state_of_concentration(torch.tensor(ca, dtype=torch.float64), params)
    x = torch.stack([torch.tensor(ca, dtype=torch.float64), temp])
    u = (tc + step_k).reshape(1)
    h = 1.0 / 60.0  # min: 1 s steps of the response
    response = [x[0]]
    for _ in range(60 * 30):  # 30 min: settled (tau is about 2 min)
        x = rk4_step(x, u, params, h)
        response.append(x[0])
    change = torch.stack(response) - ca
    gain = float(change[-1]) / step_k
    tau = float((change.abs() >= 0.632 * abs(float(change[-1]))).nonzero()[0, 0]) * h * 60.0  # s
    theta = dt / 2
    tau_c = tau / 2
    return tau / (gain * (tau_c + theta)), min(tau, 4 * (tau_c + theta))


class CSTRPIPolicy(TensorDictModuleBase):
    """Velocity-form PI on the tracking error: ``dT_c = Kc (e - e_prev) + Kc dt / Ti e``, clipped to the bound."""

    def __init__(self, kc: float, ti: float, dt: float, bound: float) -> None:
        super().__init__()
        self.in_keys = [("setpoint", "error"), ("setpoint", "error_previous")]
        self.out_keys = ["action"]
        self.kc, self.ki, self.bound = float(kc), float(kc) * float(dt) / float(ti), float(bound)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        error = tensordict["setpoint", "error"]
        move = self.kc * (error - tensordict["setpoint", "error_previous"]) + self.ki * error
        tensordict.set("action", move.clamp(-self.bound, self.bound))
        return tensordict


def _pi(task: Mapping[str, Any], env: Any, options: Any = None) -> tuple:
    base = env.base_env
    kc, ti = simc_gains(base.plant, dt=base.dt)
    return (
        env,
        CSTRPIPolicy(kc, ti, base.dt, base.dtc_max),
        {"policy": "pi", "gains": f"Kc={kc:.2f} K L/mol, Ti={ti:.1f} s"},
    )


def actor_kwargs(env: Any) -> dict:
    """:func:`psvrl.modules.make_actor`'s task arguments: the coolant temperature as the actuator, the PI's loop, dt."""
    base = env.base_env
    kc, ti = simc_gains(base.plant, dt=base.dt)
    return {
        "actuator_key": ("plant", "tc"),
        "actuator_spec": env.observation_spec_unbatched["plant", "tc"],
        "loop_gains": LoopGains(kp=(kc,), ti=(ti,), actuator_of_loop=(0,)),
        "dt": float(base.dt),
    }


# ---------------------------------------------------------------------- recording
def _coolant_limit(name: str):
    return lambda task: float(_as_dict(task["plant"])[name])


CSTR_RECORDING = RecordingSpec(
    task="cstr_servo",
    series=(
        Series("concentration/c_a", ("plant", "c_a"), 0, "state", "C_A"),
        Series("setpoint/c_a", ("setpoint", "c_a"), 0, "input", "C_A setpoint", shared=True, step_after=True),
        Series("temperature/T", ("plant", "T"), 0, "state", "T"),
        Series("coolant/tc", ("plant", "tc"), 0, "state", "T_c"),
        Series("action/dtc", ("action",), 0, "input", "ΔT_c", step_after=True),
        Series("reward", ("reward",), 0, "outcome", "reward"),
        Series("return", ("episode_reward",), 0, "outcome", "accumulated reward"),
    ),
    constraints=(
        Constraint("tc_min", "coolant minimum", _coolant_limit("Tc_min")),
        Constraint("tc_max", "coolant maximum", _coolant_limit("Tc_max")),
    ),
    columns=(
        (
            Plot("C_A against setpoint [mol/L]", ("setpoint/c_a", "concentration/c_a")),
            Plot("coolant T_c [K]", ("coolant/tc",), ("tc_min", "tc_max")),
            Plot("reactor T [K]", ("temperature/T",)),
        ),
        (
            Plot("moves ΔT_c [K/step]", ("action/dtc",)),
            Plot("reward per step", ("reward",)),
            Plot("accumulated reward", ("return",)),
        ),
    ),
    summary=cstr_metrics,
)


# ---------------------------------------------------------------------- tables (compare, report)
def cstr_series_metrics(series: Mapping[str, np.ndarray]) -> dict:
    """:func:`cstr_metrics` of one episode's recorded series (float64, by :data:`CSTR_RECORDING`'s paths)."""
    error = series["setpoint/c_a"] - series["concentration/c_a"][1:]
    return {
        "mse": float(np.mean(error**2)),
        "iae": float(np.abs(error).sum()),
        "tc_var": float(np.var(series["coolant/tc"][1:], ddof=1)),
        "episode_return": float(series["reward"].sum()),
    }


_CSTR_COLUMNS = (
    Column("C_A MSE [mol²/L²]", ("mse",), ".3e"),
    Column("C_A IAE [mol/L]", ("iae",), ".4f"),
    Column("T_c variance [K²]", ("tc_var",), ".4f"),
    Column("return", ("episode_return",), ".1f"),
)
CSTR_COMPARISON = ComparisonSpec(columns=_CSTR_COLUMNS, outputs=(TrackedOutput("C_A", ("mse",), "mol²/L²", ".3e"),))
# the first recording column: C_A against its setpoint, T_c and its limits, T
CSTR_REPORT = ReportSpec(
    columns=_CSTR_COLUMNS, series_metrics=cstr_series_metrics, grid_columns=3, time_unit=("min", 60.0)
)
CSTR_COHORT = CohortSpec(
    summary=(Column("C_A MSE [mol²/L²]", ("mse",), ".2e"),), summary_what="C_A MSE"
)  # no published cohort study


register_task(
    TaskSpec(
        name="cstr_servo",
        schema=CSTRTaskConfig,
        make_env=make_cstr_env,
        metrics=cstr_metrics,
        format_table=format_cstr_table,
        summary_keys=("mse", "iae", "tc_var", "episode_return"),
        baselines={"pi": _pi},
        actor_kwargs=actor_kwargs,
        recording=CSTR_RECORDING,
        base_env_type=CSTREnv,
        comparison=CSTR_COMPARISON,
        report=CSTR_REPORT,
        cohort=CSTR_COHORT,
    )
)
