"""The fast step of the quadruple-tank env gives the bits of the plain formulas.

The env's step precomputes the plant coefficients, stores the setpoint schedule time-major
and builds its output TensorDict without validation; these tests pin that none of it shows:
the same numbers as eqs 3.8-3.11 written out, the same schedule after (partial) resets, and
a compiled core that agrees with the eager one.
"""

from __future__ import annotations

import pickle

import pytest
import torch

from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams, derivatives, euler_step
from psvrl.envs.quadruple_tank import QuadrupleTankEnv


def _plain_euler(h, v, params, dt):
    """Eqs 3.8-3.11 and the clip, written out the obvious way (the reference)."""
    area = torch.stack([params[n] for n in ("A1", "A2", "A3", "A4")], -1)
    hole = torch.stack([params[n] for n in ("a1", "a2", "a3", "a4")], -1)
    outflow = hole * torch.sqrt(2.0 * params["g"].unsqueeze(-1) * h.clamp_min(0.0))
    g1, g2, k1, k2 = params["gamma1"], params["gamma2"], params["k1"], params["k2"]
    v1, v2 = v[..., 0], v[..., 1]
    inflow = torch.stack(
        [outflow[..., 2] + g1 * k1 * v1, outflow[..., 3] + g2 * k2 * v2, (1.0 - g2) * k2 * v2, (1.0 - g1) * k1 * v1],
        -1,
    )
    rate = (inflow - outflow) / area
    return rate, torch.minimum((h + dt * rate).clamp_min(0.0), params["tank_height"].unsqueeze(-1))


def test_plant_functions_give_the_bits_of_the_plain_formulas() -> None:
    gen = torch.Generator().manual_seed(0)
    base = QuadrupleTankParams()
    plants = [base.replace(gamma1=0.2 + 0.05 * i, k2=3.0 + 0.1 * i, a3=0.05 + 0.005 * i) for i in range(6)]
    for params in (base.to_tensordict(()), torch.stack([p.to_tensordict() for p in plants])):
        h = torch.rand(6, 4, generator=gen) * 26.0 - 3.0  # empty, normal and overflowing tanks
        v = torch.rand(6, 2, generator=gen) * 6.0
        rate, h_next = _plain_euler(h, v, params, 5.0)
        assert torch.equal(derivatives(h, v, params), rate)
        assert torch.equal(euler_step(h, v, params, 5.0), h_next)


def _rollout(env: QuadrupleTankEnv, steps: int = 40, partial_at: int = 17):
    gen = torch.Generator().manual_seed(1)
    env.set_seed(4)
    td = env.reset()
    outs = []
    for i in range(steps):
        td["action"] = torch.rand(*env.batch_size, 2, generator=gen) - 0.5
        td, nxt = env.step_and_maybe_reset(td)
        outs.append(td.clone())
        if i == partial_at:
            nxt["_reset"] = torch.tensor([[False], [True], [False], [True]])
            nxt = env.reset(nxt)
        td = nxt
    return torch.stack(outs)


def test_partial_reset_rewrites_only_the_reset_rows_of_the_time_major_schedule() -> None:
    env = QuadrupleTankEnv(batch_size=(4,), episode_steps=30, initial="random", seed=2)
    td = env.reset()
    assert env.schedule.shape == (4, 30, 2) and not env.schedule.is_contiguous()
    before = env.schedule.clone()
    td = env.reset(td.set("_reset", torch.tensor([[False], [True], [False], [True]])))
    after = env.schedule
    assert torch.equal(after[[0, 2]], before[[0, 2]]) and not torch.equal(after[[1, 3]], before[[1, 3]])
    assert torch.equal(td["setpoint", "h"], after[:, 0])
    # the rows written through the time-major path equal plain row-major indexing
    reference = before.clone()
    reference[1], reference[3] = after[1], after[3]
    assert torch.equal(after, reference)


def test_env_survives_pickling_with_its_schedule_layout() -> None:
    env = QuadrupleTankEnv(batch_size=(4,), episode_steps=30, noise_std=0.1, initial="random", seed=2)
    copy = pickle.loads(pickle.dumps(env))
    assert copy.schedule.stride() == env.schedule.stride()
    assert (_rollout(env) == _rollout(copy)).all()


# torch.compile's first use imports a module of torch that warns about its own deprecated API.
@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")
def test_compiled_core_agrees_with_eager() -> None:
    kwargs = {"batch_size": (4,), "episode_steps": 30, "noise_std": 0.1, "initial": "random", "seed": 2}
    eager, compiled = _rollout(QuadrupleTankEnv(**kwargs)), _rollout(QuadrupleTankEnv(**kwargs, compile_core=True))
    for key in eager.keys(True, True):
        if eager[key].is_floating_point():
            # fused arithmetic may round differently in the last bit; 40 steps stay within 1e-4 cm
            torch.testing.assert_close(compiled[key], eager[key], rtol=0, atol=1e-4)
        else:
            assert torch.equal(compiled[key], eager[key]), key
