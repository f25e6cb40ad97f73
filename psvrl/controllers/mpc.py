"""Nonlinear MPC of the quadruple tank (casadi + IPOPT): an oracle beside every controller.

The model is the env's own discretisation of eqs 3.8-3.11: ``task.substeps`` explicit Euler
steps per 5 s sample, levels clipped to ``[0, tank_height]`` after every sub-step, with the
task's plant parameters (Table 3.1 unless overridden). Constraints are the env's: pump
voltages in ``[v_min, v_max]`` (0-6 V) and moves ``|v_k - v_{k-1}| <= dv_max`` (0.5 V a step).
The cost, over ``horizon`` steps, is

    sum_k  track_weight * sum_i tank_weights_i (h_i,k+1 - sp_i,k)^2  +  move_weight * |v_k - v_{k-1}|^2

with ``sp_k`` the setpoint in force during step ``k``, the error convention of
:func:`psvrl.tasks.qt_servo.tracking_metrics` (the level *after* a step against the setpoint the
step was taken for).

Options (:class:`psvrl.config.MPCConfig`, the ``mpc.*`` keys of ``psvrl.evaluate`` and
``psvrl.record``, ``--mpc KEY=VALUE`` of ``psvrl.compare``):

* ``preview``: off (the default, the fair comparison: an RL actor sees only the present
  setpoint) holds the present setpoint over the horizon; on reads the coming setpoints from
  the env's schedule.
* ``estimator``: ``offset_free`` (the default) or ``none`` (a plain NMPC, no integral
  action). ``offset_free``: a constant
  additive state disturbance ``w`` in the model, ``h_{k+1} = clip(F(h_k, v_k) + w)``, moved
  after every step by ``estimator_gain`` times the error of the model's one-step prediction
  of the measured levels (a constant-disturbance observer: integral action). At a steady
  state the model then predicts the measured levels, so a setpoint is held without offset
  even when the plant is not the model (a process shift).
* ``horizon`` (80 steps = 400 s by default: with 40 the NMPC settles 0.19 cm off the setpoint
  even on the nominal plant, the finite horizon against the non-minimum-phase zero; with 10
  or 20 it drives the upper tanks to their limits and IPOPT fails often; see docs/mpc.md),
  ``track_weight``, ``tank_weights`` (h1, h2; ``[3, 1]`` by default, chosen on training
  schedules and confirmed on validation ones: with ``[1, 1]`` the MPC trades tank 1 for tank 2
  and its h1 MSE is above the PI's), ``move_weight``, ``max_iter`` (IPOPT iterations a solve).
* ``model``: ``task`` (the default, the fair oracle) builds the model from the task's plant,
  which may not be the env's (a process shift, per-copy spread); ``env`` gives each env copy
  its own plant (``copy_plants``): a perfect-model oracle, and the privileged expert that
  :mod:`psvrl.dagger` labels spread plants with.

Speed: the NLP (multiple shooting: voltages and levels over the horizon as variables, the
model as equality constraints, plant parameters, measured state, setpoints and disturbance
as NLP parameters) is built once per policy and solved for each env copy in turn, each copy
warm-started from its own previous solution shifted by one step. Solve time per step and the
number of failed solves are counted in :attr:`MPCPolicy.stats` (the ``mpc`` entry of
``psvrl.evaluate``'s JSON). A warm-started solve that fails is retried once from the present
state with IPOPT's cold-start settings and five times ``max_iter`` (counted as
``cold_retries``). A solve that still
fails (IPOPT not converged, or an exception) does not pass silently: the move is taken from the copy's previous plan (the step after the one it
applied; no move if there is none), a warning names the IPOPT status once per policy, and
the failure is counted.

casadi is an optional extra: ``pip install -e '.[mpc]'``.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from psvrl.config import MPCConfig
from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams

__all__ = ["ESTIMATORS", "MPCPolicy", "check_options"]

ESTIMATORS = ("none", "offset_free")
MODELS = ("task", "env")
# The plant's sqrt(max(h, 0)) has an infinite slope at an empty tank, which IPOPT cannot
# differentiate: below SQRT_FLOOR (1e-4 cm, a tank empty for every practical purpose) the
# model's sqrt is the quadratic through 0 that meets sqrt at the floor with the same value
# and slope (so the model is smooth once), at most 0.003 cm/s of outflow off the plant's.
SQRT_FLOOR = 1e-4
CLIP_SMOOTHING = 1e-3  # cm, see _smooth_clip


def check_options(options: Any) -> MPCConfig:
    """An :class:`MPCConfig` from a mapping, dataclass or DictConfig, every value checked.

    Raises:
        ValueError: naming the bad key or value and what is allowed.
    """
    if options is None:
        return MPCConfig()
    if isinstance(options, MPCConfig):
        values = dataclasses.asdict(options)
    elif hasattr(options, "items"):
        values = dict(options.items())
    else:
        raise ValueError(f"MPC options must be a mapping of {sorted(f.name for f in dataclasses.fields(MPCConfig))}")
    known = {f.name for f in dataclasses.fields(MPCConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown MPC option(s) {unknown}; allowed: {sorted(known)}")
    cfg = MPCConfig(**values)
    problems = []
    if not (isinstance(cfg.horizon, int) and not isinstance(cfg.horizon, bool) and 1 <= cfg.horizon <= 500):
        problems.append(f"mpc.horizon={cfg.horizon!r} must be an integer in [1, 500] (steps of dt)")
    for name in ("track_weight", "move_weight"):
        value = getattr(cfg, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            problems.append(f"mpc.{name}={value!r} must be a finite number >= 0")
    if isinstance(cfg.track_weight, (int, float)) and cfg.track_weight == 0:
        problems.append("mpc.track_weight=0 would leave nothing to track; allowed: a number > 0")
    weights = (
        list(cfg.tank_weights)
        if isinstance(cfg.tank_weights, (list, tuple)) or hasattr(cfg.tank_weights, "__len__")
        else None
    )
    if not (
        weights
        and len(weights) == 2
        and all(isinstance(w, (int, float)) and math.isfinite(w) and w > 0 for w in weights)
    ):
        problems.append(f"mpc.tank_weights={cfg.tank_weights!r} must be two finite numbers > 0 (h1, h2)")
    else:
        cfg.tank_weights = [float(w) for w in weights]
    if not isinstance(cfg.preview, bool):
        problems.append(f"mpc.preview={cfg.preview!r} must be true or false")
    if cfg.estimator not in ESTIMATORS:
        problems.append(f"mpc.estimator={cfg.estimator!r}; allowed: {list(ESTIMATORS)}")
    if not (isinstance(cfg.estimator_gain, (int, float)) and 0 < cfg.estimator_gain <= 1):
        problems.append(f"mpc.estimator_gain={cfg.estimator_gain!r} must lie in (0, 1]")
    if cfg.model not in MODELS:
        problems.append(f"mpc.model={cfg.model!r}; allowed: {list(MODELS)}")
    if not (isinstance(cfg.max_iter, int) and not isinstance(cfg.max_iter, bool) and cfg.max_iter >= 1):
        problems.append(f"mpc.max_iter={cfg.max_iter!r} must be an integer >= 1")
    if problems:
        raise ValueError("; ".join(problems))
    return cfg


def _import_casadi():
    try:
        import casadi
    except ImportError:
        raise ValueError(
            "policy=mpc needs casadi, an optional extra: pip install -e '.[mpc]' (make test installs it)"
        ) from None
    return casadi


def _plant_vector(plant: QuadrupleTankParams) -> np.ndarray:
    """The model's 14 plant numbers: holes, areas, pump gains per tank, 2 g, tank height."""
    p = plant
    return np.array(
        [p.a1, p.a2, p.a3, p.a4, p.A1, p.A2, p.A3, p.A4,
         # eqs 3.8-3.11: tank 1 gets gamma1 k1 v1, tank 2 gamma2 k2 v2, tank 3 (1 - gamma2) k2 v2,
         # tank 4 (1 - gamma1) k1 v1
         p.gamma1 * p.k1, p.gamma2 * p.k2, (1 - p.gamma2) * p.k2, (1 - p.gamma1) * p.k1,
         2.0 * p.g, p.tank_height],
        dtype=np.float64,
    )  # fmt: skip


def _model_step(ca, h, v, w, plant, dt: float, substeps: int):
    """One sample of the env's integrator (``euler_step``) in casadi, plus the disturbance ``w``.

    ``w`` is added before the last clip, so the predicted levels stay inside the tanks.
    """
    hole, area, gain, two_g, height = plant[0:4], plant[4:8], plant[8:12], plant[12], plant[13]
    h_dt = dt / substeps
    for i in range(substeps):
        level = ca.fmax(h, 0.0)
        # both branches are evaluated (and differentiated): the floor inside the sqrt keeps the
        # unused one finite, else its infinite slope at 0 times 0 gives NaN derivatives
        chord = level / math.sqrt(SQRT_FLOOR) * (1.5 - 0.5 * level / SQRT_FLOOR)
        root = ca.if_else(level >= SQRT_FLOOR, ca.sqrt(ca.fmax(level, SQRT_FLOOR)), chord)
        outflow = hole * ca.sqrt(two_g) * root
        inflow = ca.vertcat(gain[0] * v[0] + outflow[2], gain[1] * v[1] + outflow[3], gain[2] * v[1], gain[3] * v[0])
        h = h + (inflow - outflow) / area * h_dt
        if i == substeps - 1:
            h = h + w
        h = _smooth_clip(ca, h, height)
    return h


def _smooth_clip(ca, h, height):
    """``clip(h, 0, height)`` with its corners rounded over ``CLIP_SMOOTHING`` cm.

    The plant's hard clip puts a kink in the model where an upper tank empties (a pump near
    0 V, which the optimum uses to move the levels fast); IPOPT stalls on that kink (18 % of
    the solves on training schedules failed). ``max(x, 0) ~ (x + sqrt(x^2 + e^2)) / 2`` differs
    from the clip by less than ``e^2 / (4 d)`` at a distance ``d`` from a limit: 2.5e-5 cm at
    0.01 cm, and at most ``e / 2`` at the limit itself.
    """
    e2 = CLIP_SMOOTHING**2
    low = 0.5 * (h + ca.sqrt(h * h + e2))
    over = low - height
    return height - 0.5 * (-over + ca.sqrt(over * over + e2))


class _Solver:
    """The NLP of one horizon, built once; :meth:`solve` runs IPOPT for one env copy."""

    def __init__(self, cfg: MPCConfig, dt: float, substeps: int, dv_max: float) -> None:
        ca = _import_casadi()
        n = cfg.horizon
        self.n = n
        v = ca.SX.sym("v", 2, n)  # voltages applied during steps 0..n-1
        h = ca.SX.sym("h", 4, n)  # levels after steps 0..n-1
        h0 = ca.SX.sym("h0", 4)
        v_prev = ca.SX.sym("v_prev", 2)
        sp = ca.SX.sym("sp", 2, n)
        w = ca.SX.sym("w", 4)
        plant = ca.SX.sym("plant", 14)
        cost, dynamics, moves = 0, [], []
        h_before, v_before = h0, v_prev
        for k in range(n):
            predicted = _model_step(ca, h_before, v[:, k], w, plant, dt, substeps)
            dynamics.append(h[:, k] - predicted)
            move = v[:, k] - v_before
            moves.append(move)
            err = h[0:2, k] - sp[:, k]
            weighted = cfg.tank_weights[0] * err[0] ** 2 + cfg.tank_weights[1] * err[1] ** 2
            cost = cost + cfg.track_weight * weighted + cfg.move_weight * ca.dot(move, move)
            h_before, v_before = h[:, k], v[:, k]
        x = ca.vertcat(ca.reshape(v, -1, 1), ca.reshape(h, -1, 1))
        p = ca.vertcat(h0, v_prev, ca.reshape(sp, -1, 1), w, plant)
        g = ca.vertcat(*dynamics, *moves)
        self.n_dyn, self.n_move = 4 * n, 2 * n
        opts = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.max_iter": int(cfg.max_iter),
            "ipopt.tol": 1e-6,
            # an emptying upper tank (a pump near 0 V) puts the optimum on the model's clip at
            # 0 cm, where the KKT error stalls near 1e-4: accept 1e-3 when the model holds to
            # 1e-6 cm (seen on training schedules: 18 % of the solves failed without this)
            "ipopt.acceptable_tol": 1e-3,
            "ipopt.acceptable_iter": 5,
            "ipopt.acceptable_constr_viol_tol": 1e-6,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.warm_start_bound_push": 1e-6,
            "ipopt.warm_start_mult_bound_push": 1e-6,
            "ipopt.mu_init": 1e-4,
        }
        problem = {"x": x, "p": p, "f": cost, "g": g}
        self.nlp = ca.nlpsol("qt_mpc", "ipopt", problem, opts)
        # a second solver with IPOPT's cold-start settings: the retry of a warm start that failed
        # and five times the iterations (a large setpoint move that empties an upper tank took
        # about 200 from a cold start)
        cold = {k: v for k, v in opts.items() if "warm_start" not in k and k != "ipopt.mu_init"}
        cold["ipopt.max_iter"] = 5 * int(cfg.max_iter)
        self.nlp_cold = ca.nlpsol("qt_mpc_cold", "ipopt", problem, cold)
        self.lbg = np.concatenate([np.zeros(self.n_dyn), np.full(self.n_move, -dv_max)])
        self.ubg = np.concatenate([np.zeros(self.n_dyn), np.full(self.n_move, dv_max)])
        # one-step model without the NLP, for the disturbance estimator's prediction
        hs, vs, ws = ca.SX.sym("h", 4), ca.SX.sym("v", 2), ca.SX.sym("w", 4)
        self.one_step = ca.Function("qt_step", [hs, vs, ws, plant], [_model_step(ca, hs, vs, ws, plant, dt, substeps)])

    def bounds(self, v_min: float, v_max: float, height: float) -> tuple[np.ndarray, np.ndarray]:
        n = self.n
        lbx = np.concatenate([np.full(2 * n, v_min), np.zeros(4 * n)])
        ubx = np.concatenate([np.full(2 * n, v_max), np.full(4 * n, height)])
        return lbx, ubx


def _shift(x: np.ndarray, n: int, width_v: int = 2, width_h: int = 4) -> np.ndarray:
    """The previous solution moved one step ahead (the last step repeated): the warm start."""
    v = x[: width_v * n].reshape(n, width_v)
    h = x[width_v * n :].reshape(n, width_h)
    v = np.concatenate([v[1:], v[-1:]])
    h = np.concatenate([h[1:], h[-1:]])
    return np.concatenate([v.reshape(-1), h.reshape(-1)])


class MPCPolicy(TensorDictModuleBase):
    """Nonlinear MPC as a TensorDict policy: writes ``"action"`` (the voltage move, V).

    Reads the measured levels, the pump voltages, the present setpoint and the step index of
    each env copy (and, with ``preview``, the env's schedule). Per-copy state (warm start,
    disturbance estimate, previous measurement) is reset where ``time_step`` is 0.

    Args:
        plant: the model's plant (the task's parameters; the env's copies may differ from it,
            as under a process shift).
        options: an :class:`~psvrl.config.MPCConfig` or mapping (checked by :func:`check_options`).
        dt, substeps, dv_max: the env's sample time, Euler sub-steps and move bound.
        schedule_source: an object with ``schedule`` ``[*batch, steps, 2]`` (the plant env),
            read only with ``preview``.
        copy_plants: with ``model=env``, each env copy's own plant (in the order of the
            flattened batch; one plant for all copies if one is given).

    Attributes:
        stats: ``{"solves", "failed_solves", "failed_status" (count per IPOPT status),
            "solve_ms_mean", "solve_ms_max", "cold_retries", "options"}``, updated as the
            policy runs (a solve's time includes its cold retry).
    """

    in_keys = [("measurement", "h"), ("plant", "v"), ("setpoint", "h"), "time_step"]
    out_keys = ["action"]

    def __init__(
        self,
        plant: QuadrupleTankParams,
        options: Any = None,
        *,
        dt: float = 5.0,
        substeps: int = 1,
        dv_max: float = 0.5,
        schedule_source: Any = None,
        copy_plants: Any = None,
    ) -> None:
        super().__init__()
        self.cfg = check_options(options)
        if self.cfg.model == "env" and copy_plants is None:
            raise ValueError("mpc.model=env needs each env copy's plant (copy_plants)")
        if self.cfg.preview and schedule_source is None:
            raise ValueError("mpc.preview=true needs the env's schedule (schedule_source)")
        self.plant, self.dt, self.substeps, self.dv_max = plant, float(dt), int(substeps), float(dv_max)
        self.schedule_source = schedule_source
        self.solver = _Solver(self.cfg, self.dt, self.substeps, self.dv_max)
        self.plant_vec = _plant_vector(plant)
        self.copy_plant_vecs = None
        if self.cfg.model == "env":
            plants = list(copy_plants) if isinstance(copy_plants, (list, tuple)) else [copy_plants]
            self.copy_plant_vecs = [_plant_vector(p) for p in plants]
        self.lbx, self.ubx = self.solver.bounds(plant.v_min, plant.v_max, plant.tank_height)
        self._copies: dict[int, dict] = {}
        self._warned = False
        self._solve_s_total = 0.0
        self.stats: dict = {
            "solves": 0,
            "failed_solves": 0,
            "failed_status": {},
            "solve_ms_mean": float("nan"),
            "solve_ms_max": 0.0,
            "cold_retries": 0,
            "options": dataclasses.asdict(self.cfg),
        }

    # ------------------------------------------------------------ per copy
    def _setpoints(self, copy: int, t: int, present: np.ndarray, batched: bool) -> np.ndarray:
        n = self.solver.n
        if not self.cfg.preview:
            return np.repeat(present[None, :], n, axis=0)
        schedule = self.schedule_source.schedule
        rows = schedule[copy] if batched else schedule
        idx = torch.arange(t, t + n).clamp_max(rows.shape[-2] - 1)  # past the end the last value holds
        return rows.index_select(-2, idx).double().numpy()

    def _model_plant(self, copy: int) -> np.ndarray:
        """The model's plant numbers for env copy ``copy``: the task's, or with ``model=env`` its own."""
        if self.copy_plant_vecs is None:
            return self.plant_vec
        if len(self.copy_plant_vecs) == 1:
            return self.copy_plant_vecs[0]
        return self.copy_plant_vecs[copy]

    def _update_disturbance(self, state: dict, h_meas: np.ndarray, v: np.ndarray, plant_vec: np.ndarray) -> None:
        """Offset-free estimate: filter the one-step prediction error of the model with ``w``.

        The prediction ``clip(F(h_prev, v) + w)`` uses the present estimate; its error is how
        far ``w`` is off, and ``w`` moves by ``estimator_gain`` of it (a constant-disturbance
        observer, integral action in the loop).
        """
        if self.cfg.estimator == "none" or state.get("h_prev") is None:
            return
        predicted = np.asarray(self.solver.one_step(state["h_prev"], v, state["w"], plant_vec)).reshape(-1)
        state["w"] = state["w"] + self.cfg.estimator_gain * (h_meas - predicted)

    def _solve_copy(self, copy: int, h_meas, v, sp_now, t: int, batched: bool) -> np.ndarray:
        state = self._copies.get(copy)
        if state is None or t == 0:
            state = {"x": None, "lam_x": None, "lam_g": None, "w": np.zeros(4), "h_prev": None, "plan": None}
            self._copies[copy] = state
        plant_vec = self._model_plant(copy)
        self._update_disturbance(state, h_meas, v, plant_vec)
        sp = self._setpoints(copy, t, sp_now, batched)
        p = np.concatenate([h_meas, v, sp.reshape(-1), state["w"], plant_vec])
        n = self.solver.n
        if state["x"] is None:
            x0 = np.concatenate([np.tile(v, n), np.tile(np.clip(h_meas, 0.0, self.plant.tank_height), n)])
            kwargs = {}
        else:
            x0 = _shift(state["x"], n)
            kwargs = {"lam_x0": _shift(state["lam_x"], n), "lam_g0": np.concatenate(
                [_shift_rows(state["lam_g"][: 4 * n], n, 4), _shift_rows(state["lam_g"][4 * n :], n, 2)])}  # fmt: skip
        start = time.perf_counter()
        sol, ok, status = self._run(self.solver.nlp, x0, p, kwargs)
        if not ok and kwargs:
            # a warm start from the previous problem can trap IPOPT (seen after a setpoint
            # move); retry once from the present state with IPOPT's cold-start settings
            self.stats["cold_retries"] += 1
            x_cold = np.concatenate([np.tile(v, n), np.tile(np.clip(h_meas, 0.0, self.plant.tank_height), n)])
            sol, ok, status = self._run(self.solver.nlp_cold, x_cold, p, {})
        elapsed = time.perf_counter() - start
        self._count(elapsed, ok, status)
        state["h_prev"] = h_meas
        if ok:
            x = np.asarray(sol["x"]).reshape(-1)
            state["x"], state["lam_x"], state["lam_g"] = (
                x,
                np.asarray(sol["lam_x"]).reshape(-1),
                np.asarray(sol["lam_g"]).reshape(-1),
            )
            plan = x[: 2 * n].reshape(n, 2)
            state["plan"] = plan[1:]
            move = plan[0] - v
        else:
            # fall back to the previous plan's next voltage (no move if there is none)
            plan = state.get("plan")
            move = (plan[0] - v) if plan is not None and len(plan) else np.zeros(2)
            state["plan"] = plan[1:] if plan is not None and len(plan) else None
            state["x"] = None if state["x"] is None else _shift(state["x"], n)
        # the plant model's next input is the voltage after this move (the env applies it)
        return np.clip(move, -self.dv_max, self.dv_max)

    def _run(self, nlp, x0: np.ndarray, p: np.ndarray, kwargs: dict) -> tuple[Any, bool, str]:
        try:
            sol = nlp(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=self.solver.lbg, ubg=self.solver.ubg, **kwargs)
        except RuntimeError as exc:
            return None, False, f"exception: {exc}".splitlines()[0][:120]
        stats = nlp.stats()
        return sol, bool(stats["success"]), str(stats["return_status"])

    def _count(self, elapsed: float, ok: bool, status: str) -> None:
        s = self.stats
        s["solves"] += 1
        self._solve_s_total += elapsed
        s["solve_ms_mean"] = 1000.0 * self._solve_s_total / s["solves"]
        s["solve_ms_max"] = max(s["solve_ms_max"], 1000.0 * elapsed)
        if not ok:
            s["failed_solves"] += 1
            s["failed_status"][status] = s["failed_status"].get(status, 0) + 1
            if not self._warned:
                self._warned = True
                warnings.warn(
                    f"MPC solve failed ({status}); the copy's previous plan is applied instead. "
                    "Failures are counted in stats['failed_solves'] (the 'mpc' entry of an evaluation).",
                    RuntimeWarning,
                    stacklevel=3,
                )

    # ------------------------------------------------------------ policy
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        h = tensordict["measurement", "h"]
        batched = h.dim() > 1
        h_all = h.reshape(-1, 4).double().numpy()
        v_all = tensordict["plant", "v"].reshape(-1, 2).double().numpy()
        sp_all = tensordict["setpoint", "h"].reshape(-1, 2).double().numpy()
        t_all = tensordict["time_step"].reshape(-1).tolist()
        moves = np.stack(
            [self._solve_copy(i, h_all[i], v_all[i], sp_all[i], int(t_all[i]), batched) for i in range(h_all.shape[0])]
        )
        action = torch.as_tensor(moves, dtype=h.dtype).reshape(*h.shape[:-1], 2)
        tensordict.set("action", action)
        return tensordict


def _shift_rows(values: np.ndarray, n: int, width: int) -> np.ndarray:
    rows = values.reshape(n, width)
    return np.concatenate([rows[1:], rows[-1:]]).reshape(-1)
