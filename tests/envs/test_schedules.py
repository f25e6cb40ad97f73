"""Setpoint schedules: random draws, expansion of rows, CSV reading, the standard schedule."""

from __future__ import annotations

import itertools

import pytest
import torch

from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams, steady_state_voltages
from psvrl.envs.schedules import (
    MAX_SCHEDULE_BYTES,
    STANDARD_SCHEDULE,
    ReachableRegion,
    ScheduleError,
    check_reachable,
    expand_schedule,
    random_schedules,
    read_schedule_csv,
)

SHORT_HOLDS = ReachableRegion(hold_min_steps=5, hold_max_steps=12)


def _runs(values: torch.Tensor) -> list[int]:
    """Lengths of the runs of equal consecutive rows of ``values [steps, 2]``."""
    change = (values[1:] != values[:-1]).any(-1).nonzero().flatten() + 1
    edges = [0, *change.tolist(), values.shape[0]]
    return [b - a for a, b in itertools.pairwise(edges)]


# --------------------------------------------------------------------------- random schedules
@pytest.mark.parametrize("plant", [{}, {"gamma1": 0.7, "gamma2": 0.6}], ids=["nmp", "mp"])
def test_random_schedules_lie_in_region_and_hold(plant):
    params = QuadrupleTankParams(**plant).to_tensordict((8,))
    gen = torch.Generator().manual_seed(0)
    schedules = random_schedules(8, 200, params, SHORT_HOLDS, gen)
    assert schedules.shape == (8, 200, 2)
    assert torch.isfinite(schedules).all()
    flat_params = params.unsqueeze(-1).expand(8, 200)
    assert SHORT_HOLDS.contains(schedules, flat_params).all()
    assert check_reachable(schedules, flat_params).all()
    assert ((schedules >= SHORT_HOLDS.min_level) & (schedules <= SHORT_HOLDS.max_level)).all()
    # The steady-state voltages of every setpoint lie in [v_low, v_high].
    v = steady_state_voltages(schedules, flat_params)
    assert ((v >= SHORT_HOLDS.v_low - 1e-5) & (v <= SHORT_HOLDS.v_high + 1e-5)).all()
    for row in schedules:
        runs = _runs(row)
        assert len(runs) >= 200 // SHORT_HOLDS.hold_max_steps
        # Every hold but the last (cut by the episode's end) lasts hold_min..hold_max steps.
        assert all(SHORT_HOLDS.hold_min_steps <= r <= SHORT_HOLDS.hold_max_steps for r in runs[:-1])
        assert 1 <= runs[-1] <= SHORT_HOLDS.hold_max_steps


def test_random_schedules_cover_the_region():
    """Uniform in level space: draws spread over the region, not clustered at one point."""
    params = QuadrupleTankParams().to_tensordict((64,))
    schedules = random_schedules(64, 50, params, SHORT_HOLDS, torch.Generator().manual_seed(1))
    points = schedules.reshape(-1, 2).unique(dim=0)
    assert points.shape[0] > 300
    assert float(points[:, 0].max() - points[:, 0].min()) > 8.0
    assert float(points[:, 1].max() - points[:, 1].min()) > 8.0


def test_random_schedules_deterministic_under_generator():
    params = QuadrupleTankParams().to_tensordict((3,))
    a = random_schedules(3, 100, params, SHORT_HOLDS, torch.Generator().manual_seed(7))
    b = random_schedules(3, 100, params, SHORT_HOLDS, torch.Generator().manual_seed(7))
    c = random_schedules(3, 100, params, SHORT_HOLDS, torch.Generator().manual_seed(8))
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_random_schedules_raise_when_region_is_empty():
    # Voltages 0.1-0.2 V give levels far below 4 cm: no candidate is ever accepted.
    region = ReachableRegion(v_low=0.1, v_high=0.2, hold_min_steps=5, hold_max_steps=12)
    params = QuadrupleTankParams().to_tensordict((2,))
    with pytest.raises(ScheduleError, match="no reachable setpoint"):
        random_schedules(2, 20, params, region, torch.Generator().manual_seed(0))


@pytest.mark.parametrize(
    "changes",
    [
        {"v_low": 5.0, "v_high": 4.0},
        {"min_level": 0.0},
        {"hold_min_steps": 0},
        {"hold_min_steps": 9, "hold_max_steps": 8},
        {"max_fill": 1.5},
    ],
)
def test_region_validation(changes):
    with pytest.raises(ValueError, match="reachable region"):
        ReachableRegion(**changes)


# --------------------------------------------------------------------------- expand_schedule
def test_expand_schedule_each_row_holds_from_its_time_on():
    rows = [(0.0, 1.0, 2.0), (10.0, 3.0, 4.0), (12.0, 5.0, 6.0)]
    out = expand_schedule(rows, steps=6, dt=5.0)  # steps at t = 0, 5, 10, 15, 20, 25 s
    expected = torch.tensor([[1, 2], [1, 2], [3, 4], [5, 6], [5, 6], [5, 6]], dtype=torch.float32)
    # t = 10 s takes the row at 10 s (inclusive); the row at 12 s first acts at t = 15 s.
    assert torch.equal(out, expected)


def test_expand_standard_schedule_segments():
    out = expand_schedule(STANDARD_SCHEDULE, steps=1800, dt=5.0)
    assert out.shape == (1800, 2)
    for k, (_t, h1, h2) in enumerate(STANDARD_SCHEDULE):
        seg = out[k * 360 : (k + 1) * 360]  # 1800 s = 360 steps of 5 s
        assert torch.equal(seg, torch.tensor([h1, h2]).expand(360, 2))


# --------------------------------------------------------------------------- CSV reading
GOOD = "time_s,h1_sp,h2_sp\n0,12,14\n1800,9,12\n3600,13,17\n"


def _write(tmp_path, text: str, name: str = "sched.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_read_schedule_csv_accepts_good_file(tmp_path):
    params = QuadrupleTankParams().to_tensordict()
    rows = read_schedule_csv(_write(tmp_path, GOOD), params)
    assert rows.tolist() == [[0.0, 12.0, 14.0], [1800.0, 9.0, 12.0], [3600.0, 13.0, 17.0]]
    # Spaces around names and values, and column order, do not matter.
    rows2 = read_schedule_csv(_write(tmp_path, " h2_sp , time_s ,h1_sp\n 14 , 0 , 12\n", "b.csv"))
    assert rows2.tolist() == [[0.0, 12.0, 14.0]]


@pytest.mark.parametrize(
    "text, row, fault",
    [
        ("time,h1_sp,h2_sp\n0,12,14\n", 1, "missing column"),
        ("time_s,h1_sp\n0,12\n", 1, "missing column"),
        ("time_s,h1_sp,h2_sp\n0,12,14\n1800,abc,12\n", 3, "must be numbers"),
        ("time_s,h1_sp,h2_sp\n0,12,14\n1800,9\n", 3, "must be numbers"),
        ("time_s,h1_sp,h2_sp\n0,12,14\n1800,9,12\n3600,nan,12\n", 4, "finite"),
        ("time_s,h1_sp,h2_sp\n-5,12,14\n", 2, "negative"),
        ("time_s,h1_sp,h2_sp\n60,12,14\n", 2, "first row must be at time_s=0"),
        ("time_s,h1_sp,h2_sp\n0,12,14\n1800,9,12\n900,13,17\n", 4, "times must increase"),
        ("time_s,h1_sp,h2_sp\n0,12,14\n0,9,12\n", 3, "times must increase"),
        ("time_s,h1_sp,h2_sp\n0,12,14\n1800,0,12\n", 3, "levels must be positive"),
        ("time_s,h1_sp,h2_sp\n0,12,14\n1800,9,-1\n", 3, "levels must be positive"),
        # (19.5, 2) cm needs a negative pump-1 voltage on the non-minimum-phase plant.
        ("time_s,h1_sp,h2_sp\n0,12,14\n1800,9,12\n3600,19.5,2\n", 4, "not reachable"),
    ],
)
def test_read_schedule_csv_rejects_malformed(tmp_path, text, row, fault):
    path = _write(tmp_path, text)
    params = QuadrupleTankParams().to_tensordict()
    with pytest.raises(ScheduleError) as info:
        read_schedule_csv(path, params)
    message = str(info.value)
    assert f"row {row}" in message
    assert fault in message
    assert "sched.csv" in message


def test_read_schedule_csv_without_params_skips_reachability(tmp_path):
    rows = read_schedule_csv(_write(tmp_path, "time_s,h1_sp,h2_sp\n0,19.5,2\n"))
    assert rows.tolist() == [[0.0, 19.5, 2.0]]


def test_read_schedule_csv_missing_and_empty(tmp_path):
    with pytest.raises(ScheduleError, match="no such file"):
        read_schedule_csv(tmp_path / "nope.csv")
    with pytest.raises(ScheduleError, match="no data rows"):
        read_schedule_csv(_write(tmp_path, "time_s,h1_sp,h2_sp\n"))


def test_read_schedule_csv_accepts_a_byte_order_mark(tmp_path):
    # what spreadsheet programs write as "CSV UTF-8"
    path = tmp_path / "excel.csv"
    path.write_bytes("time_s,h1_sp,h2_sp\r\n0,12,14\r\n1800,9,12\r\n".encode("utf-8-sig"))
    rows = read_schedule_csv(path, QuadrupleTankParams().to_tensordict())
    assert rows.tolist() == [[0.0, 12.0, 14.0], [1800.0, 9.0, 12.0]]


def test_read_schedule_csv_refuses_a_file_over_the_limit(tmp_path):
    path = tmp_path / "huge.csv"
    with path.open("wb") as handle:  # sparse: over the limit without using the disk
        handle.write(b"time_s,h1_sp,h2_sp\n0,12,14\n")
        handle.truncate(MAX_SCHEDULE_BYTES + 1)
    with pytest.raises(ScheduleError, match=r"huge.csv.*the limit is 64 MiB"):
        read_schedule_csv(path)


@pytest.mark.parametrize(
    "text",
    [
        "time_s,h1_sp,h2_sp\n0,12,14\n\n1800,9,12\n",  # a blank line
        'time_s,h1_sp,h2_sp\n"0","12","14"\n1800,9,12\n',  # quoted values
        "time_s,h1_sp,h2_sp,note\n0,12,14,start\n1800,9,12,down\n",  # an extra column
    ],
    ids=["blank-line", "quoted", "extra-column"],
)
def test_fast_and_row_by_row_parsers_agree(tmp_path, text):
    from psvrl.envs.schedules import _header, _parse_fast, _parse_rows

    path = _write(tmp_path, text)
    with path.open(newline="") as handle:
        header = _header(path, handle)
        columns = [header.index(c) for c in ("time_s", "h1_sp", "h2_sp")]
        fast = _parse_fast(handle, columns)
    rows, lines = _parse_rows(path, columns)
    assert lines == [2, 4] if "\n\n" in text else lines == [2, 3]
    assert torch.equal(read_schedule_csv(path, QuadrupleTankParams().to_tensordict()), torch.from_numpy(rows))
    assert fast is None or (fast == rows).all()  # numpy's parser may decline a file, never read it otherwise


def test_long_schedule_is_read_whole_and_fast_path_checks_every_row(tmp_path):
    n = 20_000
    lines = ["time_s,h1_sp,h2_sp"] + [
        f"{5 * k},{12 if (k // 100) % 2 else 9},{14 if (k // 100) % 2 else 12}" for k in range(n)
    ]
    path = _write(tmp_path, "\n".join(lines) + "\n")
    params = QuadrupleTankParams().to_tensordict()
    rows = read_schedule_csv(path, params)
    assert rows.shape == (n, 3) and rows[-1, 0] == 5 * (n - 1)
    # one unreachable row at the very end is found and named by its line
    path.write_text("\n".join(lines) + "\n99999999,12,99\n")
    with pytest.raises(ScheduleError, match=f"row {n + 2}: setpoint .* not reachable"):
        read_schedule_csv(path, params)


# --------------------------------------------------------------------------- standard schedule
def test_standard_schedule_is_reachable_and_well_formed():
    params = QuadrupleTankParams().to_tensordict()
    points = torch.tensor([[h1, h2] for _t, h1, h2 in STANDARD_SCHEDULE])
    assert check_reachable(points, params.expand(len(points))).all()
    assert ReachableRegion().contains(points, params.expand(len(points))).all()
    # Its docstring: every point is a steady state of voltages inside 2.4-3.9 V.
    v = steady_state_voltages(points, params)
    assert ((v >= 2.4) & (v <= 3.9)).all()
    times = [t for t, _h1, _h2 in STANDARD_SCHEDULE]
    assert times[0] == 0.0 and all(b > a for a, b in itertools.pairwise(times))
    assert times[-1] < 1800 * 5.0  # every point acts within one 2.5 h episode


def test_check_reachable_rejects_unreachable():
    params = QuadrupleTankParams().to_tensordict()
    # In range; needs a negative pump voltage; a negative level; above the 20 cm rim.
    points = torch.tensor([[12.0, 14.0], [19.5, 2.0], [-1.0, 5.0], [25.0, 25.0]])
    assert check_reachable(points, params.expand(4)).tolist() == [True, False, False, False]
    # 19.9 cm is holdable, but not with a 10 % margin below the rim.
    full = torch.tensor([19.9, 19.9])
    assert bool(check_reachable(full, params)) and not bool(check_reachable(full, params, margin=0.9))


def test_read_schedule_csv_row_number_counts_blank_lines(tmp_path):
    # The bad value sits on line 4 of the file (line 3 is blank).
    path = _write(tmp_path, "time_s,h1_sp,h2_sp\n0,12,14\n\n1800,abc,12\n")
    with pytest.raises(ScheduleError, match="row 4"):
        read_schedule_csv(path)
