"""A declared servo task: a plant's pure step function and its named variables in, a whole task out.

A process engineer declares what the plant *is* (:class:`ServoTask`): its states and inputs
with units and limits, the outputs to track with their setpoint ranges and error scales, the
pure functions of its physics (``step``: one control step from a state under held inputs;
``steady_state``: a state and inputs that hold given setpoints) and the PI pairing of its
baseline (:class:`Loop`, one per output). :func:`register_servo_task` makes everything else
from the declaration, each once:

* the config schema (``task.plant.*`` from the plant's parameter dataclass, the episode and
  schedule fields) and its Hydra node (``task=NAME`` works with no YAML: the schema is the one
  source of the defaults);
* the TorchRL env (:class:`ServoEnv`: batched, partial resets, random and standard schedules,
  inputs moved by the action and held in their limits), the tracking transforms on its keys
  (psvrl's generic :class:`~psvrl.envs.transforms.TrackingError`, ``ErrorIntegral``,
  ``PreviousError``), the normalised flat observation;
* the reward ``-sum_j ((y_sp,j - y_j') / scale_j)^2 - lambda sum_i |du_i| / du_max,i``;
* the PI baseline (``policy=pi``: a velocity-form PI per loop) and the same PI as the
  actor's ``LoopGains`` (``model=scheduled_pi`` starts as it);
* the metrics (per output MSE and IAE, per input variance, the return) from the rollout, and
  the same figures from a recording's series (``psvrl.report``);
* the recording spec (``psvrl.record``), the comparison, report and cohort tables
  (``psvrl.compare``, ``psvrl.report``, ``psvrl.cohort``) and a gymnasium id.

Keys: ``("plant", "x")`` the states ``[..., S]`` in declaration order, ``("plant", "u")`` the
inputs in force ``[..., I]``, ``("plant", "y")`` the tracked outputs ``[..., O]`` (the states
they name), ``("setpoint", "y")`` their setpoints for the coming step, ``"action"`` the input
moves ``[..., I]``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import CatTensors, Compose, EnvBase, ObservationNorm, RewardSum, StepCounter, TransformedEnv

from psvrl.envs.transforms import ErrorIntegral, PreviousError, TrackingError, merge_reset_rows, reset_rows
from psvrl.limits import check_size
from psvrl.tasks import TaskSpec, register_task

__all__ = [
    "Loop", "ServoEnv", "ServoPI", "ServoTask", "Tracked", "Variable", "declared", "register_servo_task",
    "servo_task_spec", "tune_loops",
]  # fmt: skip


@dataclass(frozen=True)
class Variable:
    """A state or an input of the plant: its name (and series path), unit and limits.

    ``loc``/``scale`` normalise it in the actor's observation (None: the middle of the limits
    and a quarter of their span).
    """

    name: str
    unit: str
    low: float
    high: float
    loc: float | None = None
    scale: float | None = None

    def norm(self) -> tuple[float, float]:
        loc = (self.low + self.high) / 2 if self.loc is None else self.loc
        return float(loc), float((self.high - self.low) / 4 if self.scale is None else self.scale)


@dataclass(frozen=True)
class Tracked:
    """A tracked output: the state it is, its random setpoints' range, the reward's error unit and
    the standard schedule (``(time s, setpoint)`` rows, each holding from its time on)."""

    state: str
    setpoint_low: float
    setpoint_high: float
    error_scale: float
    standard: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class Loop:
    """One loop of the baseline PI: output ``output`` on input ``input``, ``du = kp (e - e_prev) + kp dt / ti e``."""

    output: str
    input: str
    kp: float
    ti: float


@dataclass(frozen=True)
class ServoTask:
    """What a servo task is; :func:`register_servo_task` makes the task from it.

    Attributes:
        name: ``task=NAME``.
        states, inputs: the plant's variables (``("plant", "x")``, ``("plant", "u")`` in this order).
        outputs: the tracked outputs, in order (one PI loop each).
        loops: the baseline PI, one :class:`Loop` per output, in the outputs' order.
        params: the plant's parameter dataclass (float fields; ``task.plant.*``).
        step: ``step(x [..., S], u [..., I], params, dt) -> x'``, one control step of the plant
            (``params`` the parameter dataclass instance; the result is clipped to the states' limits).
        steady_state: ``steady_state(y_sp [..., O], params) -> (x [..., S], u [..., I])``, where an
            episode starts (the first setpoint held).
        du_max: the largest move of each input per step (the action's bounds).
        dt: seconds per control step; episode_steps, hold_steps (a random setpoint's hold,
            min and max steps), reward_lambda: the defaults of their task fields.
        source: where the model comes from (the docs of its schema).
    """

    name: str
    states: tuple[Variable, ...]
    inputs: tuple[Variable, ...]
    outputs: tuple[Tracked, ...]
    loops: tuple[Loop, ...]
    params: type
    step: Callable[..., torch.Tensor]
    steady_state: Callable[..., tuple[torch.Tensor, torch.Tensor]]
    du_max: tuple[float, ...]
    dt: float
    episode_steps: int
    hold_steps: tuple[int, int]
    reward_lambda: float = 0.1
    source: str = ""

    def __post_init__(self) -> None:
        names = [v.name for v in self.states]
        if len(self.du_max) != len(self.inputs):
            raise ValueError(f"ServoTask {self.name!r}: du_max={self.du_max} needs one entry per input")
        unknown = [o.state for o in self.outputs if o.state not in names]
        if unknown:
            raise ValueError(f"ServoTask {self.name!r}: outputs {unknown} are not states; states: {names}")
        pairing = [(loop.output, loop.input) for loop in self.loops]
        wanted = [o.state for o in self.outputs]
        if [p[0] for p in pairing] != wanted or any(p[1] not in [v.name for v in self.inputs] for p in pairing):
            raise ValueError(f"ServoTask {self.name!r}: loops {pairing} must pair each output {wanted} with an input")

    def output_index(self) -> list[int]:
        names = [v.name for v in self.states]
        return [names.index(o.state) for o in self.outputs]


def _schema(decl: ServoTask) -> type:
    """The task's config dataclass: ``task.plant.*`` and the episode and schedule fields."""
    plant = dataclasses.make_dataclass(
        f"{decl.params.__name__}Config", [(f.name, float, f.default) for f in dataclasses.fields(decl.params)]
    )
    fields = [
        ("name", str, decl.name),
        ("plant", Any, field(default_factory=plant)),
        ("episode_steps", int, int(decl.episode_steps)),
        ("dt", float, float(decl.dt)),
        ("reward_lambda", float, float(decl.reward_lambda)),
        ("setpoint_low", list[float], field(default_factory=lambda: [float(o.setpoint_low) for o in decl.outputs])),
        ("setpoint_high", list[float], field(default_factory=lambda: [float(o.setpoint_high) for o in decl.outputs])),
        ("hold_min_steps", int, int(decl.hold_steps[0])),
        ("hold_max_steps", int, int(decl.hold_steps[1])),
        ("setpoints", str, "random"),  # random | standard
        ("eval_setpoints", str, "standard"),
    ]
    return dataclasses.make_dataclass(
        f"{decl.name.title().replace('_', '')}TaskConfig",
        fields,
        namespace={"__doc__": f"The {decl.name} servo task (psvrl.tasks.servo). {decl.source}"},
    )


def _as_dict(task: Any) -> dict:
    return OmegaConf.to_container(OmegaConf.create(task), resolve=True)


class ServoEnv(EnvBase):
    """The env of a declared servo task (module docstring for its keys); ``StepCounter`` truncates.

    Each declared task gets a subclass of its own (``decl`` its declaration), so that an env
    tells its task (:func:`psvrl.tasks.task_of_env`).
    """

    batch_locked = True
    decl: ServoTask

    def __init__(self, task: Mapping, *, batch_size=(), setpoints: str = "random", seed: int = 0) -> None:
        super().__init__(batch_size=torch.Size(batch_size))
        decl = self.decl
        steps, holds = task["episode_steps"], (task["hold_min_steps"], task["hold_max_steps"])
        low, high = [float(v) for v in task["setpoint_low"]], [float(v) for v in task["setpoint_high"]]
        limits = [(v.low, v.high) for v in (decl.states[i] for i in decl.output_index())]
        for name, ok in (
            ("episode_steps", isinstance(steps, int) and steps >= 1),
            ("dt", task["dt"] > 0),
            ("reward_lambda", task["reward_lambda"] >= 0),
            ("setpoint_low", len(low) == len(high) == len(decl.outputs)
             and all(a <= lo < hi <= b for lo, hi, (a, b) in zip(low, high, limits))),
            ("hold_min_steps", 1 <= holds[0] <= holds[1]),
        ):  # fmt: skip
            if not ok:
                raise ValueError(f"{decl.name}: task.{name}={task[name]!r} is not allowed (the declaration's limits)")
        if setpoints not in ("random", "standard"):
            raise ValueError(f"{decl.name}: setpoints={setpoints!r}; allowed: 'random', 'standard'")
        check_size("episode_steps", steps, option="task.episode_steps")
        self.plant = decl.params(**task["plant"])
        self.episode_steps, self.dt, self.reward_lambda = int(steps), float(task["dt"]), float(task["reward_lambda"])
        self.setpoint_range, self.hold_steps, self.setpoints = (low, high), holds, setpoints
        self.outputs = torch.tensor(decl.output_index())
        self.du_max = torch.tensor(decl.du_max)
        self.error_scale = torch.tensor([o.error_scale for o in decl.outputs])
        self.x_low, self.x_high = (torch.tensor([getattr(v, k) for v in decl.states]) for k in ("low", "high"))
        self.u_low, self.u_high = (torch.tensor([getattr(v, k) for v in decl.inputs]) for k in ("low", "high"))
        self._generator = torch.Generator().manual_seed(int(seed))
        shape, n_x, n_u, n_y = self.batch_size, len(decl.states), len(decl.inputs), len(decl.outputs)
        self.observation_spec = Composite(
            plant=Composite(
                x=Bounded(self.x_low.expand(*shape, n_x), self.x_high.expand(*shape, n_x), shape=(*shape, n_x)),
                u=Bounded(self.u_low.expand(*shape, n_u), self.u_high.expand(*shape, n_u), shape=(*shape, n_u)),
                y=Unbounded(shape=(*shape, n_y)),
                shape=shape,
            ),
            setpoint=Composite(y=Unbounded(shape=(*shape, n_y)), shape=shape),
            time_step=Unbounded(shape=(*shape, 1), dtype=torch.int64),
            shape=shape,
        )
        self.action_spec = Bounded(
            -self.du_max.expand(*shape, n_u), self.du_max.expand(*shape, n_u), shape=(*shape, n_u)
        )
        self.reward_spec = Unbounded(shape=(*shape, 1))
        self.done_spec = Composite(done=Categorical(2, shape=(*shape, 1), dtype=torch.bool),
                                   terminated=Categorical(2, shape=(*shape, 1), dtype=torch.bool), shape=shape)  # fmt: skip
        self.schedule = torch.zeros(*shape, self.episode_steps, n_y)

    fixed_schedules: torch.Tensor | None = None  # [N, steps, O]: a full reset's schedules, given (psvrl's tuner)

    def _schedules(self, n: int) -> torch.Tensor:
        """``n`` schedules ``[n, steps, O]``: the standard one, or uniform setpoints held a random number of steps."""
        if self.fixed_schedules is not None and self.fixed_schedules.shape[0] == n:
            return self.fixed_schedules.clone()
        n_y = len(self.decl.outputs)
        if self.setpoints == "standard":
            t = torch.arange(self.episode_steps, dtype=torch.float64) * self.dt
            out = torch.zeros(self.episode_steps, n_y)
            for j, output in enumerate(self.decl.outputs):
                rows = torch.tensor(output.standard, dtype=torch.float64)
                idx = (torch.searchsorted(rows[:, 0].contiguous(), t, right=True) - 1).clamp_min(0)
                out[:, j] = rows[idx, 1].float()
            return out.expand(n, -1, -1).clone()
        low, high = (torch.tensor(v) for v in self.setpoint_range)
        segments = self.episode_steps // self.hold_steps[0] + 1
        values = low + (high - low) * torch.rand(n, segments, n_y, generator=self._generator)
        holds = torch.randint(self.hold_steps[0], self.hold_steps[1] + 1, (n, segments), generator=self._generator)
        t = torch.arange(self.episode_steps).expand(n, -1).contiguous()
        segment = torch.searchsorted(holds.cumsum(-1), t, right=True).clamp_max(segments - 1)
        return values.gather(1, segment.unsqueeze(-1).expand(-1, -1, n_y))

    def _setpoint_at(self, t: torch.Tensor) -> torch.Tensor:
        idx = t.clamp_max(self.episode_steps - 1)  # past the schedule's end the last value holds
        return torch.gather(
            self.schedule, -2, idx.unsqueeze(-1).expand(*idx.shape[:-1], 1, self.schedule.shape[-1])
        ).squeeze(-2)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        shape = self.batch_size
        mask, n = reset_rows(tensordict, shape)
        schedule = self._schedules(n)
        x0, u0 = self.decl.steady_state(schedule[:, 0], self.plant)
        fresh = {("plant", "x"): x0.float(), ("plant", "u"): u0.float().clamp(self.u_low, self.u_high),
                 "time_step": torch.zeros(n, 1, dtype=torch.int64)}  # fmt: skip
        values = merge_reset_rows(tensordict, fresh, mask, shape)
        if shape:
            self.schedule[mask] = schedule
        else:
            self.schedule = schedule[0].clone()
        out = TensorDict(values, batch_size=shape)
        out["plant", "y"] = out["plant", "x"][..., self.outputs]
        out["setpoint", "y"] = self._setpoint_at(out["time_step"])
        out["done"] = torch.zeros(*shape, 1, dtype=torch.bool)
        out["terminated"] = torch.zeros(*shape, 1, dtype=torch.bool)
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        move = tensordict["action"].clamp(-self.du_max, self.du_max)
        u = (tensordict["plant", "u"] + move).clamp(self.u_low, self.u_high)
        x = self.decl.step(tensordict["plant", "x"], u, self.plant, self.dt).clamp(self.x_low, self.x_high)
        y = x[..., self.outputs]
        error = (tensordict["setpoint", "y"] - y) / self.error_scale
        reward = -(error**2).sum(-1, keepdim=True) - (self.reward_lambda * move.abs() / self.du_max).sum(
            -1, keepdim=True
        )
        t = tensordict["time_step"] + 1
        done = torch.zeros_like(reward, dtype=torch.bool)
        return TensorDict({"plant": {"x": x, "u": u, "y": y}, "setpoint": {"y": self._setpoint_at(t)}, "time_step": t,
                           "reward": reward, "done": done, "terminated": done.clone()}, batch_size=self.batch_size)  # fmt: skip

    def command_map(self) -> dict:
        """How the action becomes the inputs, for a controller outside psvrl (:mod:`psvrl.export`)."""
        return {"op": "increment", "action": "action", "held": "plant.u", "command": "plant.u",
                "action_low": (-self.du_max).tolist(), "action_high": self.du_max.tolist(),
                "scale": [1.0] * len(self.decl.inputs), "low": self.u_low.tolist(), "high": self.u_high.tolist()}  # fmt: skip

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))


INTEGRAL_TAU_STEPS = 12  # the error integral's time constant in steps: an error held 12 steps adds itself


class ServoPI(TensorDictModuleBase):
    """The declared PI: ``du_{input(j)} = kp_j (e_j - e_prev,j) + kp_j dt / ti_j e_j``, clipped to ``du_max``.

    ``kp``/``ti`` (``[O]``, or ``[N, O]``: one gain set per env copy, as :func:`tune_loops`
    runs them) replace the declared gains.
    """

    in_keys = [("setpoint", "error"), ("setpoint", "error_previous")]
    out_keys = ["action"]

    def __init__(
        self, decl: ServoTask, dt: float, kp: torch.Tensor | None = None, ti: torch.Tensor | None = None
    ) -> None:
        super().__init__()
        inputs = [v.name for v in decl.inputs]
        self.pairing = torch.zeros(len(decl.outputs), len(inputs))
        for j, loop in enumerate(decl.loops):
            self.pairing[j, inputs.index(loop.input)] = 1.0
        self.kp = torch.tensor([loop.kp for loop in decl.loops]) if kp is None else torch.as_tensor(kp).float()
        ti = torch.tensor([loop.ti for loop in decl.loops]) if ti is None else torch.as_tensor(ti).float()
        self.ki = self.kp * dt / ti
        self.bound = torch.tensor(decl.du_max)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        e = tensordict["setpoint", "error"]
        per_loop = self.kp * (e - tensordict["setpoint", "error_previous"]) + self.ki * e
        tensordict.set("action", (per_loop @ self.pairing).clamp(-self.bound, self.bound))
        return tensordict


def declared(name: str) -> ServoTask:
    """The declaration of the registered servo task ``name``; a ValueError names the declared tasks."""
    from psvrl.tasks import get_task

    get_task(name)
    if name not in _DECLARED:
        raise ValueError(f"task {name!r} is not a declared servo task; declared: {sorted(_DECLARED)}")
    return _DECLARED[name][0]


TUNE_SEED = 31_415  # the tuner's training schedules: not the validation or the held-out seed
TUNE_FACTORS = (0.25, 0.5, 0.71, 1.0, 1.41, 2.0, 4.0)  # the grid around the declared gains, Kp and Ti alike


@torch.no_grad()
def tune_loops(name: str, *, schedules: int = 4, factors: Sequence[float] = TUNE_FACTORS, seed: int = TUNE_SEED,
               rounds: int = 2, task: Mapping | None = None) -> dict:  # fmt: skip
    """Tune the declared PI of servo task ``name`` on random *training* schedules (seed ``seed``).

    Coordinate search: loop by loop (``rounds`` passes over the loops), every ``(Kp, Ti)`` of
    ``factors`` x the loop's present gains (the declared ones at first) is run at once in one
    batched env, the other loops held; the score is the sum over outputs of the tracking MSE in
    units of each output's ``error_scale`` squared (what the reward weighs), averaged over the
    ``schedules``, every gain set on the same schedules. Returns the declared and the best gains
    with their scores and MSEs; nothing is changed (the declaration's gains are the user's to edit).
    """
    import itertools

    from psvrl.rollouts import deterministic_rollout

    decl = declared(name)
    config = _as_dict(task) if task is not None else dataclasses.asdict(servo_schema(name)())
    pairs = list(itertools.product(factors, repeat=2))
    check_size("episodes", len(pairs) * schedules, option="--schedules x len(factors) ** 2")
    factory = _EnvFactory(name)
    drawn = factory(config, num_envs=schedules, seed=int(seed), setpoints="random").base_env._schedules(schedules)

    def run(kp: torch.Tensor, ti: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Score ``[G]`` and MSE ``[G, O]`` of ``G`` gain sets (``kp``, ``ti``: ``[G, O]``)."""
        g = kp.shape[0]
        env = factory(config, num_envs=g * schedules, seed=int(seed), setpoints="random")
        base = env.base_env
        base.fixed_schedules = drawn.repeat(g, 1, 1)
        policy = ServoPI(decl, base.dt, kp=kp.repeat_interleave(schedules, 0), ti=ti.repeat_interleave(schedules, 0))
        rollout = deterministic_rollout(env, policy, base.episode_steps)
        error = rollout["setpoint", "y"] - rollout["next", "plant", "y"]
        mse = error.pow(2).mean(-2).reshape(g, schedules, -1).mean(1)
        return (mse / base.error_scale**2).sum(-1), mse

    kp = torch.tensor([[loop.kp for loop in decl.loops]])
    ti = torch.tensor([[loop.ti for loop in decl.loops]])
    score0, mse0 = run(kp, ti)
    best_score, best_mse = score0[0], mse0[0]
    for _ in range(int(rounds)):
        for j in range(len(decl.loops)):
            f = torch.tensor(pairs)
            kps, tis = kp.repeat(len(pairs), 1), ti.repeat(len(pairs), 1)
            kps[:, j] *= f[:, 0]
            tis[:, j] *= f[:, 1]
            score, mse = run(kps, tis)
            i = int(score.argmin())
            if float(score[i]) < float(best_score):
                kp, ti, best_score, best_mse = kps[i : i + 1], tis[i : i + 1], score[i], mse[i]

    def row(k: torch.Tensor, t: torch.Tensor, score: torch.Tensor, mse: torch.Tensor) -> dict:
        gains = [{"output": loop.output, "input": loop.input, "kp": float(k[0, j]), "ti": float(t[0, j])}
                 for j, loop in enumerate(decl.loops)]  # fmt: skip
        return {
            "gains": gains,
            "score": float(score),
            "mse": {o.state: float(mse[j]) for j, o in enumerate(decl.outputs)},
        }

    declared_kp = torch.tensor([[loop.kp for loop in decl.loops]])
    declared_ti = torch.tensor([[loop.ti for loop in decl.loops]])
    return {"task": name, "schedules": schedules, "seed": seed, "factors": list(factors), "rounds": rounds,
            "candidates": len(pairs), "declared": row(declared_kp, declared_ti, score0[0], mse0[0]),
            "best": row(kp, ti, best_score, best_mse)}  # fmt: skip


def servo_schema(name: str) -> type:
    """The config schema of the declared servo task ``name``."""
    from psvrl.tasks import get_task

    declared(name)
    return get_task(name).schema


def _metrics(decl: ServoTask) -> Callable[[TensorDictBase], dict]:
    def metrics(rollout: TensorDictBase) -> dict:
        """Per output: MSE and IAE (the sum of |e| over the samples), ``e = y_sp(t) - y(t + 1)``; per
        input: the variance of the input in force; the return. Means over leading episodes."""
        error = rollout["setpoint", "y"] - rollout["next", "plant", "y"]
        u = rollout["next", "plant", "u"]
        out = {o.state: {"mse": float((error[..., j] ** 2).mean()), "iae": float(error[..., j].abs().sum(-1).mean())}
               for j, o in enumerate(decl.outputs)}  # fmt: skip
        out |= {f"{v.name}_var": float(u[..., i].var(dim=-1).mean()) for i, v in enumerate(decl.inputs)}
        out["episode_return"] = float(rollout["next", "reward"].sum(dim=(-2, -1)).mean())
        return out

    return metrics


def _series_metrics(decl: ServoTask) -> Callable[[Mapping[str, np.ndarray]], dict]:
    def series_metrics(series: Mapping[str, np.ndarray]) -> dict:
        """:func:`_metrics`'s figures from one recorded episode's series (float64)."""
        out = {}
        for o in decl.outputs:
            error = series[f"setpoint/{o.state}"] - series[f"state/{o.state}"][1:]
            out[o.state] = {"mse": float(np.mean(error**2)), "iae": float(np.abs(error).sum())}
        out |= {f"{v.name}_var": float(np.var(series[f"input/{v.name}"][1:], ddof=1)) for v in decl.inputs}
        out["episode_return"] = float(series["reward"].sum())
        return out

    return series_metrics


_DECLARED: dict[str, tuple[ServoTask, type]] = {}  # name -> (declaration, its env class)


@dataclass(frozen=True)
class _EnvFactory:
    """``TaskSpec.make_env`` of a declared task: picklable by the task's name (a collector's
    worker process finds the declaration again through the task registry)."""

    name: str

    def __call__(
        self, task: Any, *, num_envs: int = 0, seed: int = 0, setpoints: str | None = None, device: Any = "cpu"
    ):
        from psvrl.tasks import get_task

        get_task(self.name)  # imports the declaring module where this process has not yet
        decl, env_type = _DECLARED[self.name]
        task = _as_dict(task)
        env = env_type(
            task, batch_size=(num_envs,) if num_envs else (), setpoints=setpoints or task["setpoints"], seed=seed
        )
        limit = 10.0 * float(max(o.error_scale for o in decl.outputs))
        loc, scale = _observation_norm(decl)
        return TransformedEnv(env, Compose(
            StepCounter(max_steps=int(task["episode_steps"])),
            TrackingError(("setpoint", "y"), ("plant", "y")),
            ErrorIntegral(dt=float(task["dt"]), tau=INTEGRAL_TAU_STEPS * float(task["dt"]), limit=limit),
            PreviousError(),
            CatTensors(in_keys=list(OBSERVATION_KEYS), out_key="observation", del_keys=False, sort=False),
            ObservationNorm(loc=loc, scale=scale, in_keys=["observation"], standard_normal=True),
            RewardSum(),
        ))  # fmt: skip


OBSERVATION_KEYS = (
    ("plant", "x"),
    ("plant", "u"),
    ("setpoint", "y"),
    ("setpoint", "error"),
    ("setpoint", "error_integral"),
)


def _observation_norm(decl: ServoTask) -> tuple[torch.Tensor, torch.Tensor]:
    """``(loc, scale)`` of the flat observation: the variables by their norms, setpoints as their outputs, errors by 2 error scales."""
    states = {v.name: v for v in decl.states}
    norms = [v.norm() for v in decl.states] + [v.norm() for v in decl.inputs]
    norms += [states[o.state].norm() for o in decl.outputs]
    norms += [(0.0, 2.0 * o.error_scale) for o in decl.outputs] * 2  # the errors, then their integrals
    loc, scale = zip(*norms)
    return torch.tensor(loc, dtype=torch.float32), torch.tensor(scale, dtype=torch.float32)


def _constant(value: float) -> Callable[[Mapping[str, Any]], float]:
    """A recording constraint's ``value(task)``: a declared limit, whatever the task."""
    return lambda task: float(value)


def register_servo_task(decl: ServoTask) -> TaskSpec:
    """Make the whole task of ``decl`` (module docstring), register it and its Hydra node; returns its TaskSpec."""
    from hydra.core.config_store import ConfigStore

    spec = servo_task_spec(decl)
    register_task(spec)
    # the task's Hydra node: task=NAME composes the schema's defaults, no YAML (one source per fact)
    ConfigStore.instance().store(group="task", name=decl.name, node=spec.schema)
    return spec


def servo_task_spec(decl: ServoTask) -> TaskSpec:
    """The TaskSpec of ``decl``, not registered (:func:`register_servo_task` registers it)."""
    from psvrl.modules.models import LoopGains
    from psvrl.recording import Constraint, Plot, RecordingSpec, Series
    from psvrl.tables import CohortSpec, Column, ComparisonSpec, ReportSpec, TrackedOutput

    schema = _schema(decl)
    env_type = type(
        f"{schema.__name__.removesuffix('TaskConfig')}Env", (ServoEnv,), {"decl": decl, "__module__": __name__}
    )
    _DECLARED[decl.name] = (decl, env_type)
    make_env = _EnvFactory(decl.name)

    metrics = _metrics(decl)

    def format_table(result: dict) -> str:
        rows = [f"| {o.state} | {result[o.state]['mse']:.4g} | {result[o.state]['iae']:.4g} |" for o in decl.outputs]
        return "\n".join(
            ["| output | MSE | IAE |", "|---|---|---|", *rows, f"episode return: {result['episode_return']:.2f}"]
        )

    def pi(task: Mapping, env: Any, options: Any = None) -> tuple:
        gains = ", ".join(f"{loop.output}<-{loop.input}: Kp={loop.kp:g}, Ti={loop.ti:g} s" for loop in decl.loops)
        return env, ServoPI(decl, env.base_env.dt), {"policy": "pi", "gains": gains}

    inputs = [v.name for v in decl.inputs]

    def actor_kwargs(env: Any) -> dict:
        return {
            "actuator_key": ("plant", "u"),
            "actuator_spec": env.observation_spec_unbatched["plant", "u"],
            "loop_gains": LoopGains(
                kp=tuple(loop.kp for loop in decl.loops),
                ti=tuple(loop.ti for loop in decl.loops),
                actuator_of_loop=tuple(inputs.index(loop.input) for loop in decl.loops),
            ),
            "dt": float(env.base_env.dt),
        }

    unit = {v.name: v.unit for v in (*decl.states, *decl.inputs)}
    series = [Series(f"state/{v.name}", ("plant", "x"), i, "state", v.name) for i, v in enumerate(decl.states)]
    series += [Series(f"setpoint/{o.state}", ("setpoint", "y"), j, "input", f"{o.state} setpoint", shared=True,
                      step_after=True) for j, o in enumerate(decl.outputs)]  # fmt: skip
    series += [Series(f"input/{v.name}", ("plant", "u"), i, "state", v.name) for i, v in enumerate(decl.inputs)]
    series += [
        Series(f"move/{v.name}", ("action",), i, "input", f"Δ{v.name}", step_after=True)
        for i, v in enumerate(decl.inputs)
    ]
    series += [
        Series("reward", ("reward",), 0, "outcome", "reward"),
        Series("return", ("episode_reward",), 0, "outcome", "accumulated reward"),
    ]
    constraints = [Constraint(f"{v.name}_{side}", f"{v.name} {side}", _constant(getattr(v, side)))
                   for v in decl.inputs for side in ("low", "high")]  # fmt: skip
    tracked = tuple(Plot(f"{o.state} against setpoint [{unit[o.state]}]", (f"setpoint/{o.state}", f"state/{o.state}"))
                    for o in decl.outputs)  # fmt: skip
    in_plots = tuple(
        Plot(f"{v.name} [{v.unit}]", (f"input/{v.name}",), (f"{v.name}_low", f"{v.name}_high")) for v in decl.inputs
    )
    others = tuple(
        Plot(f"{v.name} [{v.unit}]", (f"state/{v.name}",))
        for v in decl.states
        if v.name not in {o.state for o in decl.outputs}
    )
    moves = tuple(Plot(f"moves Δ{v.name} [{v.unit}/step]", (f"move/{v.name}",)) for v in decl.inputs)
    recording = RecordingSpec(
        task=decl.name, series=tuple(series), constraints=tuple(constraints),
        columns=(tracked + in_plots + others, moves + (Plot("reward per step", ("reward",)), Plot("accumulated reward", ("return",)))),
        summary=metrics,
    )  # fmt: skip
    columns = tuple(Column(f"{o.state} MSE [{unit[o.state]}²]", (o.state, "mse"), ".4g") for o in decl.outputs)
    columns += tuple(Column(f"{o.state} IAE [{unit[o.state]}]", (o.state, "iae"), ".4g") for o in decl.outputs)
    columns += (Column("return", ("episode_return",), ".1f"),)
    spec = TaskSpec(
        name=decl.name,
        schema=schema,
        make_env=make_env,
        metrics=metrics,
        format_table=format_table,
        summary_keys=(*(o.state for o in decl.outputs), "episode_return"),
        baselines={"pi": pi},
        actor_kwargs=actor_kwargs,
        recording=recording,
        base_env_type=env_type,
        cost_step_hours=lambda env: float(env.base_env.dt) / 3600.0,
        comparison=ComparisonSpec(
            columns=columns,
            outputs=tuple(TrackedOutput(o.state, (o.state, "mse"), f"{unit[o.state]}²", ".4g") for o in decl.outputs),
        ),
        report=ReportSpec(columns=columns, series_metrics=_series_metrics(decl), grid_columns=2),
        cohort=CohortSpec(summary=columns[: len(decl.outputs)], summary_what=f"{decl.outputs[0].state} MSE"),
    )
    return spec
