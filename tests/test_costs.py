"""Costs declared by the tasks (TaskSpec.costs): the PSV env's per-hour cost vector, its report
against the budgets (psvrl.metrics.cost_report), and what evaluate and compare show of it."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from psvrl.envs.psv_factory import make_psv_env
from psvrl.metrics import cost_report
from psvrl.psv_metrics import PSV_INTERFACE_LIMITS, PSV_LEVEL_RESOLUTION, PSV_SANDING_THRESHOLD
from psvrl.tasks import CostSpec, get_task


@pytest.fixture(scope="module")
def wild_rollout():
    """24 h of large random moves: the interface leaves its range in some hours."""
    env = make_psv_env({"episode_hours": 24, "setpoints": "standard"}, num_envs=3, seed=0)
    gen = torch.Generator().manual_seed(5)
    moves = 2.0 * torch.rand(24, 3, 1, generator=gen) - 1.0
    step = iter(moves)
    return env.rollout(24, lambda td: td.set("action", next(step)), break_when_any_done=False)


def test_the_hours_costs_are_the_shares_of_minutes_outside_and_agree_with_the_hours_extremes(wild_rollout):
    nxt = wild_rollout["next"]
    cost, m = nxt["cost"], nxt["measurement"]
    names = [c.name for c in get_task("psv_interface").costs]
    assert cost.shape == (3, 24, len(names)) and bool((cost >= 0).all())
    outside, excess, sanding, sanding_excess = (cost[..., names.index(n)] for n in names)
    low, high = PSV_INTERFACE_LIMITS
    res = PSV_LEVEL_RESOLUTION
    any_minute_out = (m["interface_min"][..., 0] < low - res) | (m["interface_max"][..., 0] > high + res)
    assert bool(any_minute_out.any()), "the moves should take the interface out of its range"
    # a share of the hour's 60 minutes, positive exactly in the hours that had a minute outside
    assert torch.equal(outside > 0, any_minute_out) and bool((outside <= 1).all())
    assert bool(((outside * 60) - (outside * 60).round()).abs().max() < 1e-3)  # whole minutes
    # the integral (m h) is positive in the same hours, and at most the worst minute's distance
    worst = (low - m["interface_min"][..., 0]).clamp_min(0) + (m["interface_max"][..., 0] - high).clamp_min(0)
    assert torch.equal(excess > 0, any_minute_out) and bool((excess <= worst + 1e-6).all())
    over = m["tailings_density_max"][..., 0] > PSV_SANDING_THRESHOLD
    assert torch.equal(sanding > 0, over) and torch.equal(sanding_excess > 0, over)


def test_the_cost_report_sums_counts_and_judges_the_budget():
    # budgets are rates per hour: 4 steps of 2 h at 0.125 per hour may spend 1.0
    costs = (CostSpec("a", "h", budget_rate=0.125), CostSpec("b", "m h", budget_rate=0.0))
    per_step = torch.tensor(
        [[[0.0, 0.0], [0.5, 0.0], [1.0, 0.2], [0.0, 0.0]], [[0.0, 0.0]] * 4]
    )  # 2 episodes x 4 steps
    rollout = TensorDict({"next": {"cost": per_step}}, [2, 4])
    report = cost_report(rollout, costs, step_hours=2.0)
    a, b = report["a"], report["b"]
    assert (a["total"], a["hours"], a["worst"], a["budget"]) == (0.75, 2.0, 1.0, 1.0)  # mean of 1.5 and 0
    assert a["held"] and a["held_episodes"] == 0.5  # the mean holds; one episode spent 1.5 > 1
    assert b["total"] == pytest.approx(0.1) and b["budget"] == 0.0 and not b["held"]
    with pytest.raises(ValueError, match="writes 2 costs, the task declares 1"):
        cost_report(rollout, costs[:1])


def test_evaluate_and_compare_show_the_costs_beside_their_budgets(capsys):
    from psvrl.compare import compare, to_markdown

    results = compare(["pi"], heldout=1, task={**vars(get_task("psv_interface").schema()), "episode_hours": 12})
    for label in ("standard", "heldout"):
        costs = results["pi"][label]["costs"]
        assert [*costs] == ["interface_outside", "interface_excess", "sanding", "sanding_excess"]
        assert {"unit", "total", "hours", "worst", "budget", "held", "held_episodes"} <= set(costs["sanding"])
    table = to_markdown(results, heldout=1, task_name="psv_interface")
    assert "h outside 18.8-28.2 m / budget" in table and "h over 1480 kg/m³ / budget" in table


def test_the_quadruple_tank_counts_the_hours_a_tank_spills():
    """qt_servo's one cost, ``overflow``: the hours of the 5 s steps with a tank at its 20 cm brim,
    where the plant clips the level. Both pumps at full voltage fill the tanks to the brim within
    minutes and keep them there; the tuned PI never reaches it on the standard schedule."""
    from tensordict.nn import TensorDictModule

    from psvrl.policies import make_policy
    from psvrl.rollouts import evaluate_policy

    spec = get_task("qt_servo")
    task = {**vars(spec.schema()), "episode_steps": 360}  # 30 min
    env = spec.make_env(task, num_envs=2, seed=1)
    flood = TensorDictModule(lambda obs: torch.ones(*obs.shape[:-1], 2), in_keys=["observation"], out_keys=["action"])
    metrics, rollout = evaluate_policy(env, flood, metrics=spec.metrics)
    overflow = metrics["costs"]["overflow"]
    at_brim = (rollout["next", "plant", "h"] >= 20.0 - 1e-3).any(-1)  # the plant's own clip
    assert overflow["hours"] == pytest.approx(float(at_brim.double().sum(-1).mean()) * 5 / 3600, rel=1e-9)
    assert 0.1 < overflow["total"] < 0.5 and overflow["budget"] == 0.0 and not overflow["held"]
    env = spec.make_env(task, num_envs=0, seed=1, setpoints="standard")
    env, pi, _ = make_policy("pi", task, env)
    metrics, _ = evaluate_policy(env, pi, metrics=spec.metrics)
    assert metrics["costs"]["overflow"]["total"] == 0.0 and metrics["costs"]["overflow"]["held"]


def test_a_task_without_costs_says_so_and_a_published_row_has_none():
    """The CSTR declares no cost (its limits are the plant's clips and the action bounds): its
    JSON carries an empty ``costs``; the quadruple tank's table shows the thesis's row without one."""
    from psvrl.compare import compare, to_markdown

    cstr = compare(["pi"], heldout=1, task={**vars(get_task("cstr_servo").schema()), "episode_steps": 20})
    assert cstr["pi"]["standard"]["costs"] == {}
    qt = compare(["pi"], heldout=1, task={**vars(get_task("qt_servo").schema()), "episode_steps": 60})
    table = to_markdown(qt, heldout=1, task_name="qt_servo")
    assert "h at a tank's brim / budget" in table.splitlines()[0]
    assert table.splitlines()[-1].endswith("| - |")  # the thesis's row: no cost
