"""The experiment computes what it did before agent groups and loss terms, number for number.

``tests/data/experiment_reference.json`` holds a tiny run (3 batches of 128 frames, a BC warm
start from the PI) made by the code before agent groups (its ``about`` says which): its
metrics.csv rows, bc.json and eval.json. The same overrides must give the same numbers.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TIMING = ("wall_s", "frames_per_s")


def _train(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "psvrl.train", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )


@pytest.fixture
def reference(data_dir: Path) -> dict:
    return json.loads((data_dir / "experiment_reference.json").read_text())


def test_same_numbers_as_before_agent_groups(reference: dict, tmp_path: Path) -> None:
    proc = _train(*reference["overrides"], f"hydra.run.dir={tmp_path}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    with (tmp_path / "metrics.csv").open(newline="") as handle:
        reader = csv.DictReader(handle)
        header = reader.fieldnames
        rows = [{k: v for k, v in row.items() if k not in TIMING} for row in reader]
    before = list(reference["metrics"][0])
    # the old columns first, in their order; the new ones after them
    assert [k for k in header if k not in TIMING][: len(before)] == before
    assert header[-2:] == ["loss_bc", "bc_weight"]
    assert [{k: r[k] for k in before} for r in rows] == reference["metrics"]
    assert all(r["loss_bc"] == "" for r in rows)  # no bc term in this run
    assert json.loads((tmp_path / "bc.json").read_text()) == reference["bc"]  # the warm start by loss_bc's mse
    result = json.loads((tmp_path / "eval.json").read_text())
    assert {k: v for k, v in result.items() if k not in ("train_wall_s", "peak_rss_mb")} == reference["eval"]


def _experiment(overrides: list[str], run_dir: Path):
    from hydra import compose, initialize_config_dir

    from psvrl.config import register_configs
    from psvrl.experiment import Experiment

    register_configs()
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    return Experiment(cfg, run_dir, callbacks=[])


def test_bc_term_without_an_expert_is_refused_before_any_work(reference: dict, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"algo.terms=\[bc\].*\('expert', 'action'\).*algo.bc.expert_key"):
        _experiment([*reference["overrides"], "algo.terms=[bc]"], tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_unknown_term_and_group_are_clear_errors(reference: dict, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="loss term 'nope' is not registered"):
        _experiment([*reference["overrides"], "algo.terms=[nope]"], tmp_path / "a")
    with pytest.raises(ValueError, match=r"'nope'.*\['agent'\]"):
        _experiment([*reference["overrides"], "algo.train_groups=[nope]"], tmp_path / "b")
