"""The batch-() PSV env's float step against torch's batched step (``PSVPlantEnv.scalar``).

At batch size ``()`` the plant steps its minutes on Python floats
(:mod:`psvrl.envs.plants.psv_scalar`, float64) and writes its state back into tensors once per
control step, which is what makes one evaluation episode fast (issue: a 4000 h PSV evaluation in
seconds). These tests hold the whole task env (the hour's transforms, the costs, the aggregates,
the controllers) on that path to the torch step it replaces, in two ways:

- float64 envs, floats against torch: the same arithmetic, so every key agrees to 1e-9 of its
  largest magnitude (summation order and ``pow`` against ``**`` differ in the last bits; the
  plant-level test ``test_psv_scalar.py`` holds single iterations to the same);
- the float32 env users get (floats, the default) against the float64 torch env, within the
  bound the float32 torch env is held to against its stored trajectories
  (``test_psv_env_reference.py``: ``eps32`` of a key's largest magnitude per one-minute
  iteration, accumulated at most linearly). The float path rounds into float32 once an hour,
  not every minute; measured here (AMD EPYC), its worst key over the cases is 0.5-2.7e-5 of
  its largest magnitude, against 1.8e-5-3.1e-4 for the float32 torch step of before (keys
  that are differences of nearly equal values, such as the hour's interface change, lose the
  most): 2-25 times closer to float64.

Every case runs seeded actions in [-1.2, 1.2] (the clip acts) and covers one ore (constant,
white noise held a minute, an hour and 2 h, blocks, a profile whose ore flow cuts the flows),
the density loop on and off, random starts and random setpoint schedules.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from psvrl.envs.psv import PSVPlantEnv
from psvrl.envs.psv_factory import make_psv_env

DATA = Path(__file__).resolve().parents[1] / "data"
HOURS = 30
# float32 round-off over the case's one-minute iterations (test_psv_env_reference.TOLERANCE)
FLOAT32_TOLERANCE = torch.finfo(torch.float32).eps * HOURS * 60
FLOAT64_TOLERANCE = 1e-9

CASES = {
    "constant": {"initial": "random"},
    "noise_minute": {"ore": "noise", "ore_hold": "minute"},
    "noise_hour": {"ore": "noise", "ore_hold": "hour", "initial": "random"},
    "noise_2h_density_off": {"ore": "noise", "ore_hold": "2h", "density_control": "off"},
    "blocks": {"ore": "blocks"},
    "mix": {"ore": "mix", "ore_hold": "12h"},
    "profile_flow_cut": {"ore": str(DATA / "psv_ore_flow_profile.csv"), "setpoints": "standard", "reward_lambda": 0.5},
    "sanding_agent": {"ore": "noise", "density_control": "agent", "interface_control": "pi"},
}


def _task(fields: dict) -> dict:
    return {"episode_hours": HOURS, "setpoint_period_hours": 5, **fields}


def _rollout(fields: dict, seed: int, prepare=None, **kwargs):
    env = make_psv_env(_task(fields), num_envs=0, seed=seed, **kwargs)
    if prepare is not None:
        prepare(env)
    gen = torch.Generator().manual_seed(100 + seed)
    td = env.reset()
    steps = []
    for _ in range(HOURS):
        for key in env.full_action_spec.keys(True, True):
            td.set(key, (2.4 * torch.rand(1, generator=gen) - 1.2).to(env.full_action_spec[key].dtype))
        td = env.step(td)
        steps.append(td.get("next").clone())
        td = td.get("next")
    return env, torch.stack(steps)


def _worst(got, want) -> tuple[float, tuple]:
    """The largest difference of any float key, relative to that key's largest magnitude."""
    worst, where = 0.0, ()
    for key in want.keys(True, True):
        a, b = got.get(key), want.get(key)
        if not b.dtype.is_floating_point:
            assert torch.equal(a, b), f"{key}: {a} != {b}"
            continue
        scale = max(float(b.double().abs().max()), 1e-30)
        diff = float((a.double() - b.double()).abs().max()) / scale
        if diff > worst:
            worst, where = diff, key
    return worst, where


@pytest.mark.parametrize("name", list(CASES))
def test_the_float_step_is_the_torch_step(name):
    reference_env, reference = _rollout(CASES[name], seed=7, dtype=torch.float64, scalar=False)
    assert not reference_env.base_env.scalar
    env, floats = _rollout(CASES[name], seed=7, dtype=torch.float64)
    assert env.base_env.scalar, "a batch-() env steps on floats by default"
    worst, key = _worst(floats, reference)
    assert worst < FLOAT64_TOLERANCE, f"{name}, float64: {key} differs by {worst:.3g} of its largest magnitude"
    env, floats = _rollout(CASES[name], seed=7)
    assert env.base_env.scalar and floats["reward"].dtype == torch.float32
    worst, key = _worst(floats, reference)
    assert worst < FLOAT32_TOLERANCE, f"{name}, float32: {key} differs by {worst:.3g} of its largest magnitude"


def test_the_comparison_sees_a_changed_minute():
    """The same comparison fails when one minute of the float step is run on another ore: a
    change far smaller than a wrong equation makes is caught."""
    _, reference = _rollout(CASES["constant"], seed=7, dtype=torch.float64, scalar=False)
    env = make_psv_env(_task(CASES["constant"]), num_envs=0, seed=7, dtype=torch.float64)
    base = env.base_env
    richer = [x * 1.001 for x in base._scalar_constant_ore]
    base._scalar_constant_ore = richer  # 0.1 % more ore in every class: a slightly different feed
    gen = torch.Generator().manual_seed(107)
    td, steps = env.reset(), []
    for _ in range(HOURS):
        td.set("action", 2.4 * torch.rand(1, generator=gen, dtype=torch.float64) - 1.2)
        td = env.step(td)
        steps.append(td.get("next").clone())
        td = td.get("next")
    worst, _ = _worst(torch.stack(steps), reference)
    assert worst > 10 * FLOAT32_TOLERANCE


def test_scalar_is_refused_for_a_batch():
    with pytest.raises(ValueError, match=r"scalar=True needs batch_size=\(\), not \(2,\)"):
        PSVPlantEnv(batch_size=(2,), scalar=True)
    assert not PSVPlantEnv(batch_size=(2,)).scalar


@pytest.mark.parametrize("name", list(CASES))
def test_the_hours_minutes_in_one_loop_are_the_minute_by_minute_step(name):
    """MultiRateHold runs an hour's first 59 minutes of the float step in one call
    (``PSVPlantEnv.advance_steps``) and folds their series; with a step hook it steps them one by
    one (``advance``) and folds each. Both give the same floats, bit for bit, in every key."""
    env, block = _rollout(CASES[name], seed=7)
    hold = env.transform[0]
    assert hold.step_hook is None and set(hold._series_sources) <= set(env.base_env.series_keys)
    minutes = []
    original = type(env.base_env).advance_steps

    def counted(self, values, steps):
        minutes.append(steps)
        return original(self, values, steps)

    type(env.base_env).advance_steps = counted
    try:
        _, again = _rollout(CASES[name], seed=7)
    finally:
        type(env.base_env).advance_steps = original
    assert minutes == [59] * HOURS  # the block path ran every hour

    def one_by_one(task_env):
        task_env.transform[0].step_hook = lambda k, values: None  # a hook: the minute-by-minute loop

    _, stepwise = _rollout(CASES[name], seed=7, prepare=one_by_one)
    for key in block.keys(True, True):
        assert torch.equal(block.get(key), stepwise.get(key)), key
        assert torch.equal(block.get(key), again.get(key)), key


def test_the_float_step_is_the_same_under_inference_mode():
    """Evaluations run under torch.inference_mode (psvrl.rollouts), where a view's ``_base`` is
    not kept: the float step must still continue an hour's last minute from its floats, not
    from their float32 rounding, so every key is the same as under no_grad, bit for bit."""
    with torch.no_grad():
        _, plain = _rollout(CASES["noise_hour"], seed=7)
    with torch.inference_mode():
        _, inference = _rollout(CASES["noise_hour"], seed=7)
    for key in plain.keys(True, True):
        assert torch.equal(plain.get(key), inference.get(key)), key
