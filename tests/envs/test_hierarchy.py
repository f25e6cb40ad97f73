"""The hierarchical env (psvrl/envs/hierarchy.py): specs, multi-rate semantics, partial resets.

The central check: a supervisor that moves the PSV's interface setpoint gives the low level
exactly the trajectory of the interface env run on the same setpoints as a schedule, with the
PI or with the shipped RL interface agent (whose scheduled-PI head reads the expert's errors,
which the refresh recomputes), at a 2 h and a 3 h supervisor rate: the refresh is what makes
the low-level policies see the new setpoint (without it the RL agent's moves differ).
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import check_env_specs, step_mdp

from psvrl.controllers.psv_pi import PSVInterfacePIPolicy
from psvrl.envs.hierarchy import HierarchicalEnv, SetpointMove, low_steps, refresh_observation
from psvrl.envs.psv_factory import make_psv_env
from psvrl.envs.transforms import Aggregate
from psvrl.policies import load_task_checkpoint, policy_from_checkpoint

TASK = {"episode_hours": 12, "ore": "noise", "ore_hold": "hour"}
INTERFACE = ("setpoint", "interface")


class Scripted(TensorDictModuleBase):
    """The supervisor's actions, one per block, read by the block's index from the low env's clock."""

    in_keys = [("low", "time_step")]
    out_keys = ["action"]

    def __init__(self, actions: torch.Tensor, steps: int) -> None:
        super().__init__()
        self.actions, self.steps = actions, steps

    def forward(self, td):
        k = (td.get(("low", "time_step")) // self.steps).clamp_max(len(self.actions) - 1)
        td.set("action", self.actions[k.squeeze(-1)].unsqueeze(-1).to(torch.float32))
        return td


def _low_policy(kind: str, env):
    if kind == "pi":
        return PSVInterfacePIPolicy()
    return policy_from_checkpoint(load_task_checkpoint("pretrained", "psv_interface"), env)


def _hierarchy(num_envs=0, steps=2, low="pi", trace=True, task=TASK, seed=1):
    low_env = make_psv_env(task, num_envs=num_envs, seed=seed, setpoints="held")
    return HierarchicalEnv(
        low_env,
        _low_policy(low, low_env),
        SetpointMove(INTERFACE, 1.2, 18.8, 28.2),
        steps=steps,
        aggregate={("supervisor", "bitumen_in"): Aggregate("sum", ("measurement", "bitumen_in"))},
        reward=lambda td, inp: -inp["action"].abs(),
        trace=trace,
    )


@pytest.mark.parametrize("num_envs", [0, 3])
@pytest.mark.parametrize("trace", [False, True])
def test_specs_hold_at_every_batch_size(num_envs: int, trace: bool) -> None:
    check_env_specs(_hierarchy(num_envs=num_envs, trace=trace), seed=0)


@pytest.mark.parametrize(("low", "steps"), [("pi", 2), ("rl", 2), ("rl", 3)])
def test_a_supervisor_moving_the_setpoint_equals_the_same_setpoints_as_a_schedule(tmp_path, low, steps) -> None:
    # no move in the first block: a schedule's first setpoint is the one the env resets to, while
    # a supervisor's first move is a step from the reset's 23.5 m (the expert PI sees it as one)
    actions = torch.tensor([0.0, -1.0, 1.0, 0.25, -0.5, 0.75], dtype=torch.float64)[: 12 // steps]
    env = _hierarchy(steps=steps, low=low)
    rollout = env.rollout(12 // steps, Scripted(actions, steps), break_when_any_done=False)
    hourly = low_steps(rollout)
    # the moves as eq 4.41 makes them, then the same setpoints as a schedule file, one row per block
    expected = (23.5 + 1.2 * actions.cumsum(0)).clamp(18.8, 28.2)
    torch.testing.assert_close(rollout["next", "low", *INTERFACE][:, 0].double(), expected, rtol=0, atol=1e-5)
    rows = ["time_h,interface_setpoint"]
    for k, level in enumerate(rollout["next", "low", *INTERFACE][:, 0].tolist()):  # float32, exactly
        rows.append(f"{k * steps},{level!r}")
    path = tmp_path / "schedule.csv"
    path.write_text("\n".join(rows) + "\n")
    plain = make_psv_env(TASK, seed=1, setpoints=str(path))
    reference = plain.rollout(12, _low_policy(low, plain), break_when_any_done=False)
    for key in [INTERFACE, "observation", "action", ("expert", "action"), ("next", "measurement", "interface"),
                ("next", "plant", "F_m"), ("next", "reward"), ("next", "measurement", "tailings_density")]:  # fmt: skip
        torch.testing.assert_close(hourly[key], reference[key], rtol=0, atol=1e-6, msg=lambda m, key=key: f"{key}: {m}")
    assert float((hourly["action"] - reference["action"]).abs().max()) < 1e-6


def test_without_the_refresh_the_rl_agent_acts_on_the_old_setpoint() -> None:
    """The test above can fail: a low td whose setpoint was moved but not refreshed gives other moves."""
    env = _hierarchy(low="rl", trace=False)
    td = env.reset()
    low = td["low"].clone(False)
    changed = env.command(TensorDict({"action": torch.ones(1)}, []), low)
    stale = env.low_policy(low.clone(False))["action"]
    fresh = env.low_policy(refresh_observation(env.low_env, low.clone(False), changed))["action"]
    assert float((fresh - stale).abs()) > 1e-3


def test_partial_reset_keeps_the_other_rows_trajectories() -> None:
    actions = torch.tensor([0.5, -1.0, 1.0, 0.25, -0.5, 0.75], dtype=torch.float64)
    policy = Scripted(actions, 2)

    def run(reset_row0_at: int | None):
        env = _hierarchy(num_envs=2, low="rl", trace=False, task={**TASK, "ore": "constant"})
        td = env.reset()
        out = []
        for k in range(5):
            if k == reset_row0_at:
                td = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
            td = env.step(policy(td))
            out.append(td["next", "low", "measurement", "interface"].clone())
            td = step_mdp(td)
        return torch.stack(out)

    straight, interrupted = run(None), run(3)
    torch.testing.assert_close(interrupted[:, 1], straight[:, 1], rtol=0, atol=0)
    assert not torch.equal(interrupted[3:, 0], straight[3:, 0])


def test_a_block_must_not_straddle_an_episode_end() -> None:
    with pytest.raises(ValueError, match="not a whole number of blocks"):
        _hierarchy(steps=5)
