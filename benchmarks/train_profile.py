"""Where the default training's time goes: ``python -m psvrl.train``'s run, phase by phase.

``python -m benchmarks.train_profile [OVERRIDE ...]`` runs :meth:`psvrl.experiment.Experiment.run`
on the config ``python -m psvrl.train OVERRIDE ...`` composes (default: the default task,
``qt_servo``, with every default setting; ``make train``'s run) in a temporary directory, with
a timer around each phase of the loop, and prints one Markdown table:

* collection: the collector's iteration (the envs stepped with the actor in the loop);
* updates: :meth:`~psvrl.experiment.Experiment.learn` (the A2C update, the weights sent to the
  collector);
* validation: :meth:`~psvrl.experiment.Experiment._validate` (one deterministic episode per
  validation env copy, every ``eval_every`` batches and once at the end, best.pt when it improves);
  with ``eval_background`` (the default) the trainer's time handing validations to the second
  process and waiting for their results;
* checkpoints: :meth:`~psvrl.experiment.Experiment._save_resumable`;
* final evaluation: :meth:`~psvrl.experiment.Experiment.final_evaluation` (the best checkpoint on
  the evaluation schedule and 16 held-out ones);
* the rest of ``run`` (metrics.csv, logging, provenance), and the set-up before it (building the
  experiment: envs, models, collector), outside the run's own clock.

The phases are timed by wrapping the experiment's own methods on the instance; nothing else
changes, so the run's numbers are the ones ``psvrl.train`` writes (its eval.json is printed).
Times vary by 30-40 % between runs on a shared 2-core machine: read the shares.

Examples:
    python -m benchmarks.train_profile
    python -m benchmarks.train_profile collector.total_frames=491520 --json profile.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

PHASES = ("collection", "updates", "validation", "checkpoints", "final evaluation")


def _timed(times: dict, name: str, fn, calls: dict | None = None):
    def wrapper(*args, **kwargs):
        if calls is not None:
            calls[name] = calls.get(name, 0) + 1
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            times[name] += time.perf_counter() - t0

    return wrapper


class _TimedIterable:
    """The collector, its iteration timed (the envs stepped with the actor in the loop)."""

    def __init__(self, collector, times: dict) -> None:
        self._collector, self._times = collector, times

    def __iter__(self):
        it = iter(self._collector)
        while True:
            t0 = time.perf_counter()
            try:
                batch = next(it)
            except StopIteration:
                self._times["collection"] += time.perf_counter() - t0
                return
            self._times["collection"] += time.perf_counter() - t0
            yield batch

    def __getattr__(self, name):
        return getattr(self._collector, name)


def profile_run(overrides: list[str]) -> dict:
    """Phase times (s) of one training run of ``overrides`` and its eval.json."""
    import torch
    from hydra import compose, initialize_config_dir

    from psvrl.config import register_configs
    from psvrl.experiment import Experiment
    from psvrl.train import with_task_overrides

    register_configs()
    conf = Path(__file__).resolve().parents[1] / "psvrl" / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(config_name="config", overrides=with_task_overrides(["train", "progress=false", *overrides])[1:])
    torch.set_num_threads(int(cfg.num_threads))
    times, calls = dict.fromkeys(PHASES, 0.0), {}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        exp = Experiment(cfg, Path(tmp) / "run", callbacks=[])
        setup = time.perf_counter() - t0
        exp.collector = _TimedIterable(exp.collector, times)
        exp.learn = _timed(times, "updates", exp.learn)
        exp._validate = _timed(times, "validation", exp._validate, calls)
        start_validator = exp._start_background_validation

        def timed_validator():  # eval_background: the trainer's waits on the validation process count as validation
            validator = start_validator()
            if validator is not None:
                validator.submit = _timed(times, "validation", validator.submit)
                validator.take = _timed(times, "validation", validator.take)
            return validator

        exp._start_background_validation = timed_validator
        exp._save_resumable = _timed(times, "checkpoints", exp._save_resumable)
        exp.final_evaluation = _timed(times, "final evaluation", exp.final_evaluation)
        t0 = time.perf_counter()
        result = exp.run()
        total = time.perf_counter() - t0
    rest = total - sum(times.values())
    return {
        "overrides": overrides,
        "setup_s": setup,
        "run_s": total,
        "phases_s": {**times, "rest of run": rest},
        "frames": exp.frames,
        "batches": exp.batches,
        "validations": calls.get("validation", 0),
        "eval": {k: result[k] for k in result if k in ("episode_return", "h1", "h2", "train_wall_s")},
    }


def format_table(res: dict) -> str:
    total = res["run_s"]
    lines = [
        f"| `python -m psvrl.train {' '.join(res['overrides'])}`".rstrip() + " | s | share of the run |",
        "|---|---:|---:|",
    ]
    for name, seconds in res["phases_s"].items():
        lines.append(f"| {name} | {seconds:.1f} | {seconds / total:.0%} |")
    lines.append(f"| **the run** ({res['batches']} batches, {res['validations']} validations) | {total:.1f} | 100% |")
    lines.append(f"| set-up before the run (envs, models, collector) | {res['setup_s']:.1f} | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.train_profile", description=__doc__.splitlines()[0])
    ap.add_argument("overrides", nargs="*", help="training overrides, as psvrl.train takes them")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args(argv)
    res = profile_run(list(args.overrides))
    print(format_table(res))
    print(json.dumps(res["eval"]))
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
