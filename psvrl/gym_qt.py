"""``psvrl/QuadrupleTank-v0`` for gymnasium users: one env and a vector env on one batched plant.

Both step the quadruple tank's numbers (eqs 3.8-3.11, reward eq 3.18, the task's
observation transforms) without TensorDicts or TorchRL transforms: the vector env in numpy
float32 on ``[N, ...]`` arrays, the single env in Python floats. They are
built from the TorchRL task env that :func:`psvrl.envs.qt_factory.make_qt_env` makes for the
same task and seed, and read everything from it: the plant parameters (one set per copy
with ``task.param_spread``), the Euler settings, the transforms' constants (observation keys
and normalisation, the error integral's ``tau`` and clamp, the reward), and its reset: each
episode starts through the plant env's own ``_reset`` (random schedule, initial state), so
the same seed and actions give the TorchRL env's trajectory to float rounding (tested).
For one copy, Python floats were measured several times faster than numpy, and numpy
faster than one-thread torch (``python -m benchmarks.gym_clients``, "QT step alone").

The vector env resets and draws measurement noise (``task.noise_std > 0``) for all copies
at once from the batched TorchRL env's generator, so it follows that env (same seed, same
actions) step for step, partial resets included; the single env follows the batch-``()``
TorchRL env. Both are tested in ``tests/test_gym_qt.py``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from tensordict import TensorDict
from torchrl.envs import CatTensors, ObservationNorm, StepCounter

from psvrl.envs.plants.quadruple_tank import plant_coefficients
from psvrl.envs.qt_factory import ErrorIntegral, SquaredErrorReward, make_qt_env
from psvrl.gym_common import BatchedVectorEnv, Canvas, OneCopyEnv, check_action, find_transform
from psvrl.tasks.qt_servo_schema import QTTaskConfig

__all__ = ["QuadrupleTankGymEnv", "QuadrupleTankVectorEnv", "task_dict"]

RENDER_FPS = 12  # one frame per 5 s step: a minute of plant time per second of video
NOISE_SIGMAS = 6.0  # measured levels are bounded at this many noise std outside the tank


def task_dict(defaults: Any, task: Mapping | Any | None) -> dict:
    """``defaults`` (a dataclass) with the fields of ``task`` replaced; unknown fields raise."""
    base = dataclasses.asdict(defaults)
    if task is None:
        return base
    if dataclasses.is_dataclass(task) and not isinstance(task, type):
        overrides = dataclasses.asdict(task)
    elif isinstance(task, Mapping):
        overrides = dict(task)
    else:
        length = "episode_hours" if "episode_hours" in base else "episode_steps"
        raise ValueError(
            f"task={task!r}: give a dict of the task's fields (e.g. task={{'{length}': 100}}) or its config "
            f"dataclass ({type(defaults).__name__}); the env id chooses the task"
        )
    bad_keys = [k for k in overrides if not isinstance(k, str)]
    if bad_keys:
        raise ValueError(f"task field names must be strings, got {bad_keys!r}; allowed: {sorted(base)}")
    unknown = sorted(set(overrides) - set(base))
    if unknown:
        raise ValueError(f"unknown task field(s) {unknown}; allowed: {sorted(base)}")
    return {**base, **overrides}


class _QTCopies:
    """The state of ``N`` quadruple-tank task copies in numpy, stepped as one batch.

    Args:
        task: the task (a complete dict, see :func:`task_dict`).
        num_envs: copies; 0 means one copy of a batch-size-``()`` task (the single env).
        seed: the TorchRL env's seed: plant spread and the first episodes' draws.
    """

    def __init__(self, task: dict, num_envs: int, seed: int) -> None:
        self.task = task
        # the batch-() TorchRL task env: its plant env's _reset starts every episode
        single = make_qt_env(task, num_envs=0, seed=seed)
        env = single if num_envs == 0 else make_qt_env(task, num_envs=num_envs, seed=seed)
        self.n = max(num_envs, 1)
        self.reset_env = single.base_env
        base = env.base_env
        self.episode_steps, self.dt, self.substeps = base.episode_steps, base.dt, base.substeps
        self.dv_max, self.reward_lambda, self.noise_std = base.dv_max, base.reward_lambda, base.noise_std

        params = base.params.reshape(-1) if num_envs else base.params.unsqueeze(0)
        if float(task.get("param_spread", 0.0)) > 0 and num_envs:
            self.copy_params = [params[i].clone() for i in range(self.n)]
        else:
            self.copy_params = None  # every copy is the reset env's plant
        coeffs = plant_coefficients(params)
        self.two_g, self.hole, self.area = (c.numpy().copy() for c in (coeffs.two_g, coeffs.hole, coeffs.area))
        self.pump_gain, self.height = coeffs.pump_gain.numpy().copy(), coeffs.height.numpy().copy()
        self.pump_of_tank = coeffs.pump_of_tank.numpy().copy()
        self.v_min = np.repeat(params["v_min"].numpy()[:, None], 2, axis=1).astype(np.float32)
        self.v_max = np.repeat(params["v_max"].numpy()[:, None], 2, axis=1).astype(np.float32)

        counter, integral = find_transform(env, StepCounter), find_transform(env, ErrorIntegral)
        cat = next(t for t in env.transform if isinstance(t, CatTensors) and t.out_keys[0] == "observation")
        norm = find_transform(env, ObservationNorm)
        self.max_steps = int(counter.max_steps)
        self.int_dt, self.int_tau, self.int_limit = integral.dt, integral.tau, integral.limit
        self.obs_keys = [tuple(k) if isinstance(k, tuple) else (k,) for k in cat.in_keys]
        self.loc, self.scale = norm.loc.numpy().astype(np.float32), norm.scale.numpy().astype(np.float32)
        squared = find_transform(env, SquaredErrorReward)
        self.reward_power = None if squared is None else squared.power
        self.low, self.high = self._bounds(
            float(params["tank_height"].max()), float(params["v_min"].min()), float(params["v_max"].max())
        )

        n = self.n
        self.batch_env = base if num_envs else None
        # the batched env's generator: autoresets and step noise of all copies, as in the TorchRL env
        self.generator = base._generator
        self.copy_generators: dict[int, torch.Generator] = {}  # copies reset with their own seed
        self.h = np.zeros((n, 4), np.float32)
        self.v = np.zeros((n, 2), np.float32)
        self.measured = np.zeros((n, 4), np.float32)
        self.setpoint = np.zeros((n, 2), np.float32)
        self.error = np.zeros((n, 2), np.float32)
        self.error_previous = np.zeros((n, 2), np.float32)
        self.integral = np.zeros((n, 2), np.float32)
        self.t = np.zeros(n, np.int64)
        if self.batch_env is not None:  # the batched env's time-major schedule storage, shared
            self.schedule = self.batch_env.schedule.movedim(-2, 0).numpy()
        else:
            self.schedule = np.zeros((self.episode_steps, 1, 2), np.float32)
        self.rows = np.arange(n)

    # ------------------------------------------------------------ bounds and observation
    def _bounds(self, height: float, v_min: float, v_max: float) -> tuple[np.ndarray, np.ndarray]:
        margin = NOISE_SIGMAS * self.noise_std
        ranges = {
            ("measurement", "h"): (-margin, height + margin, 4),
            ("plant", "h"): (0.0, height, 4),
            ("setpoint", "h"): (0.0, height, 2),
            ("plant", "v"): (v_min, v_max, 2),
            ("setpoint", "error"): (-height - margin, height + margin, 2),
            ("setpoint", "error_previous"): (-height - margin, height + margin, 2),
            ("setpoint", "error_integral"): (-self.int_limit, self.int_limit, 2),
        }
        lo, hi = [], []
        for key in self.obs_keys:
            if key not in ranges:
                raise ValueError(f"observation key {key} has no known physical range (known: {sorted(ranges)})")
            a, b, width = ranges[key]
            lo += [a] * width
            hi += [b] * width
        low = (np.array(lo, np.float32) - self.loc) / self.scale
        high = (np.array(hi, np.float32) - self.loc) / self.scale
        return low.astype(np.float32), high.astype(np.float32)

    def observation(self) -> np.ndarray:
        """The normalised flat observation ``[N, D]``, clipped to the bounds (a no-op without noise)."""
        parts = {
            ("measurement", "h"): self.measured,
            ("plant", "h"): self.h,
            ("setpoint", "h"): self.setpoint,
            ("plant", "v"): self.v,
            ("setpoint", "error"): self.error,
            ("setpoint", "error_previous"): self.error_previous,
            ("setpoint", "error_integral"): self.integral,
        }
        obs = (np.concatenate([parts[k] for k in self.obs_keys], axis=-1) - self.loc) / self.scale
        return np.clip(obs, self.low, self.high, out=obs)

    def info(self) -> dict[str, np.ndarray]:
        return {"measurement/h": self.measured.copy(), "setpoint/h": self.setpoint.copy(), "plant/v": self.v.copy()}

    # ------------------------------------------------------------ reset and step
    def seed(self, seed: int) -> None:
        """Seed the batched draws (the TorchRL env's ``set_seed``)."""
        self.generator.manual_seed(int(seed))

    def reset_copies(self, mask: np.ndarray) -> None:
        """Start the next episode of the copies in ``mask`` [N] through the batched plant env's ``_reset``.

        One call for all of them, drawing from the batched env's generator: the copies follow
        the TorchRL batched env of the same seed, partial resets included.
        """
        if self.batch_env is None:
            return self.reset_copy(0, None)
        td = TensorDict(
            {
                "_reset": torch.from_numpy(mask[:, None]),
                ("plant", "h"): torch.from_numpy(self.h),
                ("plant", "v"): torch.from_numpy(self.v),
                "time_step": torch.from_numpy(self.t[:, None]),
            },
            batch_size=[self.n],
        )
        out = self.batch_env._reset(td)
        for name, key in (
            ("h", ("plant", "h")),
            ("v", ("plant", "v")),
            ("measured", ("measurement", "h")),
            ("setpoint", ("setpoint", "h")),
        ):
            getattr(self, name)[mask] = out[key].numpy()[mask]
        self._started(mask)

    def _started(self, rows) -> None:
        self.t[rows] = 0
        self.error[rows] = self.setpoint[rows] - self.measured[rows, :2]  # TrackingError
        self.error_previous[rows] = self.error[rows]  # PreviousError at reset
        self.integral[rows] = 0.0  # ErrorIntegral at reset

    def reset_copy(self, i: int, seed: int | None) -> None:
        """Start copy ``i``'s episode as a batch-``()`` env does, with its own generator.

        With a ``seed``, copy ``i`` starts as :class:`QuadrupleTankGymEnv` does after
        ``reset(seed=seed)`` (through the batch-``()`` plant env's own ``_reset``).
        """
        env = self.reset_env
        if self.batch_env is not None:
            gen = self.copy_generators.setdefault(i, torch.Generator())
            env._generator = gen  # the copy's draws come from its own generator
        else:
            gen = env._generator
        if seed is not None:
            gen.manual_seed(int(seed))
        if self.copy_params is not None:
            env.params = self.copy_params[i]
        td = env._reset(None)
        self.h[i] = td["plant", "h"].numpy()
        self.v[i] = td["plant", "v"].numpy()
        self.measured[i] = td["measurement", "h"].numpy()
        self.setpoint[i] = td["setpoint", "h"].numpy()
        self.schedule[:, i] = env.schedule.numpy()
        self._started(i)

    def step(self, action: np.ndarray, noise: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Advance all copies by one 5 s step with voltage moves ``action`` [N, 2] (V).

        Returns:
            ``(reward [N], truncated [N])``.
        """
        dv = np.clip(action, -self.dv_max, self.dv_max)
        v_next = np.clip(self.v + dv, self.v_min, self.v_max)  # pumps hold their range
        h = self.h
        h_dt = self.dt / self.substeps
        inflow_pumps = self.pump_gain * v_next[:, self.pump_of_tank]
        for _ in range(self.substeps):  # eqs 3.8-3.11, explicit Euler (§3.4)
            outflow = self.hole * np.sqrt(self.two_g * np.maximum(h, 0.0))  # Torricelli
            inflow = inflow_pumps.copy()
            inflow[:, :2] += outflow[:, 2:]  # tanks 3, 4 drain into tanks 1, 2
            h = np.clip(h + (inflow - outflow) / self.area * np.float32(h_dt), 0.0, self.height)
        error = self.setpoint - h[:, :2]
        move = np.abs(dv)
        effort = move[:, 0] + move[:, 1]
        if self.reward_power is None:
            tracking = np.abs(error[:, 0]) + np.abs(error[:, 1])
            reward = -(tracking + effort * np.float32(self.reward_lambda))  # eq 3.18 as a penalty
        else:  # task.reward=squared
            e = np.abs(error) ** np.float32(self.reward_power)
            reward = -(e[:, 0] + e[:, 1] + np.float32(self.reward_lambda) * effort)
        self.h, self.v = h, v_next
        self.measured = h.copy() if noise is None else h + noise * np.float32(self.noise_std)
        self.t = self.t + 1
        self.setpoint = self.schedule[np.minimum(self.t, self.episode_steps - 1), self.rows]
        self.error_previous = self.error
        self.error = self.setpoint - self.measured[:, :2]
        integral = self.integral + self.error * np.float32(self.int_dt) / np.float32(self.int_tau)
        self.integral = np.clip(integral, -self.int_limit, self.int_limit)
        return reward.astype(np.float32), self.t >= self.max_steps

    def scale_action(self, a: np.ndarray) -> np.ndarray:
        """``Box(-1, 1)`` onto the voltage moves ``±dv_max`` (clipping values outside)."""
        return np.clip(a, -1.0, 1.0) * np.float32(self.dv_max)

    def advance(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step of all copies with normalised actions ``a`` [N, 2]; noise drawn as the TorchRL env does."""
        noise = None
        if self.noise_std != 0.0:
            noise = torch.randn((self.n, 4), generator=self.generator).numpy()
        return self.step(self.scale_action(a), noise)

    def draw(self, i: int) -> np.ndarray:
        """Copy ``i`` as an RGB image: tanks 3, 4 above tanks 1, 2, setpoints red, pumps green."""
        canvas = Canvas(256, 256)
        height = self.height[i, 0]
        boxes = {2: (24, 40, 104, 104), 3: (24, 152, 104, 216), 0: (136, 40, 216, 104), 1: (136, 152, 216, 216)}
        for tank, (top, left, bottom, right) in boxes.items():
            canvas.vessel(top, left, bottom, right, self.h[i, tank] / height)
            if tank < 2:
                canvas.mark(top, left, bottom, right, self.setpoint[i, tank] / height)
        v_top = float(self.v_max[i, 0])
        for pump, left in ((0, 40), (1, 152)):
            canvas.rect(232, left, 244, left + 64 * float(self.v[i, pump]) / v_top, Canvas.PUMP)
        return canvas.image


class _QTOne(_QTCopies):
    """One copy with its state in Python floats: for four tanks, numpy's per-call overhead
    is most of a step, and plain float arithmetic is several times faster (measured in
    ``benchmarks/gym_clients.py``). The same equations as :meth:`_QTCopies.step`, in float64
    (the TorchRL env computes in float32: the two agree to float rounding, tested)."""

    def __init__(self, task: dict, seed: int) -> None:
        super().__init__(task, 0, seed)
        c = (self.two_g[0], self.hole[0], self.area[0], self.pump_gain[0], self.height[0])
        self._two_g, self._hole, self._area, self._gain, self._height = (x.tolist() for x in c)
        self._v_lo, self._v_hi = self.v_min[0].tolist(), self.v_max[0].tolist()
        self._loc, self._scale = self.loc.tolist(), self.scale.tolist()
        self._lo, self._hi = self.low.tolist(), self.high.tolist()
        attrs = {
            ("measurement", "h"): "_meas",
            ("plant", "h"): "_h",
            ("setpoint", "h"): "_sp",
            ("plant", "v"): "_v",
            ("setpoint", "error"): "_err",
            ("setpoint", "error_previous"): "_err_prev",
            ("setpoint", "error_integral"): "_int",
        }
        self._obs_attrs = [attrs[key] for key in self.obs_keys]

    def reset_copy(self, i: int, seed: int | None) -> None:
        super().reset_copy(i, seed)
        self._sched = self.schedule[:, 0].tolist()
        self._h, self._v = self.h[0].tolist(), self.v[0].tolist()
        self._meas, self._sp = self.measured[0].tolist(), self.setpoint[0].tolist()
        self._err, self._err_prev = self.error[0].tolist(), self.error_previous[0].tolist()
        self._int, self._t = [0.0, 0.0], 0

    def step_one(self, a0: float, a1: float, noise: list[float] | None) -> tuple[float, bool]:
        """One step with voltage moves ``(a0, a1)`` V; returns ``(reward, truncated)``."""
        dv_max = self.dv_max
        dv0, dv1 = min(max(a0, -dv_max), dv_max), min(max(a1, -dv_max), dv_max)
        v0 = min(max(self._v[0] + dv0, self._v_lo[0]), self._v_hi[0])  # pumps hold their range
        v1 = min(max(self._v[1] + dv1, self._v_lo[1]), self._v_hi[1])
        g0, g1, g2, g3 = self._two_g
        k0, k1, k2, k3 = self._gain
        o0, o1, o2, o3 = self._hole
        s0, s1, s2, s3 = self._area
        t0, t1, t2, t3 = self._height
        p0, p1, p2, p3 = k0 * v0, k1 * v1, k2 * v1, k3 * v0  # pump inflows of eqs 3.8-3.11
        h0, h1, h2, h3 = self._h
        h_dt = self.dt / self.substeps
        sqrt = math.sqrt
        for _ in range(self.substeps):  # explicit Euler (§3.4); Torricelli outflows
            q0, q1 = o0 * sqrt(g0 * max(h0, 0.0)), o1 * sqrt(g1 * max(h1, 0.0))
            q2, q3 = o2 * sqrt(g2 * max(h2, 0.0)), o3 * sqrt(g3 * max(h3, 0.0))
            h0 = min(max(h0 + (p0 + q2 - q0) / s0 * h_dt, 0.0), t0)  # tank 3 drains into tank 1
            h1 = min(max(h1 + (p1 + q3 - q1) / s1 * h_dt, 0.0), t1)  # tank 4 drains into tank 2
            h2 = min(max(h2 + (p2 - q2) / s2 * h_dt, 0.0), t2)
            h3 = min(max(h3 + (p3 - q3) / s3 * h_dt, 0.0), t3)
        h = [h0, h1, h2, h3]
        e0, e1 = self._sp[0] - h[0], self._sp[1] - h[1]
        effort = abs(dv0) + abs(dv1)
        if self.reward_power is None:
            reward = -(abs(e0) + abs(e1) + effort * self.reward_lambda)  # eq 3.18 as a penalty
        else:
            p = self.reward_power
            reward = -(abs(e0) ** p + abs(e1) ** p + self.reward_lambda * effort)
        self._h, self._v = h, [v0, v1]
        self._meas = list(h) if noise is None else [h[k] + noise[k] * self.noise_std for k in range(4)]
        self._t += 1
        self._sp = self._sched[min(self._t, self.episode_steps - 1)]
        self._err_prev = self._err
        self._err = [self._sp[0] - self._meas[0], self._sp[1] - self._meas[1]]
        lim, k = self.int_limit, self.int_dt / self.int_tau
        self._int = [min(max(self._int[j] + self._err[j] * k, -lim), lim) for j in range(2)]
        return reward, self._t >= self.max_steps

    def observation_one(self) -> np.ndarray:
        flat = [x for name in self._obs_attrs for x in getattr(self, name)]
        return np.array(
            [
                min(max((x - m) / s, lo), hi)
                for x, m, s, lo, hi in zip(flat, self._loc, self._scale, self._lo, self._hi)
            ],
            dtype=np.float32,
        )

    def info_one(self) -> dict[str, np.ndarray]:
        return {
            "measurement/h": np.array(self._meas, np.float32),
            "setpoint/h": np.array(self._sp, np.float32),
            "plant/v": np.array(self._v, np.float32),
        }

    def draw(self, i: int) -> np.ndarray:
        self.h[0], self.v[0], self.setpoint[0] = self._h, self._v, self._sp
        return super().draw(0)


class QuadrupleTankGymEnv(OneCopyEnv):
    """``psvrl/QuadrupleTank-v0``: the quadruple-tank servo task (thesis chapter 3), one env.

    Description:
        Make the bottom levels h1, h2 of the quadruple tank (eqs 3.8-3.11, Table 3.1) follow a
        setpoint schedule by moving the two pump voltages; the task of
        :func:`psvrl.envs.qt_factory.make_qt_env` (default: ``psvrl/conf/task/qt_servo.yaml``'s).

    Action Space:
        ``Box(-1, 1, (2,), float32)``, mapped onto the voltage moves ``±task.dv_max`` V per
        step (eqs 3.14-3.15); values outside [-1, 1] are clipped. A wrong shape or a
        non-finite value raises ``ValueError`` and leaves the state as it was.

    Observation Space:
        The task's flat observation (``task.observation``, default ``voltages_integral``:
        measured levels, setpoints, voltages, tracking error, its integral; 12 values),
        normalised by the task's fixed loc/scale. The Box's finite bounds are those of the
        physical ranges (levels 0..tank height, voltages v_min..v_max, error ±tank height,
        integral ± its clamp); measured levels with noise are bounded at 6 noise std outside
        the tank and clipped there.

    Rewards:
        eq 3.18 as a penalty (or ``task.reward="squared"``).

    Starting State:
        The plant env's reset (``task.initial``, ``task.setpoints``).

    Episode End:
        Never terminates; truncated after ``task.episode_steps`` (1800 steps = 2.5 h, §3.4;
        the registered ``max_episode_steps`` is 1800: pass ``max_episode_steps=`` to
        ``gymnasium.make`` with a longer task). Stepping after the end without ``reset()``
        raises ``RuntimeError``.

    Arguments:
        task: task fields to change (a mapping or a ``QTTaskConfig``).
        seed: the env's seed until ``reset(seed=...)`` gives another.
        render_mode: ``None`` or ``"rgb_array"`` (the four tanks, setpoints and pumps).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(self, task: Mapping | Any | None = None, *, seed: int = 0, render_mode: str | None = None) -> None:
        self._start(render_mode)
        self._copies = _QTOne(task_dict(QTTaskConfig(), task), int(seed))
        self.observation_space = spaces.Box(self._copies.low, self._copies.high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._dv_max = self._copies.dv_max

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._copies.reset_copy(0, seed)
        self._state = "running"
        return self._copies.observation_one(), self._copies.info_one()

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._check_running()
        a0, a1 = check_action(action, (2,)).tolist()
        copies = self._copies
        noise = None
        if copies.noise_std != 0.0:  # drawn as the TorchRL env draws it, from the episode's generator
            noise = torch.randn((4,), generator=copies.generator).tolist()
        dv_max = self._dv_max  # Box(-1, 1) onto the voltage moves ±dv_max, clipped
        reward, truncated = copies.step_one(min(max(a0, -1.0), 1.0) * dv_max, min(max(a1, -1.0), 1.0) * dv_max, noise)
        if truncated:
            self._state = "ended"
        return copies.observation_one(), reward, False, truncated, copies.info_one()


class QuadrupleTankVectorEnv(BatchedVectorEnv):
    """``num_envs`` copies of ``psvrl/QuadrupleTank-v0`` stepped as one batched plant.

    ``gymnasium.make_vec("psvrl/QuadrupleTank-v0", num_envs=N, vectorization_mode="vector_entry_point")``.
    Each copy behaves as a :class:`QuadrupleTankGymEnv` (same spaces, rewards, ends). Seeds:
    ``reset(seed=s)`` seeds the batched plant's one generator (the vector env then follows
    ``make_qt_env(task, num_envs=N)`` after ``set_seed(s)``: resets of many copies are one
    batched draw, which is what makes autoresets cheap); ``reset(seed=[s0, s1, ...])`` seeds
    each copy on its own: copy ``i``'s episode is then the single env's after
    ``reset(seed=s_i)`` (later autoresets draw from the batched generator again). With
    ``task.param_spread > 0`` each copy has its own plant (the TorchRL batched env's for the
    same seed). Autoreset follows gymnasium 1.x: ``autoreset_mode="NextStep"`` (the
    default, as in gymnasium 1.4's vector envs: the step after an end resets that copy and
    ignores its action, reward 0) or ``"SameStep"`` (the copy resets in the step that ends it;
    its last observation is in ``info["final_obs"]``, what SB3 expects) or ``"Disabled"``
    (reset ended copies with ``reset(options={"reset_mask": mask})``). ``info`` holds arrays
    ``[N, ...]`` of the measured levels, setpoints and voltages.

    Arguments:
        num_envs: copies (>= 1).
        task: task fields to change (a mapping or a ``QTTaskConfig``).
        seed: the batched plant's seed (schedules, starts, noise, per-copy plants) until ``reset(seed=...)``.
        render_mode: ``None`` or ``"rgb_array"`` (``render()`` gives one image per copy).
        autoreset_mode: an :class:`~gymnasium.vector.AutoresetMode` or its value.
        max_episode_steps: truncate earlier than the task's length (``make_vec`` passes the
            registered 1800), as gymnasium's ``TimeLimit`` does for the single env.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS, "autoreset_mode": AutoresetMode.NEXT_STEP}

    action_shape = (2,)

    def _make_copies(self, task: Mapping | Any | None, num_envs: int, seed: int) -> _QTCopies:
        return _QTCopies(task_dict(QTTaskConfig(), task), num_envs, seed)
