"""The sanding agent's env (``task.density_control=agent``, thesis §4.4.4, eqs 4.45-4.51).

Specs at batch () and (N) with the sanding group's keys, the action's ±20 % bounds (eq 4.49),
the gate ("active above the density setpoint, otherwise F_t may only return to F_t-bar",
docs/psv_model.md "The sanding agent") and the density PI played through the gate being
``density_control=pi`` again.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

from psvrl.controllers.psv_pi import PSVInterfacePIPolicy
from psvrl.envs.psv_factory import make_psv_env
from psvrl.envs.transforms import LimitingAction
from psvrl.groups import task_groups
from psvrl.policies import make_policy

# 5-min plant iterations keep these tests fast; the gate and the bounds do not depend on them
FAST = {"density_control": "agent", "steps_per_hour": 12, "episode_hours": 12}
F_T_BAR = 1.3  # m^3/s, PSVParams.tailings_flow


@pytest.mark.parametrize("interface_control", ["agent", "pi"])
def test_specs_pass_at_batch_sizes_one_and_n_with_the_sanding_keys(interface_control: str) -> None:
    for n in (0, 3):
        env = make_psv_env({**FAST, "interface_control": interface_control}, num_envs=n, seed=1)
        check_env_specs(env)
        batch = (n,) if n else ()
        action = env.full_action_spec[("sanding", "action")]
        assert action.shape == (*batch, 1)
        assert float(action.space.low.min()) == -1.0 and float(action.space.high.max()) == 1.0
        assert env.observation_spec[("sanding", "observation")].shape == (*batch, 4)  # markov: rho, rho_SP, F_t, d rho
        assert set(env.reward_keys) == {"reward", ("sanding", "reward")}
        names = [g.name for g in task_groups("psv_interface", env)]
        assert names == ["agent", "psv_sanding"]
        interface = task_groups("psv_interface", env)[0]
        assert (interface.controller is not None) == (interface_control == "pi")


def test_the_default_task_has_the_one_interface_group_and_no_sanding_keys() -> None:
    env = make_psv_env({"steps_per_hour": 12, "episode_hours": 4}, num_envs=2, seed=0)
    (group,) = task_groups("psv_interface", env)
    assert group.name == "agent" and group.controller is None
    assert env.reward_keys == ["reward"] and "sanding" not in env.observation_spec


def test_thesis_observation_is_eq_4_45() -> None:
    env = make_psv_env({**FAST, "sanding": {"observation": "thesis"}}, num_envs=2, seed=0)
    td = env.reset()
    assert td["sanding", "observation"].shape == (2, 2)
    rho, rho_sp = td["measurement", "tailings_density"], td["setpoint", "tailings_density"]
    torch.testing.assert_close(td["sanding", "observation"], torch.cat([rho - 1460.0, rho_sp - 1460.0], -1) / 20.0)


def _run(task: dict, sanding_action: float, hours: int, n: int = 2):
    env = make_psv_env(task, num_envs=n, seed=0, setpoints="constant")
    td = env.reset()
    rows = []
    for _ in range(hours):
        td = PSVInterfacePIPolicy()(td)
        td["sanding", "action"] = torch.full((n, 1), sanding_action)
        td = env.step(td)
        rows.append(td.clone())
        td = step_mdp(td)
    return rows


@pytest.mark.parametrize("move", [1.0, -1.0, 7.0])
def test_the_sanding_action_stays_within_eq_4_49_and_moves_at_most_its_scale(move: float) -> None:
    # density setpoint far under the tailings' 1450 kg/m^3: the gate is open every hour
    rows = _run({**FAST, "density_setpoint": 1300.0}, move, hours=5)
    f_t = torch.stack([r["next", "plant", "F_t"] for r in rows])
    assert all(bool(r["sanding", "active"].all()) for r in rows)
    assert float(f_t.max()) <= 1.2 * F_T_BAR + 1e-6 and float(f_t.min()) >= 0.8 * F_T_BAR - 1e-6
    steps = torch.diff(torch.cat([torch.full_like(f_t[:1], F_T_BAR), f_t]), dim=0).abs()
    assert float(steps.max()) <= 0.1 * F_T_BAR + 1e-6  # |a| clipped to 1: 10 % of F_t-bar per hour
    expected = 1.2 * F_T_BAR if move > 0 else 0.8 * F_T_BAR  # reached after 2 h, then held at the bound
    torch.testing.assert_close(f_t[-1], torch.full_like(f_t[-1], expected))


def test_below_the_density_setpoint_the_agent_cannot_move_f_t_away_from_nominal() -> None:
    # the nominal tailings (1450 kg/m^3) under a 1500 setpoint: the gate stays shut
    rows = _run({**FAST, "density_setpoint": 1500.0}, 1.0, hours=4)
    for r in rows:
        assert not bool(r["sanding", "active"].any()) and not bool(r["next", "sanding", "active"].any())
        torch.testing.assert_close(r["next", "plant", "F_t"], torch.full((2, 1), F_T_BAR))
    # eq 4.51 every hour: -|rho_t - rho_tSP| at the end of the hour
    r = rows[-1]["next"]
    torch.testing.assert_close(r["sanding", "reward"], -(r["measurement", "tailings_density"] - 1500.0).abs())


def test_limiting_action_applies_the_move_above_the_limit_and_only_returns_below_it() -> None:
    gate = LimitingAction(
        "a", "command", "held", scale=0.1, low=0.8, high=1.2, measured_key="x", limit_key="limit", rest=1.0,
        active_key="active",
    )  # fmt: skip
    held = torch.tensor([[1.15], [1.15], [1.0], [1.0], [0.85], [0.85], [1.15], [0.95]])
    action = torch.tensor([[1.0], [-1.0], [1.0], [-1.0], [-1.0], [1.0], [-0.2], [1.0]])
    measured = torch.tensor([[1.0], [0.0], [0.0], [0.0], [0.0], [0.0], [0.0], [0.0]])  # only row 0 above its limit
    td = TensorDict({"a": action, "held": held, "x": measured, "limit": torch.zeros(8, 1)}, batch_size=[8])
    command = gate._inv_call(td)["command"]
    expected = torch.tensor([
        [1.2],  # open: 1.15 + 0.1, clipped to the eq 4.49 bound
        [1.05],  # shut, above rest: may come down by up to the scale
        [1.0], [1.0],  # shut, at rest: stays there whatever the action
        [0.85],  # shut, below rest: may not go further from it
        [0.95],  # shut, below rest: comes back up
        [1.13],  # shut: a smaller move back is the agent's choice
        [1.0],  # shut: returns to rest, not past it
    ])  # fmt: skip
    torch.testing.assert_close(command, expected)


def test_the_density_pi_played_through_the_gate_is_density_control_pi() -> None:
    """policy=pi with density_control=agent (both PIs as the two groups' policies) gives the
    trajectory of the density PI inside the env, on ore noise that takes the loop into action."""
    runs = {}
    for mode in ("pi", "agent"):
        task = {"name": "psv_interface", "density_control": mode, "ore": "noise", "steps_per_hour": 12}
        task["episode_hours"] = 40
        env = make_psv_env(task, num_envs=2, seed=3, setpoints="random")
        env, policy, _ = make_policy("pi", task, env)
        with torch.no_grad():
            runs[mode] = env.rollout(40, policy, break_when_any_done=False)
    pi, agent = runs["pi"], runs["agent"]
    assert int(agent["sanding", "active"].sum()) > 5  # the loop acted
    assert float(pi["next", "plant", "F_t"].max()) > F_T_BAR + 0.01
    for key in (("plant", "F_t"), ("measurement", "tailings_density"), ("measurement", "interface")):
        torch.testing.assert_close(agent["next", key], pi["next", key], rtol=0, atol=1e-4)


def test_the_threshold_penalty_adds_what_the_hour_passed_1480_by() -> None:
    # random moves of both agents with the gate open from the start: the density passes 1480
    task = {**FAST, "ore": "noise", "density_setpoint": 1440.0, "episode_hours": 30}
    rewards = {}
    for weight in (0.0, 10.0):
        env = make_psv_env({**task, "sanding": {"threshold_penalty": weight}}, num_envs=4, seed=3)
        torch.manual_seed(0)
        rollout = env.rollout(30, break_when_any_done=False)
        nxt = rollout["next"]
        over = (nxt["measurement", "tailings_density_max"] - 1480.0).clamp_min(0.0)
        torch.testing.assert_close(nxt["sanding", "reward"], -nxt["sanding", "density_error"].abs() - weight * over)
        rewards[weight] = nxt["sanding", "reward"]
    assert float(over.sum()) > 0 and bool((rewards[10.0] < rewards[0.0]).any())


def test_bad_sanding_settings_are_refused() -> None:
    for task, named in (
        ({"density_control": "agents"}, "density_control"),
        ({"interface_control": "mpc"}, "interface_control"),
        ({"sanding": {"action_scale": 0.0}}, "action_scale"),
        ({"sanding": {"observation": "all"}}, "observation"),
        ({"sanding": {"gain": 1}}, "gain"),
        ({"sanding": {"threshold_penalty": -1.0}}, "threshold_penalty"),
    ):
        with pytest.raises(ValueError, match=named):
            make_psv_env({**FAST, **task}, num_envs=0, seed=0)


def test_a_partial_reset_keeps_the_other_rows_sanding_keys_and_their_future() -> None:
    task = {**FAST, "ore": "noise", "density_setpoint": 1440.0}

    def drive(env, td, hours: int, seed: int):
        gen = torch.Generator().manual_seed(seed)
        rows = []
        for _ in range(hours):
            td["action"] = torch.rand(3, 1, generator=gen) * 2 - 1
            td["sanding", "action"] = torch.rand(3, 1, generator=gen) * 2 - 1
            td = env.step(td)
            rows.append(td["next"].clone())
            td = step_mdp(td)
        return td, rows

    env_a, env_b = (make_psv_env(task, num_envs=3, seed=5) for _ in range(2))  # env_b: the reference
    td_a, _ = drive(env_a, env_a.reset(), 3, seed=1)
    td_b, _ = drive(env_b, env_b.reset(), 3, seed=1)
    td_a["_reset"] = torch.tensor([[False], [True], [False]])
    td_a = env_a.reset(td_a)
    kept = torch.tensor([0, 2])
    for key in td_b["sanding"].keys(True, True):
        assert torch.equal(td_a["sanding", key][kept], td_b["sanding", key][kept]), key
    torch.testing.assert_close(td_a["plant", "F_t"][1], torch.tensor([F_T_BAR]))  # the fresh row: nominal F_t
    assert float(td_a["measurement", "tailings_density_change"][1]) == 0.0
    _, rows_a = drive(env_a, td_a, 3, seed=2)
    _, rows_b = drive(env_b, td_b, 3, seed=2)
    for row_a, row_b in zip(rows_a, rows_b):
        for key in (("sanding", "reward"), ("sanding", "observation"), ("plant", "F_t")):
            assert torch.equal(row_a[key][kept], row_b[key][kept]), key
