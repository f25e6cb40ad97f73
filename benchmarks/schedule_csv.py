"""How fast a setpoint-schedule CSV is read and validated, against plain CSV parsers in the same run.

``python -m benchmarks.schedule_csv`` writes a valid ``time_s,h1_sp,h2_sp`` file of ``--rows``
rows (a setpoint held for 100 rows at a time, every level reachable), then times

* ``read_schedule_csv`` with the plant's reachability check (what ``task.setpoints=FILE``
  does before an episode), and the same file with one faulty row at the end (the row-by-row
  reader that names the row);
* baselines: Python's ``csv.reader`` only splitting the rows, and ``numpy.loadtxt`` only
  parsing them.

It prints rows per second and each as a ratio to ``csv.reader`` measured in this run (the
target: validation at the speed of a CSV parser, >= 1 M rows/s). Medians of ``--repeats``.

Example:
    python -m benchmarks.schedule_csv --rows 1000000 --repeats 3
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams
from psvrl.envs.schedules import ScheduleError, read_schedule_csv

__all__ = ["main", "measure", "write_schedule"]


def write_schedule(path: Path, rows: int, *, bad_last_row: bool = False) -> Path:
    """A valid schedule of ``rows`` rows (5 s apart, two setpoints alternating every 100 rows)."""
    t = np.arange(rows, dtype=np.float64) * 5.0
    up = (np.arange(rows) // 100) % 2 == 1
    data = np.c_[t, np.where(up, 12.0, 9.0), np.where(up, 14.0, 12.0)]
    with path.open("w") as handle:
        handle.write("time_s,h1_sp,h2_sp\n")
        np.savetxt(handle, data, fmt="%.1f", delimiter=",")
        if bad_last_row:
            handle.write(f"{rows * 5.0 + 5.0},12,99\n")  # unreachable: needs a negative pump voltage
    return path


def _median_time(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(rows: int, repeats: int) -> dict[str, dict[str, float]]:
    """``{name: {"rows_per_s", "vs_csv_reader"}}`` for each reader, on one file of ``rows`` rows."""
    params = QuadrupleTankParams().to_tensordict()
    with tempfile.TemporaryDirectory() as tmp:
        good = write_schedule(Path(tmp) / "good.csv", rows)
        bad = write_schedule(Path(tmp) / "bad.csv", rows, bad_last_row=True)

        def csv_reader() -> None:
            with good.open(newline="") as handle:
                for _ in csv.reader(handle):
                    pass

        def refused() -> None:
            try:
                read_schedule_csv(bad, params)
            except ScheduleError:
                return
            raise AssertionError("the faulty row was not found")

        timings = {
            "csv.reader (split only)": _median_time(csv_reader, repeats),
            "numpy.loadtxt (parse only)": _median_time(
                lambda: np.loadtxt(good, delimiter=",", skiprows=1, comments=None), repeats
            ),
            "read_schedule_csv (valid file)": _median_time(lambda: read_schedule_csv(good, params), repeats),
            "read_schedule_csv (faulty last row)": _median_time(refused, repeats),
        }
    base = timings["csv.reader (split only)"]
    return {name: {"rows_per_s": rows / t, "vs_csv_reader": base / t} for name, t in timings.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.schedule_csv", description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.rows < 1 or args.repeats < 1:
        parser.error(f"--rows={args.rows} and --repeats={args.repeats} must be >= 1")
    torch.set_num_threads(1)
    results = measure(args.rows, args.repeats)
    print(f"| reader ({args.rows:,} rows) | rows/s | vs csv.reader |")
    print("|---|---|---|")
    for name, r in results.items():
        print(f"| {name} | {r['rows_per_s']:,.0f} | {r['vs_csv_reader']:.2f} |")
    if args.json:
        from psvrl.files import atomic_write

        atomic_write(args.json, json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
