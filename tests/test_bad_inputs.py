"""The bad-input table: every CLI refuses bad values with a clear message, a non-zero exit, and no file touched.

Each case runs one command line in a workspace that holds earlier work (a finished run, a
killed run, checkpoints, schedules) and checks three things: the exit status, the key words
of the message (the value and what is allowed), and that no file or folder under the
workspace was added, removed or changed (byte for byte, modes included).

The commands run in this process (``sys.argv`` set, the module's ``main`` called, its
``SystemExit`` caught), which is what ``python -m MODULE ARGS`` does after the imports; the
end-to-end tests run the same entry points as real subprocesses.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import shutil
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from tests.fs_snapshot import changes, snapshot

TINY = ["collector.total_frames=512", "collector.envs_per_worker=4", "collector.frames_per_batch=128",
        "task.episode_steps=64", "eval_every=2", "progress=false"]  # fmt: skip


@dataclass(frozen=True)
class Case:
    id: str
    module: str
    args: tuple[str, ...]
    code: int  # 2: refused by psvrl; 1: refused by Hydra's config check
    words: tuple[str, ...]  # all must appear in stderr (case-insensitive)
    absent: tuple[str, ...] = ()  # none may appear


def _case(id: str, module: str, args: str, code: int, *words: str, absent: tuple[str, ...] = ()) -> Case:
    return Case(id, module, tuple(args.split()), code, words, absent)


T = " ".join(TINY)
CASES = [
    # --- train: config values
    _case("train-lr-negative", "psvrl.train", f"algo.lr=-1 {T}", 2, "algo.lr=-1", "> 0"),
    # an infinite step trained to NaN weights and failed only when best.pt was read back
    _case("train-lr-infinite", "psvrl.train", f"algo.lr=inf {T}", 2, "algo.lr=inf", "finite"),
    _case("train-grad-norm-negative", "psvrl.train", f"algo.max_grad_norm=-1 {T}", 2, "algo.max_grad_norm=-1", "> 0"),
    _case("train-critic-coeff-negative", "psvrl.train", f"algo.critic_coeff=-1 {T}", 2, "algo.critic_coeff", "> 0"),
    _case("train-entropy-coeff-nan", "psvrl.train", f"algo.entropy_coeff=nan {T}", 2, "algo.entropy_coeff=nan"),
    _case("train-gae-lambda-above-one", "psvrl.train", f"algo.gae_lambda=2 {T}", 2, "algo.gae_lambda", "[0, 1]"),
    _case("train-minibatches-zero", "psvrl.train", f"algo.num_minibatches=0 {T}", 2, "num_minibatches=0", ">= 1"),
    _case(
        "train-constraint-without-costs",
        "psvrl.train",
        f"task=cstr_servo {T.replace('task.episode_steps=64', 'task.episode_steps=20')} algo.terms=[constraint]",
        2,
        "algo.terms=[constraint]",
        "declares no costs",
        "psv_hierarchy, psv_interface, qt_servo",
    ),
    _case(
        "train-constraint-unknown-cost",
        "psvrl.train",
        f"task=psv_interface {T.replace('task.episode_steps=64', 'task.episode_hours=8')} algo.terms=[bc,constraint] "
        "algo.constraint.costs=[interface_outside,overflow]",
        2,
        "['overflow']",
        "interface_outside",
        "sanding_excess",
    ),
    _case(
        "train-constraint-gain-negative",
        "psvrl.train",
        f"task=psv_interface {T.replace('task.episode_steps=64', 'task.episode_hours=8')} algo.terms=[bc,constraint] "
        "algo.constraint.ki=-1",
        2,
        "algo.constraint.ki=-1",
        ">= 0",
    ),
    _case(
        "train-total-frames-negative",
        "psvrl.train",
        f"{T} collector.total_frames=-100",
        2,
        "collector.total_frames=-100",
        ">= 1",
    ),
    _case(
        "train-checkpoint-every-negative", "psvrl.train", f"{T} checkpoint.every=-1", 2, "checkpoint.every=-1", ">= 0"
    ),
    _case("train-lr-not-a-number", "psvrl.train", f"algo.lr=abc {T}", 1, "algo.lr", "abc"),
    _case("train-unknown-key", "psvrl.train", f"algo.foo=1 {T}", 1, "foo"),
    _case("train-unknown-algo", "psvrl.train", f"algo=sac {T}", 1, "algo/sac", "a2c"),
    _case("train-schema-as-task", "psvrl.train", f"task=qt_schema {T}", 1, "task/qt_schema", "qt_servo"),
    _case("train-unknown-task", "psvrl.train", f"task=cstr {T}", 1, "task/cstr"),
    _case("train-plant-out-of-range", "psvrl.train", f"task.plant.gamma1=2 {T}", 2, "gamma1"),
    _case("train-collector-kind", "psvrl.train", f"collector.kind=bogus {T}", 2, "collector.kind", "allowed"),
    _case(
        "train-frames-per-batch",
        "psvrl.train",
        "collector.frames_per_batch=100 progress=false",
        2,
        "frames_per_batch=100",
        "multiple",
    ),
    _case("train-initial", "psvrl.train", f"task.initial=foo {T}", 2, "task.initial='foo'", "nominal"),
    _case("train-model-head", "psvrl.train", f"model.head=bogus {T}", 2, "model.head", "allowed"),
    _case("train-logger", "psvrl.train", f"logger=bogus {T}", 2, "logger='bogus'", "allowed"),
    _case("train-recording-every", "psvrl.train", f"recording.every=-1 {T}", 2, "recording.every", "allowed"),
    _case("train-bc-expert", "psvrl.train", f"algo.bc_expert=bogus {T}", 2, "algo.bc_expert", "allowed"),
    _case(
        "train-psv-coerce-band",
        "psvrl.train",
        "task=psv_interface task.coerce.band=bogus progress=false",
        2,
        "band='bogus'",
        "expert",
    ),
    _case("train-missing-schedule", "psvrl.train", f"task.setpoints=nope.csv {T}", 2, "nope.csv", "no such file"),
    _case("train-bad-schedule", "psvrl.train", f"task.setpoints=bad.csv {T}", 2, "bad.csv", "row 3"),
    _case(
        "train-init-policy-missing",
        "psvrl.train",
        f"init_policy=gone.pt {T}",
        2,
        "init_policy='gone.pt'",
        "no such checkpoint file",
    ),
    _case(
        "train-init-policy-other-model",
        "psvrl.train",
        f"init_policy=runs/done/best.pt {T}",
        2,
        "other model settings",
        "head=",
    ),
    _case(
        "train-init-policy-and-bc",
        "psvrl.train",
        f"init_policy=pretrained algo.bc_expert=pi {T}",
        2,
        "give one of them",
    ),
    # --- train: where it writes
    _case("train-into-finished-run", "psvrl.train", f"hydra.run.dir=runs/done {T}", 2, "already holds a training run"),
    _case("train-into-nonempty-dir", "psvrl.train", f"hydra.run.dir=. {T}", 2, "already holds", "untouched"),
    _case("train-run-dir-is-file", "psvrl.train", f"hydra.run.dir=plain.txt {T}", 2, "plain.txt", "is a file"),
    _case("train-new-dir-bad-value", "psvrl.train", f"hydra.run.dir=runs/new/deep algo.lr=-1 {T}", 2, "algo.lr"),
    _case("train-out-missing-folder", "psvrl.train", f"out=nodir/eval.json {T}", 2, "nodir", "does not exist"),
    # --- resume
    _case("resume-missing", "psvrl.train", "resume=runs/nope", 2, "runs/nope", "no such directory"),
    _case("resume-file", "psvrl.train", "resume=plain.txt", 2, "plain.txt", "is a file"),
    _case("resume-not-a-run", "psvrl.train", "resume=.", 2, "not a training run"),
    _case("resume-finished", "psvrl.train", "resume=runs/done", 2, "finished", "nothing to resume"),
    _case("resume-no-checkpoint", "psvrl.train", "resume=runs/nockpt", 2, "no resumable checkpoint"),
    _case("resume-changed-config", "psvrl.train", "resume=runs/killed algo.lr=0.5", 2, "algo.lr"),
    _case("resume-in-multirun", "psvrl.train", "--multirun resume=runs/killed", 2, "multirun", "one run"),
    # --- evaluate: policies and checkpoints
    _case("evaluate-unknown-policy", "psvrl.evaluate", "policy=bogus", 2, "policy='bogus'", "allowed"),
    _case(
        "evaluate-model-plant-out-of-range",
        "psvrl.evaluate",
        "task.model_plant.gamma1=1.5",
        2,
        "task.model_plant",
        "gamma1=1.5",
        "between 0 and 1",
    ),
    _case(
        "evaluate-model-plant-not-a-number",
        "psvrl.evaluate",
        "task.model_plant.gamma1=abc",
        1,
        "task.model_plant.gamma1",
        "abc",
    ),
    _case(
        "evaluate-model-plant-unknown-field", "psvrl.evaluate", "task.model_plant.foo=1", 1, "foo", "QTModelPlantConfig"
    ),
    _case("evaluate-missing-checkpoint", "psvrl.evaluate", "policy=gone.pt", 2, "gone.pt", "no such checkpoint file"),
    _case("evaluate-empty-checkpoint", "psvrl.evaluate", "policy=empty.pt", 2, "empty.pt", "empty", "best.pt"),
    _case("evaluate-text-checkpoint", "psvrl.evaluate", "policy=text.pt", 2, "text.pt", "not a torch checkpoint"),
    _case(
        "evaluate-code-checkpoint",
        "psvrl.evaluate",
        "policy=evil.pt",
        2,
        "evil.pt",
        "not loaded",
        absent=("weights_only", "PWNED"),
    ),
    _case("evaluate-foreign-torch-file", "psvrl.evaluate", "policy=other.pt", 2, "not a psvrl checkpoint"),
    # damaged checkpoints (issue: hostile inputs, second round): refused before any weight is used
    _case("evaluate-overwritten-checkpoint", "psvrl.evaluate", "policy=damaged.pt", 2, "damaged.pt", "damaged", "CRC"),
    _case("train-init-overwritten-checkpoint", "psvrl.train", f"init_policy=damaged.pt {T}", 2, "damaged.pt", "CRC"),
    _case("record-overwritten-checkpoint", "psvrl.record", "policy=damaged.pt out=d.rrd", 2, "damaged.pt", "CRC"),
    _case(
        "evaluate-nan-weights",
        "psvrl.evaluate",
        "policy=nan.pt",
        2,
        "nan.pt",
        "NaN or infinite",
        "actor.",
    ),
    _case("evaluate-checkpoint-without-model", "psvrl.evaluate", "policy=nomodel.pt", 2, "nomodel.pt", "'model'"),
    _case("evaluate-actor-of-another-shape", "psvrl.evaluate", "policy=shape.pt", 2, "do not fit", "size mismatch"),
    _case(
        "train-init-actor-of-another-shape",
        "psvrl.train",
        f"init_policy=shape.pt {T} model.actor_hidden=[128,128] model.critic_activation=sigmoid model.head=move "
        "model.init_std=0.05 task.observation=voltages_integral_disturbance",
        2,
        "shape.pt",
        "do not fit",
    ),
    _case("evaluate-checkpoint-is-dir", "psvrl.evaluate", "policy=runs/done", 2, "directory", "best.pt"),
    _case(
        "evaluate-wrong-task",
        "psvrl.evaluate",
        "task=psv_interface policy=runs/done/best.pt",
        2,
        "trained on task 'qt_servo'",
        "task=qt_servo",
    ),
    # --- evaluate: schedules and output paths
    _case(
        "evaluate-out-under-file", "psvrl.evaluate", "policy=pi out=plain.txt/x.json", 2, "plain.txt", "not a folder"
    ),
    _case("evaluate-out-missing-folder", "psvrl.evaluate", "policy=pi out=nodir/x.json", 2, "does not exist"),
    _case("evaluate-out-is-dir", "psvrl.evaluate", "policy=pi out=runs", 2, "is a directory"),
    _case("evaluate-out-proc", "psvrl.evaluate", "policy=pi out=/proc/x.json", 2, "/proc", "cannot create"),
    _case(
        "evaluate-schedule-too-large",
        "psvrl.evaluate",
        "policy=pi task.setpoints=huge.csv",
        2,
        "huge.csv",
        "MiB",
        "limit",
    ),
    _case(
        "evaluate-schedule-unreachable",
        "psvrl.evaluate",
        "policy=pi task.setpoints=unreachable.csv",
        2,
        "row 3",
        "not reachable",
    ),
    _case("evaluate-schedule-not-csv", "psvrl.evaluate", "policy=pi task.setpoints=sched", 2, "allowed"),
    _case("evaluate-initial", "psvrl.evaluate", "policy=pi task.initial=foo", 2, "task.initial"),
    _case("evaluate-seed-type", "psvrl.evaluate", "policy=pi seed=abc", 1, "seed"),
    _case(
        "evaluate-psv-schedule-too-large",
        "psvrl.evaluate",
        "task=psv_interface policy=pi task.setpoints=huge_psv.csv",
        2,
        "interface setpoint schedule",
        "limit",
    ),
    _case(
        "evaluate-psv-bad-ore",
        "psvrl.evaluate",
        "task=psv_interface policy=pi task.ore=bad_ore.csv",
        2,
        "ore profile",
        "line 3",
    ),
    _case(
        "evaluate-psv-out-missing-folder",
        "psvrl.evaluate",
        "task=psv_interface policy=pi out=nodir/x.json",
        2,
        "does not exist",
    ),
    # --- record
    _case("record-out-suffix", "psvrl.record", "policy=pi out=episode.txt", 2, ".rrd"),
    _case("record-out-missing-folder", "psvrl.record", "policy=pi out=nodir/e.rrd", 2, "does not exist"),
    _case("record-out-under-file", "psvrl.record", "policy=pi out=plain.txt/e.rrd", 2, "not a folder"),
    _case("record-episodes", "psvrl.record", "policy=pi episodes=0", 2, "episodes=0", "allowed"),
    _case("record-compare", "psvrl.record", "policy=pi compare=foo", 2, "compare='foo'", "allowed"),
    _case("record-pi-twice", "psvrl.record", "policy=pi compare=pi", 2, "twice"),
    _case(
        "record-code-checkpoint", "psvrl.record", "policy=evil.pt out=e.rrd", 2, "not loaded", absent=("weights_only",)
    ),
    # --- compare, report, cohort
    _case("compare-unknown-policy", "psvrl.compare", "--policies bogus --heldout 1", 2, "policy='bogus'"),
    _case("compare-heldout", "psvrl.compare", "--heldout 0", 2, "--heldout=0"),
    _case("compare-json-missing-folder", "psvrl.compare", "--policies pi --json nodir/x.json", 2, "does not exist"),
    _case(
        "compare-unknown-task",
        "psvrl.compare",
        "--task cstr --policies pi",
        2,
        "task 'cstr' is not known",
        "cstr_servo",
    ),
    _case("compare-set-unknown-key", "psvrl.compare", "--task cstr_servo --policies pi --set foo=1", 2, "--set", "foo"),
    _case("report-no-out", "psvrl.report", "runs/done", 2, "out=DIR"),
    _case("report-missing-input", "psvrl.report", "runs/nope out=rep", 2, "runs/nope"),
    _case("report-out-is-file", "psvrl.report", "runs/done out=plain.txt", 2, "plain.txt", "is a file"),
    _case("report-out-missing-parent", "psvrl.report", "runs/done out=nodir/rep", 2, "does not exist"),
    _case("report-baseline", "psvrl.report", "runs/done out=rep baseline=mpc9", 2, "baseline", "allowed"),
    _case("cohort-missing-dir", "psvrl.cohort", "multirun/nope", 2, "multirun/nope"),
    _case("cohort-no-jobs", "psvrl.cohort", "nojobs", 2, "no Hydra job directory"),
    _case("cohort-out-missing-folder", "psvrl.cohort", "runs out=nodir/c.md", 2, "does not exist"),
    # --- second round: numbers that mean something else (ranges and sizes, before any work)
    _case(
        "evaluate-psv-setpoint-above-the-range",
        "psvrl.evaluate",
        "task=psv_interface policy=pi task.setpoints=sp500.csv",
        2,
        "sp500.csv",
        "time_h=10",
        "500 m",
        "18.8-28.2",
    ),
    _case(
        "evaluate-psv-setpoint-negative",
        "psvrl.evaluate",
        "task=psv_interface policy=pi task.setpoints=spneg.csv",
        2,
        "spneg.csv",
        "-5 m",
        "outside",
    ),
    _case(
        "train-psv-setpoint-above-the-range",
        "psvrl.train",
        "task=psv_interface task.setpoints=sp500.csv progress=false",
        2,
        "sp500.csv",
        "setpoint range",
    ),
    _case(
        "evaluate-psv-setpoint-range-outside-the-vessel",
        "psvrl.evaluate",
        "task=psv_interface policy=pi task.setpoint_high=200",
        2,
        "setpoint_range=(18.8, 200)",
        "leaves the vessel",
    ),
    _case(
        "evaluate-huge-episode",
        "psvrl.evaluate",
        "policy=pi task.episode_steps=100000000",
        2,
        "task.episode_steps=100000000",
        "1,000,000",
        "PSVRL_ALLOW_LONG=1",
    ),
    _case(
        "train-huge-episode", "psvrl.train", f"{T} task.episode_steps=100000000", 2, "episode_steps", "PSVRL_ALLOW_LONG"
    ),
    _case(
        "evaluate-psv-huge-episode",
        "psvrl.evaluate",
        "task=psv_interface policy=pi task.episode_hours=10000000",
        2,
        "task.episode_hours=10000000",
        "PSVRL_ALLOW_LONG",
    ),
    _case("evaluate-huge-batch", "psvrl.evaluate", "policy=pi episodes=1000000", 2, "episodes=1000000", "4,096"),
    _case("record-huge-batch", "psvrl.record", "policy=pi episodes=1000000 out=e.rrd", 2, "episodes=1000000", "4,096"),
    _case("compare-huge-heldout", "psvrl.compare", "--policies pi --heldout 1000000", 2, "--heldout=1000000"),
    _case("optimum-huge-points", "psvrl.psv_optimum", "points=2000000", 2, "points=2000000", "PSVRL_ALLOW_LONG"),
    _case("optimum-huge-grid", "psvrl.psv_optimum", "table=1 grid=0.6:1.4:100000", 2, "grid N=100000"),
    _case("optimum-points-too-few", "psvrl.psv_optimum", "points=2", 2, "points=2", ">= 3"),
    _case(
        "compare-set-negative-length",
        "psvrl.compare",
        "--policies pi --heldout 1 --set episode_steps=-5",
        2,
        "--set episode_steps=-5",
        "integer >= 1",
        absent=("arange", "step sign"),
    ),
    _case(
        "compare-psv-set-negative-noise",
        "psvrl.compare",
        "--task psv_interface --policies pi --heldout 1 --set ore_noise=-0.3",
        2,
        "ore_noise=-0.3",
        "[0, 1)",
    ),
    _case("dagger-set-not-a-number", "psvrl.dagger", "--out d --set episode_steps=abc", 2, "episode_steps", "abc"),
    _case("dagger-set-negative", "psvrl.dagger", "--out d --set episode_steps=-5", 2, "episode_steps=-5", ">= 1"),
    _case("dagger-set-unknown-field", "psvrl.dagger", "--out d --set foo=1", 2, "['foo']", "episode_steps"),
    _case("dagger-task-unknown", "psvrl.dagger", "--out d --task nope", 2, "--task 'nope'", "cstr_servo"),
    _case("dagger-task-without-mpc", "psvrl.dagger", "--out d --task cstr_servo", 2, "no MPC", "['qt_servo']"),
    _case("dagger-huge-envs", "psvrl.dagger", "--out d --envs 100000", 2, "--envs=100000", "PSVRL_ALLOW_LONG"),
    # --- input files that are not files
    _case(
        "evaluate-schedule-is-a-directory", "psvrl.evaluate", "policy=pi task.setpoints=adir.csv", 2, "is a directory"
    ),
    _case("evaluate-schedule-is-a-fifo", "psvrl.evaluate", "policy=pi task.setpoints=fifo.csv", 2, "fifo.csv", "FIFO"),
    _case(
        "evaluate-psv-schedule-is-a-fifo",
        "psvrl.evaluate",
        "task=psv_interface policy=pi task.setpoints=fifo.csv",
        2,
        "interface setpoint schedule",
        "FIFO",
    ),
    _case(
        "evaluate-psv-ore-is-a-directory",
        "psvrl.evaluate",
        "task=psv_interface policy=pi task.ore=adir.csv",
        2,
        "ore profile",
        "is a directory",
    ),
    _case("cohort-config-not-yaml", "psvrl.cohort", "badjobs", 2, "config.yaml", "is not YAML"),
    _case("cohort-eval-not-json", "psvrl.cohort", "badeval", 2, "eval.json", "is not JSON"),
    # --- every output path checked before any work, no folder created that was not asked for
    _case(
        "train-run-dir-under-a-file", "psvrl.train", f"hydra.run.dir=plain.txt/run {T}", 2, "plain.txt", "not a folder"
    ),
    _case("train-run-dir-unwritable", "psvrl.train", f"hydra.run.dir=/proc/psvrl-run {T}", 2, "/proc", "cannot create"),
    _case(
        "train-sweep-dir-under-a-file",
        "psvrl.train",
        f"--multirun hydra.sweep.dir=plain.txt/sweep {T}",
        2,
        "hydra.sweep.dir",
        "not a folder",
    ),
    _case("train-refused-sweep", "psvrl.train", f"--multirun hydra.sweep.dir=sweeps/a algo.lr=abc,0.1 {T}", 1, "abc"),
    _case(
        "optimum-out-under-a-file",
        "psvrl.psv_optimum",
        "grades=0.11 out=plain.txt/o.json",
        2,
        "plain.txt",
        "not a folder",
    ),
    _case("optimum-out-missing-folder", "psvrl.psv_optimum", "grades=0.11 out=nodir/o.json", 2, "does not exist"),
    _case("optimum-out-unwritable", "psvrl.psv_optimum", "grades=0.11 out=/proc/o.json", 2, "cannot create"),
    _case("dagger-out-is-a-file", "psvrl.dagger", "--out plain.txt", 2, "--out='plain.txt'", "is a file"),
    _case("dagger-out-missing-parent", "psvrl.dagger", "--out nodir/d", 2, "nodir", "does not exist"),
    _case(
        "export-missing-folder",
        "psvrl.checkpoint",
        "export runs/done/best.pt nodir/p.pt",
        2,
        "export destination",
        "does not exist",
    ),
    _case("export-under-a-file", "psvrl.checkpoint", "export runs/done/best.pt plain.txt/p.pt", 2, "not a folder"),
    _case("export-unwritable", "psvrl.checkpoint", "export runs/done/best.pt /proc/p.pt", 2, "cannot create"),
    _case("export-damaged-source", "psvrl.checkpoint", "export damaged.pt p.pt", 2, "damaged.pt", "CRC"),
    _case("psv-report-figures-missing-parent", "psvrl.psv_report", "--figures nodir/fig", 2, "does not exist"),
    # --- messages that name the problem
    _case("evaluate-non-ascii-unquoted", "psvrl.evaluate", "policy=pi out=\u00e9.json", 2, "quotes", "out='"),
    _case("train-non-ascii-unquoted", "psvrl.train", f"hydra.run.dir=runs/\u00e9t\u00e9 {T}", 2, "non-ascii"),
]


class _Evil:
    """Unpickling this runs code: a checkpoint loader that is not weights-only would create PWNED."""

    def __reduce__(self):
        return (os.system, ("touch PWNED",))


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory, tiny_recorded_run: Path) -> Path:
    """A folder with earlier work in it: finished, killed and checkpoint-less runs, files of every kind."""
    root = tmp_path_factory.mktemp("workspace")
    runs = root / "runs"
    shutil.copytree(tiny_recorded_run, runs / "done")
    shutil.copytree(tiny_recorded_run, runs / "nockpt")
    (runs / "nockpt" / "eval.json").unlink()
    shutil.copytree(tiny_recorded_run, runs / "killed")
    (runs / "killed" / "eval.json").unlink()
    (runs / "killed" / "checkpoints").mkdir()
    shutil.copy(runs / "done" / "last.pt", runs / "killed" / "checkpoints" / "batch_00000004.pt")
    (root / "plain.txt").write_text("not a folder\n")
    (root / "nojobs").mkdir()
    (root / "nojobs" / "notes.txt").write_text("no job here\n")
    (root / "empty.pt").write_bytes(b"")
    (root / "text.pt").write_text("hello\n")
    torch.save({"weights": _Evil()}, root / "evil.pt")
    torch.save({"a": torch.zeros(2)}, root / "other.pt")
    _damaged_checkpoints(root)
    (root / "sp500.csv").write_text("time_h,interface_setpoint\n0,23.5\n10,500\n")
    (root / "spneg.csv").write_text("time_h,interface_setpoint\n0,23.5\n10,-5\n")
    (root / "adir.csv").mkdir()
    os.mkfifo(root / "fifo.csv")  # reading it would block the command until something writes to it
    (root / "badjobs" / "0" / ".hydra").mkdir(parents=True)
    (root / "badjobs" / "0" / ".hydra" / "config.yaml").write_text("collector: [1, 2\nseed: }\n")
    shutil.copytree(runs / "done", root / "badeval" / "0")
    (root / "badeval" / "0" / ".hydra").mkdir(exist_ok=True)
    (root / "badeval" / "0" / ".hydra" / "config.yaml").write_text("seed: 0\n")
    (root / "badeval" / "0" / "eval.json").write_text("{not json")
    (root / "bad.csv").write_text("time_s,h1_sp,h2_sp\n0,12,14\n-5,9,12\n")
    (root / "unreachable.csv").write_text("time_s,h1_sp,h2_sp\n0,12,14\n600,12,99\n")
    (root / "bad_ore.csv").write_text("time_h,bitumen_fraction\n0,0.11\n5,abc\n")
    with (root / "huge_psv.csv").open("wb") as handle:
        handle.write(b"time_h,interface_setpoint\n0,23.5\n")
        handle.truncate(65 * 2**20)
    with (root / "huge.csv").open("wb") as handle:  # sparse: over the limit without the disk space
        handle.write(b"time_s,h1_sp,h2_sp\n0,12,14\n")
        handle.truncate(65 * 2**20)
    return root


def _damaged_checkpoints(root: Path) -> None:
    """The shipped QT policy damaged four ways: 256 bytes overwritten in the middle of the file (its
    CRCs no longer match), a NaN weight saved cleanly, no ``model`` entry, an actor tensor of another shape."""
    from psvrl.checkpoint import save_checkpoint
    from psvrl.policies import pretrained_path

    source = pretrained_path("qt_servo")
    data = bytearray(source.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 256] = bytes(range(256))
    (root / "damaged.pt").write_bytes(bytes(data))
    checkpoint = torch.load(source, weights_only=True)
    checkpoint.pop("format")
    name, weight = next(iter(checkpoint["actor"].items()))
    save_checkpoint(root / "nan.pt", {**checkpoint, "actor": {**checkpoint["actor"], name: weight * float("nan")}})
    save_checkpoint(root / "nomodel.pt", {k: v for k, v in checkpoint.items() if k != "model"})
    wrong = {**checkpoint["actor"], name: torch.zeros(weight.shape[0] + 1, *weight.shape[1:])}
    save_checkpoint(root / "shape.pt", {**checkpoint, "actor": wrong})


def run_cli(module: str, args: tuple[str, ...], cwd: Path) -> tuple[int, str, str]:
    """``python -m module *args`` in ``cwd``, in this process: (exit status, stdout, stderr)."""
    mod = importlib.import_module(module)
    out, err = io.StringIO(), io.StringIO()
    argv, old_cwd, old_main = sys.argv, os.getcwd(), os.environ.get("HYDRA_MAIN_MODULE")
    sys.argv = [module.replace(".", "/") + ".py", *args]
    # Hydra finds psvrl/conf/ beside the entry point's file (under `python -m`: the package psvrl.conf)
    os.environ["HYDRA_MAIN_MODULE"] = "__main__"
    os.chdir(cwd)
    code = 0
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                result = mod.main()
                code = result if isinstance(result, int) else 0
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            except Exception:  # noqa: BLE001 (a raw traceback is what a user would get: exit 1)
                traceback.print_exc()
                code = 1
    finally:
        sys.argv = argv
        os.chdir(old_cwd)
        if old_main is None:
            os.environ.pop("HYDRA_MAIN_MODULE", None)
        else:
            os.environ["HYDRA_MAIN_MODULE"] = old_main
    return code, out.getvalue(), err.getvalue()


def test_table_is_large_and_covers_every_cli() -> None:
    assert len(CASES) >= 40
    assert len({c.id for c in CASES}) == len(CASES)
    modules = {c.module for c in CASES}
    assert modules >= {"psvrl.train", "psvrl.evaluate", "psvrl.record", "psvrl.report", "psvrl.compare", "psvrl.cohort"}
    assert any(a.startswith("resume=") for c in CASES for a in c.args)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_refused_and_changes_nothing(case: Case, workspace: Path) -> None:
    before = snapshot(workspace)
    code, _, err = run_cli(case.module, case.args, workspace)
    assert code == case.code, f"exit {code}, expected {case.code}; stderr:\n{err[-3000:]}"
    assert "Traceback" not in err, err[-3000:]
    low = err.lower()
    for word in case.words:
        assert word.lower() in low, f"{word!r} not in the message:\n{err[-2000:]}"
    for word in case.absent:
        assert word.lower() not in low, f"{word!r} in the message:\n{err[-2000:]}"
    assert changes(before, snapshot(workspace)) == []
