"""A task from outside the repository: ``examples/external_task`` (a declared servo task,
``two_tanks``) installed as a user installs it.

The package is built and installed with pip into a folder of this test (``--target``, no
dependencies, no network) and put on the subprocesses' ``PYTHONPATH`` only, so the suite's own
interpreter never sees the extra task. psvrl finds the task through the entry point of group
``psvrl.tasks``; a declared task needs no YAML (its schema is its Hydra node), a package with
YAML of its own gets it through Hydra's search path (``hydra_plugins/psvrl_tasks``).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# the export extra (onnx, onnxruntime): `make test` installs it; without it the export step is left out
HAS_EXPORT = all(importlib.util.find_spec(m) is not None for m in ("onnx", "onnxruntime", "onnxscript"))
EXAMPLE = REPO / "examples" / "external_task"


def _run(args: list[str], pythonpath: Path, cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(pythonpath), "PYTHONWARNINGS": "ignore"}
    return subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    target = tmp_path_factory.mktemp("site")
    build = tmp_path_factory.mktemp("src") / "external_task"
    import shutil

    shutil.copytree(EXAMPLE, build)  # pip builds in the source folder: never in the repository
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index",
         "--target", str(target), str(build)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (target / "psvrl_example_tanks" / "two_tanks.py").is_file()
    return target


def test_an_installed_task_package_runs_through_every_entry_point(installed: Path, tmp_path: Path) -> None:
    """A declared two-input, two-output task (psvrl.tasks.servo) from a package of its own: train,
    evaluate, compare, record, report, tune, export and a gymnasium id, with no YAML and no edit
    of psvrl."""
    run = tmp_path / "run"
    train = _run(
        ["-m", "psvrl.train", "task=two_tanks", "collector.total_frames=512", "collector.envs_per_worker=4",
         "collector.frames_per_batch=128", "task.episode_steps=60", "eval_every=2", "progress=false",
         "num_threads=1", "task.reward_lambda=0.2", f"hydra.run.dir={run}"],
        installed, tmp_path,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    config = (run / "config.yaml").read_text()
    assert "name: two_tanks" in config and "reward_lambda: 0.2" in config  # its schema's node, overridden
    result = json.loads((run / "eval.json").read_text())
    assert {"h1", "h2", "q1_var", "episode_return"} <= set(result) and result["frames"] == 512
    best = run / "best.pt"
    # one interpreter as a user's script: the registry, the gym id, then each command's main
    script = f"""
import sys, gymnasium, psvrl.gym
from psvrl.tasks import TASKS
assert "two_tanks" in TASKS and "qt_servo" in TASKS
env = gymnasium.make("psvrl/two_tanks-v0", task={{"episode_steps": 5}})
obs, _ = env.reset(seed=0)
assert obs.shape == (10,) and env.action_space.shape == (2,)
from psvrl import compare, evaluate, record, report
def call(module, *argv):
    sys.argv = [module.__name__, *argv]
    try:
        module.main()
    except SystemExit as exc:
        assert not exc.code, (module.__name__, exc.code)
call(evaluate, "task=two_tanks", "policy={best}", "out={tmp_path / "e.json"}")
call(compare, "--policies", "pi", "{best}", "--heldout", "2", "--json", "{tmp_path / "compare.json"}")
call(record, "task=two_tanks", "policy={best}", "compare=pi", "task.episode_steps=60", "out={tmp_path / "tt.rrd"}")
call(report, "{run}", "{tmp_path / "tt.rrd"}", "out={tmp_path / "report"}")
from psvrl.controllers import tune
assert tune.main(["--task", "two_tanks", "--schedules", "1", "--json", "{tmp_path / "tune.json"}"]) == 0
if {HAS_EXPORT}:
    from psvrl import export
    call(export, "{best}", "out={tmp_path / "export"}")
"""
    check = _run(["-c", script], installed, tmp_path)
    assert check.returncode == 0, check.stderr[-3000:]
    assert json.loads((tmp_path / "e.json").read_text())["h2"]["mse"] > 0
    compared = json.loads((tmp_path / "compare.json").read_text())
    assert {"pi", str(best)} <= set(compared) and compared["pi"]["heldout"]["h2"]["mse"] > 0
    assert (tmp_path / "tt.rrd").stat().st_size > 10_000
    assert {"servo_run.png", "servo_tt.png", "metrics.md"} <= {p.name for p in (tmp_path / "report").iterdir()}
    tuned = json.loads((tmp_path / "tune.json").read_text())
    assert tuned["best"]["score"] <= tuned["declared"]["score"] and len(tuned["best"]["gains"]) == 2
    if not HAS_EXPORT:
        return
    # the exported controller's loop outside psvrl (numpy and onnxruntime) equals evaluate
    loop = _run([str(tmp_path / "export" / "run_loop.py"), "--out", str(tmp_path / "loop.json")], installed, tmp_path)
    assert loop.returncode == 0, loop.stderr[-3000:]
    card = json.loads((tmp_path / "export" / "card.json").read_text())["metrics"]["evaluate"]
    got = json.loads((tmp_path / "loop.json").read_text())
    for name in ("h1", "h2"):
        assert got[name]["mse"] == pytest.approx(card[name]["mse"], rel=1e-4)


def test_a_broken_task_package_is_named_not_reported_as_a_bug(installed: Path, tmp_path: Path) -> None:
    """A task module that fails to import: every command says which package, and exits 1."""
    broken = tmp_path / "site"
    broken.mkdir()
    (broken / "broken_task.py").write_text("raise ImportError('needs a library that is not installed')\n")
    dist = broken / "broken_task-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-task\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[psvrl.tasks]\nbroken = broken_task\n")
    proc = _run(["-m", "psvrl.train", "task=qt_servo", f"hydra.run.dir={tmp_path / 'run'}"], broken, tmp_path)
    assert proc.returncode == 1
    assert "'broken-task'" in proc.stderr and "needs a library that is not installed" in proc.stderr
    assert "bug in psvrl" not in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "run").exists()


def test_the_guide_shows_the_examples_declaration_as_it_is() -> None:
    """docs/adding_a_plant.md quotes the example's declaration: the quote is the file's."""
    source = (EXAMPLE / "psvrl_example_tanks" / "two_tanks.py").read_text(encoding="utf-8")
    declaration = source[source.index("TWO_TANKS = register_servo_task(") :].rstrip("\n")
    guide = (REPO / "docs" / "adding_a_plant.md").read_text(encoding="utf-8")
    assert f"```python\n{declaration}\n```" in guide
    for line in ('two_tanks = "psvrl_example_tanks.two_tanks"', "python -m psvrl.train task=two_tanks"):
        assert line in guide and (line in (EXAMPLE / "pyproject.toml").read_text() or "train" in line)
