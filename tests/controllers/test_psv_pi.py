"""PI loops of the PSV (psvrl/controllers/psv_pi.py): signs, bounds, anti-windup, settling, envelope."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from psvrl.controllers.psv_pi import PSVPIController, PSVPIGains, closed_loop
from psvrl.envs.plants.psv import PSVParams, from_thesis_level, nominal_inputs, steady_state
from psvrl.envs.plants.psv_disturbances import WhiteNoiseOre
from psvrl.psv_metrics import PSV_LEVEL_RESOLUTION, psv_metrics

P = PSVParams()
F64 = torch.float64


@pytest.fixture(scope="module")
def nominal():
    return nominal_inputs(P)


def _ctrl(nominal, **gains):
    return PSVPIController(float(nominal[1].middlings_flow), P.tailings_flow, PSVPIGains(**gains))


def _call(ctrl, memory, level, sp, rho, rho_sp, fm, ft):
    t = lambda x: torch.tensor(x, dtype=F64)
    return ctrl(memory, t(level), t(sp), t(rho), t(rho_sp), t(fm), t(ft))


def test_signs_and_bounds(nominal):
    ctrl = _ctrl(nominal, density_mode="regulate")
    fm0, ft0 = float(nominal[1].middlings_flow), P.tailings_flow
    mem = ctrl.reset(torch.tensor(0.0, dtype=F64))
    # froth too thick (e > 0, eq 4.54) -> less F_m; tailings too dense -> more F_t
    fm, ft, _ = _call(ctrl, mem, 1.1, 1.0, 1500.0, 1460.0, fm0, ft0)
    assert float(fm) < fm0 and float(ft) > ft0
    fm, ft, _ = _call(ctrl, mem, 0.9, 1.0, 1400.0, 1460.0, fm0, ft0)
    assert float(fm) > fm0 and float(ft) < ft0
    # huge errors: clipped to ±20 % of nominal (eqs 4.33, 4.49)
    fm, ft, _ = _call(ctrl, mem, 50.0, 1.0, 5000.0, 1460.0, fm0, ft0)
    assert float(fm) == pytest.approx(0.8 * fm0) and float(ft) == pytest.approx(1.2 * ft0)


def test_limit_mode_never_cuts_tailings_flow_below_nominal(nominal):
    ctrl = _ctrl(nominal)
    mem = ctrl.reset(torch.tensor(0.0, dtype=F64))
    _, ft, _ = _call(ctrl, mem, 1.0, 1.0, 1300.0, 1460.0, 0.6, P.tailings_flow)
    assert float(ft) == pytest.approx(P.tailings_flow)
    _, ft, _ = _call(ctrl, mem, 1.0, 1.0, 1300.0, 1460.0, 0.6, 1.4)  # raised earlier: walks back
    assert P.tailings_flow <= float(ft) < 1.4


def test_no_windup_after_long_saturation(nominal):
    ctrl = _ctrl(nominal)
    fm0 = float(nominal[1].middlings_flow)
    mem = ctrl.reset(torch.tensor(0.0, dtype=F64))
    fm = torch.tensor(fm0, dtype=F64)
    for _ in range(200):  # 200 h with the froth far too thin: F_m sits on its upper bound
        fm, _, mem = ctrl(mem, torch.tensor(0.2, dtype=F64), torch.tensor(1.0, dtype=F64), torch.tensor(1400.0, dtype=F64),
                          torch.tensor(1460.0, dtype=F64), fm, torch.tensor(P.tailings_flow, dtype=F64))  # fmt: skip
    assert float(fm) == pytest.approx(1.2 * fm0)
    fm, _, mem = ctrl(mem, torch.tensor(1.05, dtype=F64), torch.tensor(1.0, dtype=F64), torch.tensor(1400.0, dtype=F64),
                      torch.tensor(1460.0, dtype=F64), fm, torch.tensor(P.tailings_flow, dtype=F64))  # fmt: skip
    assert float(fm) < 1.2 * fm0  # leaves the bound at once: nothing was accumulated


def test_interface_loop_settles_after_a_thesis_move(nominal):
    state, inputs = nominal
    sp = torch.full((30,), 1.0, dtype=F64)
    target = float(from_thesis_level(23.5 - 1.2, P))  # a -1.2 m move (eq 4.41)
    sp[2:] = target
    tr = closed_loop(P, state, inputs, sp)
    assert abs(float(tr.interface_level[-1]) - target) < 0.01
    assert abs(float(tr.interface_level[-4:].max() - tr.interface_level[-4:].min())) < 0.01
    assert float(tr.middlings_flow.min()) >= 0.8 * float(inputs.middlings_flow) - 1e-12


def test_long_noisy_episode_stays_in_envelope(nominal):
    # 4000 h (the thesis's episode length) under both loops, ±30 % white ore noise. For test
    # time the plant steps at 600 s, so the noise is drawn every 10 min instead of every
    # minute: a harsher disturbance than the 60 s run of psv_report (same loops).
    state, inputs = nominal
    hours = 4000
    sp = torch.full((hours,), 1.0, dtype=F64)
    tr = closed_loop(P, state, inputs, sp, ore=WhiteNoiseOre(P, 0.3, seed=3, hold="minute"), dt=600.0)
    level = tr.thesis_interface_level
    assert float(level.min()) >= 18.8 and float(level.max()) <= 28.2
    assert float(tr.tailings_density.max()) < 1480
    fm0 = float(inputs.middlings_flow)
    assert 0.8 * fm0 - 1e-9 <= float(tr.middlings_flow.min()) and float(tr.middlings_flow.max()) <= 1.2 * fm0 + 1e-9
    assert float(tr.froth_flow.min()) >= 0
    assert float(tr.ore_bitumen.std()) > 0  # the noise acted


def test_interface_pi_is_usable_as_a_policy(tmp_path) -> None:
    """make_policy("pi") on the PSV task plays the env's conventional controller and tracks a move."""
    from psvrl.envs.psv_factory import make_psv_env
    from psvrl.policies import make_policy
    from psvrl.tasks.psv_interface_schema import PSVTaskConfig

    schedule = tmp_path / "move.csv"
    schedule.write_text("time_h,interface_setpoint\n0,23.5\n4,24.7\n")  # a +1.2 m move (eq 4.41)
    task = dataclasses.asdict(PSVTaskConfig(episode_hours=48, setpoints=str(schedule)))
    env = make_psv_env(task, num_envs=2, seed=0)
    env, policy, info = make_policy("pi", task, env)
    assert info["policy"] == "pi"
    rollout = env.rollout(48, policy, break_when_any_done=False)
    torch.testing.assert_close(rollout["action"], rollout["expert", "action"])
    error = rollout["next", "setpoint", "interface_error"].abs()
    assert float(error.max()) > 0.5  # the move is seen ...
    assert float(error[:, -6:].max()) < 0.1 * float(error.max())  # ... and the loop settles on it
    idle = make_psv_env(task, num_envs=2, seed=0)
    held = idle.rollout(48, lambda td: td.set("action", torch.zeros(2, 1)), break_when_any_done=False)
    assert float(held["next", "setpoint", "interface_error"][:, -6:].abs().min()) > 0.5  # no control, no tracking


def test_no_admissible_setpoint_move_takes_the_interface_outside_its_range():
    # moves of eq 4.41's 1.2 m that end exactly at either limit, smaller ones, and the full-range
    # jumps of setpoint_move_max=null: with the tuned gains (P mostly on measurement) the
    # interface approaches each setpoint without passing it at any minute. None of these was
    # in the tuner's training schedules. (The old gains, Kp 0.06, Ti 3 h, beta 1, undershot
    # 18.8 m by 2.85 m after the 28.2 -> 18.8 m jump.)
    from psvrl.controllers.psv_pi import PSVInterfacePIPolicy
    from psvrl.envs.psv_factory import make_psv_hour_env

    hours = 30
    moves = [(20.0, 18.8), (27.0, 28.2), (28.2, 18.8), (18.8, 28.2), (19.0, 18.8), (28.0, 28.2)]
    schedule = torch.tensor([[a] * 3 + [b] * (hours - 3) for a, b in moves], dtype=F64)
    env = make_psv_hour_env(
        batch_size=(len(moves),), episode_hours=hours, schedule=schedule, initial="nominal", dtype=F64
    )
    td = env.reset()
    # start each copy in the steady state at its first setpoint, F_m the flow that holds it
    start = torch.tensor([a for a, _ in moves], dtype=F64)
    state, held = steady_state(P, froth_thickness=from_thesis_level(start, P))
    for name, value in state._asdict().items():
        td["plant", name] = value.unsqueeze(-1) if value.dim() == 1 else value
    td["plant", "F_m"] = held.middlings_flow.unsqueeze(-1)
    td["measurement", "interface"] = start.unsqueeze(-1)
    td["setpoint", "interface_error"] = torch.zeros(len(moves), 1, dtype=F64)
    td["expert", "action"] = torch.zeros(len(moves), 1, dtype=F64)
    rollout = env.rollout(hours, PSVInterfacePIPolicy(), tensordict=td, auto_reset=False, break_when_any_done=False)
    m = rollout["next", "measurement"]
    # within the 1e-3 thesis m (0.1 mm of froth) that psv_metrics allows for resolution: even
    # the steady start drifts by ~1e-4 m/h (the froth approaches packing only algebraically)
    assert float(m["interface_min"].min()) >= 18.8 - PSV_LEVEL_RESOLUTION
    assert float(m["interface_max"].max()) <= 28.2 + PSV_LEVEL_RESOLUTION
    assert psv_metrics(rollout)["violations"] == {"interface_low": 0.0, "interface_high": 0.0, "sanding": 0.0}
    final = m["interface"][:, -1, 0]
    torch.testing.assert_close(final, torch.tensor([b for _, b in moves], dtype=F64), atol=0.02, rtol=0)
    assert float(m["tailings_density_max"].max()) < 1480
