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
* the metrics (per output MSE and IAE, per input variance, the return; one output's at the top
  level, several nested by output) from the rollout, and the same figures from a recording's
  series (``psvrl.report``);
* the recording spec (``psvrl.record``), the comparison, report and cohort tables
  (``psvrl.compare``, ``psvrl.report``, ``psvrl.cohort``) and a gymnasium id.

A task may keep a config schema of its own (``schema``, ``settings``: the CSTR's, with its YAML),
take limits from its plant's parameters (a limit that names a parameter field) and its PI's
gains from the plant (``gains``).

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
    """A state or an input of the plant: its name (its metrics' and series' names), unit and limits.

    ``low``/``high``: numbers, or the name of a field of the plant's parameters (a limit the
    plant sets, ``task.plant.NAME``). ``loc``/``scale`` normalise it in the actor's observation
    (None: a tracked output's setpoint mid-range, else the middle of the limits, and a quarter of
    their span). ``label`` names it in tables and plots (None: its name); ``var_format`` formats
    an input's variance column.
    """

    name: str
    unit: str
    low: float | str
    high: float | str
    loc: float | None = None
    scale: float | None = None
    label: str | None = None
    var_format: str = ".4g"

    def limits(self, plant: Any) -> tuple[float, float]:
        """``(low, high)``, a plant field's value where a limit names one."""
        return tuple(float(getattr(plant, v)) if isinstance(v, str) else float(v) for v in (self.low, self.high))

    def norm(self, plant: Any, mid: float | None = None) -> tuple[float, float]:
        low, high = self.limits(plant)
        loc = self.loc if self.loc is not None else (mid if mid is not None else (low + high) / 2)
        return float(loc), float((high - low) / 4 if self.scale is None else self.scale)

    @property
    def shown(self) -> str:
        return self.name if self.label is None else self.label


def squared(unit: str) -> str:
    """The unit of a square: ``mol/L`` -> ``mol²/L²``, ``m³/s`` -> ``m⁶/s²``."""
    powers = {"²": "⁴", "³": "⁶"}
    return "/".join(f[:-1] + powers[f[-1]] if f[-1:] in powers else f + "²" for f in unit.split("/"))


@dataclass(frozen=True)
class Tracked:
    """A tracked output: the state it is, its random setpoints' range, the reward's error unit and
    the standard schedule (``(time s, setpoint)`` rows, each holding from its time on).
    ``formats``: its MSE, IAE and cohort columns' formats."""

    state: str
    setpoint_low: float
    setpoint_high: float
    error_scale: float
    standard: tuple[tuple[float, float], ...]
    formats: tuple[str, str, str] = (".4g", ".4g", ".4g")


@dataclass(frozen=True)
class Loop:
    """One loop of the baseline PI: output ``output`` on input ``input``, ``du = kp (e - e_prev) + kp dt / ti e``.

    ``kp``/``ti`` None: the declaration's ``gains`` gives them. ``note`` describes the gains
    (``policy=pi``'s ``gains`` entry).
    """

    output: str
    input: str
    kp: float | None = None
    ti: float | None = None
    note: str = "{output}<-{input}: Kp={kp:g}, Ti={ti:g} s"


@dataclass(frozen=True)
class ServoTask:
    """What a servo task is; :func:`register_servo_task` makes the task from it.

    Attributes:
        name: ``task=NAME``.
        states, inputs: the plant's variables (``("plant", "x")``, ``("plant", "u")`` in this order).
        outputs: the tracked outputs, in order (one PI loop each).
        loops: the baseline PI, one :class:`Loop` per output, in the outputs' order.
        params: the plant's parameter dataclass (float fields; ``task.plant.*``).
        step: ``step(x [..., S], u [..., I], params, dt, **step_options) -> x'``, one control
            step of the plant (``params`` the parameter dataclass instance; the result is
            clipped to the states' limits; ``step_options`` from the task's settings).
        steady_state: ``steady_state(y_sp [..., O], params) -> (x [..., S], u [..., I])``, where an
            episode starts (the first setpoint held; ``initial="random"``: a random output's).
        du_max: the largest move of each input per step (the action's bounds).
        dt: seconds per control step; episode_steps, hold_steps (a random setpoint's hold,
            min and max steps), reward_lambda, initial (``nominal``: the first setpoint's steady
            state; ``random``: a random one in the setpoint ranges): the defaults of their task fields.
        gains: ``gains(params, dt) -> ((kp, ti), ...)``, the PI's gains where the plant sets them
            (None: the loops' own).
        integral_tau: the error integral's time constant in seconds (None: 12 control steps).
        schema, settings, option_names: a task with a config schema of its own (None: one is
            made from the declaration): ``settings(task) -> dict`` gives the env's settings
            (:func:`settings`' keys) from its config, ``option_names`` the schema's name of a
            setting where they differ (for the errors).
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
    initial: str = "nominal"
    gains: Callable[[Any, float], Sequence[tuple[float, float]]] | None = None
    integral_tau: float | None = None
    schema: type | None = None
    settings: Callable[[dict], dict] | None = None
    option_names: tuple[tuple[str, str], ...] = ()
    source: str = ""

    def __post_init__(self) -> None:
        names = [v.name for v in self.states]
        fields = {f.name for f in dataclasses.fields(self.params)}
        problems = []
        if len(self.du_max) != len(self.inputs):
            problems.append(f"du_max={self.du_max} needs one entry per input")
        unknown = [o.state for o in self.outputs if o.state not in names]
        if unknown:
            problems.append(f"outputs {unknown} are not states; states: {names}")
        pairing = [(loop.output, loop.input) for loop in self.loops]
        wanted = [o.state for o in self.outputs]
        if [p[0] for p in pairing] != wanted or any(p[1] not in [v.name for v in self.inputs] for p in pairing):
            problems.append(f"loops {pairing} must pair each output {wanted} with an input")
        if self.gains is None and any(loop.kp is None or loop.ti is None for loop in self.loops):
            problems.append("a loop without kp and ti needs the declaration's gains")
        for v in (*self.states, *self.inputs):
            named = [limit for limit in (v.low, v.high) if isinstance(limit, str) and limit not in fields]
            if named:
                problems.append(f"{v.name}'s limits {named} are not fields of {self.params.__name__}: {sorted(fields)}")
            infinite = any(isinstance(x, float) and not np.isfinite(x) for x in (v.low, v.high))
            if infinite and (v.loc is None or v.scale is None):
                problems.append(f"{v.name} has an infinite limit: give its loc and scale")
        if self.initial not in INITIAL:
            problems.append(f"initial={self.initial!r}; allowed: {INITIAL}")
        if problems:
            raise ValueError(f"ServoTask {self.name!r}: " + "; ".join(problems))

    def output_index(self) -> list[int]:
        names = [v.name for v in self.states]
        return [names.index(o.state) for o in self.outputs]

    def loop_gains(self, plant: Any, dt: float) -> list[tuple[float, float]]:
        """Each loop's ``(kp, ti)``: the declared ones, or ``gains(plant, dt)``."""
        if self.gains is None:
            return [(float(loop.kp), float(loop.ti)) for loop in self.loops]
        return [(float(kp), float(ti)) for kp, ti in self.gains(plant, dt)]

    def gains_note(self, gains: Sequence[tuple[float, float]]) -> str:
        return ", ".join(
            loop.note.format(output=loop.output, input=loop.input, kp=kp, ti=ti)
            for loop, (kp, ti) in zip(self.loops, gains)
        )


INITIAL = ("nominal", "random")
OBSERVATIONS = ("error_integral", "error")  # the flat observation with or without the error integral


def _schema(decl: ServoTask) -> type:
    """The task's config dataclass: ``task.plant.*`` and the episode and schedule fields."""
    if decl.schema is not None:
        return decl.schema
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
        ("initial", str, decl.initial),  # nominal | random
        ("setpoints", str, "random"),  # random | standard
        ("eval_setpoints", str, "standard"),
        ("observation", str, "error_integral"),  # error_integral | error
    ]
    return dataclasses.make_dataclass(
        f"{decl.name.title().replace('_', '')}TaskConfig",
        fields,
        namespace={"__doc__": f"The {decl.name} servo task (psvrl.tasks.servo). {decl.source}"},
    )


def settings(decl: ServoTask, task: Mapping) -> dict:
    """The env's settings from a task config: its fields (through ``decl.settings``), with
    ``du_max`` and ``error_scale`` (lists) from the declaration where the config has none,
    ``initial``, ``observation`` and ``step_options`` (the ``step``'s keyword arguments)."""
    out = dict(decl.settings(task) if decl.settings is not None else task)
    out.setdefault("du_max", [float(v) for v in decl.du_max])
    out.setdefault("error_scale", [float(o.error_scale) for o in decl.outputs])
    out.setdefault("initial", decl.initial)
    out.setdefault("observation", "error_integral")
    out.setdefault("step_options", {})
    return out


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
        cfg = settings(decl, task)
        self.plant = decl.params(**cfg["plant"])
        steps, holds = cfg["episode_steps"], (cfg["hold_min_steps"], cfg["hold_max_steps"])
        low, high = [float(v) for v in cfg["setpoint_low"]], [float(v) for v in cfg["setpoint_high"]]
        limits = [decl.states[i].limits(self.plant) for i in decl.output_index()]
        n_x, n_u, n_y = len(decl.states), len(decl.inputs), len(decl.outputs)
        for name, ok in (
            ("episode_steps", isinstance(steps, int) and steps >= 1),
            ("dt", cfg["dt"] > 0),
            ("reward_lambda", cfg["reward_lambda"] >= 0),
            ("du_max", len(cfg["du_max"]) == n_u and all(v > 0 for v in cfg["du_max"])),
            ("error_scale", len(cfg["error_scale"]) == n_y and all(v > 0 for v in cfg["error_scale"])),
            ("setpoint_low", len(low) == len(high) == n_y
             and all(a < lo < hi < b for lo, hi, (a, b) in zip(low, high, limits))),
            ("hold_min_steps", 1 <= holds[0] <= holds[1]),
            ("initial", cfg["initial"] in INITIAL),
            ("observation", cfg["observation"] in OBSERVATIONS),
        ):  # fmt: skip
            if not ok:
                key = dict(decl.option_names).get(name, name)
                raise ValueError(
                    f"{decl.name}: task.{key}={task.get(key, cfg[name])!r} is not allowed (the declaration's "
                    f"limits; setpoint ranges strictly inside their outputs' {limits}; initial in {INITIAL}, "
                    f"observation in {OBSERVATIONS})"
                )
        if setpoints not in ("random", "standard"):
            raise ValueError(f"{decl.name}: setpoints={setpoints!r}; allowed: 'random', 'standard'")
        check_size("episode_steps", steps, option="task.episode_steps")
        self.episode_steps, self.dt, self.reward_lambda = int(steps), float(cfg["dt"]), float(cfg["reward_lambda"])
        self.setpoint_range, self.hold_steps, self.setpoints = (low, high), holds, setpoints
        # a fixed schedule starts at the steady state of its first setpoint
        self.initial = cfg["initial"] if setpoints == "random" else "nominal"
        self.observation = cfg["observation"]
        self.step_options = dict(cfg["step_options"])
        self.outputs = torch.tensor(decl.output_index())
        self.du_max = torch.tensor([float(v) for v in cfg["du_max"]])
        self.error_scale = torch.tensor([float(v) for v in cfg["error_scale"]])
        bounds = [[v.limits(self.plant) for v in group] for group in (decl.states, decl.inputs)]
        (self.x_low, self.x_high), (self.u_low, self.u_high) = (torch.tensor(b).T for b in bounds)
        self._generator = torch.Generator().manual_seed(int(seed))
        shape = self.batch_size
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

    def _uniform(self, u: torch.Tensor) -> torch.Tensor:
        """``u`` (``[..., O]``, uniform in [0, 1)) mapped onto each output's setpoint range (Python-float arithmetic)."""
        low, high = self.setpoint_range
        return torch.stack([lo + (hi - lo) * u[..., j] for j, (lo, hi) in enumerate(zip(low, high))], dim=-1)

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
        segments = self.episode_steps // self.hold_steps[0] + 1
        values = self._uniform(torch.rand(n, segments, n_y, generator=self._generator))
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
        y0 = schedule[:, 0]
        if self.initial == "random":
            y0 = self._uniform(torch.rand(n, y0.shape[-1], generator=self._generator))
        x0, u0 = self.decl.steady_state(y0, self.plant)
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
        x = self.decl.step(tensordict["plant", "x"], u, self.plant, self.dt, **self.step_options)
        x = x.clamp(self.x_low, self.x_high)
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
                "scale": [1.0] * len(self.decl.inputs), "low": self.u_low.tolist(), "high": self.u_high.tolist(),
                "unit": self.units()["plant.u"]}  # fmt: skip

    def units(self) -> dict[str, str]:
        """The units of the env's keys, by their export names (``"plant.x"``: ``"C_A mol/L, T K"``)."""
        decl = self.decl
        states = {v.name: v for v in decl.states}

        def of(variables) -> str:
            return ", ".join(f"{v.shown} {v.unit}" for v in variables)

        tracked = of(states[o.state] for o in decl.outputs)
        return {"plant.x": of(decl.states), "plant.u": of(decl.inputs), "plant.y": tracked, "setpoint.y": tracked,
                "setpoint.error": tracked, "setpoint.error_previous": tracked,
                "setpoint.error_integral": tracked}  # fmt: skip

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))


INTEGRAL_TAU_STEPS = 12  # the error integral's time constant in steps: an error held 12 steps adds itself


class ServoPI(TensorDictModuleBase):
    """The declared PI: ``du_{input(j)} = kp_j (e_j - e_prev,j) + kp_j dt / ti_j e_j``, clipped to ``du_max``.

    ``kp``/``ti``: ``[O]`` (one gain per loop, :meth:`ServoTask.loop_gains`), or ``[N, O]``: one
    gain set per env copy, as :func:`tune_loops` runs them. ``kp dt / ti`` is formed in float64.
    """

    in_keys = [("setpoint", "error"), ("setpoint", "error_previous")]
    out_keys = ["action"]

    def __init__(self, decl: ServoTask, dt: float, kp: Any, ti: Any, du_max: Sequence[float] | None = None) -> None:
        super().__init__()
        inputs = [v.name for v in decl.inputs]
        self.pairing = torch.zeros(len(decl.outputs), len(inputs))
        for j, loop in enumerate(decl.loops):
            self.pairing[j, inputs.index(loop.input)] = 1.0
        kp, ti = torch.as_tensor(kp, dtype=torch.float64), torch.as_tensor(ti, dtype=torch.float64)
        self.kp, self.ki = kp.float(), (kp * float(dt) / ti).float()
        self.bound = torch.tensor(decl.du_max if du_max is None else [float(v) for v in du_max])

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
    probe = factory(config, num_envs=schedules, seed=int(seed), setpoints="random").base_env
    drawn = probe._schedules(schedules)
    start = decl.loop_gains(probe.plant, probe.dt)

    def run(kp: torch.Tensor, ti: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Score ``[G]`` and MSE ``[G, O]`` of ``G`` gain sets (``kp``, ``ti``: ``[G, O]``)."""
        g = kp.shape[0]
        env = factory(config, num_envs=g * schedules, seed=int(seed), setpoints="random")
        base = env.base_env
        base.fixed_schedules = drawn.repeat(g, 1, 1)
        policy = ServoPI(decl, base.dt, kp.repeat_interleave(schedules, 0), ti.repeat_interleave(schedules, 0),
                         base.du_max.tolist())  # fmt: skip
        rollout = deterministic_rollout(env, policy, base.episode_steps)
        error = rollout["setpoint", "y"] - rollout["next", "plant", "y"]
        mse = error.pow(2).mean(-2).reshape(g, schedules, -1).mean(1)
        return (mse / base.error_scale**2).sum(-1), mse

    kp = torch.tensor([[g[0] for g in start]], dtype=torch.float64)
    ti = torch.tensor([[g[1] for g in start]], dtype=torch.float64)
    score0, mse0 = run(kp, ti)
    best_score, best_mse = score0[0], mse0[0]
    for _ in range(int(rounds)):
        for j in range(len(decl.loops)):
            f = torch.tensor(pairs, dtype=torch.float64)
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

    declared_kp = torch.tensor([[g[0] for g in start]], dtype=torch.float64)
    declared_ti = torch.tensor([[g[1] for g in start]], dtype=torch.float64)
    return {"task": name, "schedules": schedules, "seed": seed, "factors": list(factors), "rounds": rounds,
            "candidates": len(pairs), "declared": row(declared_kp, declared_ti, score0[0], mse0[0]),
            "best": row(kp, ti, best_score, best_mse)}  # fmt: skip


def servo_schema(name: str) -> type:
    """The config schema of the declared servo task ``name``."""
    from psvrl.tasks import get_task

    declared(name)
    return get_task(name).schema


def _nest(decl: ServoTask, per_output: list[dict]) -> dict:
    """The metrics' layout: one tracked output's ``mse``/``iae`` at the top level, several by output name."""
    if len(decl.outputs) == 1:
        return dict(per_output[0])
    return {o.state: figures for o, figures in zip(decl.outputs, per_output)}


def _metrics(decl: ServoTask) -> Callable[[TensorDictBase], dict]:
    def metrics(rollout: TensorDictBase) -> dict:
        """Per output: MSE and IAE (the sum of |e| over the samples), ``e = y_sp(t) - y(t + 1)``; per
        input: the variance of the input in force; the return. Means over leading episodes."""
        error = rollout["setpoint", "y"] - rollout["next", "plant", "y"]
        u = rollout["next", "plant", "u"]
        out = _nest(decl, [{"mse": float((error[..., j] ** 2).mean()), "iae": float(error[..., j].abs().sum(-1).mean())}
                           for j in range(len(decl.outputs))])  # fmt: skip
        out |= {f"{v.name}_var": float(u[..., i].var(dim=-1).mean()) for i, v in enumerate(decl.inputs)}
        out["episode_return"] = float(rollout["next", "reward"].sum(dim=(-2, -1)).mean())
        return out

    return metrics


def _series_metrics(decl: ServoTask) -> Callable[[Mapping[str, np.ndarray]], dict]:
    def series_metrics(series: Mapping[str, np.ndarray]) -> dict:
        """:func:`_metrics`'s figures from one recorded episode's series (float64)."""
        errors = [series[f"setpoint/{o.state}"] - series[f"state/{o.state}"][1:] for o in decl.outputs]
        out = _nest(decl, [{"mse": float(np.mean(e**2)), "iae": float(np.abs(e).sum())} for e in errors])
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
        dt = env.dt
        # the observation's scales are the declaration's (the reward's unit may be overridden, not these)
        limit = 10.0 * max(float(o.error_scale) for o in decl.outputs)  # the integral's clamp: 10 error scales
        tau = INTEGRAL_TAU_STEPS * dt if decl.integral_tau is None else float(decl.integral_tau)
        keys = [key for key in OBSERVATION_KEYS if env.observation == "error_integral" or key[-1] != "error_integral"]
        loc, scale = _observation_norm(decl, env, limit, keys)
        return TransformedEnv(env, Compose(
            StepCounter(max_steps=env.episode_steps),
            TrackingError(("setpoint", "y"), ("plant", "y")),
            ErrorIntegral(dt=dt, tau=tau, limit=limit),
            PreviousError(),
            CatTensors(in_keys=keys, out_key="observation", del_keys=False, sort=False),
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


def _observation_norm(decl: ServoTask, env: ServoEnv, limit: float, keys: list) -> tuple:
    """``(loc, scale)`` of the flat observation of ``keys``: the variables by their norms (a tracked
    output's loc is its setpoint mid-range), setpoints as their outputs, errors by 2 declared
    error scales, their integrals by half the integral's clamp."""
    states = {v.name: v for v in decl.states}
    mid = {o.state: (lo + hi) / 2 for o, lo, hi in zip(decl.outputs, *env.setpoint_range)}
    tracked = [states[o.state].norm(env.plant, mid[o.state]) for o in decl.outputs]
    norms = {
        "x": [v.norm(env.plant, mid.get(v.name)) for v in decl.states],
        "u": [v.norm(env.plant) for v in decl.inputs],
        "y": tracked,
        "error": [(0.0, 2.0 * float(o.error_scale)) for o in decl.outputs],
        "error_integral": [(0.0, limit / 2)] * len(decl.outputs),
    }
    loc, scale = zip(*(pair for key in keys for pair in norms[key[-1]]))
    return torch.tensor(loc, dtype=torch.float32), torch.tensor(scale, dtype=torch.float32)


def _limit_value(decl: ServoTask, v: Variable, side: str) -> Callable[[Mapping[str, Any]], float]:
    """A recording constraint's ``value(task)``: a variable's declared limit, or the plant field it names."""
    limit = getattr(v, side)
    if isinstance(limit, str):
        return lambda task: float(settings(decl, _as_dict(task))["plant"][limit])
    return lambda task: float(limit)


def register_servo_task(decl: ServoTask) -> TaskSpec:
    """Make the whole task of ``decl`` (module docstring), register it and its Hydra node; returns its TaskSpec."""
    from hydra.core.config_store import ConfigStore

    spec = servo_task_spec(decl)
    register_task(spec)
    # the task's Hydra node: task=NAME composes the schema's defaults, no YAML (one source per fact);
    # a task with a schema of its own has its YAML (checked equal to the schema by a test)
    if decl.schema is None:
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
    label = {v.name: v.shown for v in (*decl.states, *decl.inputs)}
    unit = {v.name: v.unit for v in (*decl.states, *decl.inputs)}
    path = (lambda o, key: (key,)) if len(decl.outputs) == 1 else (lambda o, key: (o.state, key))
    columns = tuple(Column(f"{label[o.state]} MSE [{squared(unit[o.state])}]", path(o, "mse"), o.formats[0])
                    for o in decl.outputs)  # fmt: skip
    columns += tuple(Column(f"{label[o.state]} IAE [{unit[o.state]}]", path(o, "iae"), o.formats[1])
                     for o in decl.outputs)  # fmt: skip
    columns += tuple(Column(f"{v.shown} variance [{squared(v.unit)}]", (f"{v.name}_var",), v.var_format)
                     for v in decl.inputs)  # fmt: skip
    columns += (Column("return", ("episode_return",), ".1f"),)

    def format_table(result: dict) -> str:
        """The evaluation's table: one output with its units in the header, several with theirs in the rows."""

        def cell(c: Column) -> str:
            value = result
            for k in c.path:
                value = value[k]
            return format(value, c.fmt)

        n_y = len(decl.outputs)
        if n_y == 1:
            u = unit[decl.outputs[0].state]
            heads = ["variable", f"MSE [{squared(u)}]", f"IAE [{u}]", *(c.header for c in columns[2:-1])]
            rows = [[label[decl.outputs[0].state], *(cell(c) for c in columns[:-1])]]
        else:
            heads = ["output", "MSE", "IAE"]
            rows = [[f"{label[o.state]} [{unit[o.state]}]", cell(columns[j]), cell(columns[n_y + j])]
                    for j, o in enumerate(decl.outputs)]  # fmt: skip
            rows += [[c.header, cell(c), ""] for c in columns[2 * n_y : -1]]
        lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
        lines += ["| " + " | ".join(row) + " |" for row in rows]
        return "\n".join([*lines, f"episode return: {result['episode_return']:.2f}"])

    def pi(task: Mapping, env: Any, options: Any = None) -> tuple:
        base = env.base_env
        gains = decl.loop_gains(base.plant, base.dt)
        policy = ServoPI(decl, base.dt, [g[0] for g in gains], [g[1] for g in gains], base.du_max.tolist())
        return env, policy, {"policy": "pi", "gains": decl.gains_note(gains)}

    inputs = [v.name for v in decl.inputs]

    def actor_kwargs(env: Any) -> dict:
        base = env.base_env
        gains = decl.loop_gains(base.plant, base.dt)
        return {
            "actuator_key": ("plant", "u"),
            "actuator_spec": env.observation_spec_unbatched["plant", "u"],
            "loop_gains": LoopGains(
                kp=tuple(g[0] for g in gains),
                ti=tuple(g[1] for g in gains),
                actuator_of_loop=tuple(inputs.index(loop.input) for loop in decl.loops),
            ),
            "dt": float(base.dt),
        }

    series = [Series(f"state/{v.name}", ("plant", "x"), i, "state", v.shown) for i, v in enumerate(decl.states)]
    series += [Series(f"setpoint/{o.state}", ("setpoint", "y"), j, "input", f"{label[o.state]} setpoint",
                      shared=True, step_after=True) for j, o in enumerate(decl.outputs)]  # fmt: skip
    series += [Series(f"input/{v.name}", ("plant", "u"), i, "state", v.shown) for i, v in enumerate(decl.inputs)]
    series += [
        Series(f"move/{v.name}", ("action",), i, "input", f"Δ{v.shown}", step_after=True)
        for i, v in enumerate(decl.inputs)
    ]
    series += [
        Series("reward", ("reward",), 0, "outcome", "reward"),
        Series("return", ("episode_reward",), 0, "outcome", "accumulated reward"),
    ]
    constraints = [Constraint(f"{v.name}_{side}", f"{v.shown} {side}", _limit_value(decl, v, side))
                   for v in decl.inputs for side in ("low", "high")]  # fmt: skip
    tracked = tuple(Plot(f"{label[o.state]} against setpoint [{unit[o.state]}]",
                         (f"setpoint/{o.state}", f"state/{o.state}")) for o in decl.outputs)  # fmt: skip
    in_plots = tuple(
        Plot(f"{v.shown} [{v.unit}]", (f"input/{v.name}",), (f"{v.name}_low", f"{v.name}_high")) for v in decl.inputs
    )
    others = tuple(
        Plot(f"{v.shown} [{v.unit}]", (f"state/{v.name}",))
        for v in decl.states
        if v.name not in {o.state for o in decl.outputs}
    )
    moves = tuple(Plot(f"moves Δ{v.shown} [{v.unit}/step]", (f"move/{v.name}",)) for v in decl.inputs)
    first = tracked + in_plots + others
    recording = RecordingSpec(
        task=decl.name, series=tuple(series), constraints=tuple(constraints),
        columns=(first, moves + (Plot("reward per step", ("reward",)), Plot("accumulated reward", ("return",)))),
        summary=metrics,
    )  # fmt: skip
    n_y = len(decl.outputs)
    minutes = decl.episode_steps * decl.dt >= 1800.0  # a time axis in minutes for episodes of half an hour or more
    spec = TaskSpec(
        name=decl.name,
        schema=schema,
        make_env=make_env,
        metrics=metrics,
        format_table=format_table,
        summary_keys=(
            *(("mse", "iae") if n_y == 1 else (o.state for o in decl.outputs)),
            *(f"{v.name}_var" for v in decl.inputs),
            "episode_return",
        ),
        baselines={"pi": pi},
        actor_kwargs=actor_kwargs,
        recording=recording,
        base_env_type=env_type,
        cost_step_hours=lambda env: float(env.base_env.dt) / 3600.0,
        comparison=ComparisonSpec(
            columns=columns,
            outputs=tuple(
                TrackedOutput(label[o.state], path(o, "mse"), squared(unit[o.state]), o.formats[0])
                for o in decl.outputs
            ),
        ),
        report=ReportSpec(
            columns=columns,
            series_metrics=_series_metrics(decl),
            grid_columns=2 if len(first) % 2 == 0 else 3,
            time_unit=("min", 60.0) if minutes else ("s", 1.0),
        ),
        cohort=CohortSpec(
            summary=tuple(Column(c.header, c.path, o.formats[2]) for c, o in zip(columns, decl.outputs)),
            summary_what=f"{label[decl.outputs[0].state]} MSE",
        ),
    )
    return spec
