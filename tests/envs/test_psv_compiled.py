"""The compiled batched PSV step (``task.compile_core=true``) against the eager one and float64."""

from __future__ import annotations

import pickle

import pytest
import torch

from psvrl.controllers.psv_pi import PSVInterfacePIPolicy
from psvrl.envs.psv import PSVPlantEnv
from psvrl.envs.psv_factory import COMPILE_AUTO_COPIES, make_psv_env, psv_compile_core
from psvrl.tasks.psv_interface_schema import PSVTaskConfig

HOURS = 24
KEYS = [
    ("next", "measurement", "interface"),
    ("next", "measurement", "tailings_density"),
    ("next", "measurement", "recovery_rate"),
    ("next", "plant", "froth"),
    ("next", "plant", "middlings"),
    ("next", "plant", "F_m"),
]


def _rollout(compile_core: bool, dtype: torch.dtype):
    task = PSVTaskConfig(episode_hours=HOURS + 1, compile_core=compile_core, ore="noise")
    env = make_psv_env(task, num_envs=3, seed=3, dtype=dtype)
    assert env.base_env.compile_core is compile_core
    with torch.no_grad():
        return env.rollout(HOURS, PSVInterfacePIPolicy(), break_when_any_done=False)


def test_the_compiled_step_is_as_close_to_float64_as_the_eager_float32_step():
    """Inductor fuses and reorders the step's arithmetic, so its float32 trajectories are not the
    eager step's bit for bit. What must hold is that compiling costs no accuracy: against the
    float64 env, over a day with the PI in the loop and noisy ore, the compiled float32 env
    deviates no more than the eager float32 env does (twice its deviation, plus a float32 ulp of
    the quantity's size, since either deviation can be near zero on a given key). Measured here:
    both about 1e-4 m of interface and 1e-5 relative on the fractions and the recovery."""
    eager, compiled, exact = (
        _rollout(c, d) for c, d in ((False, torch.float32), (True, torch.float32), (False, torch.float64))
    )
    for key in KEYS:
        ref = exact.get(key)
        e32 = (eager.get(key).double() - ref).abs().max().item()
        c32 = (compiled.get(key).double() - ref).abs().max().item()
        ulp = torch.finfo(torch.float32).eps * ref.abs().max().item()
        assert c32 <= 2 * e32 + 4 * ulp, (key, c32, e32)
    # and the run is a real one: the PI moved F_m and the interface moved with the noisy ore
    assert compiled.get(("next", "measurement", "interface")).std() > 1e-3
    assert torch.equal(compiled.get(("next", "time_step")), eager.get(("next", "time_step")))


def test_compile_core_is_checked_and_keeps_the_env_picklable():
    with pytest.raises(ValueError, match="compile_core=True compiles torch's batched step"):
        PSVPlantEnv(batch_size=(), scalar=True, compile_core=True)
    with pytest.raises(TypeError, match="compile_core=.yes. must be True or False"):
        PSVPlantEnv(batch_size=(2,), compile_core="yes")
    env = PSVPlantEnv(batch_size=(2,), compile_core=True)
    assert pickle.loads(pickle.dumps(env)).compile_core
    # at batch size () the factory keeps the float step (one evaluation episode is fastest there)
    single = make_psv_env(PSVTaskConfig(episode_hours=5, compile_core=True), num_envs=0)
    assert single.base_env.scalar and not single.base_env.compile_core


def test_compile_core_null_compiles_large_batches_only():
    assert COMPILE_AUTO_COPIES == 256
    assert psv_compile_core({"compile_core": None}, 256) and psv_compile_core({}, 1024)
    assert not psv_compile_core({"compile_core": None}, 64)  # the default training's copies: eager, its numbers kept
    assert psv_compile_core({"compile_core": True}, 4) and not psv_compile_core({"compile_core": False}, 1024)
    assert not psv_compile_core({"compile_core": True}, 0)
    with pytest.raises(ValueError, match=r"task.compile_core='on' is not allowed; allowed: true, false, null"):
        psv_compile_core({"compile_core": "on"}, 64)
    assert PSVTaskConfig().compile_core is None
