"""``psvrl/PSVInterface-v0`` for gymnasium users: one env and a vector env on one batched plant.

Both are built on the TorchRL task env that :func:`psvrl.envs.psv_factory.make_psv_env`
builds, and every reset is that env's ``reset``. The single env then runs each hour on Python
floats (:class:`_PSVOneCopy`: the task env's transforms written out for one copy around the
plant step of :mod:`psvrl.envs.plants.psv_scalar`), because at batch size ``()`` the torch
step costs its ~150 tensor operations' dispatch 60 times an hour; it follows the float64
TorchRL env to round-off (tested). The vector env calls the batched env's own ``_step`` (the
hour of 60 one-minute plant iterations, the sanding PI and the expert as transforms, the ore)
without TorchRL's per-step bookkeeping (spec checks, ``"next"`` nesting, the ``step_mdp``
copy), so its per-copy cost falls with N. The flat observation and its normalisation are
computed here in numpy from their constants, read off the built env. See docs/results/benchmarks.md's
benchmark section for the speeds.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from torchrl.envs import CatTensors, ObservationNorm, StepCounter

from psvrl.controllers.psv_pi import PSVDensityLoop, PSVInterfaceExpert, interface_move
from psvrl.envs.plants.psv_scalar import minute
from psvrl.envs.psv import GENERATED_ORES
from psvrl.envs.psv_factory import make_psv_env
from psvrl.envs.transforms import ActionPenalty, CoercedAction, ControllerInLoop, IncrementalAction
from psvrl.gym_common import BatchedVectorEnv, Canvas, OneCopyEnv, check_action, find_transform
from psvrl.gym_qt import task_dict
from psvrl.tasks.psv_interface_schema import PSVTaskConfig

__all__ = ["PSVInterfaceGymEnv", "PSVInterfaceVectorEnv"]

RENDER_FPS = 10  # one frame per plant hour
INFO_KEYS = (
    ("measurement", "interface"),
    ("setpoint", "interface"),
    ("measurement", "tailings_density"),
    ("measurement", "recovery_rate"),
    ("plant", "F_m"),
    ("plant", "F_t"),
    ("expert", "action"),
)


class _PSVCopies:
    """``N`` PSV task copies (or one at batch size ``()``) behind the task env's ``reset``/``_step``."""

    def __init__(self, task: dict, num_envs: int, seed: int, dtype: torch.dtype = torch.float32) -> None:
        env = make_psv_env(task, num_envs=num_envs, seed=seed, dtype=dtype)
        if env.psv_controls["interface"] != "agent" or env.psv_controls["density"] == "agent":
            raise ValueError(
                f"the gymnasium PSV env is the interface agent's alone; task.density_control="
                f"{env.psv_controls['density']!r}, task.interface_control={env.psv_controls['interface']!r} "
                "make other agent groups (use the TorchRL env, psvrl.envs.psv_factory.make_psv_env): allowed here "
                "are density_control=pi|off with interface_control=agent"
            )
        self.env, self.base = env, env.base_env
        self.n, self.batched = max(num_envs, 1), num_envs > 0
        counter = next(t for t in env.transform if isinstance(t, StepCounter))
        cat = next(t for t in env.transform if isinstance(t, CatTensors) and t.out_keys[0] == "observation")
        norm = next(t for t in env.transform if isinstance(t, ObservationNorm) and t.in_keys == ["observation"])
        self.max_steps = int(counter.max_steps)
        self.obs_keys = [tuple(k) for k in cat.in_keys]
        self.loc, self.scale = norm.loc.numpy().astype(np.float32), norm.scale.numpy().astype(np.float32)
        self.low, self.high = self._bounds()
        self.td = None
        self.count = np.zeros(self.n, np.int64)

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        base = self.base
        # the interface can sit anywhere between an empty froth and an empty middlings zone:
        # froth thickness 0 .. settling height, on the thesis scale (eq 4.28 mapped, docs/psv_model.md)
        ends = base.vessel_levels
        width = ends[1] - ends[0]
        ranges = {
            ("measurement", "interface"): ends,
            ("setpoint", "interface"): ends,  # a setpoint outside the vessel is clipped to it
            ("plant", "F_m"): base.middlings_bounds,  # eq 4.33
            ("measurement", "interface_change"): (-width, width),
            ("setpoint", "interface_error"): (-width, width),
            ("measurement", "ore_grade"): (0.0, 1.0),  # the analyser's reading: a volume fraction (plant floor)
        }
        missing = [k for k in self.obs_keys if k not in ranges]
        if missing:
            raise ValueError(f"observation keys {missing} have no known physical range (known: {sorted(ranges)})")
        lo = np.array([ranges[k][0] for k in self.obs_keys], np.float32)
        hi = np.array([ranges[k][1] for k in self.obs_keys], np.float32)
        return ((lo - self.loc) / self.scale).astype(np.float32), ((hi - self.loc) / self.scale).astype(np.float32)

    def _rows(self, key) -> np.ndarray:
        return self.td[key].numpy().reshape(self.n, -1)

    def observation(self) -> np.ndarray:
        flat = np.concatenate([self._rows(k) for k in self.obs_keys], axis=-1).astype(np.float32)
        return np.clip((flat - self.loc) / self.scale, self.low, self.high)

    def info(self) -> dict[str, np.ndarray]:
        return {"/".join(k): self._rows(k)[:, 0].astype(np.float32) for k in INFO_KEYS}

    def seed(self, seed: int) -> None:
        """Seed setpoint draws, random starts and ore noise (the TorchRL env's ``set_seed``)."""
        self.base.set_seed(int(seed))

    def reset_copies(self, mask: np.ndarray) -> None:
        td_in = None
        if self.td is not None and self.batched and not mask.all():
            td_in = self.td.clone(recurse=False)
            td_in.set("_reset", torch.from_numpy(mask.copy()).reshape(self.n, 1))
        with torch.inference_mode():
            # the public reset: it keeps the other copies' values on a partial reset
            self.td = self.env.reset(td_in)
        self.count[mask] = 0

    def reset_copy(self, i: int, seed: int | None) -> None:
        raise ValueError(
            "PSVInterface vector envs take one seed, reset(seed=s), for the batched plant: its resets "
            "are one batched draw (per-copy seed lists are not supported)"
        )

    def advance(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        action = torch.from_numpy(np.clip(a, -1.0, 1.0).reshape(self.n, 1))
        td = self.td.set("action", action if self.batched else action.reshape(1))
        # the hour: the task env's own step, without TorchRL's bookkeeping; no autograd
        # records (inference mode: about 20 % faster at batch size (), where each of the
        # hour's ~9000 small tensor operations costs its dispatch)
        with torch.inference_mode():
            self.td = self.env._step(td)
        self.count += 1
        return self.td["reward"].numpy().reshape(self.n).astype(np.float32), self.count >= self.max_steps

    def draw(self, i: int) -> np.ndarray:
        """Copy ``i``: the vessel's froth (top) and middlings, the interface setpoint red, F_m green."""
        p, base = self.base.plant, self.base
        froth = float(self._rows(("plant", "froth_volume"))[i, 0]) / p.settling_volume
        canvas = Canvas(256, 256)
        top, left, bottom, right = 16, 72, 200, 184
        canvas.vessel(top, left, bottom, right, 1.0, color=(150, 150, 140))  # middlings fill the zone
        canvas.rect(top, left, top + froth * (bottom - top), right, (200, 160, 60))  # froth from the top
        ends = base.vessel_levels
        setpoint = float(self._rows(("setpoint", "interface"))[i, 0])
        # the thesis scale grows with the froth thickness, i.e. downward from the top
        canvas.mark(top, left, bottom, right, 1.0 - (setpoint - ends[0]) / (ends[1] - ends[0]))
        lo, hi = base.middlings_bounds
        f_m = float(self._rows(("plant", "F_m"))[i, 0])
        canvas.rect(220, left, 232, left + (right - left) * (f_m - lo) / (hi - lo), Canvas.PUMP)
        return canvas.image


class _PSVOneCopy(_PSVCopies):
    """One copy (batch size ``()``) whose hour runs on Python floats: the single env's fast path.

    Resets go through the TorchRL task env (its ``reset``: setpoint schedule, random start,
    every transform's reset) and its output is read into floats; each step is then the task
    env's hour written out for one copy, in the order its transforms run
    (:func:`psvrl.envs.psv_factory.psv_hour_transforms`): the agent's incremental F_m move
    (eqs 4.31-4.33), the sanding PI on F_t (§4.4.4), the feed cut (§4.2.5), 60 one-minute
    plant iterations of :func:`psvrl.envs.plants.psv_scalar.minute` with the env's ore
    (constant, or the env's own white-noise draws on its own clock), the hour's interface
    change, eq 4.37's reward (minus the move penalty) and the expert PI's move. The TorchRL
    env is built in float64 here, so the floats and its own step agree to round-off (the
    whole plant state to 1e-9 over 120 h, ``tests/test_gym_psv.py``). An ore profile keeps
    the TorchRL step (``fast`` is False; the env is then float32 as elsewhere).
    """

    def __init__(self, task: dict, seed: int) -> None:
        self.fast = self.supported(task)
        # float64 where the floats step: the TorchRL env then resets (and would step) in the
        # same precision, so the two agree to round-off (tests/test_gym_psv.py)
        super().__init__(task, 0, seed, dtype=torch.float64 if self.fast else torch.float32)
        if not self.fast:
            return
        env, base = self.env, self.base
        self.coeffs = base._scalar_coeffs  # the plant env's own float step constants (batch size (): scalar)
        self.minutes, self.substeps, self.plant_dt = base.steps_per_hour, base.substeps, base.plant_dt
        self.ore_flow, self.flood_flow = base._ore_flow, base._flood_flow
        self.feed = base.plant.ore_flow + base.plant.flood_flow  # FeedCut: PSVPlantEnv.least_feed without a profile
        self.constant_ore = base._constant_ore.reshape(6).tolist()
        self.density_setpoint = base.density_setpoint
        move = find_transform(env, IncrementalAction)
        self.move_scale, self.move_low, self.move_high = move.scale, move.low, move.high
        density = find_transform(env, ControllerInLoop, PSVDensityLoop).module
        self.density_active, self.density_pi = density.active, density.controller
        expert = find_transform(env, ControllerInLoop, PSVInterfaceExpert).module
        g = expert.gains
        self.expert = (
            g.interface_kp,
            g.interface_ti,
            g.interface_setpoint_weight,
            expert.per_metre,
            expert.action_flow,
        )
        penalty = find_transform(env, ActionPenalty)
        self.penalty = 0.0 if penalty is None else penalty.weight
        coerce = find_transform(env, CoercedAction)
        assert coerce is None or coerce.steps == 0, "an evaluation env is never coerced"
        self.values: dict = {}

    @staticmethod
    def supported(task: dict) -> bool:
        """Whether the task's hour is one this path writes out: the thesis's hourly layering with
        a generated ore; an ore profile (CSV: per-minute lookups, the least-feed cut) and the
        plant-floor layering (``task.low_level_minutes`` < 60, ``task.ore_analyser``) keep the TorchRL step."""
        return (
            str(task["ore"]) in GENERATED_ORES
            and int(task.get("low_level_minutes", 60)) == 60
            and task.get("ore_analyser", "none") == "none"
        )

    def reset_copies(self, mask: np.ndarray) -> None:
        super().reset_copies(mask)
        if not self.fast:
            return
        td, v = self.td, {}
        for key in (
            *self.obs_keys,
            *INFO_KEYS,
            ("plant", "F_t"),
            ("measurement", "tailings_density"),
            ("controller", "density_error"),
        ):
            v[key] = float(td[key])
        self.state = (
            float(td["plant", "froth_volume"]),
            float(td["plant", "middlings_volume"]),
            *(td["plant", k].tolist() for k in ("froth", "middlings", "tailings", "mixer")),
        )
        self.clock = int(td["clock", "plant_step"])
        self.schedule = self.base.schedule.tolist()
        self.values = v

    def advance(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not self.fast:
            return super().advance(a)
        v, base, c = self.values, self.base, self.coeffs
        action = min(max(float(a.reshape(-1)[0]), -1.0), 1.0)
        level_before, setpoint_before = v[("measurement", "interface")], v[("setpoint", "interface")]
        # the hour's commands: the agent's move of F_m, the sanding PI's F_t, both cut to the feed
        f_m = min(max(v[("plant", "F_m")] + action * self.move_scale, self.move_low), self.move_high)
        error = v[("measurement", "tailings_density")] - self.density_setpoint
        f_t = v[("plant", "F_t")]
        if self.density_active:
            f_t = float(
                self.density_pi.tailings_flow(
                    *(torch.tensor(x, dtype=torch.float64) for x in (error, v[("controller", "density_error")], f_t))
                )
            )
        v[("controller", "density_error")] = error
        f_t = min(f_t, self.feed)
        f_m = min(f_m, self.feed - f_t)
        # the hour: 60 one-minute plant iterations with the env's ore
        state, noise, ore, draw = self.state, base._noise, self.constant_ore, None
        clock = base._steps_taken
        for _ in range(self.minutes):
            if noise is not None:
                fresh = noise(clock[0] // self.minutes, 0)[0]
                if fresh is not draw:  # a new draw (hold="minute": every iteration)
                    draw, ore = fresh, fresh.to(torch.float64).tolist()
            state, _, _, _ = minute(
                state, f_m, f_t, self.ore_flow, self.flood_flow, ore, c, self.plant_dt, self.substeps
            )
            clock[0] += 1
        self.state, self.clock = state, self.clock + self.minutes
        level = base._scalar_level(state[0])  # eq 4.28, thesis scale
        tailings = c.rho_water + sum(x * e for x, e in zip(state[4], c.species_excess))  # eq 4.6
        reward = -abs(level - setpoint_before) - self.penalty * abs(action)  # eq 4.37
        time_step = self.clock // self.minutes
        setpoint = self.schedule[min(time_step, len(self.schedule) - 1)]
        # eq 4.13 on the hour's last minute: F_f as the plant computes it (the flows starved to the feed)
        feed = self.ore_flow + self.flood_flow
        tailings_flow = min(max(f_t, 0.0), feed)
        froth_flow = max(feed - min(max(f_m, 0.0), feed - tailings_flow) - tailings_flow, 0.0)
        recovery = sum(state[2][:3]) * froth_flow / (self.ore_flow * sum(ore[:3]))
        kp, ti, beta, per_metre, action_flow = self.expert
        expert = interface_move(
            kp, ti, beta, level / per_metre, level_before / per_metre, setpoint / per_metre, setpoint_before / per_metre
        )
        v.update({
            ("measurement", "interface"): level,
            ("setpoint", "interface"): setpoint,
            ("plant", "F_m"): f_m,
            ("plant", "F_t"): f_t,
            ("measurement", "tailings_density"): tailings,
            ("measurement", "recovery_rate"): recovery,
            ("measurement", "interface_change"): level - level_before,
            ("setpoint", "interface_error"): level - setpoint,
            ("expert", "action"): min(max(expert / action_flow, -1.0), 1.0),
        })  # fmt: skip
        self.count += 1
        return np.array([reward], np.float32), self.count >= self.max_steps

    def _rows(self, key) -> np.ndarray:
        if not self.fast:
            return super()._rows(key)
        if key == ("plant", "froth_volume"):
            return np.array([[self.state[0]]])
        return np.array([[self.values[key]]])

    def observation(self) -> np.ndarray:
        if not self.fast:
            return super().observation()
        flat = np.array([[self.values[k] for k in self.obs_keys]], np.float32)
        return np.clip((flat - self.loc) / self.scale, self.low, self.high)

    def info(self) -> dict[str, np.ndarray]:
        if not self.fast:
            return super().info()
        return {"/".join(k): np.array([self.values[k]], np.float32) for k in INFO_KEYS}


class PSVInterfaceGymEnv(OneCopyEnv):
    """``psvrl/PSVInterface-v0``: the PSV interface-level task (thesis §4.3.5), one env.

    Description:
        Move the middlings withdrawal F_m so that the froth-middlings interface of the Primary
        Separation Vessel follows a setpoint schedule; the task of
        :func:`psvrl.envs.psv_factory.make_psv_env` (defaults: :class:`PSVTaskConfig`).

    Action Space:
        ``Box(-1, 1, (1,), float32)``: the normalised move of F_m (eqs 4.31-4.33); values
        outside are clipped. A wrong shape or a non-finite value raises ``ValueError`` and
        leaves the state as it was.

    Observation Space:
        The task's flat normalised observation (``task.observation``, default ``markov``:
        interface, setpoint, F_m, last hour's interface change). The Box's bounds are the
        physical ranges: the interface anywhere in the vessel (froth thickness 0 to the
        settling height, on the thesis scale: about 14-91 m), F_m within eq 4.33's ±20 %,
        the hour's change and the error within ± that range's width; setpoints are clipped
        to the vessel's range (no other value can leave its bound).

    Rewards:
        eq 4.37: ``-|I(t+1) - I_SP(t)|`` in thesis m (minus ``task.reward_lambda |a|``).

    Starting State:
        The plant env's reset (``task.initial``, ``task.setpoints``).

    Episode End:
        One step is one plant hour (60 one-minute iterations). Never terminates; truncated
        after ``task.episode_hours`` (4000 h, §4.4.2, the registered ``max_episode_steps``).
        Stepping after the end without ``reset()`` raises ``RuntimeError``.

    Arguments:
        task: task fields to change (a mapping or a :class:`PSVTaskConfig`).
        seed: the env's seed until ``reset(seed=...)`` gives another.
        render_mode: ``None`` or ``"rgb_array"`` (the vessel, interface setpoint and F_m).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(self, task: Mapping | Any | None = None, *, seed: int = 0, render_mode: str | None = None) -> None:
        self._start(render_mode)
        self._copies = _PSVOneCopy(task_dict(PSVTaskConfig(), task), int(seed))
        self.observation_space = spaces.Box(self._copies.low, self._copies.high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self._copies.seed(seed)
        self._copies.reset_copies(np.ones(1, bool))
        self._state = "running"
        return self._copies.observation()[0], {k: v[0] for k, v in self._copies.info().items()}

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._check_running()
        a = check_action(action, (1,))
        reward, truncated = self._copies.advance(a[None])
        if truncated[0]:
            self._state = "ended"
        info = {k: v[0] for k, v in self._copies.info().items()}
        return self._copies.observation()[0], float(reward[0]), False, bool(truncated[0]), info


class PSVInterfaceVectorEnv(BatchedVectorEnv):
    """``num_envs`` copies of ``psvrl/PSVInterface-v0`` stepped as one batched plant env.

    ``gymnasium.make_vec("psvrl/PSVInterface-v0", num_envs=N, vectorization_mode="vector_entry_point")``.
    Each copy behaves as a :class:`PSVInterfaceGymEnv`; the env follows
    ``make_psv_env(task, num_envs=N, seed=seed)`` step for step, partial resets included.
    ``reset(seed=s)`` seeds the batched plant (setpoint draws, random starts, ore noise);
    autoreset modes as :class:`psvrl.gym_qt.QuadrupleTankVectorEnv`. ``info`` holds arrays
    ``[N]`` of the interface, its setpoint, the tailings density, recovery, F_m, F_t and the
    expert's move.

    Arguments:
        num_envs: copies (>= 1).
        task: task fields to change (a mapping or a :class:`PSVTaskConfig`).
        seed: the batched plant's seed until ``reset(seed=...)`` gives another.
        render_mode: ``None`` or ``"rgb_array"`` (one image per copy).
        autoreset_mode: an :class:`~gymnasium.vector.AutoresetMode` or its value.
        max_episode_steps: truncate earlier than the task's length (``make_vec`` passes 4000).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS, "autoreset_mode": AutoresetMode.NEXT_STEP}

    action_shape = (1,)

    def _make_copies(self, task: Mapping | Any | None, num_envs: int, seed: int) -> _PSVCopies:
        return _PSVCopies(task_dict(PSVTaskConfig(), task), num_envs, seed)
