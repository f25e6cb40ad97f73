"""psvrl.files, psvrl.limits and psvrl.cli: metrics JSON that any parser reads, input and output paths
checked before any work, interrupted writes cleaned, sizes that take hours, bugs said as bugs."""

from __future__ import annotations

import json
import os

import pytest

from psvrl.cli import check_overrides, refusing
from psvrl.files import (
    OutputPathError,
    atomic_path,
    check_input_file,
    check_output_dir,
    metrics_json,
    remove_interrupted_writes,
)
from psvrl.limits import LIMITS, OPT_IN, check_size


def test_non_finite_numbers_become_null_and_are_listed():
    """Bare ``NaN`` or ``Infinity`` is not JSON (a strict parser refuses the whole file): each becomes
    ``null`` and ``non_finite`` names where it was; finite numbers and the rest are untouched."""
    text = metrics_json({"h1": {"mse": float("nan"), "iae": 2.5}, "rows": [1.0, float("inf")], "name": "pi"})
    data = json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))  # strict: no NaN
    assert data == {
        "h1": {"mse": None, "iae": 2.5},
        "rows": [1.0, None],
        "name": "pi",
        "non_finite": ["h1.mse", "rows[1]"],
    }
    assert "non_finite" not in json.loads(metrics_json({"h1": {"mse": 0.1}}))


def test_input_that_is_not_a_regular_file_is_named(tmp_path):
    (tmp_path / "dir.csv").mkdir()
    os.mkfifo(tmp_path / "pipe.csv")
    (tmp_path / "ok.csv").write_text("x\n")
    assert check_input_file(tmp_path / "ok.csv", "schedule") == tmp_path / "ok.csv"
    for name, words in (("gone.csv", "no such file"), ("dir.csv", "is a directory"), ("pipe.csv", "is a FIFO")):
        with pytest.raises(ValueError, match=words):
            check_input_file(tmp_path / name, "schedule")


def test_output_folder_checked_without_creating_anything(tmp_path):
    (tmp_path / "file").write_text("x")
    assert check_output_dir(tmp_path / "new") == tmp_path / "new"  # a new folder in an existing one
    assert check_output_dir(tmp_path / "a" / "b" / "c", parents=True) == tmp_path / "a" / "b" / "c"
    with pytest.raises(OutputPathError, match="does not exist"):
        check_output_dir(tmp_path / "a" / "b")  # its parent is missing: refused unless parents=True
    with pytest.raises(OutputPathError, match="is a file; give a folder"):
        check_output_dir(tmp_path / "file")
    with pytest.raises(OutputPathError, match="is a file, not a folder"):
        check_output_dir(tmp_path / "file" / "x" / "y", parents=True)
    with pytest.raises(OutputPathError, match="cannot create a file"):
        check_output_dir("/proc/psvrl-probe")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # no folder, no probe file left


def test_interrupted_writes_removed_and_nothing_else(tmp_path):
    kept = [tmp_path / "best.pt", tmp_path / "notes.tmp", tmp_path / ".hidden"]
    for path in kept:
        path.write_bytes(b"x")
    with atomic_path(tmp_path / "last.pt") as tmp:  # the name a write in progress has
        leftover = tmp.with_name(tmp.name.replace(".last.pt.", ".best.pt."))
        leftover.write_bytes(b"")  # what a SIGKILL before the rename leaves (no except runs then)
    assert remove_interrupted_writes(tmp_path) == [leftover]
    assert not leftover.exists() and all(path.exists() for path in kept)
    assert (tmp_path / "last.pt").exists()


def test_sizes_that_take_hours_ask_for_the_opt_in(monkeypatch):
    monkeypatch.delenv(OPT_IN, raising=False)
    check_size("episode_steps", LIMITS["episode_steps"][0])  # at the limit: fine
    with pytest.raises(ValueError, match=rf"task.episode_steps=1000001 is above 1,000,000 .*{OPT_IN}=1"):
        check_size("episode_steps", 1_000_001, option="task.episode_steps")
    monkeypatch.setenv(OPT_IN, "1")
    check_size("episode_steps", 10**9)


def test_an_unexpected_error_is_reported_as_a_bug(capsys):
    def broken():
        return {}["missing"]

    with pytest.raises(SystemExit) as exc:
        refusing(broken)
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "KeyError" in err and "this is a bug in psvrl" in err

    def refused():
        raise ValueError("x=3 is not allowed")

    with pytest.raises(SystemExit) as exc:
        refusing(refused)
    assert exc.value.code == 2
    assert capsys.readouterr().err == "error: x=3 is not allowed\n"


def test_non_ascii_outside_quotes_gets_the_remedy(capsys):
    check_overrides(["out='é.json'", "policy=pi", "--multirun"])  # quoted: Hydra reads it
    with pytest.raises(SystemExit) as exc:
        check_overrides(["policy=pi", "out=é.json"])
    assert exc.value.code == 2
    assert "write out='é.json'" in capsys.readouterr().err
