"""``python -m psvrl.export``: the ONNX actor, the card, the numpy reference and the outside loop.

The loop tests run the exported ``run_loop.py`` as a user does: in its own process (which
must not import torch or psvrl), against ``python -m psvrl.plant_server`` in another.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("onnx", reason="psvrl.export needs the export extra: pip install -e '.[export]'")
ort = pytest.importorskip("onnxruntime", reason="the exported policy runs on onnxruntime: pip install -e '.[export]'")
pytest.importorskip("onnxscript", reason="torch's ONNX exporter needs onnxscript: pip install -e '.[export]'")

from psvrl.deploy import reference
from psvrl.export import export, key_name, name_key
from psvrl.policies import pretrained_path

pytestmark = pytest.mark.xdist_group("export")
REPO = Path(__file__).resolve().parents[1]
SHIPPED = pretrained_path("qt_servo").parent
OBSERVATIONS = 10_000  # drawn from evaluation rollouts, per shipped policy (issue acceptance)

# (policy, options, overrides): the shipped policies, exported as a user exports them
POLICIES = {
    "qt_servo": ("pretrained", {}, []),
    "qt_servo_scheduled_pi": (str(SHIPPED / "qt_servo_scheduled_pi.pt"), {}, []),
    "psv_interface": ("pretrained", {"task": "psv_interface"}, ["task.episode_hours=1000"]),
    "psv_sanding": (str(SHIPPED / "psv_sanding.pt"), {"metrics": "false"}, []),
    "psv_hierarchy": ("pretrained", {"task": "psv_hierarchy", "metrics": "false"}, []),
    "psv_hierarchy_constrained": (str(SHIPPED / "psv_hierarchy_constrained.pt"), {"metrics": "false"}, []),
    # the plant floor's agent: 5-minute steps, the analyser's grade in its input and its PI head's feedforward
    "psv_interface_plant_floor": (
        str(SHIPPED / "psv_interface_plant_floor.pt"),
        {"task": "psv_interface"},
        ["task.episode_hours=24", "task.ore=noise"],
    ),
}


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory):
    made: dict[str, Path] = {}

    def get(name: str) -> Path:
        if name not in made:
            policy, options, overrides = POLICIES[name]
            out = tmp_path_factory.mktemp("export") / name
            made[name] = export(policy, {**options, "out": str(out)}, overrides)
        return made[name]

    return get


def _leaves(x, path=""):
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _leaves(v, f"{path}.{k}" if path else k)
    elif isinstance(x, int | float) and not isinstance(x, bool):
        yield path, float(x)


def _env_and_actor(directory: Path, num_envs: int, setpoints: str | None = None, validation: bool = False, **changes):
    from psvrl.checkpoint import load_checkpoint
    from psvrl.policies import group_actor_from_checkpoint, policy_from_checkpoint
    from psvrl.tasks import get_task

    card = reference.load_card(directory)
    task = {**card["task"]["config"], **changes}
    source = card["policy"]["source"]
    path = pretrained_path(card["task"]["name"]) if source == "pretrained" else SHIPPED / source
    checkpoint = load_checkpoint(path)
    spec = get_task(card["task"]["name"])
    make_env = (spec.validation_env or spec.make_env) if validation else spec.make_env
    env = make_env(task, num_envs=num_envs, seed=11, setpoints=setpoints or task["setpoints"])
    actor = group_actor_from_checkpoint(checkpoint, card["policy"]["group"], env)
    return card, env, actor, policy_from_checkpoint(checkpoint, env)


# ------------------------------------------------------------------ onnxruntime equals torch
@pytest.mark.parametrize(
    ("name", "num_envs", "setpoints", "changes"),
    [
        ("qt_servo", 256, "random", {}),
        ("qt_servo_scheduled_pi", 256, "random", {}),
        ("psv_interface", 256, "random", {}),
        # the sanding agent was trained on constant ore, where the density hardly moves: hourly ore
        # noise (the interface agent's) makes it act
        ("psv_sanding", 256, "random", {"ore": "noise"}),
        ("psv_hierarchy", 256, None, {}),
        ("psv_hierarchy_constrained", 256, None, {}),
    ],
)
def test_onnx_actions_equal_torch_on_evaluation_observations(exported, name, num_envs, setpoints, changes):
    """onnxruntime's action equals the torch actor's deterministic action to 1e-5 on at least
    10,000 observations of deterministic rollouts of the task's validation env (batched copies,
    the training schedules and ore: the states the policy meets)."""
    from psvrl.rollouts import deterministic_rollout

    directory = exported(name)
    card, env, actor, policy = _env_and_actor(directory, num_envs, setpoints, validation=True, **changes)
    steps = math.ceil(OBSERVATIONS / num_envs)
    rollout = deterministic_rollout(env, policy, steps).reshape(-1)
    assert rollout.shape[0] >= OBSERVATIONS
    with torch.no_grad(), reference_exploration():
        expected = actor(rollout.select(*actor.in_keys).clone()).get(_action_key(actor))
    session = ort.InferenceSession(str(directory / "policy.onnx"), providers=["CPUExecutionProvider"])
    feeds = {i["name"]: rollout.get(name_key(i["value"])).numpy().astype(np.float32) for i in card["onnx"]["inputs"]}
    got = session.run(["action"], feeds)[0]
    gap = np.abs(got - expected.numpy()).max()
    assert gap <= 1e-5, f"{name}: onnxruntime differs from torch by {gap:.2e} on {rollout.shape[0]} observations"
    # the observations are not one repeated state: the test would not see a wrong weight otherwise
    assert np.unique(feeds[card["onnx"]["inputs"][0]["name"]].round(4), axis=0).shape[0] > 1000


def reference_exploration():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    return set_exploration_type(ExplorationType.DETERMINISTIC)


def _action_key(actor):
    keys = [k for k in actor.out_keys if key_name(k).endswith("action")]
    return keys[0]


# ------------------------------------------------------------------ the loop outside psvrl
def _run_loop(directory: Path, tmp_path: Path, *extra: str) -> dict:
    out = tmp_path / f"{directory.name}_loop.json"
    proc = subprocess.run(
        [sys.executable, str(directory / "run_loop.py"), "--out", str(out), *extra],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.mark.parametrize("name", ["qt_servo_scheduled_pi", "psv_interface", "psv_interface_plant_floor"])
def test_outside_loop_metrics_equal_evaluate(exported, name, tmp_path):
    """The exported controller run by onnxruntime and the numpy pipeline, in a process without
    torch or psvrl, against the plant simulator: every metric of ``psvrl.evaluate`` on the
    standard schedule (the card's, computed by the export) to 1e-4 relative."""
    directory = exported(name)
    card = reference.load_card(directory)
    result = _run_loop(directory, tmp_path)
    loop = result.pop("loop")
    assert loop["controller_imports"].startswith("numpy, onnxruntime")
    assert loop["refused_steps"] == 0 and loop["fallback_steps"] == 0
    assert loop["plant_check"]["requested_action_used"] == loop["steps"]
    assert loop["plant_check"]["max_held_gap"] < 1e-6  # the card's held value is the command in force
    expected = dict(_leaves(card["metrics"]["evaluate"]))
    got = dict(_leaves(result))
    assert set(expected) == set(got)
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, rel=1e-4, abs=1e-9), key


def test_outside_loop_of_the_dagger_policy_and_why_its_moves_differ(exported, tmp_path):
    """The shipped QT DAgger policy: its closed loop amplifies rounding while its moves ring after
    the first setpoint step (docs/export.md), so the bounds are set from what was measured here
    with margin for another CPU's rounding: MSE (3e-6 measured) to 1e-4, IAE (6e-5) to 1e-3,
    ``vc`` (3.5e-4) to 5e-3 and the return (1.7e-3, its move term) to 1e-2."""
    directory = exported("qt_servo")
    card = reference.load_card(directory)
    result = _run_loop(directory, tmp_path)
    result.pop("loop")
    expected = card["metrics"]["evaluate"]
    for loop in ("h1", "h2"):
        assert result[loop]["mse"] == pytest.approx(expected[loop]["mse"], rel=1e-4)
        assert result[loop]["iae"] == pytest.approx(expected[loop]["iae"], rel=1e-3)
        assert result[loop]["vc"] == pytest.approx(expected[loop]["vc"], rel=5e-3)
    assert result["episode_return"] == pytest.approx(expected["episode_return"], rel=1e-2)


def test_outside_loop_fallback_runs_the_task_pi(exported, tmp_path):
    """``--fallback``: the card's PI for the whole episode tracks (a bounded MSE) without the policy."""
    directory = exported("psv_interface")
    result = _run_loop(directory, tmp_path, "--fallback", "--", "task.episode_hours=200")
    assert result["loop"]["controller"] == "fallback"
    assert math.isfinite(result["interface"]["mse"]) and result["interface"]["mse"] < 1.0


# ------------------------------------------------------------------ the reference's semantics and safety
def test_card_pipeline_reproduces_the_env_and_fallback_is_the_expert(exported):
    """On a TorchRL rollout of the PSV interface task: the card's pipeline gives the actor's
    inputs, and the card's fallback (the PI) gives the env's own interface PI move, ``("expert", "action")``."""
    from psvrl.rollouts import deterministic_rollout

    directory = exported("psv_interface")
    card, env, _, policy = _env_and_actor(directory, 0, "standard")
    rollout = deterministic_rollout(env, policy, 200)
    pipeline = reference.Pipeline(card)
    worst = 0.0
    for t in range(rollout.shape[0]):
        step = rollout[t]
        values = pipeline({i["name"]: step.get(name_key(i["name"])).tolist() for i in card["inputs"]})
        for item in card["onnx"]["inputs"]:
            np.testing.assert_allclose(
                values[item["value"]], step.get(name_key(item["value"])).numpy(), rtol=1e-4, atol=1e-5
            )
        pi = reference.fallback_actions(card, values)["action"]
        worst = max(worst, float(np.abs(pi - step["expert", "action"].numpy()).max()))
    assert worst < 1e-5


class _Session:
    """A stand-in for onnxruntime's session that returns a fixed action (the safety tests)."""

    def __init__(self, action):
        self.action = np.asarray([action], dtype=np.float32)

    def run(self, names, feeds):
        return [self.action]


def _measurements(card: dict) -> dict:
    values = {"measurement.h": [12.4, 12.7, 1.8, 1.4], "setpoint.h": [13.0, 12.0], "plant.v": [5.9, 0.2]}
    return {i["name"]: values[i["name"]] for i in card["inputs"]}


def test_reference_clamps_moves_and_actuators(exported):
    """Whatever the policy outputs, a command moves at most the card's move limit and stays in
    the actuator's range: +100 V asked from 5.9 V gives 6.0 V (the pump's top), -100 from 0.2 gives 0."""
    directory = exported("qt_servo")
    controller = reference.Controller(directory, session=_Session([100.0, -100.0]))
    commands = controller.act(_measurements(controller.card))
    assert commands["plant.v"] == pytest.approx([6.0, 0.0])
    controller = reference.Controller(directory, session=_Session([100.0, 100.0]))
    commands = controller.act({**_measurements(controller.card), "plant.v": [3.0, 3.0]})
    assert commands["plant.v"] == pytest.approx([3.5, 3.5])  # the 0.5 V move limit of eqs 3.14-3.15


def test_reference_refuses_non_finite_and_missing_inputs(exported):
    directory = exported("qt_servo")
    controller = reference.Controller(directory, session=_Session([0.0, 0.0]))
    good = _measurements(controller.card)
    with pytest.raises(reference.UnsafeInput, match="measurement.h.*not finite"):
        controller.act({**good, "measurement.h": [12.0, float("nan"), 1.0, 1.0]})
    with pytest.raises(reference.UnsafeInput, match="'setpoint.h' is missing"):
        controller.act({k: v for k, v in good.items() if k != "setpoint.h"})
    with pytest.raises(reference.UnsafeInput, match="has 1 value"):
        controller.act({**good, "plant.v": [3.0]})


def test_reference_falls_back_to_the_pi_on_a_non_finite_policy_output(exported):
    directory = exported("qt_servo")
    controller = reference.Controller(directory, session=_Session([float("nan"), 0.0]))
    card = controller.card
    commands = controller.act({**_measurements(card), "plant.v": [3.0, 3.0]})
    assert controller.source == "fallback"
    # the first step of an episode: e_prev = e, so the PI's move is its integral term ki e
    fb = card["fallback"]
    e = np.array([13.0 - 12.4, 12.0 - 12.7])
    move = np.zeros(2)
    for loop, actuator in enumerate(fb["actuator_of_loop"]):
        move[actuator] += fb["ki"][loop] * e[loop]
    assert commands["plant.v"] == pytest.approx((3.0 + np.clip(move, -0.5, 0.5)).tolist())


def test_card_describes_inputs_outputs_and_provenance(exported):
    card = reference.load_card(exported("psv_interface"))
    assert card["task"]["name"] == "psv_interface" and card["rate"]["period_s"] == 3600.0
    assert {i["name"] for i in card["inputs"]} == {"measurement.interface", "setpoint.interface", "plant.F_m"}
    assert all(i["unit"] and i["size"] >= 1 for i in card["inputs"])
    (output,) = card["outputs"]
    assert (
        output["name"] == "command.F_m" and output["low"][0] < output["high"][0] and output["max_move_per_step"][0] > 0
    )
    assert card["fallback"]["kind"] == "velocity_pi" and card["metrics"]["validation"]
    assert {op["op"] for op in card["pipeline"]} >= {"step_change", "weighted_pi_errors", "concat", "normalize"}
    assert card["psvrl_version"] and card["plant"]


# ------------------------------------------------------------------ the command line refuses bad input
def _refused(capsys, *args: str) -> str:
    from psvrl.export import main

    with pytest.raises(SystemExit) as exit_info:
        main(list(args))
    assert exit_info.value.code == 2
    return capsys.readouterr().err


def test_export_refuses_an_existing_export_and_unknown_options(exported, tmp_path, capsys):
    directory = exported("qt_servo")
    before = (directory / "card.json").read_bytes()
    assert "not an empty directory" in _refused(capsys, "pretrained", f"out={directory}")
    assert (directory / "card.json").read_bytes() == before  # nothing overwritten
    err = _refused(capsys, "pretrained", f"out={tmp_path / 'x'}", "group=psv_sanding")
    assert "group='psv_sanding'" in err and "['agent']" in err
    assert "unknown option 'colour'" in _refused(capsys, "pretrained", f"out={tmp_path / 'y'}", "colour=red")
    assert "out=DIR is required" in _refused(capsys, "pretrained")
    assert "the path of a checkpoint file" in _refused(capsys, str(tmp_path / "missing.pt"), f"out={tmp_path / 'z'}")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_export_of_a_task_beyond_the_thesis(tiny_cstr_run, tmp_path):
    """Any task's checkpoint exports: the CSTR example's (its coolant move map from the env's
    ``command_map``); the export's own replay checks its card against the TorchRL env."""
    options = {"out": str(tmp_path / "cstr"), "metrics": "false", "heldout": "2"}
    out = export(str(tiny_cstr_run / "best.pt"), options, [])
    card = reference.load_card(out)
    # the held-out metrics it ships with: the run's own (eval.json) and, asked for, measured anew
    run = json.loads((tiny_cstr_run / "eval.json").read_text())
    assert card["metrics"]["heldout_random_16"] == run["heldout_random_16"]
    assert card["metrics"]["heldout_random_2"]["mse"] >= 0
    (action,) = card["action"]
    assert action["command"] == "plant.u" and action["action_high"] == [1.0] and action["unit"] == "T_c K"
    inputs = {i["name"]: i["unit"] for i in card["inputs"]}
    assert (
        inputs["plant.x"] == "C_A mol/L, T K" and inputs["setpoint.y"] == "C_A mol/L" and inputs["plant.u"] == "T_c K"
    )


def test_a_failed_export_leaves_no_folder_behind(exported, tmp_path, monkeypatch):
    """An export that fails after its checks (here its replay check) removes the folders it made
    for ``out=`` and leaves nothing else: the file system as it was."""
    import psvrl.export as export_module

    def failing(*args, **kwargs):
        raise export_module.ExportError("the replay differs (made to fail here)")

    monkeypatch.setattr(export_module, "_self_check", failing)
    before = sorted(tmp_path.iterdir())
    with pytest.raises(export_module.ExportError, match="made to fail"):
        export("pretrained", {"out": str(tmp_path / "new" / "deeper" / "qt"), "metrics": "false"}, [])
    assert sorted(tmp_path.iterdir()) == before


def test_the_plant_floor_agent_exports_its_rate_and_the_grade_feedforward(exported):
    """The 5-minute agent's card: a 300 s step, the analyser's reading among its inputs and the
    feedforward folded into the PI errors as the env's expert folds it (the export's own 48-step
    check holds the numpy pipeline to the env's inputs)."""
    card = reference.load_card(exported("psv_interface_plant_floor"))
    assert card["rate"]["period_s"] == pytest.approx(300.0)
    (op,) = [op for op in card["pipeline"] if op["op"] == "weighted_pi_errors"]
    assert op["feedforward"] == "measurement.ore_grade" and op["feedforward_gain"] < 0
    assert "measurement.ore_grade" in [entry["name"] for entry in card["inputs"]]
