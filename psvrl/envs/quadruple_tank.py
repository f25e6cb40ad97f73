"""Batched TorchRL environment for servo-tracking of the quadruple tank (thesis chapter 3)."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from psvrl.envs.plants.quadruple_tank import (
    PlantCoefficients,
    QuadrupleTankParams,
    euler_step_from_coefficients,
    plant_coefficients,
    steady_state_levels,
    steady_state_voltages,
)
from psvrl.envs.schedules import ReachableRegion, expand_schedule, random_schedules
from psvrl.limits import check_size

__all__ = ["QuadrupleTankEnv", "stack_params"]


def stack_params(params: QuadrupleTankParams | Sequence[QuadrupleTankParams], batch_size: torch.Size) -> TensorDict:
    """One parameter TensorDict of shape ``batch_size`` from one plant or one plant per copy."""
    if isinstance(params, QuadrupleTankParams):
        return params.to_tensordict(batch_size)
    params = list(params)
    numel = batch_size.numel()
    if len(params) != numel:
        raise ValueError(f"got {len(params)} plant parameter sets for a batch of {numel} env copies")
    return torch.stack([p.to_tensordict() for p in params]).reshape(batch_size)


def _step_core(
    h: torch.Tensor,
    v: torch.Tensor,
    t: torch.Tensor,
    setpoint: torch.Tensor,
    action: torch.Tensor,
    schedule: torch.Tensor,
    copy_index: torch.Tensor,
    noise: torch.Tensor | None,
    v_min: torch.Tensor,
    v_max: torch.Tensor,
    coeffs: PlantCoefficients,
    dt: float,
    substeps: int,
    dv_max: float,
    reward_lambda: float,
    noise_std: float,
) -> tuple[torch.Tensor, ...]:
    """The numbers of one env step, free of TensorDicts (so that it can be compiled).

    Written for eager speed at a few thousand copies, where a step costs about as much in
    per-operation overhead as in arithmetic; every rewrite below gives the same bits as the
    plain formulas:

    * ``v_min``, ``v_max`` and ``coeffs`` come expanded to the full shape of ``v`` and ``h``
      (the CPU kernels are several times slower when they broadcast a ``[..., 1]`` operand);
    * sums over the last dimension are adds of its two columns (a reduction over a dimension
      of 2 is slow), slices are ``narrow`` and scalars sit on the right of a product (the
      reflected operators go through a Python wrapper);
    * the setpoints are read from the time-major storage of ``schedule`` (see
      :class:`QuadrupleTankEnv`), where all copies at one time index are one block.
    """
    dv = action.clamp(-dv_max, dv_max)
    v_next = torch.clamp(v + dv, v_min, v_max)  # pumps hold their range
    h_next = euler_step_from_coefficients(h, v_next, coeffs, dt, substeps)
    error = (setpoint - h_next.narrow(-1, 0, 2)).abs()
    tracking = error.narrow(-1, 0, 1) + error.narrow(-1, 1, 1)
    move = dv.abs()
    effort = move.narrow(-1, 0, 1) + move.narrow(-1, 1, 1)
    reward = -(tracking + effort * reward_lambda)  # eq 3.18 as a penalty
    t_next = t + 1
    measured = h_next.clone() if noise is None else h_next + noise * noise_std
    steps = schedule.shape[-2]
    idx = t_next.clamp_max(steps - 1)  # past the schedule's end the last value holds
    by_time = schedule.movedim(-2, 0)
    if by_time.is_contiguous():
        rows = idx.view(-1) * copy_index.numel() + copy_index
        setpoint_next = by_time.view(-1, 2).index_select(0, rows).view(setpoint.shape)
    else:  # a schedule tensor assigned from outside: read it as it is laid out
        setpoint_next = torch.gather(schedule, -2, idx.unsqueeze(-1).expand(*idx.shape, 2)).squeeze(-2)
    done = torch.zeros_like(reward, dtype=torch.bool)
    return h_next, v_next, measured, setpoint_next, t_next, reward, done, done.clone()


@functools.cache
def _compiled_step_core() -> Callable[..., tuple[torch.Tensor, ...]]:
    # Built on first use and shared by all envs, so an env stays picklable. Shapes are
    # static per env (batch_locked); each new batch shape compiles once.
    return torch.compile(_step_core, dynamic=False, fullgraph=True)


def _version_counters(tensors: Sequence[torch.Tensor]) -> tuple[int, ...] | None:
    """In-place edit counters of ``tensors``; None where they cannot be tracked."""
    try:
        if any(t.requires_grad for t in tensors):
            return None  # differentiable parameters: rebuild every step to keep the graph
        return tuple(t._version for t in tensors)  # torch's counter of in-place edits
    except RuntimeError:  # inference-mode tensors keep no version counter
        return None


class QuadrupleTankEnv(EnvBase):
    """Servo-tracking of the two bottom-tank levels of the quadruple tank.

    Description:
        Four interconnected tanks (eqs 3.8-3.11, Table 3.1). Pump 1 feeds tank 1 and tank 4,
        pump 2 feeds tank 2 and tank 3; the upper tanks drain into the lower ones. With the
        thesis's gamma1 + gamma2 = 0.7 < 1 the plant is non-minimum-phase. The controller
        moves the pump voltages to make h1, h2 follow a setpoint schedule.

    Action Space:
        ``"action"``: voltage moves (dv1, dv2) in V per 5 s step (eqs 3.14-3.15), bounded to
        ``[-dv_max, dv_max]``. The pumps then hold ``clip(v + dv, v_min, v_max)``.

    Observation Space (named keys):
        ``("plant", "h")`` true levels [cm] (4), ``("measurement", "h")`` measured levels [cm]
        (true plus optional Gaussian noise), ``("plant", "v")`` pump voltages [V] (2),
        ``("setpoint", "h")`` bottom-tank setpoints [cm] (2) for the coming step,
        ``"time_step"`` index of the coming step. The flat actor input of eq 3.12 is built by
        a transform (:func:`psvrl.envs.qt_factory.make_qt_env`), not here.

    Rewards:
        eq 3.18 as a penalty: ``-(|h1_sp - h1| + |h2_sp - h2| + lambda (|dv1| + |dv2|))`` with
        the levels after the step and the setpoint the step was taken for; lambda = 0.25.

    Starting State:
        ``initial="nominal"``: the steady state of v1 = v2 = 3.15 V (Table 3.1, computed from
        the parameters). ``initial="random"``: the steady state of the first setpoint of a
        random schedule, moved by a random voltage offset.

    Episode End:
        Never terminates; a :class:`~torchrl.envs.StepCounter` transform truncates after
        ``episode_steps`` (1800 steps = 2.5 h, §3.4).

    Attributes:
        schedule: the setpoints of the current episodes, ``[*batch_size, episode_steps, 2]``.
            In a batched env a view of time-major storage (so not contiguous): each step
            reads the setpoints of all copies at one time index, one block of memory.
        params: the plant parameters, one TensorDict entry per field with the batch shape.
            Read at every step: an in-place edit takes effect at the next one.

    Arguments:
        params: one :class:`QuadrupleTankParams` for every copy, or one per copy.
        batch_size: env copies in this env, ``()`` or ``(N,)``.
        schedule: ``"random"``, or a ``[episode_steps, 2]`` tensor shared by all copies, or
            one ``[*batch_size, episode_steps, 2]`` per copy, or rows ``(time_s, h1_sp, h2_sp)``.
        region: where random setpoints are drawn.
        dt: sample time in s (5 s, §3.4); substeps: Euler sub-steps per sample.
        dv_max: action bound in V; reward_lambda: lambda of eq 3.18.
        noise_std: standard deviation of the level measurement noise in cm.
        initial: ``"nominal"`` or ``"random"``.
        compile_core: run the numeric part of each step (plant, reward, setpoint look-up)
            through :func:`torch.compile`. The first step of each batch shape compiles for
            seconds; results may differ from eager in the last bits (fused arithmetic). On
            the 2-core CPU it was measured a few per cent faster at 64 copies and 30-40 %
            slower at 4096 (inductor's fused kernel for ``[N, 4]`` rows is slower there than
            the eager kernels), so it is off by default. Not named ``compile``: TorchRL's
            ``EnvBase`` takes that keyword itself and compiles the whole
            ``step_and_maybe_reset``, TensorDict bookkeeping included. Can also be switched
            on an existing env through the attribute of the same name.
    """

    batch_locked = True

    def __init__(
        self,
        params: QuadrupleTankParams | Sequence[QuadrupleTankParams] | None = None,
        *,
        batch_size: Sequence[int] | torch.Size = (),
        schedule: str | torch.Tensor | Sequence[tuple[float, float, float]] = "random",
        region: ReachableRegion | None = None,
        episode_steps: int = 1800,
        dt: float = 5.0,
        substeps: int = 1,
        dv_max: float = 0.5,
        reward_lambda: float = 0.25,
        noise_std: float = 0.0,
        initial: str = "nominal",
        nominal_voltage: float = 3.15,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        compile_core: bool = False,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        for name, value, ok, allowed in (
            ("episode_steps", episode_steps, isinstance(episode_steps, int) and episode_steps >= 1, "an integer >= 1"),
            ("dt", dt, dt > 0, "> 0 s"),
            ("substeps", substeps, isinstance(substeps, int) and substeps >= 1, "an integer >= 1"),
            ("dv_max", dv_max, dv_max > 0, "> 0 V"),
            ("reward_lambda", reward_lambda, reward_lambda >= 0, ">= 0"),
            ("noise_std", noise_std, noise_std >= 0, ">= 0 cm"),
        ):
            if not (ok and math.isfinite(float(value))):
                raise ValueError(f"QuadrupleTankEnv: {name}={value!r} is not allowed; allowed: {allowed}")
        check_size("episode_steps", episode_steps, option="task.episode_steps")
        if initial not in ("nominal", "random"):
            raise ValueError(f"QuadrupleTankEnv: initial={initial!r}; allowed: 'nominal', 'random'")
        self.plant = params if isinstance(params, QuadrupleTankParams) else (params or QuadrupleTankParams())
        self.params = stack_params(self.plant, self.batch_size).to(self.device)
        self.region = region or ReachableRegion()
        self.episode_steps = episode_steps
        self.dt, self.substeps = float(dt), int(substeps)
        self.dv_max, self.reward_lambda, self.noise_std = float(dv_max), float(reward_lambda), float(noise_std)
        self.initial, self.nominal_voltage = initial, float(nominal_voltage)
        if isinstance(schedule, str):
            if schedule != "random":
                raise ValueError(f"QuadrupleTankEnv: schedule={schedule!r}; allowed: 'random', a tensor or rows")
            self._fixed_schedule = None
        else:
            if not isinstance(schedule, torch.Tensor):
                schedule = expand_schedule(schedule, episode_steps, dt)
            if schedule.shape not in ((episode_steps, 2), (*self.batch_size, episode_steps, 2)):
                raise ValueError(
                    f"schedule must have shape ({episode_steps}, 2) or (*batch_size, {episode_steps}, 2), "
                    f"got {tuple(schedule.shape)}"
                )
            schedule = schedule.to(self.device, torch.float32)
            self._fixed_schedule = schedule.expand(*self.batch_size, episode_steps, 2).clone()
        # [*batch_size, episode_steps, 2], stored time-major: a step reads the setpoints of
        # all copies at (mostly) the same time index, which is then one contiguous block
        # instead of one cache line (and page) per copy; that read was the costliest part
        # of a step at N = 4096.
        self.schedule = torch.zeros(episode_steps, *self.batch_size, 2, device=self.device).movedim(0, -2)
        self._generator = torch.Generator()
        self._generator.manual_seed(0 if seed is None else int(seed))
        self.compile_core = bool(compile_core)
        self._copy_index = torch.arange(self.batch_size.numel(), device=self.device)
        self._constants_key: tuple | None = None
        self._make_specs()

    # ---------------------------------------------------------------- specs
    def _make_specs(self) -> None:
        shape = self.batch_size
        height = float(self.params["tank_height"].max())
        v_lo, v_hi = float(self.params["v_min"].min()), float(self.params["v_max"].max())
        self.observation_spec = Composite(
            plant=Composite(
                h=Bounded(0.0, height, shape=(*shape, 4), device=self.device),
                v=Bounded(v_lo, v_hi, shape=(*shape, 2), device=self.device),
                shape=shape,
            ),
            measurement=Composite(h=Unbounded(shape=(*shape, 4), device=self.device), shape=shape),
            setpoint=Composite(h=Bounded(0.0, height, shape=(*shape, 2), device=self.device), shape=shape),
            time_step=Unbounded(shape=(*shape, 1), dtype=torch.int64, device=self.device),
            shape=shape,
        )
        self.action_spec = Bounded(-self.dv_max, self.dv_max, shape=(*shape, 2), device=self.device)
        self.reward_spec = Unbounded(shape=(*shape, 1), device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=self.device),
            shape=shape,
        )

    # ---------------------------------------------------------------- helpers
    def _measure(self, h: torch.Tensor) -> torch.Tensor:
        if self.noise_std == 0.0:
            return h.clone()
        noise = torch.randn(h.shape, generator=self._generator).to(h.device)
        return h + self.noise_std * noise

    def _setpoint_at(self, t: torch.Tensor) -> torch.Tensor:
        idx = t.clamp_max(self.episode_steps - 1)  # past the schedule's end the last value holds
        return torch.gather(self.schedule, -2, idx.unsqueeze(-1).expand(*idx.shape, 2)).squeeze(-2)

    def _store_schedules(self, mask: torch.Tensor, new_schedule: torch.Tensor) -> None:
        """``self.schedule[mask] = new_schedule``, written as whole rows of its time-major storage.

        Indexing the ``[*batch_size, steps, 2]`` view writes one setpoint pair at a time, five
        times slower than this; each pair is moved as one complex number (the same bits).
        """
        by_time = self.schedule.movedim(-2, 0)
        pairs_ok = by_time.dtype in (torch.float32, torch.float64) and new_schedule.dtype == by_time.dtype
        if not (pairs_ok and by_time.is_contiguous()):
            self.schedule[mask] = new_schedule  # a schedule tensor assigned from outside
            return
        pairs = torch.view_as_complex(by_time.reshape(by_time.shape[0], -1, 2))  # [steps, copies]
        new_pairs = torch.view_as_complex(new_schedule.contiguous()).transpose(0, 1)  # [steps, reset copies]
        if bool(mask.all()):
            pairs.copy_(new_pairs)
        else:
            pairs.index_copy_(1, mask.reshape(-1).nonzero().squeeze(-1), new_pairs.contiguous())

    # ---------------------------------------------------------------- EnvBase API
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        shape = self.batch_size
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(shape)
        else:
            mask = torch.ones(shape, dtype=torch.bool, device=self.device)
        n = int(mask.sum())
        params = self.params[mask] if shape else self.params.unsqueeze(0)
        if self._fixed_schedule is not None:
            new_schedule = self._fixed_schedule[mask] if shape else self._fixed_schedule.unsqueeze(0)
        else:
            new_schedule = random_schedules(n, self.episode_steps, params.cpu(), self.region, self._generator)
            new_schedule = new_schedule.to(self.device)
        if self.initial == "nominal":
            v0 = torch.full((n, 2), self.nominal_voltage, device=self.device)
        else:
            offset = (torch.rand(n, 2, generator=self._generator) - 0.5).to(self.device)  # ±0.5 V
            v0 = steady_state_voltages(new_schedule[:, 0], params) + offset
            v0 = torch.minimum(v0.clamp_min(params["v_min"].unsqueeze(-1)), params["v_max"].unsqueeze(-1))
        h0 = torch.minimum(steady_state_levels(v0, params), params["tank_height"].unsqueeze(-1))

        if tensordict is not None and ("plant", "h") in tensordict.keys(True) and shape:
            h = tensordict["plant", "h"].clone()
            v = tensordict["plant", "v"].clone()
            t = tensordict["time_step"].clone()
        else:
            h = torch.zeros(*shape, 4, device=self.device)
            v = torch.zeros(*shape, 2, device=self.device)
            t = torch.zeros(*shape, 1, dtype=torch.int64, device=self.device)
        if shape:
            h[mask], v[mask], t[mask] = h0, v0, 0
            self._store_schedules(mask, new_schedule)
        else:
            h, v, t = h0[0], v0[0], torch.zeros(1, dtype=torch.int64, device=self.device)
            self.schedule = new_schedule[0].clone()
        return TensorDict(
            {
                ("plant", "h"): h,
                ("plant", "v"): v,
                ("measurement", "h"): self._measure(h),
                ("setpoint", "h"): self._setpoint_at(t),
                "time_step": t,
                "done": torch.zeros(*shape, 1, dtype=torch.bool, device=self.device),
                "terminated": torch.zeros(*shape, 1, dtype=torch.bool, device=self.device),
            },
            batch_size=shape,
            device=self.device,
        )

    def _step_constants(self) -> tuple[torch.Tensor, torch.Tensor, PlantCoefficients]:
        """Pump range and plant coefficients of ``self.params``, rebuilt only when they change.

        ``self.params`` is read as it is at every step (as if it were stacked anew), so an
        in-place edit of a parameter or a new parameter TensorDict takes effect at the next
        step; only the stacking is saved.
        """
        params = self.params
        leaves = tuple(params.values())
        versions = _version_counters(leaves)
        key = self._constants_key
        if (
            versions is not None
            and key is not None
            and key[1] == versions
            and len(key[0]) == len(leaves)
            and all(a is b for a, b in zip(key[0], leaves))
        ):
            return self._constants
        v_min, v_max = (params[name].unsqueeze(-1).expand(*params.batch_size, 2) for name in ("v_min", "v_max"))
        constants = (v_min.contiguous(), v_max.contiguous(), plant_coefficients(params))
        if versions is not None:
            self._constants, self._constants_key = constants, (leaves, versions)
        return constants

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        plant = tensordict.get("plant")
        noise = None
        if self.noise_std != 0.0:
            h = plant.get("h")
            noise = torch.randn(h.shape, generator=self._generator).to(h.device)
        v_min, v_max, coeffs = self._step_constants()
        core = _compiled_step_core() if self.compile_core else _step_core
        h_next, v_next, measured, setpoint_next, t_next, reward, done, terminated = core(
            plant.get("h"),
            plant.get("v"),
            tensordict.get("time_step"),
            tensordict.get("setpoint").get("h"),  # the setpoint this step was taken for
            tensordict.get("action"),
            self.schedule,
            self._copy_index,
            noise,
            v_min,
            v_max,
            coeffs,
            self.dt,
            self.substeps,
            self.dv_max,
            self.reward_lambda,
            self.noise_std,
        )
        # Every value is a fresh tensor of this env's batch shape and device, so the checks
        # of the public constructor (about 45 us a step against 9 us, measured at N = 4096)
        # are skipped, as TorchRL's own GymLikeEnv._step does.
        return TensorDict._new_unsafe(
            {
                "plant": {"h": h_next, "v": v_next},
                "measurement": {"h": measured},
                "setpoint": {"h": setpoint_next},
                "time_step": t_next,
                "reward": reward,
                "done": done,
                "terminated": terminated,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def command_map(self) -> dict:
        """How the action becomes the pump command, for a controller outside psvrl (a
        :mod:`psvrl.export` card's ``increment``): ``v <- clip(v + clip(a, -dv_max, dv_max), v_min, v_max)``
        (eqs 3.14-3.15 and the pump range; one copy's parameters)."""
        v_min, v_max = (self.params[name].reshape(-1)[0].item() for name in ("v_min", "v_max"))
        return {"op": "increment", "action": "action", "held": "plant.v", "command": "plant.v",
                "action_low": [-self.dv_max] * 2, "action_high": [self.dv_max] * 2, "scale": [1.0, 1.0],
                "low": [v_min] * 2, "high": [v_max] * 2}  # fmt: skip

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))
