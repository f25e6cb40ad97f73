"""The PSV hierarchy task (psvrl/tasks/psv_hierarchy.py): its env, baselines, figures and entry points."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from psvrl.policies import make_policy
from psvrl.rollouts import evaluate_policy
from psvrl.tasks import get_task
from tests.test_resume import _finish, _rows, _train

ROOT = Path(__file__).resolve().parents[2]
SHORT = {"name": "psv_hierarchy", "episode_hours": 12, "steps_per_hour": 12}


def _full(task: dict) -> dict:
    """The hierarchy task's whole config with ``task``'s fields."""
    import dataclasses

    from psvrl.tasks.psv_hierarchy_schema import PSVHierarchyConfig

    return {**dataclasses.asdict(PSVHierarchyConfig()), **task}


def _evaluate(policy: str, num_envs: int = 2, **task) -> tuple[dict, dict]:
    spec = get_task("psv_hierarchy")
    task = {**SHORT, **task}
    env = spec.make_env(task, num_envs=num_envs, seed=700_001)  # a fresh env: the same ore for every policy
    env, actor, info = make_policy(policy, task, env)
    metrics, _ = evaluate_policy(env, actor, metrics=spec.metrics)
    return metrics, info


@pytest.mark.parametrize("num_envs", [0, 3])
@pytest.mark.parametrize(("low", "sanding"), [("pi", "pi"), ("pretrained", "pi"), ("pretrained", "pretrained")])
def test_the_task_env_passes_check_env_specs(num_envs: int, low: str, sanding: str) -> None:
    """The PI loops, the shipped interface agent, and three agents on one plant (+ the shipped sanding agent)."""
    task = {**SHORT, "interface_policy": low, "sanding_policy": sanding, "supervisor_critic": "thesis"}
    env = get_task("psv_hierarchy").make_env(task, num_envs=num_envs)
    check_env_specs(env, seed=0)
    assert env.observation_spec["observation"].shape[-1] == 5  # eq 4.38 + lab sample, setpoint, interface
    assert env.observation_spec["critic_observation"].shape[-1] == 2  # eq 4.42
    assert (("low", "sanding", "observation") in env.observation_spec.keys(True)) == (sanding != "pi")


def test_fixed_setpoints_are_reached_at_the_eq_4_41_rate_and_held() -> None:
    regulated, _ = _evaluate("regulated")
    assert regulated["supervisor"]["setpoint_mean"] == pytest.approx(23.5)
    assert regulated["supervisor"]["setpoint_moves"] == 0
    fixed, info = _evaluate("fixed:26.0")
    assert info["setpoint"] == 26.0
    assert fixed["supervisor"]["setpoint_final"] == pytest.approx(26.0, abs=1e-5)
    assert fixed["supervisor"]["setpoint_moves"] == 3  # 2.5 m at <= 1.2 m per 2 h step
    with pytest.raises(ValueError, match=r"fixed:31.*\[18.8, 28.2\]"):
        _evaluate("fixed:31")
    # on constant ore the lab sample is constant (to float32 round-off): no correlation, not 1.000
    steady, _ = _evaluate("fixed:26.0", ore="constant")
    assert math.isnan(steady["supervisor"]["ore_tracking"])
    assert steady["supervisor"]["setpoint_moves"] == 3


def test_in_the_thesis_plant_a_setpoint_gains_only_inventory() -> None:
    """Raw RR rises when the setpoint falls (froth drained); corrected for the froth's holdup it does not move."""
    thesis = {"variant": "thesis"}
    high, _ = _evaluate("fixed:26.0", ore="constant", plant=thesis)
    low, _ = _evaluate("fixed:21.0", ore="constant", plant=thesis)
    assert low["rr_mean"] > high["rr_mean"] + 0.005
    assert low["rr_inventory_corrected"] == pytest.approx(high["rr_inventory_corrected"], abs=1e-3)
    # and eq 4.44 as printed (-0.5 dI_SP, signed) pays for the drawdown
    thesis_low, _ = _evaluate("fixed:21.0", ore="constant", reward="thesis", plant=thesis)
    thesis_reg, _ = _evaluate("regulated", ore="constant", reward="thesis", plant=thesis)
    assert thesis_low["episode_return"] > thesis_reg["episode_return"] + 1.0


def test_in_the_extended_plant_a_thicker_froth_pays() -> None:
    plant = {"variant": "extended"}
    regulated, _ = _evaluate("regulated", ore="constant", plant=plant)
    fixed, _ = _evaluate("fixed:25.5", ore="constant", plant=plant)
    gain = fixed["supervisor"]["economic_corrected_mean"] / regulated["supervisor"]["economic_corrected_mean"] - 1
    assert gain > 0.01


def test_bad_task_values_are_refused() -> None:
    spec = get_task("psv_hierarchy")
    for key, value, match in [("reward", "rr", "task.reward"), ("supervisor_hours", 5, "multiple of"),
                              ("setpoint_move", 9.0, "setpoint_move"), ("plant", {"variant": "big"}, "variant"),
                              ("setpoints", "standard.csv", "supervisor sets")]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            spec.make_env({**SHORT, key: value})


def test_evaluate_cli_writes_the_supervisor_block_and_refuses_bad_input(tmp_path: Path) -> None:
    out = tmp_path / "h.json"
    args = [
        sys.executable,
        "-m",
        "psvrl.evaluate",
        "task=psv_hierarchy",
        "task.episode_hours=8",
        "task.steps_per_hour=6",
    ]
    done = subprocess.run(
        [*args, "policy=fixed:24.7", f"out={out}"], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["supervisor"]["setpoint_final"] == pytest.approx(24.7, abs=1e-5) and result["policy"] == "fixed:24.7"
    assert {"rr_mean", "rr_inventory_corrected", "economic_mean", "violations"} <= set(result)
    before = out.read_bytes()
    bad = subprocess.run(
        [*args, "policy=fixed:high", f"out={out}"], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert bad.returncode == 2 and "fixed:high" in bad.stderr
    assert out.read_bytes() == before


@pytest.mark.parametrize("kind", ["single", "multi_sync", "multi_async"])
def test_the_supervisor_trains_with_every_collector_kind(tmp_path: Path, kind: str) -> None:
    run = tmp_path / kind
    args = ["task=psv_hierarchy", "progress=false", "num_threads=1", f"collector={kind}", "collector.envs_per_worker=2",
            "collector.frames_per_batch=12", "collector.total_frames=24", "task.episode_hours=12",
            "task.steps_per_hour=6", "eval_every=1", "checkpoint.every=0"]  # fmt: skip
    if kind != "single":
        args.append("collector.num_workers=2")
    done = _finish(_train(*args, f"hydra.run.dir={run}"), timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = _rows(run)
    assert rows and all(r["loss_objective"] != "" for r in rows)
    assert "supervisor" in json.loads((run / "eval.json").read_text())


def test_the_oracle_follows_the_steady_optimum_of_the_present_ore() -> None:
    from psvrl.psv_optimum import oracle_table

    plant = {"variant": "extended"}
    oracle, info = _evaluate("oracle", ore="constant", plant=plant)
    best = float(oracle_table("extended").setpoint(torch.tensor(0.2306)))
    assert info["policy"] == "oracle_budget_blind" and 25.0 < best < 26.0
    assert oracle["supervisor"]["setpoint_final"] == pytest.approx(best, abs=0.05)
    # on a varying ore it moves the setpoint with the grade: more than one level over the episode
    noisy, _ = _evaluate("oracle", num_envs=0, plant=plant, ore_hold="2h")
    assert noisy["supervisor"]["setpoint_moves"] > 3


def test_a_recording_of_a_hierarchical_episode(tmp_path: Path) -> None:
    """Each agent under its own entity path, the supervisor's 2 h steps on the time axis."""
    from psvrl.recording import read_recording

    rrd = tmp_path / "h.rrd"
    args = [sys.executable, "-m", "psvrl.record", "task=psv_hierarchy", "policy=fixed:25.5", "compare=pi",
            "task.episode_hours=8", "task.steps_per_hour=6", f"out={rrd}"]  # fmt: skip
    done = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    rec = read_recording(rrd)
    for agent in ("policy", "pi"):
        for part in (
            "supervisor/setpoint",
            "supervisor/action",
            "interface_agent/move_hour_1",
            "interface_agent/move_hour_2",
        ):
            assert f"/{agent}/episode_0/{part}" in rec.scalars
    setpoint = rec.scalars["/policy/episode_0/supervisor/setpoint"]
    assert [float(t) for t in setpoint.time[:3]] == [0.0, 7200.0, 14400.0]  # one sample per 2 h step
    assert float(setpoint.values[-1]) == pytest.approx(25.5, abs=1e-4)
    assert "fixed:25.5" in done.stdout  # the label keeps the decimals


def test_a_killed_supervisor_run_resumes_to_the_uninterrupted_end_state(tmp_path: Path) -> None:
    """The low env's state two levels down (its plant, the ore noise's 12 h draw and clock, its
    transforms) comes back with the checkpoint: the resumed run ends bit for bit as the other."""
    from psvrl.checkpoint import load_checkpoint
    from tests.test_resume import _eval, _kill_after

    args = ["task=psv_hierarchy", "progress=false", "num_threads=1", "collector.envs_per_worker=2",
            "collector.frames_per_batch=12", "collector.total_frames=120", "task.episode_hours=24",
            "task.steps_per_hour=6", "eval_every=3", "checkpoint.every=2", "checkpoint.keep=5"]  # fmt: skip
    reference, killed = tmp_path / "reference", tmp_path / "killed"
    done = _finish(_train(*args, f"hydra.run.dir={reference}"), timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    _kill_after(_train(*args, f"hydra.run.dir={killed}"), killed / "checkpoints" / "batch_00000004.pt")
    assert not (killed / "last.pt").exists()
    done = _finish(_train(f"resume={killed}"), timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    a, b = (
        load_checkpoint(reference / "last.pt")["groups"]["agent"],
        load_checkpoint(killed / "last.pt")["groups"]["agent"],
    )
    for part in ("actor", "critic"):
        assert all(torch.equal(a[part][k], b[part][k]) for k in a[part])
    assert _rows(reference) == _rows(killed)
    assert json.loads((reference / "validation.json").read_text()) == json.loads(
        (killed / "validation.json").read_text()
    )
    assert _eval(reference) == _eval(killed)


def test_compare_tabulates_table_4_3_for_the_hierarchy(tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    args = [sys.executable, "-m", "psvrl.compare", "--task", "psv_hierarchy", "--policies", "regulated", "fixed:25.5",
            "--heldout", "2", "--set", "episode_hours=8", "--json", str(out)]  # fmt: skip
    done = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "economic, corrected [$/h]" in done.stdout and "| fixed:25.5 |" in done.stdout
    result = json.loads(out.read_text())
    assert result["fixed:25.5"]["heldout"]["supervisor"]["setpoint_final"] == pytest.approx(25.5, abs=1e-4)
    assert result["regulated"]["standard"]["hours"] == 8


def test_the_shipped_supervisor_evaluates_and_moves_toward_the_thick_froth_optimum() -> None:
    shipped, info = _evaluate("pretrained", ore="constant", episode_hours=24)
    assert info["policy"] == "pretrained" and info["frames"] > 0
    # the extended plant's steady optimum at the nominal ore is 25.5 m (psv_optimum table=1)
    assert 24.5 < shipped["supervisor"]["setpoint_final"] < 26.5
    regulated, _ = _evaluate("regulated", ore="constant", episode_hours=24)
    assert shipped["supervisor"]["economic_corrected_mean"] > regulated["supervisor"]["economic_corrected_mean"]


def test_the_shipped_constrained_supervisor_spends_less_of_the_interface_budget() -> None:
    """``psvrl/pretrained/psv_hierarchy_constrained.pt``: trained on the ore mix under the
    constrained loss, its best.pt the last validation that kept every budget; on the same 12 h
    draws it spends fewer interface hours outside 18.8-28.2 m than the budget-blind shipped
    supervisor (measured 0.36 against 0.82 h here; 0.129 against 0.403 on the docs' 16 x 100 h)
    and still earns more than the regulated interface."""
    from psvrl.checkpoint import load_checkpoint
    from psvrl.policies import pretrained_path

    path = pretrained_path("psv_hierarchy").with_name("psv_hierarchy_constrained.pt")
    card = load_checkpoint(path)
    assert card["task"]["ore"] == "mix"
    assert all(cost["held"] for cost in card["validation"]["costs"].values())
    outside = {}
    for policy in ("pretrained", str(path), "regulated"):
        metrics, _ = _evaluate(policy, num_envs=8, episode_hours=100)
        outside[policy] = (
            metrics["costs"]["interface_outside"]["total"],
            metrics["supervisor"]["economic_corrected_mean"],
        )
    assert outside[str(path)][0] < outside["pretrained"][0]
    assert outside[str(path)][1] > outside["regulated"][1]


def test_best_fixed_is_the_best_setpoint_that_keeps_the_budgets_on_the_training_ore() -> None:
    """Comparisons at equal violations: ``best_fixed`` is the best-scoring setpoint of the sweep
    among those whose training episodes keep every budget, ``best_fixed_budget_blind`` the best of
    all; a sweep over the range under 12 h ore steps has setpoints above 28.2 m's reach that break
    the interface's budget and score higher (the measured trade docs/results/psv.md's hierarchy table shows)."""
    from psvrl.tasks.psv_hierarchy import best_fixed_setpoint

    task = {"train_episode_hours": 48}
    kept, sweep = best_fixed_setpoint(task, points=5, copies=4, resolution=None)
    blind, same = best_fixed_setpoint(task, points=5, copies=4, within_budget=False, resolution=None)
    assert sweep == same and len(sweep) == 5 and all(len(p) == 3 for p in sweep)
    assert any(p[2] for p in sweep) and not all(p[2] for p in sweep)
    assert kept == max((p for p in sweep if p[2]), key=lambda p: p[1])[0]
    assert blind == max(sweep, key=lambda p: p[1])[0]
    score = {p[0]: p[1] for p in sweep}
    assert score[blind] > score[kept]  # spending the budget buys objective: why the rows must be ranked with it
    # a task whose nested configs are dataclasses (compare's, from the schema: its plant, its
    # sanding loop) is the same sweep, from the memo (it failed to make its cache key before)
    from psvrl.tasks.psv_hierarchy_schema import PSVHierarchyConfig

    nested = {**vars(PSVHierarchyConfig()), "train_episode_hours": 48}
    assert best_fixed_setpoint(nested, points=5, copies=4, resolution=None) == (kept, sweep)
    # refined between the grid's neighbours (to 0.5 m here, 0.05 m by default: fewer runs in a test),
    # a kept setpoint at least as good as the grid's; the grid's runs are memoised, not run again
    fine, tried = best_fixed_setpoint(task, points=5, copies=4, resolution=0.5)
    assert {p[0] for p in sweep} < {p[0] for p in tried} and len(tried) >= 5 + 4
    refined = {p[0]: p for p in tried}[fine]
    assert refined[2] and refined[1] >= score[kept] and abs(fine - kept) <= (28.2 - 18.8) / 4
    near = sorted(abs(p[0] - fine) for p in tried if p[0] != fine)
    assert near[0] < 0.5 + 1e-9  # a neighbour tried within the resolution
    # an ore file is evaluation data: the sweep runs on the training noise, never on the file
    from psvrl.tasks.psv_hierarchy import sweep_task

    assert sweep_task({**_full(task), "ore": "held_out_ore.csv"})["ore"] == "noise"
    assert sweep_task({**_full(task), "ore": "constant"})["ore"] == "constant"


def test_nozzle_depth_spread_moves_the_depth_per_copy_and_nothing_else() -> None:
    """The extended plant's optimum is set by the middlings nozzle's depth (docs/psv_model.md): a
    per-episode spread of it, unseen by any controller, so that a setpoint tuned on the nominal
    plant is not the answer by construction."""
    from psvrl.envs.plants.psv import psv_variant
    from psvrl.envs.psv_factory import psv_spread_params

    base = psv_variant("extended")
    plants = psv_spread_params(base, 8, 0.0, seed=3, depth_spread=0.1)
    depths = [p.nozzle_depth for p in plants]
    assert all(abs(d / base.nozzle_depth - 1) <= 0.1 for d in depths) and len(set(depths)) == 8
    assert all(p.replace(nozzle_depth=base.nozzle_depth) == base for p in plants)
    settling = psv_spread_params(base, 4, 0.2, seed=3)
    both = psv_spread_params(base, 4, 0.2, seed=3, depth_spread=0.1)
    assert [p.viscosity for p in settling] == [p.viscosity for p in both]  # its own generator
    nominal, _ = _evaluate("fixed:26.0", num_envs=3, ore="constant")
    spread, _ = _evaluate("fixed:26.0", num_envs=3, ore="constant", nozzle_depth_spread=0.1)
    objective = ("supervisor", "economic_corrected_mean")
    assert spread[objective[0]][objective[1]] != pytest.approx(nominal[objective[0]][objective[1]], rel=1e-4)
    with pytest.raises(ValueError, match=r"nozzle_depth_spread=1.5 must lie in \[0, 1\)"):
        _evaluate("fixed:26.0", num_envs=3, nozzle_depth_spread=1.5)


def test_the_grade_rule_moves_the_setpoint_with_the_lab_sample() -> None:
    """``rule``: a + b (lab sample / nominal - 1), clipped to the range, reached at <= 1.2 m a step."""
    from tensordict import TensorDict

    from psvrl.tasks.psv_hierarchy import INTERFACE_SP, GradeRule, _command

    task = _full({})
    rule = GradeRule(24.0, 5.0, 0.2, _command(task), 18.8, 28.2)
    sample = torch.tensor([[0.2], [0.26], [0.14], [0.6]])  # nominal, +30 %, -30 %, far above: clipped
    td = TensorDict({("low", *INTERFACE_SP): torch.full((4, 1), 24.0), ("supervisor", "ore_sample"): sample}, [4])
    action = rule(td)["action"]
    moved = _command(task).action_toward(torch.tensor([[24.0], [25.5], [22.5], [28.2]]), td[("low", *INTERFACE_SP)])
    assert torch.allclose(action, moved.to(action.dtype))


def test_best_rule_is_the_best_rule_that_keeps_the_budgets() -> None:
    from psvrl.tasks.psv_hierarchy import best_fixed_setpoint, best_rule

    task = {"train_episode_hours": 10}
    (level, slope), tried = best_rule(task, copies=1, slopes=(0.0, 5.0), resolution=1.0, points=3)
    assert {p[1] for p in tried} == {0.0, 5.0} and all(len(p) == 4 for p in tried)
    kept = [p for p in tried if p[3]]
    assert [level, slope] == max(kept, key=lambda p: p[2])[:2]
    fixed = best_fixed_setpoint(task, points=3, copies=1, resolution=1.0)[1]
    assert [p[:1] + p[2:] for p in tried if p[1] == 0.0] == [[a, s, k] for a, s, k in fixed]  # b = 0: best_fixed's
