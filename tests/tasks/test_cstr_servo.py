"""The CSTR servo task (psvrl.tasks.cstr_servo, a declared servo task): env specs, schedules, reward, the SIMC PI, bad input."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from psvrl.envs.plants.cstr import CSTRParams
from psvrl.rollouts import evaluate_policy
from psvrl.tasks import get_task, task_of_env
from psvrl.tasks.cstr_servo import STANDARD_CSTR_SCHEDULE, CSTRTaskConfig, make_cstr_env, simc_gains
from psvrl.tasks.servo import ServoPI, declared

TASK = dataclasses.asdict(CSTRTaskConfig())


@pytest.mark.parametrize("num_envs", [0, 4])
def test_env_specs_at_both_batch_sizes(num_envs):
    env = make_cstr_env(TASK, num_envs=num_envs, seed=1)
    check_env_specs(env)
    assert task_of_env(env) is get_task("cstr_servo")


def test_random_setpoints_come_from_the_seed_and_the_standard_schedule_is_fixed():
    def schedule(seed, setpoints="random"):
        env = make_cstr_env(TASK, num_envs=3, seed=seed, setpoints=setpoints)
        env.reset()
        return env.base_env.schedule.clone()

    a, b, c = schedule(5), schedule(5), schedule(6)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.min() >= TASK["setpoint_low"] and a.max() <= TASK["setpoint_high"]
    standard = schedule(0, "standard")[0, :, 0]
    for time_min, value in STANDARD_CSTR_SCHEDULE:
        assert float(standard[int(time_min * 4)]) == pytest.approx(value)  # 4 steps a minute


def test_reward_is_the_squared_scaled_error_plus_the_move_penalty_and_tc_holds_its_range():
    env = make_cstr_env(TASK, num_envs=2, seed=0, setpoints="standard")
    td = env.reset()
    td["action"] = torch.tensor([[5.0], [-0.5]])  # the first is clipped to dtc_max = 1 K
    out = env.step(td)["next"]
    tc0 = td["plant", "u"]
    assert torch.allclose(out["plant", "u"], tc0 + torch.tensor([[1.0], [-0.5]]))
    error = (td["setpoint", "y"] - out["plant", "y"]) / TASK["error_scale"]
    expected = -(error**2) - TASK["reward_lambda"] * torch.tensor([[1.0], [0.5]])
    assert torch.allclose(out["reward"], expected)
    td = out.clone()
    td["action"] = torch.full((2, 1), 1.0)
    for _ in range(10):  # pushed up for 10 steps: held at Tc_max
        td = env.step(td)["next"]
        td["action"] = torch.full((2, 1), 1.0)
    assert torch.all(td["plant", "u"] == TASK["plant"]["Tc_max"])


def test_a_partial_reset_keeps_the_other_copies():
    env = make_cstr_env(TASK, num_envs=3, seed=2)
    td = env.reset()
    td["action"] = torch.full((3, 1), 0.7)
    td = env.step(td)["next"]
    before = td.clone()
    td["_reset"] = torch.tensor([[True], [False], [False]])
    after = env.reset(td)
    assert int(after["time_step"][0]) == 0 and torch.equal(after["time_step"][1:], before["time_step"][1:])
    assert torch.equal(after["plant", "x"][1:], before["plant", "x"][1:])
    assert torch.equal(after["setpoint", "error_integral"][1:], before["setpoint", "error_integral"][1:])


def test_the_simc_pi_tracks_the_standard_schedule_and_beats_holding_the_coolant():
    kc, ti = simc_gains(CSTRParams())
    assert kc < 0 and 30.0 < ti < 300.0  # a warmer coolant lowers C_A; Ti near the plant's time constant
    spec = get_task("cstr_servo")
    env = make_cstr_env(TASK, setpoints="standard")
    env, pi, info = spec.baselines["pi"](TASK, env, None)
    assert isinstance(pi, ServoPI) and info == {"policy": "pi", "gains": f"Kc={kc:.2f} K L/mol, Ti={ti:.1f} s"}
    pi_metrics, rollout = evaluate_policy(env, pi, metrics=spec.metrics)
    hold = ServoPI(declared("cstr_servo"), 15.0, [0.0], [1.0])  # zero gains: never moves
    hold_metrics, _ = evaluate_policy(make_cstr_env(TASK, setpoints="standard"), hold, metrics=spec.metrics)
    assert (
        pi_metrics["mse"] < 0.3 * hold_metrics["mse"] and pi_metrics["episode_return"] > hold_metrics["episode_return"]
    )
    # the last 5 min of the last setpoint (0.90 mol/L): the integral action removes the offset
    gap = (rollout["next", "plant", "y"][-20:, 0] - 0.90).abs()
    assert float(gap[-1]) < 1e-3 and bool((gap[1:] <= gap[:-1]).all())
    assert set(pi_metrics) == {"mse", "iae", "tc_var", "episode_return", "costs"} and pi_metrics["costs"] == {}
    assert "| C_A |" in spec.format_table(pi_metrics)


def test_bad_task_values_are_named():
    with pytest.raises(ValueError, match=r"setpoints='bogus'; allowed: 'random', 'standard'"):
        make_cstr_env(TASK, setpoints="bogus")
    with pytest.raises(
        ValueError, match=r"task.observation='x' is not allowed .*observation in \('error_integral', 'error'\)"
    ):
        make_cstr_env({**TASK, "observation": "x"})
    with pytest.raises(ValueError, match=r"task.dtc_max=0.0 is not allowed"):  # the schema's name, not the setting's
        make_cstr_env({**TASK, "dtc_max": 0.0})
    with pytest.raises(ValueError, match=r"task.substeps=0 is not allowed \(an integer >= 1\)"):
        make_cstr_env({**TASK, "substeps": 0})
    with pytest.raises(ValueError, match=r"task.setpoint_low=0.95 is not allowed"):
        make_cstr_env({**TASK, "setpoint_low": 0.95})
    with pytest.raises(ValueError, match=r"invalid CSTR parameters: V=0.0 must be a finite number > 0"):
        make_cstr_env({**TASK, "plant": {**TASK["plant"], "V": 0.0}})


@pytest.mark.parametrize("model", ["tanh", "thesis", "scheduled_pi"])
def test_a_tiny_training_run_goes_through_the_experiment(model, tmp_path):
    """``python -m psvrl.train task=cstr_servo model=...`` in small: 3 batches of 128 frames, then the final evaluation."""
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    from psvrl.config import register_configs
    from psvrl.experiment import Experiment
    from tests.conftest import CSTR_EXPERIMENT

    register_configs()
    conf = Path(__file__).resolve().parents[2] / "psvrl" / "conf"
    overrides = [*CSTR_EXPERIMENT, f"model={model}", "collector.total_frames=384", "algo.critic_warmup_batches=1"]
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    result = Experiment(cfg, tmp_path / "run", callbacks=[]).run()
    assert result["frames"] == 384 and set(get_task("cstr_servo").summary_keys) <= set(result)
    assert (tmp_path / "run" / "eval.json").exists()


def test_the_pi_warm_start_clones_the_cstr_pi():
    """``algo.bc_expert=pi`` on a task whose actuator is not the quadruple tank's pumps: the
    expert's rollout keeps every key the task's actor reads, and cloning brings the actor's
    deterministic move toward the PI's."""
    import functools

    from psvrl.config import ModelConfig
    from psvrl.modules import make_actor
    from psvrl.objectives.bc import pretrain_actor
    from psvrl.policies import collect_expert

    task = dataclasses.asdict(CSTRTaskConfig(episode_steps=40))
    make_env = functools.partial(make_cstr_env, task)
    data = collect_expert(make_env, "pi", num_envs=4, steps=40, seed=5)
    env = make_env(num_envs=1)
    spec = get_task("cstr_servo")
    torch.manual_seed(0)
    actor = make_actor(ModelConfig(head="target", init_std=0.05), env.observation_spec["observation"].shape[-1],
                       env.action_spec_unbatched, **spec.actor_kwargs(env))  # fmt: skip
    first = pretrain_actor(actor, data, epochs=1, seed=0)
    last = pretrain_actor(actor, data, epochs=40, seed=0)
    assert last < 0.5 * first, (first, last)
