"""DAgger toward the MPC: labels on the learner's states, cached; the result loads as a policy."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from psvrl.config import MPCConfig

pytest.importorskip("casadi", reason="the optional extra `mpc` (pip install -e '.[mpc]'; make test installs it)")

from psvrl.dagger import dagger
from psvrl.envs.qt_factory import make_qt_env
from psvrl.experiment import evaluate_policy
from psvrl.policies import make_policy
from psvrl.tasks.qt_servo_schema import QTTaskConfig


def test_dagger_labels_are_cached_and_the_policy_loads(tmp_path: Path) -> None:
    task = dataclasses.asdict(QTTaskConfig(episode_steps=20))
    first = dagger(tmp_path, task=task, iterations=2, envs=1, epochs=3, log=lambda _: None)
    rows = first["iterations"]
    assert [r["labels"] for r in rows] == [20, 20] and not any(r["cached"] for r in rows)
    assert all(r["mpc_failed_solves"] == 0 for r in rows)
    labels = sorted(p.name for p in tmp_path.glob("labels_*.pt"))
    assert labels == ["labels_0.pt", "labels_1.pt"]
    # a rerun with the same settings solves nothing and fits the same actor
    again = dagger(tmp_path, task=task, iterations=2, envs=1, epochs=3, log=lambda _: None)
    assert all(r["cached"] and r["label_s"] == 0.0 for r in again["iterations"])
    assert [r["validation_mse"] for r in again["iterations"]] == [r["validation_mse"] for r in rows]
    # the cache is keyed on the MPC's resolved options: the defaults named explicitly are the
    # same settings, a changed option (or a changed default) is not
    named = dagger(tmp_path, task=task, iterations=2, envs=1, epochs=3, mpc={"tank_weights": list(MPCConfig().tank_weights)},
                   log=lambda _: None)  # fmt: skip
    assert all(r["cached"] for r in named["iterations"])
    assert json.loads((tmp_path / "dagger.json").read_text())["settings"]["mpc"] == dataclasses.asdict(MPCConfig())
    moved = dagger(tmp_path, task=task, iterations=1, envs=1, epochs=3, mpc={"move_weight": 0.02}, log=lambda _: None)
    assert not moved["iterations"][0]["cached"]
    # other settings do not reuse the labels
    other = dagger(tmp_path, task=task, iterations=1, envs=1, epochs=4, log=lambda _: None)
    assert not other["iterations"][0]["cached"]
    assert json.loads((tmp_path / "dagger.json").read_text())["settings"]["epochs"] == 4
    # best.pt is a policy like a training run's
    env = make_qt_env(task, num_envs=0, seed=1, setpoints="standard")
    env, actor, _ = make_policy(str(tmp_path / "best.pt"), task, env)
    metrics, rollout = evaluate_policy(env, actor)
    assert rollout.shape == (20,) and torch.isfinite(torch.tensor(metrics["h1"]["mse"]))


def test_dagger_refuses_bad_settings(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="iterations=0"):
        dagger(tmp_path, iterations=0)
    with pytest.raises(ValueError, match=r"task 'cstr_servo' has none \(its baselines: \['pi'\]\)"):
        dagger(tmp_path, task={"name": "cstr_servo"})


def test_dagger_command_refuses_a_bad_mpc_option_before_solving(tmp_path: Path, capsys) -> None:
    from psvrl.dagger import main

    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["--out", str(out), "--mpc", "tank_weights=[0,1]"])
    assert exc.value.code == 2
    assert "tank_weights" in capsys.readouterr().err
    assert not out.exists()  # nothing written


def test_dagger_command_refuses_an_unknown_task_field(tmp_path: Path, capsys) -> None:
    from psvrl.dagger import main

    with pytest.raises(SystemExit) as exc:
        main(["--out", str(tmp_path / "run"), "--set", "param_spreed=0.1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "param_spreed" in err and "param_spread" in err  # the bad name and what is allowed


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--model", "hed=1"], "--model: unknown model field(s) ['hed']"),
        (["--model", "head=bogus"], "model.head='bogus'"),
        (["--set", "nope=1"], "--set: unknown task field(s) ['nope']"),
    ],
)
def test_dagger_command_refuses_bad_model_and_task_fields(tmp_path: Path, capsys, argv: list, message: str) -> None:
    from psvrl.dagger import main

    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["--out", str(out), *argv])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()  # refused before anything is written or solved
