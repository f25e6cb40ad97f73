"""Setpoint schedules for the quadruple tank: random, standard, or read from a CSV file.

A schedule is a tensor ``[steps, 2]`` holding the bottom-tank setpoints (h1_sp, h2_sp) in
cm for every control step of an episode. Each source yields one such tensor per env copy.
"""

from __future__ import annotations

import csv
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from psvrl.envs.plants.quadruple_tank import steady_state_levels, steady_state_voltages
from psvrl.files import MAX_CSV_BYTES, check_input_file, check_input_size

__all__ = [
    "MAX_SCHEDULE_BYTES",
    "STANDARD_SCHEDULE",
    "ReachableRegion",
    "ScheduleError",
    "check_reachable",
    "expand_schedule",
    "random_schedules",
    "read_schedule_csv",
]

# (time_s, h1_sp, h2_sp): the standard servo schedule (docs/results/quadruple_tank.md). The plant starts at the
# steady state of v1 = v2 = 3.15 V (Table 3.1) and the setpoint moves four more times. Every
# point is a steady state of voltages inside 2.4-3.9 V.
STANDARD_SCHEDULE: tuple[tuple[float, float, float], ...] = (
    (0.0, 12.0, 14.0),
    (1800.0, 9.0, 12.0),
    (3600.0, 13.0, 17.0),
    (5400.0, 8.0, 13.0),
    (7200.0, 11.0, 16.0),
)


class ScheduleError(ValueError):
    """A setpoint schedule that cannot be used (malformed file, unreachable level)."""


@dataclass(frozen=True)
class ReachableRegion:
    """Where random setpoints are drawn: uniform in level space, kept where reachable.

    A candidate ``(h1_sp, h2_sp)`` is drawn uniformly from ``[min_level, max_level]`` cm
    squared and kept only if its steady-state voltages lie in ``[v_low, v_high]`` and no tank
    of its steady state fills above ``max_fill`` of the tank height. Drawing in level space
    (not voltage space) covers the standard schedule's points evenly.
    """

    min_level: float = 4.0  # cm
    max_level: float = 18.0  # cm
    v_low: float = 1.0  # V
    v_high: float = 4.5  # V
    max_fill: float = 0.9  # fraction of the tank height
    hold_min_steps: int = 300  # a setpoint holds 25-50 min (5 s steps)
    hold_max_steps: int = 600

    def __post_init__(self) -> None:
        if not 0.0 <= self.v_low < self.v_high:
            raise ValueError(f"reachable region: need 0 <= v_low < v_high, got {self.v_low}, {self.v_high}")
        if not 0.0 < self.min_level < self.max_level:
            raise ValueError(
                f"reachable region: need 0 < min_level < max_level, got {self.min_level}, {self.max_level}"
            )
        if not 1 <= self.hold_min_steps <= self.hold_max_steps:
            raise ValueError(
                f"reachable region: need 1 <= hold_min_steps <= hold_max_steps, got "
                f"{self.hold_min_steps}, {self.hold_max_steps}"
            )
        if not 0.0 < self.max_fill <= 1.0:
            raise ValueError(f"reachable region: max_fill={self.max_fill} must lie in (0, 1]")

    def contains(self, setpoints: torch.Tensor, params: TensorDict) -> torch.Tensor:
        """Bool mask: True where ``setpoints [..., 2]`` lie in this region for plant ``params``."""
        v = steady_state_voltages(setpoints, params)
        levels = steady_state_levels(v.clamp_min(0.0), params)
        return (
            ((v >= self.v_low) & (v <= self.v_high)).all(-1)
            & (levels <= self.max_fill * params["tank_height"].unsqueeze(-1)).all(-1)
            & ((setpoints >= self.min_level) & (setpoints <= self.max_level)).all(-1)
        )


def check_reachable(setpoints: torch.Tensor, params: TensorDict, margin: float = 1.0) -> torch.Tensor:
    """Bool mask ``[...]``: True where the bottom levels ``setpoints [..., 2]`` can be held.

    Reachable means the steady-state voltages lie inside the pump range and no tank of the
    steady state rises above ``margin`` times the tank height.
    """
    v = steady_state_voltages(setpoints, params)
    levels = steady_state_levels(v.clamp_min(0.0), params)
    in_range = ((v >= params["v_min"].unsqueeze(-1)) & (v <= params["v_max"].unsqueeze(-1))).all(-1)
    fits = (levels <= margin * params["tank_height"].unsqueeze(-1)).all(-1)
    return in_range & fits & (setpoints > 0).all(-1)


def random_schedules(
    n: int, steps: int, params: TensorDict, region: ReachableRegion, generator: torch.Generator
) -> torch.Tensor:
    """``n`` random piecewise-constant schedules ``[n, steps, 2]`` inside ``region``.

    Args:
        n: number of schedules (one per env copy being reset).
        steps: control steps per episode.
        params: plant parameters with batch shape ``[n]`` (each copy its own plant).
        region: where and how long setpoints are held.
        generator: the env's random generator (so the env is deterministic under a seed).
    """
    segments = math.ceil(steps / region.hold_min_steps) + 1
    dtype = params["A1"].dtype
    seg_params = params.unsqueeze(-1).expand(n, segments)
    levels = torch.empty(n, segments, 2, dtype=dtype)
    todo = torch.ones(n, segments, dtype=torch.bool)
    for _ in range(100):
        k = int(todo.sum())
        if k == 0:
            break
        h = region.min_level + (region.max_level - region.min_level) * torch.rand(
            k, 2, generator=generator, dtype=dtype
        )
        ok = region.contains(h, seg_params[todo])
        chosen = levels[todo]
        chosen[ok] = h[ok]
        levels[todo] = chosen
        idx = todo.nonzero()
        todo[idx[ok, 0], idx[ok, 1]] = False
    if todo.any():
        raise ScheduleError(
            f"no reachable setpoint found for {int(todo.sum())} segments after 100 draws: the plant "
            f"parameters admit (almost) no steady state with levels in [{region.min_level}, "
            f"{region.max_level}] cm for voltages in [{region.v_low}, {region.v_high}] V"
        )
    holds = torch.randint(region.hold_min_steps, region.hold_max_steps + 1, (n, segments), generator=generator)
    ends = holds.cumsum(-1)  # segment j covers steps [ends[j-1], ends[j])
    t = torch.arange(steps).expand(n, steps).contiguous()
    seg = torch.searchsorted(ends, t, right=True).clamp_max(segments - 1)
    return torch.gather(levels, 1, seg.unsqueeze(-1).expand(n, steps, 2))


def expand_schedule(rows: Sequence[tuple[float, float, float]] | torch.Tensor, steps: int, dt: float) -> torch.Tensor:
    """Turn ``(time_s, h1_sp, h2_sp)`` rows (each holds from its time on) into ``[steps, 2]``."""
    rows = torch.as_tensor(rows, dtype=torch.float64).reshape(-1, 3)
    times = rows[:, 0].contiguous()
    values = rows[:, 1:].to(torch.float32)
    t = torch.arange(steps, dtype=torch.float64) * dt
    idx = torch.searchsorted(times, t, right=True) - 1
    return values[idx.clamp_min(0)]


MAX_SCHEDULE_BYTES = MAX_CSV_BYTES  # larger files are refused unread (psvrl.files)
_COLUMNS = ("time_s", "h1_sp", "h2_sp")


def read_schedule_csv(path: str | Path, params: TensorDict | None = None) -> torch.Tensor:
    """Read and validate a schedule file with header ``time_s,h1_sp,h2_sp``: rows ``[n, 3]`` (float64).

    Rows hold from their time on; the first row must be at time 0, times strictly increase,
    levels are positive and (where ``params`` is given) reachable by the plant. A UTF-8
    byte-order mark (what spreadsheets write as "CSV UTF-8") is accepted. Files above
    ``MAX_SCHEDULE_BYTES`` are refused unread.

    A well-formed file is parsed and checked in one vectorised pass (numpy's C parser, several
    million rows a second); only when that pass finds a fault is the file walked row by row,
    to name the row.

    Raises:
        ScheduleError: naming the file, the row (1-based, the header is row 1) and the fault.
    """
    path = Path(path)
    try:
        check_input_file(path, "setpoint schedule")
        check_input_size(path, "setpoint schedule", MAX_SCHEDULE_BYTES)
    except ValueError as exc:
        raise ScheduleError(str(exc)) from None
    with path.open(newline="", encoding="utf-8-sig") as handle:
        header = _header(path, handle)
        columns = [header.index(c) for c in _COLUMNS]
        data = _parse_fast(handle, columns)
    lines = None  # file line of each data row: counted only where a fault must be named
    if data is None:  # something numpy's parser does not take (quotes, short rows, text): row by row
        data, lines = _parse_rows(path, columns)
    _validate(path, data, lines, params)
    return torch.from_numpy(data)


def _header(path: Path, handle) -> list[str]:
    header = [h.strip() for h in next(csv.reader([handle.readline()]), [])]
    missing = [c for c in _COLUMNS if c not in header]
    if missing:
        raise ScheduleError(
            f"setpoint schedule {str(path)!r}, row 1 (header): missing column(s) {missing}; "
            f"the header must be 'time_s,h1_sp,h2_sp', found {header}"
        )
    return header


def _parse_fast(handle, columns: list[int]) -> np.ndarray | None:
    """The rows ``[n, 3]`` as numpy's C parser reads them (blank lines skipped), or None."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": handled by _validate
            return np.loadtxt(handle, delimiter=",", ndmin=2, usecols=columns, comments=None, dtype=np.float64)
    except ValueError:
        return None


def _parse_rows(path: Path, columns: list[int]) -> tuple[np.ndarray, list[int]]:
    """Row by row with the csv module: the rows ``[n, 3]`` and their file lines; names a row that is not numbers."""
    rows: list[tuple[float, float, float]] = []
    lines: list[int] = []
    with path.open(newline="", encoding="utf-8-sig") as handle:
        handle.readline()  # the header, checked already
        reader = csv.reader(handle)
        for raw in reader:
            if not any(c.strip() for c in raw):
                continue
            line = reader.line_num + 1  # the file's line (the header is row 1), blank lines counted
            record = {c: (raw[i].strip() if i < len(raw) else "") for c, i in zip(_COLUMNS, columns)}
            try:
                rows.append(tuple(float(record[c]) for c in _COLUMNS))
            except ValueError:
                raise ScheduleError(
                    f"setpoint schedule {str(path)!r}, row {line}: values must be numbers, got "
                    f"time_s={record['time_s']!r}, h1_sp={record['h1_sp']!r}, h2_sp={record['h2_sp']!r}"
                ) from None
            lines.append(line)
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3), lines


def _data_line(path: Path, index: int) -> int:
    """The file line (header = 1) of data row ``index`` (0-based), blank lines counted."""
    with path.open(newline="", encoding="utf-8-sig") as handle:
        handle.readline()
        seen = -1
        for line, text in enumerate(handle, start=2):
            if text.strip(" \t\r\n,"):
                seen += 1
                if seen == index:
                    return line
    raise AssertionError(f"data row {index} not found in {path}")  # pragma: no cover


def _validate(path: Path, data: np.ndarray, lines: list[int] | None, params: TensorDict | None) -> None:
    """All rules on all rows at once; the first faulty row (in file order) is named."""
    if data.shape[0] == 0:
        raise ScheduleError(f"setpoint schedule {str(path)!r}: no data rows after the header")
    t, h1, h2 = data[:, 0], data[:, 1], data[:, 2]
    previous = np.r_[-np.inf, t[:-1]]
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(data).all(-1)
        faults = [
            (~finite, lambda k: f"values must be finite, got {t[k]}, {h1[k]}, {h2[k]}"),
            (t < 0, lambda k: f"time_s={t[k]} is negative"),
            (
                (np.arange(len(t)) == 0) & (t != 0),
                lambda k: f"the first row must be at time_s=0 (got {t[k]}); rows hold from their time on",
            ),
            (
                (np.arange(len(t)) > 0) & (t <= previous),
                lambda k: f"time_s={t[k]} is not after the previous row's {previous[k]}; times must increase",
            ),
            ((h1 <= 0) | (h2 <= 0), lambda k: f"levels must be positive, got h1_sp={h1[k]}, h2_sp={h2[k]}"),
        ]
        if params is not None:
            levels = data[:, 1:]
            held = np.flatnonzero(np.r_[True, (levels[1:] != levels[:-1]).any(-1)] & finite)  # one check a setpoint
            reachable = check_reachable(torch.from_numpy(levels[held].astype(np.float32)), params).numpy()
            unreachable = np.zeros(len(t), dtype=bool)
            unreachable[held[~reachable]] = True

            def message(k: int) -> str:
                v = steady_state_voltages(torch.tensor([h1[k], h2[k]], dtype=torch.float32), params)
                return (
                    f"setpoint (h1_sp={h1[k]}, h2_sp={h2[k]}) cm is not reachable: it needs pump voltages "
                    f"({float(v[0]):.2f}, {float(v[1]):.2f}) V against the pump range "
                    f"[{float(params['v_min'])}, {float(params['v_max'])}] V, or overflows a tank of height "
                    f"{float(params['tank_height'])} cm"
                )

            faults.append((unreachable, message))
    first = [(int(np.argmax(mask)), n) for n, (mask, _) in enumerate(faults) if mask.any()]
    if first:
        k, n = min(first)
        line = lines[k] if lines is not None else _data_line(path, k)
        raise ScheduleError(f"setpoint schedule {str(path)!r}, row {line}: {faults[n][1](k)}")
