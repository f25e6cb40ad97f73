"""A task from outside the repository: ``examples/external_task`` installed as a user installs it.

The package is built and installed with pip into a folder of this test (``--target``, no
dependencies, no network) and put on the subprocesses' ``PYTHONPATH`` only, so the suite's own
interpreter never sees the extra task. psvrl finds the task through the entry point of group
``psvrl.tasks`` and its YAML through Hydra's search path (``hydra_plugins/psvrl_tasks``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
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
    assert (target / "psvrl_example_tank" / "conf" / "task" / "tank_level.yaml").is_file()
    return target


def test_an_installed_task_package_trains_evaluates_and_has_a_gym_id(installed: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    train = _run(
        ["-m", "psvrl.train", "task=tank_level", "collector.total_frames=512", "collector.envs_per_worker=4",
         "collector.frames_per_batch=128", "task.episode_steps=60", "eval_every=2", "progress=false",
         "num_threads=1", "task.dq_max=0.03", f"hydra.run.dir={run}"],
        installed, tmp_path,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    config = (run / "config.yaml").read_text()
    assert "name: tank_level" in config and "dq_max: 0.03" in config  # its YAML, typed by its schema, overridden
    result = json.loads((run / "eval.json").read_text())
    assert {"mse", "iae", "episode_return"} <= set(result) and result["frames"] == 512
    # the same interpreter state as a user's script: the registry, the gym id, evaluate of the checkpoint
    check = _run(
        ["-c", (
            "import gymnasium, psvrl.gym, sys\n"
            "from psvrl.tasks import TASKS\n"
            "from psvrl.evaluate import main\n"
            "assert 'tank_level' in TASKS and 'qt_servo' in TASKS\n"
            "env = gymnasium.make('psvrl/tank_level-v0', task={'episode_steps': 5})\n"
            "obs, _ = env.reset(seed=0)\n"
            "assert obs.shape == (5,) and env.action_space.shape == (1,)\n"
            f"sys.argv = ['evaluate', 'task=tank_level', 'policy={run / 'best.pt'}', 'out={tmp_path / 'e.json'}']\n"
            "main()\n"
        )],
        installed, tmp_path,
    )  # fmt: skip
    assert check.returncode == 0, check.stderr[-3000:]
    assert json.loads((tmp_path / "e.json").read_text())["mse"] > 0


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
