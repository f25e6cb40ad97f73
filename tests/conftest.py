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

from psvrl.config import QTTaskConfig
from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams

DATA_DIR = Path(__file__).resolve().parent / "data"

# Hypothesis keeps an example database and a constants cache under ./.hypothesis; no test may
# write into the working tree, so both go to a temporary folder removed at exit. Examples are
# derandomized: a property test draws the same cases on every run (seeds are fixed).
_HYPOTHESIS_HOME = tempfile.mkdtemp(prefix="psvrl-hypothesis-")
atexit.register(shutil.rmtree, _HYPOTHESIS_HOME, ignore_errors=True)
set_hypothesis_home_dir(_HYPOTHESIS_HOME)
settings.register_profile("psvrl", database=None, derandomize=True, deadline=None)
settings.load_profile("psvrl")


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
