"""The cohort sweep end to end: a tiny ``--multirun sweep=cohort`` with failing jobs, then its tables."""

from __future__ import annotations

import csv
import os
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from psvrl.cohort import build_tables, read_jobs
from psvrl.config import register_configs
from psvrl.tasks.qt_servo import THESIS_TABLE_3_2

REPO = Path(__file__).resolve().parents[1]
# one xdist worker for the module: its sweep fixture (about a minute) runs once, not once per worker
pytestmark = pytest.mark.xdist_group("cohort")
# 2 env copies shared by the workers (batch held fixed), 16 steps a batch, 32-step episodes.
# num_workers=3 cannot share 2 copies: those two jobs fail, the four others must not.
SWEEP = [
    "sweep=cohort",
    "cohort.envs=2",
    "cohort.steps=16",
    "collector.total_frames=256",
    "task.episode_steps=32",
    "eval_every=2",
    "collector.num_workers=1,2,3",
    "seed=0,1",
]


def _run(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout, env=env
    )


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("multirun") / "sweep"
    proc = _run("psvrl.train", "--multirun", *SWEEP, f"hydra.sweep.dir={root}")
    # Hydra's basic sweeper runs every job, then re-raises the first failure
    assert proc.returncode != 0, proc.stderr[-2000:]
    return root


@pytest.mark.parametrize(
    ("batch", "workers", "envs", "frames"),
    [("total", 4, 4, 3200), ("per_worker", 4, 1, 800), ("per_worker", 16, 1, 3200)],
)
def test_preset_sizes_the_batch_by_treatment(batch: str, workers: int, envs: int, frames: int) -> None:
    register_configs()
    with initialize_config_dir(config_dir=str(REPO / "psvrl" / "conf"), version_base="1.3"):
        cfg = compose(
            config_name="config",
            overrides=["sweep=cohort", f"cohort.batch={batch}", f"collector.num_workers={workers}"],
        )
    assert cfg.collector.kind == "multi_sync" and cfg.collector.envs_per_worker == envs
    assert cfg.collector.frames_per_batch == frames
    assert cfg.collector.total_frames % frames == 0


@pytest.mark.parametrize(
    ("kind", "batch", "workers", "every"),
    [("multi_sync", "total", 8, 10), ("multi_async", "total", 8, 80), ("multi_async", "total", 1, 10),
     ("multi_sync", "per_worker", 1, 160), ("multi_sync", "per_worker", 16, 10), ("multi_async", "per_worker", 4, 160)],
)  # fmt: skip
def test_preset_validates_after_the_same_frames_whatever_the_collector(
    kind: str, batch: str, workers: int, every: int
) -> None:
    # an update learns from a sync batch or one worker's share of it (async): the cadence in
    # updates differs, the frames between validations do not
    register_configs()
    overrides = ["sweep=cohort", f"collector.kind={kind}", f"cohort.batch={batch}", f"collector.num_workers={workers}"]
    with initialize_config_dir(config_dir=str(REPO / "psvrl" / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    assert cfg.eval_every == every and cfg.checkpoint.every == every
    update = cfg.collector.frames_per_batch // (workers if kind == "multi_async" else 1)
    assert every * update == cfg.cohort.every_frames == 32_000
    assert cfg.collector.total_frames % cfg.collector.frames_per_batch == 0


def test_a_failing_job_does_not_stop_the_sweep(sweep: Path) -> None:
    jobs = read_jobs(sweep)
    assert len(jobs) == 6
    finished = [j for j in jobs if j.eval is not None]
    failed = [j for j in jobs if j.eval is None]
    assert sorted((j.workers, j.seed) for j in finished) == [(1, 0), (1, 1), (2, 0), (2, 1)]
    assert sorted((j.workers, j.seed) for j in failed) == [(3, 0), (3, 1)]
    for job in failed:
        assert "must divide" in job.error and (job.path / "error.txt").is_file()


def test_cohort_command_builds_the_tables(sweep: Path, tmp_path: Path) -> None:
    out = tmp_path / "cohort.md"
    proc = _run("psvrl.cohort", str(sweep), f"out={out}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = out.read_text()
    assert text.strip() == proc.stdout.strip()
    assert "Table 3.2" in text and "Table 3.3" in text and "Table 3.4" in text
    assert "Failed jobs (2 of 6)" in text and "must divide" in text
    # the 1-worker row: median of the jobs' highest training returns, beside the thesis's
    maxima = []
    for job in read_jobs(sweep):
        if job.workers == 1 and job.eval is not None:
            with (job.path / "metrics.csv").open(newline="") as handle:
                maxima.append(max(float(r["return"]) for r in csv.DictReader(handle)))
    row = next(line for line in text.splitlines() if line.startswith("| 1 | 2 |"))
    assert f"{statistics.median(maxima):.1f} [{min(maxima):.1f}, {max(maxima):.1f}]" in row
    assert f"{THESIS_TABLE_3_2[1][0]:.1f}" in row
    # the summary: one row per cohort, 256 frames / 32-frame batches = 8 updates
    summary = text.split("### Summary")[1].split("###")[0]
    assert sum(line.startswith("| A2C (sync) | total |") for line in summary.splitlines()) == 2  # 1 and 2 workers
    assert "| A2C (sync) | total | 1 | 2 | 8 [8, 8] |" in summary
    # the collection table: sync jobs have no stale frames; 256 frames / 32-frame batches = 8 updates
    assert "**Collection" in text
    collection = text.split("**Collection")[1].splitlines()
    row = next(line for line in collection if line.startswith("| 1 |"))
    assert "| 8 [8, 8] | 0.00 [0.00, 0.00] | 0.000 [0.000, 0.000] | – |" in row


def test_unfinished_job_is_reported_and_the_rest_kept(sweep: Path, tmp_path: Path) -> None:
    copy = tmp_path / "sweep"
    shutil.copytree(sweep, copy)
    victim = next(j for j in read_jobs(copy) if j.workers == 2 and j.seed == 1)
    (victim.path / "eval.json").unlink()  # as a job killed before its final evaluation leaves it
    text = build_tables(read_jobs(copy))
    assert "Failed jobs (3 of 6)" in text and "did not finish" in text
    assert any(line.startswith("| 2 | 1 |") for line in text.splitlines())  # one seed left of 2 workers
    assert any(line.startswith("| 1 | 2 |") for line in text.splitlines())


def test_the_tables_are_those_of_the_jobs_task(tmp_path: Path) -> None:
    """A CSTR sweep gets the CSTR's summary column and no thesis tables; jobs of two tasks are refused."""
    from psvrl.cohort import Job

    def job(task: str, seed: int, evaluation: dict) -> Job:
        return Job(path=tmp_path / f"{task}_{seed}", kind="single", batch="total", workers=1, seed=seed, task=task,
                   returns=[-5.0, -3.0, -2.0, -2.1], eval={"frames": 256, "train_wall_s": 1.0, **evaluation})  # fmt: skip

    cstr = [job("cstr_servo", seed, {"mse": 1e-4 * (seed + 1), "iae": 0.5, "tc_var": 0.1}) for seed in (0, 1)]
    text = build_tables(cstr)
    assert "| study | batch | workers | jobs | updates | C_A MSE [mol²/L²] | highest reward | versions behind |" in text
    assert "| 1.50e-04 [1.00e-04, 2.00e-04] |" in text and "**Training**" in text and "Table 3." not in text
    assert "updates, C_A MSE of each job's best policy" in text and "level MSE" not in text
    level = {"mse": 0.2, "iae": 300.0, "vc": 0.2}
    with pytest.raises(ValueError, match="one task"):
        build_tables([*cstr, job("qt_servo", 2, {"h1": level, "h2": level})])
