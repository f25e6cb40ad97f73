"""The experiment computes what it did before agent groups and loss terms, number for number.

``tests/data/experiment_reference.json`` holds a tiny run (3 batches of 128 frames, a BC warm
start from the PI) made by the code before agent groups (its ``about`` says which): its
metrics.csv rows, bc.json and eval.json. The same overrides must give the same numbers, to
within :data:`RTOL`: the file was written on one machine, and float32 results differ in their
last bits between CPUs. Three A2C updates and the rollouts between them carry that round-off
into every later number; another x86-64 CPU (AMD EPYC) ended up to 3.8e-6 (relative) from
the stored figures (the worst: the first update's policy loss). ``RTOL`` = 1e-3 is 260 times
that, room for CPUs whose kernels round further apart, while another update rule, loss term, seed or batch order moves the returns and losses
by percent. Counters (episodes, frames, batches, staleness) and the text fields are equal.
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
RTOL = 1e-3  # float32 round-off between CPUs, carried through three updates (module docstring)


def _is_float_text(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return not text.lstrip("-").isdigit()  # an integer counter stays text, compared exactly


def _close(got, want, where: str = "") -> None:
    """``got`` equals ``want`` (nested dicts, lists, numbers or the CSV's strings), floats to RTOL."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and sorted(got) == sorted(want), f"{where}: keys {sorted(got)} != {sorted(want)}"
        for key in want:
            _close(got[key], want[key], f"{where}.{key}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), f"{where}: {got!r} != {want!r}"
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            _close(g, w, f"{where}[{i}]")
    elif isinstance(want, str) and _is_float_text(want):
        _close(float(got), float(want), where)  # a float of metrics.csv, as text
    elif isinstance(want, float) and not isinstance(got, bool):
        assert got == pytest.approx(want, rel=RTOL), f"{where}: {got!r} != {want!r} (rel {RTOL})"
    else:
        assert got == want, f"{where}: {got!r} != {want!r}"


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
    _close([{k: r[k] for k in before} for r in rows], reference["metrics"], "metrics.csv")
    assert all(r["loss_bc"] == "" for r in rows)  # no bc term in this run
    _close(
        json.loads((tmp_path / "bc.json").read_text()), reference["bc"], "bc.json"
    )  # the warm start by loss_bc's mse
    result = json.loads((tmp_path / "eval.json").read_text())
    # written since the reference was stored: the task's costs (qt_servo's overflow)
    for level in (result, result["heldout_random_16"]):
        assert level.pop("costs")["overflow"]["total"] >= 0.0
    _close(
        {k: v for k, v in result.items() if k not in ("train_wall_s", "peak_rss_mb")}, reference["eval"], "eval.json"
    )


def _experiment(overrides: list[str], run_dir: Path):
    from hydra import compose, initialize_config_dir

    from psvrl.config import register_configs
    from psvrl.experiment import Experiment

    register_configs()
    with initialize_config_dir(config_dir=str(REPO / "psvrl" / "conf"), version_base="1.3"):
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
