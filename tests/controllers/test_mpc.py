"""The nonlinear MPC (policy=mpc): its model is the env's, it beats the PI, failures are counted."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

pytest.importorskip("casadi", reason="the optional extra `mpc` (pip install -e '.[mpc]'; make test installs it)")

from psvrl.config import MPCConfig
from psvrl.controllers.mpc import MPCPolicy, check_options
from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams, euler_step
from psvrl.envs.qt_factory import make_qt_env
from psvrl.experiment import HELDOUT_SEED, evaluate_policy
from psvrl.policies import make_policy
from psvrl.tasks.qt_servo_schema import QTTaskConfig

ROOT = Path(__file__).resolve().parents[2]


def _task(steps: int, **plant) -> dict:
    task = dataclasses.asdict(QTTaskConfig(episode_steps=steps))
    task["plant"].update(plant)
    return task


def _run(spec: str, task: dict, *, num_envs: int = 0, setpoints: str = "standard", env_task: dict | None = None,
         mpc: dict | None = None, seed: int = HELDOUT_SEED):  # fmt: skip
    env = make_qt_env(env_task or task, num_envs=num_envs, seed=seed, setpoints=setpoints)
    env, policy, info = make_policy(spec, task, env, mpc=mpc)
    metrics, rollout = evaluate_policy(env, policy)
    return metrics, rollout, info


# With sub-steps an emptied tank keeps the rounded clip's 5e-4 cm between them, whose outflow
# (about 0.07 cm^3/s) reaches the tank below: up to 6e-3 cm a 5 s step.
@pytest.mark.parametrize(("substeps", "atol_inside"), [(1, 2.5e-6), (3, 6e-3)])
def test_model_is_the_envs_integrator(substeps: int, atol_inside: float) -> None:
    """The casadi model (w = 0) gives the levels of ``euler_step``, clips included."""
    plant = QuadrupleTankParams(gamma1=0.4, gamma2=0.3)
    policy = MPCPolicy(plant, {"horizon": 2}, substeps=substeps)
    gen = torch.Generator().manual_seed(3)
    h = torch.rand(64, 4, generator=gen, dtype=torch.float64) * 21.0  # some above the rim
    h[:8, 2:] = 0.0  # empty upper tanks: the clip at the bottom
    v = torch.rand(64, 2, generator=gen, dtype=torch.float64) * 6.0
    v[:8] = 0.0  # ... that stay empty
    h[8:16] = 20.0  # full tanks at full pumps: the clip at the rim
    v[8:16] = 6.0
    expected = euler_step(h, v, plant.to_tensordict((64,), dtype=torch.float64), 5.0, substeps)
    got = torch.stack([
        torch.as_tensor(policy.solver.one_step(h[i].numpy(), v[i].numpy(), [0.0] * 4, policy.plant_vec).full()).reshape(4)
        for i in range(64)
    ])  # fmt: skip
    # float64 on both sides. Where the plant's clip is not touched (levels 0.1 cm or more
    # inside the tank) the model's rounded clip is off by at most 1e-3^2 / (4 * 0.1) = 2.5e-6 cm;
    # at a limit by at most half the rounding, 5e-4 cm (psvrl.controllers.mpc._smooth_clip).
    inside = (expected > 0.1) & (expected < plant.tank_height - 0.1)
    assert int(inside.sum()) > 150 and int((~inside).sum()) > 10  # both cases are tried
    torch.testing.assert_close(got[inside], expected[inside], atol=atol_inside, rtol=0)
    torch.testing.assert_close(got[~inside], expected[~inside], atol=max(5e-4, atol_inside), rtol=0)


def test_mpc_beats_the_pi_on_both_tanks_held_out() -> None:
    """Two held-out random schedules of 600 steps (a start off the setpoint and a move)."""
    task = _task(600)
    mpc, _, info = _run("mpc", task, num_envs=2, setpoints="random")
    pi, _, _ = _run("pi", task, num_envs=2, setpoints="random")
    # measured: MPC 0.0160 / 0.0496 cm^2 (the defaults: tank weights [3, 1], offset-free) against the PI's 0.0449 / 0.1571
    assert mpc["h1"]["mse"] < pi["h1"]["mse"]
    assert mpc["h2"]["mse"] < pi["h2"]["mse"]
    stats = info["mpc"]
    assert stats["solves"] == 2 * 600 and stats["failed_solves"] == 0
    assert stats["solve_ms_mean"] > 0 and stats["solve_ms_max"] >= stats["solve_ms_mean"]


def test_actions_respect_the_move_bound_and_the_pump_range() -> None:
    _, rollout, _ = _run("mpc", _task(120))
    assert float(rollout["action"].abs().max()) <= 0.5 + 1e-6
    v = rollout["next", "plant", "v"]
    assert float(v.min()) >= 0.0 and float(v.max()) <= 6.0


def test_copies_are_solved_independently() -> None:
    """A batch of two copies acts as each copy alone (own warm start, own estimate)."""
    task = _task(30)
    options = {"estimator": "offset_free"}
    _, batched, _ = _run("mpc", task, num_envs=2, setpoints="random", mpc=options)
    for i in range(2):
        env = make_qt_env(task, num_envs=2, seed=HELDOUT_SEED, setpoints="random")
        env, policy, _ = make_policy("mpc", task, env, mpc=options)
        td = env.reset()
        actions = []
        for _ in range(30):
            one = td[i : i + 1].clone()
            actions.append(policy(one)["action"][0])
            td["action"] = batched["action"][:, len(actions) - 1]
            td = env.step(td)["next"]
        torch.testing.assert_close(torch.stack(actions), batched["action"][i], atol=1e-6, rtol=0)


def test_preview_anticipates_a_setpoint_move(tmp_path: Path) -> None:
    """With the coming setpoints in view the MPC moves early and scores a lower MSE."""
    csv = tmp_path / "move.csv"
    csv.write_text("time_s,h1_sp,h2_sp\n0,12,14\n400,9,12\n")
    task = _task(160)
    task["setpoints"] = str(csv)
    mse = {}
    for name, options in (("plain", None), ("preview", {"preview": True})):
        _, rollout, _ = _run("mpc", task, setpoints=str(csv), mpc=options)
        error = rollout["setpoint", "h"] - rollout["next", "plant", "h"][..., :2]
        mse[name] = float((error[60:] ** 2).mean())  # from 100 s before the move (step 80) on
        moved = rollout["action"][60:80].abs().sum()
        if name == "plain":  # without preview nothing happens before the move, the levels have settled
            assert float(moved) < 0.05
        else:
            assert float(moved) > 0.5
    # measured 0.0285 against 0.2533 cm^2
    assert mse["preview"] < 0.5 * mse["plain"]


def test_offset_free_estimator_removes_the_offset_of_a_shifted_plant(tmp_path: Path) -> None:
    """Plant gamma1 = 0.40, gamma2 = 0.30 against the model's 0.35, 0.35, one setpoint held: a
    plain NMPC settles off the setpoint; with the disturbance estimator it settles on it."""
    csv = tmp_path / "hold.csv"
    csv.write_text("time_s,h1_sp,h2_sp\n0,12,14\n")
    task, shifted = _task(300), _task(300, gamma1=0.40, gamma2=0.30)
    task["setpoints"] = shifted["setpoints"] = str(csv)
    tails = {}
    for name, options in (("plain", {"estimator": "none"}), ("offset_free", None)):  # offset_free: the default
        _, rollout, _ = _run("mpc", task, env_task=shifted, setpoints=str(csv), mpc=options)
        error = rollout["setpoint", "h"] - rollout["next", "plant", "h"][..., :2]
        tails[name] = float(error[250:].abs().max())  # the last 50 steps (4 min)
    assert tails["plain"] > 0.5  # measured 1.93 cm
    assert tails["offset_free"] < 0.02  # measured 1e-6 cm


def test_a_perfect_model_needs_no_estimator_on_a_shifted_plant(tmp_path: Path) -> None:
    """``mpc.model=env``: the model is the env copy's own (shifted) plant, so even the plain NMPC
    holds the setpoint the task-model one misses (the previous test's 1.93 cm)."""
    csv = tmp_path / "hold.csv"
    csv.write_text("time_s,h1_sp,h2_sp\n0,12,14\n")
    task, shifted = _task(300), _task(300, gamma1=0.40, gamma2=0.30)
    task["setpoints"] = shifted["setpoints"] = str(csv)
    _, rollout, info = _run(
        "mpc", task, env_task=shifted, setpoints=str(csv), mpc={"estimator": "none", "model": "env"}
    )
    error = rollout["setpoint", "h"] - rollout["next", "plant", "h"][..., :2]
    assert float(error[250:].abs().max()) < 0.02
    assert info["mpc"]["options"]["model"] == "env"


def test_a_perfect_model_is_each_copys_own_plant() -> None:
    """With per-copy plants (task.param_spread) ``model=env`` solves copy i with plant i: its
    moves are those of a task-model MPC whose task plant is plant i."""
    import dataclasses

    task = {**_task(12), "param_spread": 0.15}
    options = {"estimator": "none", "model": "env"}
    _, batched, _ = _run("mpc", task, num_envs=2, setpoints="random", mpc=options)
    plants = make_qt_env(task, num_envs=2, seed=HELDOUT_SEED, setpoints="random").base_env.plant
    assert plants[0] != plants[1]
    for i in range(2):
        own = {**task, "plant": dataclasses.asdict(plants[i])}
        env = make_qt_env(task, num_envs=2, seed=HELDOUT_SEED, setpoints="random")  # the same spread plants
        env, policy, _ = make_policy("mpc", own, env, mpc={"estimator": "none"})
        rollout = env.rollout(12, policy, break_when_any_done=False)
        torch.testing.assert_close(rollout["action"][i], batched["action"][i], atol=1e-6, rtol=0)
    other = batched["action"][0] - batched["action"][1]
    assert float(other.abs().max()) > 1e-3  # the copies do differ


def test_the_disturbance_observation_is_the_mpcs_estimate() -> None:
    """``task.observation=voltages_integral_disturbance`` on a shifted plant (the observer on the
    nominal ``model_plant``): the env's ``("estimate", "disturbance")`` is the offset-free MPC's
    own ``w`` at every step (its model differs only by the rounded clip and square root)."""
    import numpy as np

    task = {**_task(200), "observation": "voltages_integral_disturbance"}
    shifted = {**task, "plant": {**task["plant"], "gamma1": 0.40, "gamma2": 0.30}, "model_plant": task["plant"]}
    env = make_qt_env(shifted, num_envs=2, seed=HELDOUT_SEED, setpoints="random")
    env, policy, _ = make_policy("mpc", task, env)
    td, gap = env.reset(), 0.0
    for _ in range(200):
        td = env.step(policy(td))["next"]
        # the MPC moves its estimate when it next acts, from the same measurements
        for i in range(2):
            state = policy._copies[i]
            h = td["measurement", "h"][i].double().numpy()
            v = td["plant", "v"][i].double().numpy()
            predicted = np.asarray(policy.solver.one_step(state["h_prev"], v, state["w"], policy.plant_vec)).reshape(-1)
            w_next = state["w"] + policy.cfg.estimator_gain * (h - predicted)
            gap = max(gap, float(np.abs(w_next - td["estimate", "disturbance"][i].double().numpy()).max()))
    assert gap < 1e-4
    assert float(td["estimate", "disturbance"].abs().max()) > 0.02  # the shift is seen (measured 0.04-0.07 cm)


def test_failed_solves_fall_back_and_are_counted() -> None:
    """One IPOPT iteration cannot converge: every such solve falls back, is counted and warned of."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, rollout, info = _run("mpc", _task(8), mpc={"max_iter": 1})
    stats = info["mpc"]
    assert stats["solves"] == 8
    assert stats["failed_solves"] > 0
    assert sum(stats["failed_status"].values()) == stats["failed_solves"]
    assert "Maximum_Iterations_Exceeded" in stats["failed_status"]
    assert [w for w in caught if issubclass(w.category, RuntimeWarning) and "MPC solve failed" in str(w.message)]
    assert float(rollout["action"].abs().max()) <= 0.5 + 1e-6


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"horizon": 0}, "mpc.horizon=0"),
        ({"horizon": 2.5}, "mpc.horizon=2.5"),
        ({"estimator": "kalman"}, "mpc.estimator='kalman'; allowed: ['none', 'offset_free']"),
        ({"estimator_gain": 0.0}, "mpc.estimator_gain=0.0"),
        ({"move_weight": -1.0}, "mpc.move_weight=-1.0"),
        ({"track_weight": 0.0}, "mpc.track_weight=0"),
        ({"max_iter": 0}, "mpc.max_iter=0"),
        ({"model": "true"}, "mpc.model='true'; allowed: ['task', 'env']"),
        ({"tank_weights": [1.0]}, "mpc.tank_weights=[1.0] must be two finite numbers > 0"),
        ({"tank_weights": [1.0, -2.0]}, "mpc.tank_weights=[1.0, -2.0]"),
        ({"horizn": 10}, "unknown MPC option(s) ['horizn']"),
    ],
)
def test_bad_options_are_refused(options: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
        check_options(options)


def test_defaults_are_the_schema() -> None:
    assert check_options(None) == MPCConfig()
    assert check_options({"preview": True}).preview is True


def test_mpc_is_refused_for_another_task() -> None:
    with pytest.raises(ValueError, match="not a baseline of task 'psv_interface'; its baselines: \\['pi'\\]"):
        make_policy("mpc", {"name": "psv_interface"}, make_qt_env(_task(4)))


def test_evaluate_cli_writes_the_solver_counts(tmp_path: Path) -> None:
    out = tmp_path / "mpc.json"
    cmd = [sys.executable, "-m", "psvrl.evaluate", "policy=mpc", "task.episode_steps=6", "mpc.max_iter=1", f"out={out}"]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, env=_env())
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out.read_text())
    assert result["policy"] == "mpc"
    assert result["mpc"]["solves"] == 6 and result["mpc"]["failed_solves"] >= 1
    assert result["mpc"]["options"]["max_iter"] == 1
    bad = subprocess.run(
        cmd[:4] + ["mpc.horizon=0", f"out={out}"], cwd=tmp_path, capture_output=True, text=True, env=_env()
    )
    assert bad.returncode == 2 and "mpc.horizon=0" in bad.stderr
    assert json.loads(out.read_text()) == result  # the earlier file is left untouched


def _env() -> dict:
    import os

    return {**os.environ, "PYTHONPATH": str(ROOT)}


def test_mpc_as_the_expert_of_behavioural_cloning() -> None:
    """``algo.bc_expert=mpc``: collect_expert builds the MPC from the env's own plant."""
    import functools

    from psvrl.policies import collect_expert

    task = _task(12)
    data = collect_expert(functools.partial(make_qt_env, task), "mpc", num_envs=2, steps=12, seed=5)
    assert data.numel() == 2 * 12 and {"observation", "action"} <= set(data.keys())
    assert float(data["action"].abs().max()) <= 0.5 + 1e-6
    assert float(data["action"].abs().sum()) > 0.1  # the MPC moves the pumps toward the setpoints
