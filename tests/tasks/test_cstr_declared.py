"""The declared CSTR task reproduces the hand-written one it replaced, bit for bit in one process.

``_Reference`` is the former ``psvrl.tasks.cstr_servo.CSTREnv`` (its reset, schedules and step,
condensed, with its transforms, PI and metrics as they were). Both run in the same process on
the same machine, so the same float32 operations in the same order give the same bits: the
comparisons are exact (``torch.equal``), which is what "outputs byte-identical" asks (the
evaluate JSON and compare tables were also diffed byte for byte across the change, the note of
issue 28). A difference here means the generic servo layer changed the CSTR's arithmetic.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import CatTensors, Compose, EnvBase, ObservationNorm, RewardSum, StepCounter, TransformedEnv

from psvrl.envs.plants.cstr import CSTRParams, rk4_step, steady_state_of_concentration
from psvrl.envs.transforms import ErrorIntegral, PreviousError, TrackingError, merge_reset_rows, reset_rows
from psvrl.rollouts import evaluate_policy
from psvrl.tasks import get_task
from psvrl.tasks.cstr_servo import STANDARD_CSTR_SCHEDULE, CSTRTaskConfig, make_cstr_env, simc_gains

TASK = dataclasses.asdict(CSTRTaskConfig())


class _Reference(EnvBase):
    """The hand-written CSTR env of before the declaration (keys ``("plant", "c_a" | "T" | "tc")``)."""

    batch_locked = True

    def __init__(self, cfg: dict, batch_size=(), schedule="random", seed=0) -> None:
        super().__init__(batch_size=torch.Size(batch_size))
        self.plant = CSTRParams(**cfg["plant"])
        self.params = self.plant.to_tensordict(self.batch_size)
        self.steps, self.dt, self.substeps = cfg["episode_steps"], cfg["dt"], cfg["substeps"]
        self.dtc_max, self.error_scale, self.reward_lambda = cfg["dtc_max"], cfg["error_scale"], cfg["reward_lambda"]
        self.range, self.holds = (cfg["setpoint_low"], cfg["setpoint_high"]), (cfg["hold_min_steps"], cfg["hold_max_steps"])  # fmt: skip
        self.initial = cfg["initial"] if isinstance(schedule, str) else "nominal"
        self.fixed = None if isinstance(schedule, str) else schedule.float()
        self.schedule = torch.zeros(*self.batch_size, self.steps, 1)
        self.gen = torch.Generator().manual_seed(seed)
        shape, one = self.batch_size, (*self.batch_size, 1)
        p = self.plant
        self.observation_spec = Composite(
            plant=Composite(c_a=Bounded(0.0, p.C_Af, shape=one), T=Unbounded(shape=one),
                            tc=Bounded(p.Tc_min, p.Tc_max, shape=one), shape=shape),
            setpoint=Composite(c_a=Bounded(0.0, p.C_Af, shape=one), shape=shape),
            time_step=Unbounded(shape=one, dtype=torch.int64), shape=shape,
        )  # fmt: skip
        self.action_spec = Bounded(-self.dtc_max, self.dtc_max, shape=one)
        self.reward_spec = Unbounded(shape=one)
        self.done_spec = Composite(done=Categorical(2, shape=one, dtype=torch.bool),
                                   terminated=Categorical(2, shape=one, dtype=torch.bool), shape=shape)  # fmt: skip

    def _setpoint_at(self, t):
        return torch.gather(self.schedule, -2, t.clamp_max(self.steps - 1).unsqueeze(-1)).squeeze(-2)

    def _reset(self, tensordict, **kwargs):
        shape = self.batch_size
        mask, n = reset_rows(tensordict, shape)
        (low, high), (h0, h1) = self.range, self.holds
        if self.fixed is not None:
            schedule = self.fixed.expand(n, -1, -1)
        else:
            segments = self.steps // h0 + 1
            values = low + (high - low) * torch.rand(n, segments, generator=self.gen)
            holds = torch.randint(h0, h1 + 1, (n, segments), generator=self.gen)
            t = torch.arange(self.steps).expand(n, -1).contiguous()
            segment = torch.searchsorted(holds.cumsum(-1), t, right=True).clamp_max(segments - 1)
            schedule = values.gather(1, segment).unsqueeze(-1)
        ca0 = schedule[:, 0, 0]
        if self.initial == "random":
            ca0 = low + (high - low) * torch.rand(n, generator=self.gen)
        temp0, tc0 = steady_state_of_concentration(ca0, self.params[mask] if shape else self.params.unsqueeze(0))
        fresh = {("plant", "c_a"): ca0.unsqueeze(-1), ("plant", "T"): temp0.unsqueeze(-1),
                 ("plant", "tc"): tc0.clamp(self.plant.Tc_min, self.plant.Tc_max).unsqueeze(-1),
                 "time_step": torch.zeros(n, 1, dtype=torch.int64)}  # fmt: skip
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

    def _step(self, td):
        move = td["action"].clamp(-self.dtc_max, self.dtc_max)
        tc = (td["plant", "tc"] + move).clamp(self.plant.Tc_min, self.plant.Tc_max)
        x = rk4_step(
            torch.cat([td["plant", "c_a"], td["plant", "T"]], -1), tc, self.params, self.dt / 60.0, self.substeps
        )
        error = (td["setpoint", "c_a"] - x[..., :1]) / self.error_scale
        reward = -(error**2) - self.reward_lambda * move.abs() / self.dtc_max
        t = td["time_step"] + 1
        done = torch.zeros_like(reward, dtype=torch.bool)
        return TensorDict({"plant": {"c_a": x[..., :1], "T": x[..., 1:], "tc": tc}, "setpoint": {"c_a": self._setpoint_at(t)},
                           "time_step": t, "reward": reward, "done": done, "terminated": done.clone()}, batch_size=self.batch_size)  # fmt: skip

    def _set_seed(self, seed):
        self.gen.manual_seed(0 if seed is None else int(seed))


def _reference_env(cfg: dict, num_envs: int, seed: int, setpoints: str) -> TransformedEnv:
    if setpoints == "standard":
        rows = torch.tensor(STANDARD_CSTR_SCHEDULE, dtype=torch.float64)
        t = torch.arange(cfg["episode_steps"], dtype=torch.float64) * cfg["dt"] / 60.0
        schedule = rows[(torch.searchsorted(rows[:, 0].contiguous(), t, right=True) - 1).clamp_min(0), 1:].float()
    else:
        schedule = "random"
    env = _Reference(cfg, (num_envs,) if num_envs else (), schedule, seed)
    p, mid = env.plant, (cfg["setpoint_low"] + cfg["setpoint_high"]) / 2
    keys = [("plant", "c_a"), ("plant", "T"), ("plant", "tc"), ("setpoint", "c_a"), ("setpoint", "error")]
    norms = [
        (mid, 0.05),
        (323.0, 10.0),
        ((p.Tc_min + p.Tc_max) / 2, (p.Tc_max - p.Tc_min) / 4),
        (mid, 0.05),
        (0.0, 0.02),
    ]
    if cfg["observation"] == "error_integral":
        keys, norms = [*keys, ("setpoint", "error_integral")], [*norms, (0.0, 0.05)]
    loc, scale = zip(*norms)
    return TransformedEnv(env, Compose(
        StepCounter(max_steps=cfg["episode_steps"]),
        TrackingError(("setpoint", "c_a"), ("plant", "c_a"), components=None),
        ErrorIntegral(dt=cfg["dt"], tau=60.0, limit=0.1), PreviousError(),
        CatTensors(in_keys=keys, out_key="observation", del_keys=False, sort=False),
        ObservationNorm(loc=torch.tensor(loc), scale=torch.tensor(scale), in_keys=["observation"], standard_normal=True),
        RewardSum(),
    ))  # fmt: skip


def _pairs(ref: TensorDict, new: TensorDict) -> list[tuple[str, torch.Tensor, torch.Tensor]]:
    """The same quantity under the old and the new keys."""
    return [
        ("c_a", ref["plant", "c_a"], new["plant", "x"][..., :1]),
        ("T", ref["plant", "T"], new["plant", "x"][..., 1:]),
        ("T_c", ref["plant", "tc"], new["plant", "u"]),
        ("setpoint", ref["setpoint", "c_a"], new["setpoint", "y"]),
        ("observation", ref["observation"], new["observation"]),
    ]


@pytest.mark.parametrize(
    ("overrides", "setpoints"),
    [({}, "random"), ({"initial": "nominal", "observation": "error"}, "random"), ({}, "standard"),
     ({"dt": 7.0, "substeps": 3, "dtc_max": 0.3, "error_scale": 0.003, "setpoint_low": 0.86}, "random")],
)  # fmt: skip
def test_the_declared_env_equals_the_hand_written_one(overrides, setpoints):
    """Random moves (some beyond the bound, so clipped) over two episodes with partial resets."""
    cfg = {**TASK, "episode_steps": 50, **overrides}
    ref, new = _reference_env(cfg, 5, 3, setpoints), make_cstr_env(cfg, num_envs=5, seed=3, setpoints=setpoints)
    a, b = ref.reset(), new.reset()
    moves = torch.Generator().manual_seed(1)
    for step in range(80):
        for name, x, y in _pairs(a, b):
            assert torch.equal(x, y), (step, name)
        action = 1.5 * cfg["dtc_max"] * (2 * torch.rand(5, 1, generator=moves) - 1)
        a["action"], b["action"] = action, action.clone()
        a, b = ref.step(a), new.step(b)
        assert torch.equal(a["next", "reward"], b["next", "reward"]), step
        a, b = ref.step_mdp(a), new.step_mdp(b)
        if step % 23 == 22:  # a partial reset of two copies
            mask = torch.tensor([[True], [False], [True], [False], [False]])
            a["_reset"], b["_reset"] = mask, mask.clone()
            a, b = ref.reset(a), new.reset(b)


def test_the_pi_metrics_and_table_equal_the_hand_written_ones():
    """``policy=pi`` on the standard schedule: the old PI (gains in float64, then each float32 op
    in its order), the old metrics' formulas and table, all exact."""
    spec = get_task("cstr_servo")
    env, pi, info = spec.baselines["pi"](TASK, make_cstr_env(TASK, setpoints="standard"))
    result, rollout = evaluate_policy(env, pi, metrics=spec.metrics)
    kc, ti = simc_gains(CSTRParams())
    ki = kc * TASK["dt"] / ti
    ref_env = _reference_env(TASK, 0, 0, "standard")
    td = ref_env.reset()
    rows = []
    for _ in range(TASK["episode_steps"]):
        e = td["setpoint", "error"]
        td["action"] = (kc * (e - td["setpoint", "error_previous"]) + ki * e).clamp(-1.0, 1.0)
        td = ref_env.step(td)
        rows.append(td.clone())
        td = ref_env.step_mdp(td)
    ref = torch.stack(rows)
    error = ref["setpoint", "c_a"][..., 0] - ref["next", "plant", "c_a"][..., 0]
    expected = {
        "mse": float((error**2).mean()),
        "iae": float(error.abs().sum(-1).mean()),
        "tc_var": float(ref["next", "plant", "tc"][..., 0].var(dim=-1).mean()),
        "episode_return": float(ref["next", "reward"].sum(dim=(-2, -1)).mean()),
    }
    assert torch.equal(rollout["action"], ref["action"])
    assert {k: result[k] for k in expected} == expected and result["costs"] == {}
    assert info == {"policy": "pi", "gains": f"Kc={kc:.2f} K L/mol, Ti={ti:.1f} s"}
    assert spec.format_table(result).splitlines() == [
        "| variable | MSE [mol²/L²] | IAE [mol/L] | T_c variance [K²] |",
        "|---|---|---|---|",
        f"| C_A | {expected['mse']:.3e} | {expected['iae']:.4f} | {expected['tc_var']:.4f} |",
        f"episode return: {expected['episode_return']:.2f}",
    ]
    headers = [c.header for c in spec.comparison.columns]
    assert headers == ["C_A MSE [mol²/L²]", "C_A IAE [mol/L]", "T_c variance [K²]", "return"]
    assert [c.fmt for c in spec.comparison.columns] == [".3e", ".4f", ".4f", ".1f"]
    assert [(c.header, c.fmt) for c in spec.cohort.summary] == [("C_A MSE [mol²/L²]", ".2e")]
