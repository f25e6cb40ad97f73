"""The comparison table docs/results/quadruple_tank.md quotes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from psvrl.compare import compare, to_markdown
from psvrl.tasks.qt_servo import THESIS_TRACKING as THESIS

REPO = Path(__file__).resolve().parents[1]


def test_compare_pi_and_pretrained_table() -> None:
    results = compare(["pi", "pretrained"], heldout=2)
    for spec in ("pi", "pretrained"):
        for label in ("standard", "heldout"):
            m = results[spec][label]
            assert m["h1"]["mse"] > 0 and m["h2"]["mse"] > 0 and m["episode_return"] < 0
    # the shipped policy (DAgger toward the MPC) beats the PI on both tanks on the standard
    # schedule (measured 0.1424 / 0.2462 against 0.2148 / 0.3682) and on these two held-out ones
    for label in ("standard", "heldout"):
        for tank in ("h1", "h2"):
            assert results["pretrained"][label][tank]["mse"] < results["pi"][label][tank]["mse"], (label, tank)
    table = to_markdown(results, 2)
    assert len(table.splitlines()) == 7  # header, rule, 4 policy rows, thesis row
    assert f"{THESIS['h1']['mse']:.4f}" in table and "2 held-out (mean)" in table


def test_gap_to_oracle_shares() -> None:
    """The share of the PI -> MPC gap: 0 for the PI, 1 for the MPC, in between for a policy between."""
    from psvrl.compare import gap_to_oracle

    def metrics(h1: float, h2: float) -> dict:
        return {"h1": {"mse": h1}, "h2": {"mse": h2}}

    results = {
        "pi": {"heldout": metrics(0.4, 1.0), "shift": metrics(0.5, 1.0)},
        "mpc": {"heldout": metrics(0.2, 0.5), "shift": metrics(3.0, 4.0)},
        "rl": {"heldout": metrics(0.3, 0.6), "shift": metrics(0.6, 1.1)},
    }
    gaps = gap_to_oracle(results)
    assert gaps["pi"]["heldout"]["sum"]["gap_closed"] == 0.0
    assert gaps["mpc"]["heldout"]["h1"]["gap_closed"] == 1.0
    rl = gaps["rl"]["heldout"]
    assert abs(rl["h1"]["gap_closed"] - 0.5) < 1e-12 and abs(rl["h2"]["gap_closed"] - 0.8) < 1e-12
    assert abs(rl["sum"]["gap_closed"] - (1.4 - 0.9) / (1.4 - 0.7)) < 1e-12
    assert abs(rl["sum"]["ratio"] - 0.9 / 0.7) < 1e-12
    # under the shift the MPC is worse than the PI: there is no gap to close
    assert gaps["rl"]["shift"]["sum"]["gap_closed"] is None
    assert gap_to_oracle({"pi": results["pi"]}) == {}


def test_compare_with_the_mpc_and_a_process_shift() -> None:
    """Short episodes: the gap table, the shifted set on the nominal schedules, the solver counts."""
    pytest.importorskip("casadi", reason="the optional extra `mpc` (pip install -e '.[mpc]'; make test installs it)")
    from psvrl.compare import gap_markdown
    from psvrl.experiment import HELDOUT_SEED
    from psvrl.tasks import get_task
    from psvrl.tasks.qt_servo import QT_PROCESS_SHIFT as DEFAULT_SHIFT
    from psvrl.tasks.qt_servo import env_schedules
    from psvrl.tasks.qt_servo_schema import QTTaskConfig

    def _heldout_schedules(make_env, task: dict, heldout: int) -> torch.Tensor:
        return env_schedules(make_env(task, num_envs=heldout, seed=HELDOUT_SEED, setpoints="random"))

    task = dataclasses.asdict(QTTaskConfig(episode_steps=40))
    results = compare(["pi", "mpc"], heldout=2, task=task, shift=DEFAULT_SHIFT)
    assert set(results["mpc"]) == {"standard", "heldout", "shift"}
    assert results["mpc"]["heldout"]["mpc"]["solves"] == 2 * 40
    # the shifted plant changes the PI's result on the same schedules
    assert results["pi"]["shift"]["h1"]["mse"] != results["pi"]["heldout"]["h1"]["mse"]
    shifted = {**task, "plant": {**task["plant"], **DEFAULT_SHIFT}}
    make_env = get_task("qt_servo").make_env
    nominal = _heldout_schedules(make_env, task, 2)
    assert not torch.equal(_heldout_schedules(make_env, shifted, 2), nominal)  # why compare pins them
    table = gap_markdown(results, 2)
    assert "| mpc | 2 held-out (mean) |" in table and "| pi | 2 held-out, shifted plant |" in table
    assert "loss against nominal" in table
    assert table.count("| 100 % |") >= 1


def _main(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str, str]:
    """``python -m psvrl.compare ARGV`` in this process: (exit status, stdout, stderr)."""
    from psvrl.compare import main

    monkeypatch.setattr("sys.argv", ["psvrl.compare", *argv])
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def test_compare_cstr_reads_its_columns_from_the_task() -> None:
    """Another task's table: its columns, no thesis row, no analysis, no gap table without an MPC."""
    from psvrl.compare import analysis_markdown, gap_markdown

    results = compare(["pi"], heldout=2, task_name="cstr_servo")
    for label in ("standard", "heldout"):
        m = results["pi"][label]
        assert (
            0 < m["mse"] < 1e-3
            and m["episode_return"] < 0
            and set(m) == {"mse", "iae", "tc_var", "episode_return", "costs"}
        )
    table = to_markdown(results, 2, "cstr_servo").splitlines()
    assert table[0] == "| policy | schedule | C_A MSE [mol²/L²] | C_A IAE [mol/L] | T_c variance [K²] | return |"
    assert len(table) == 4  # header, rule, 2 rows: no published row
    assert table[3].startswith(f"| pi | 2 held-out (mean) | {results['pi']['heldout']['mse']:.3e} |")
    assert (
        analysis_markdown(results, 2, None, "cstr_servo") == []
        and gap_markdown(results, 2, task_name="cstr_servo") == ""
    )


def test_compare_psv_on_short_episodes() -> None:
    """The PSV's table on 12 h episodes (its standard schedule's first hours); 4000 h take minutes."""
    from psvrl.tasks.psv_interface_schema import PSVTaskConfig

    task = dataclasses.asdict(PSVTaskConfig(episode_hours=12))
    results = compare(["pi"], heldout=2, task=task)
    assert results["pi"]["standard"]["hours"] == 12 and results["pi"]["heldout"]["interface"]["mse"] >= 0
    table = to_markdown(results, 2, "psv_interface")
    assert table.splitlines()[0].startswith("| policy | schedule | interface MSE [m²] | interface IAE [m h] |")
    assert "| pi | 2 held-out (mean) |" in table


def test_a_missing_policy_is_refused_before_the_first_episode(monkeypatch: pytest.MonkeyPatch) -> None:
    """A bad name anywhere in the list fails at once, not after the earlier policies' episodes (minutes for the PSV)."""
    import psvrl.compare as compare_module

    def no_episodes(*args, **kwargs):
        raise AssertionError("an episode ran before the policies were checked")

    monkeypatch.setattr(compare_module, "evaluate_policy", no_episodes)
    with pytest.raises(ValueError, match=r"policy='runs/gone/best.pt': no such checkpoint file"):
        compare(["pi", "runs/gone/best.pt"], heldout=1, task_name="psv_interface")


def test_cli_takes_the_task_from_a_checkpoint_and_names_bad_tasks(
    tiny_cstr_run, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture, tmp_path
) -> None:
    import json

    best = str(tiny_cstr_run / "best.pt")
    out = tmp_path / "c.json"
    code, stdout, err = _main(monkeypatch, capsys, "--policies", best, "pi", "--heldout", "1", "--json", str(out))
    assert code == 0, err
    assert stdout.startswith("| policy | schedule | C_A MSE [mol²/L²] |") and f"| {best} | standard |" in stdout
    assert set(json.loads(out.read_text())) == {best, "pi"}

    code, _, err = _main(monkeypatch, capsys, "--task", "no_such_task", "--policies", "pi", "--heldout", "1")
    assert code == 2 and "no_such_task" in err and "cstr_servo" in err and "qt_servo" in err  # the tasks there are
    code, _, err = _main(monkeypatch, capsys, "--task", "qt_servo", "--policies", best, "--heldout", "1")
    assert code == 2 and "cstr_servo" in err  # a CSTR checkpoint is not a quadruple-tank policy
    code, _, err = _main(monkeypatch, capsys, "--task", "cstr_servo", "--policies", "pi", "--window", "10")
    assert code == 2 and "no analysis with a window" in err
    code, _, err = _main(monkeypatch, capsys, "--task", "cstr_servo", "--policies", "pi", "--set", "episode_stepz=8")
    assert code == 2 and "episode_stepz" in err
    code, _, err = _main(monkeypatch, capsys, "--task", "cstr_servo", "--policies", "pi", "--shift", "gamma1=0.4")
    assert code == 2 and "not plant parameters of task 'cstr_servo'" in err and "UA" in err
    code, stdout, err = _main(
        monkeypatch, capsys, "--task", "cstr_servo", "--policies", "pi", "--heldout", "1", "--set", "episode_steps=8",
        "--shift", "UA=45000",
    )  # fmt: skip
    assert code == 0, err
    assert "| pi | 1 held-out, shifted plant |" in stdout


def test_the_shift_moves_the_plant_not_the_controllers_model() -> None:
    from psvrl.compare import shifted_task
    from psvrl.tasks.qt_servo_schema import QTTaskConfig

    task = dataclasses.asdict(QTTaskConfig())
    shifted = shifted_task(task, {"gamma1": 0.40, "gamma2": 0.30})
    assert (shifted["plant"]["gamma1"], shifted["plant"]["gamma2"]) == (0.40, 0.30)
    assert shifted["model_plant"] == task["plant"]  # every field the controller was not told: the nominal plant's
    assert set(task["model_plant"].values()) == {None}  # the input is not edited
    given = {**task, "model_plant": {**task["model_plant"], "gamma1": 0.5}}
    assert shifted_task(given, {"gamma1": 0.40})["model_plant"]["gamma1"] == 0.5  # a model named is kept
    assert "model_plant" not in shifted_task({"plant": {"k": 1.0}}, {"k": 2.0})  # other tasks: the plant only


# (task, policy, shift, task overrides, whether the policy's inputs depend on the shifted
# parameters): every shipped policy, short PSV episodes. The scheduled-PI policy's observation
# has no disturbance estimate, so nothing it computes depends on the valve ratios.
SHIPPED = [
    ("qt_servo", "pretrained", {"gamma1": 0.40, "gamma2": 0.30}, [], True),  # the results' process shift
    ("qt_servo", "qt_servo_scheduled_pi.pt", {"gamma1": 0.40, "gamma2": 0.30}, [], False),
    ("psv_interface", "pretrained", {"tailings_flow": 1.2}, ["episode_hours=24"], True),
    ("psv_interface", "psv_sanding.pt", {"tailings_flow": 1.2}, ["episode_hours=24"], True),
    ("psv_hierarchy", "pretrained", {"tailings_flow": 1.2}, ["episode_hours=24"], True),
]


@pytest.mark.parametrize(
    ("task_name", "policy", "shift", "overrides", "reads_the_model"), SHIPPED, ids=[f"{t}-{p}" for t, p, *_ in SHIPPED]
)
def test_evaluate_under_task_plant_scores_what_compare_shift_does(task_name, policy, shift, overrides, reads_the_model):
    """A policy carries the model its inputs are computed with (the observation's normalisation,
    the disturbance observer, the PSV's flows per unit of action): ``psvrl.evaluate
    task.plant.KEY=X`` moves the plant and not the policy's model, exactly as ``psvrl.compare
    --shift KEY=X`` does (on the same schedule, the standard one here: compare's shifted set is
    built by the same ``shifted_task``); told the shift on purpose (``task.model_plant.KEY=X``),
    the policy scores otherwise."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from psvrl.compare import shifted_task
    from psvrl.config import register_configs
    from psvrl.evaluate import evaluate
    from psvrl.policies import checkpoint_task_overrides, make_policy, pretrained_path
    from psvrl.rollouts import evaluate_policy
    from psvrl.tasks import get_task

    spec = policy if policy == "pretrained" else str(pretrained_path("qt_servo").with_name(policy))
    base = [f"task={task_name}", f"policy={spec}", "task.setpoints=standard", *(f"task.{o}" for o in overrides)]
    plant = [f"task.plant.{key}={value}" for key, value in shift.items()]
    register_configs()
    with initialize_config_dir(config_dir=str(REPO / "psvrl" / "conf"), version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=[*base, *plant])
        told = compose(
            config_name="evaluate", overrides=[*base, *plant, *(p.replace(".plant.", ".model_plant.") for p in plant)]
        )
        task = OmegaConf.to_container(compose(config_name="evaluate", overrides=base).task, resolve=True)
    evaluated = evaluate(cfg)
    task_spec = get_task(task_name)
    task.update(checkpoint_task_overrides(spec, task_name, task))
    # the seed of evaluate's episode (the hierarchy's ore noise is drawn from it)
    env = task_spec.make_env(shifted_task(task, shift), num_envs=0, seed=int(cfg.seed), setpoints="standard")
    env, actor, _ = make_policy(spec, task, env)
    compared, _ = evaluate_policy(env, actor, metrics=task_spec.metrics)
    assert {k: evaluated[k] for k in compared} == compared  # one process, the same operations: equal
    moved = evaluate(told)
    assert (moved["episode_return"] != pytest.approx(evaluated["episode_return"], rel=1e-6)) == reads_the_model
