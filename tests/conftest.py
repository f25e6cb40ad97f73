"""Shared fixtures of the psvrl test suite.

Every fixture is seeded and small: the machine that runs the suite may have two cores.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

import pytest
import torch
from hypothesis import settings
from hypothesis.configuration import set_hypothesis_home_dir

from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams
from psvrl.tasks.qt_servo_schema import QTTaskConfig

DATA_DIR = Path(__file__).resolve().parent / "data"

# The suite's in-process work is many small tensor operations: torch's default intra-op
# threads oversubscribe a 2-core machine (a million-step PSV property test took 45 s against
# 1.3 s with one thread). Subprocesses set their own (num_threads=1 in the train config).
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Every test starts on one thread, whatever an earlier one (or an entry point's ``main``) set."""
    torch.set_num_threads(1)
    yield


# Hypothesis keeps an example database and a constants cache under ./.hypothesis; no test may
# write into the working tree, so both go to a temporary folder removed at exit. Examples are
# derandomized: a property test draws the same cases on every run (seeds are fixed).
_HYPOTHESIS_HOME = tempfile.mkdtemp(prefix="psvrl-hypothesis-")
atexit.register(shutil.rmtree, _HYPOTHESIS_HOME, ignore_errors=True)
set_hypothesis_home_dir(_HYPOTHESIS_HOME)
settings.register_profile("psvrl", database=None, derandomize=True, deadline=None)
settings.load_profile("psvrl")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under pytest-xdist (``make test`` runs ``-n auto --dist loadgroup``), the tests that start a
    local Ray run one after the other on one worker: two Ray clusters at once on a small machine
    starve each other past the tests' time limits."""
    for item in items:
        if "ray" in item.nodeid.lower().replace("array", ""):
            item.add_marker(pytest.mark.xdist_group("ray"))


@pytest.fixture
def data_dir() -> Path:
    """Folder of the small stored reference data (read-only at test time)."""
    return DATA_DIR


@pytest.fixture
def thesis_params() -> QuadrupleTankParams:
    """Table 3.1: gamma1 = gamma2 = 0.35, non-minimum-phase."""
    return QuadrupleTankParams()


@pytest.fixture
def thesis_params_f64(thesis_params: QuadrupleTankParams):
    """Table 3.1 as a float64 parameter TensorDict with batch shape ()."""
    return thesis_params.to_tensordict(dtype=torch.float64)


@pytest.fixture
def small_task() -> QTTaskConfig:
    """The default task with 20-step episodes, so truncation comes quickly."""
    return QTTaskConfig(episode_steps=20)


@pytest.fixture
def action_generator() -> torch.Generator:
    """A fixed-seed generator for hand-made action sequences (never the global RNG)."""
    return torch.Generator().manual_seed(1234)


# A tiny training run that also records validation episodes (every 2nd of 6 validations,
# the last 2 kept, PI beside the policy) and logs its curves to Rerun. Shared by the
# recording and report tests: one ~10 s run for the session.
TINY_RECORDED_RUN = [
    "collector.total_frames=512",
    "collector.envs_per_worker=4",
    "collector.frames_per_batch=128",
    "task.episode_steps=64",
    "eval_every=1",
    "progress=false",
    "num_threads=1",
    "recording.every=2",
    "recording.keep=2",
    "recording.compare=pi",
    "logger=rerun",
    # a PI clone as the starting actor, so that validation 1 (before any A2C update) exists
    "model=tanh",
    "algo.bc_expert=pi",
    "algo.bc_envs=4",
    "algo.bc_epochs=2",
]


def _train_run(overrides: list[str], run_dir: Path) -> Path:
    """``python -m psvrl.train OVERRIDES`` into ``run_dir`` (a subprocess, as a user runs it)."""
    import os
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "psvrl.train", *overrides, f"hydra.run.dir={run_dir}"],
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir


@pytest.fixture(scope="session")
def tiny_recorded_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Run directory of ``python -m psvrl.train`` with :data:`TINY_RECORDED_RUN`."""
    return _train_run(TINY_RECORDED_RUN, tmp_path_factory.mktemp("recorded_run"))


# An in-process CSTR Experiment of 128-frame batches (the frames are the caller's): no validation,
# no checkpoints, no progress bar
CSTR_EXPERIMENT = [
    "task=cstr_servo",
    "collector.envs_per_worker=4",
    "collector.frames_per_batch=128",
    "task.episode_steps=32",
    "eval_every=0",
    "checkpoint.every=0",
    "progress=false",
]


# A tiny CSTR training run (32-step episodes): a run directory of a task other than the
# quadruple tank, for the commands that read a run's task from its checkpoint (report, compare).
TINY_CSTR_RUN = [
    "task=cstr_servo",
    "collector.total_frames=256",
    "collector.envs_per_worker=2",
    "collector.frames_per_batch=64",
    "task.episode_steps=32",
    "eval_every=2",
    "progress=false",
    "num_threads=1",
]


@pytest.fixture(scope="session")
def tiny_cstr_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Run directory of ``python -m psvrl.train`` with :data:`TINY_CSTR_RUN`."""
    return _train_run(TINY_CSTR_RUN, tmp_path_factory.mktemp("cstr_run"))
