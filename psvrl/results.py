"""Results pages that are checked against the commands that made them.

A Markdown page marks a table as the output of a command::

    <!-- results: python -m psvrl.compare --task cstr_servo --policies pi --heldout 4 -->
    | policy | schedule | C_A MSE [mol²/L²] | ... |
    |---|---|---|...|
    | pi | standard | 1.567e-04 | ... |
    <!-- /results -->

Between the markers stand the table lines (``|`` first) of the command's standard output,
verbatim. ``python -m psvrl.results check [PAGE ...]`` reruns every marked command of the
pages (default: ``docs/results/*.md`` and ``docs/adding_a_plant.md``) from the repository's
root and fails (exit 1) where a block differs from what its command prints now, with a diff;
``update`` writes the command's tables into the blocks instead (atomically, a page at a time);
``list`` prints the blocks and their commands without running them. ``--only TEXT`` keeps the
blocks whose command contains TEXT. ``check`` of the default pages also checks the README's
headline rows that cite a block's command: each of their figures must appear in the block
(:func:`summary_problems`; no run, and ``tests/test_results.py`` checks it on every test run).

Only ``python -m psvrl.*`` and ``python -m benchmarks.*`` commands are run (no shell: the
command is split by :func:`shlex.split`, ``python`` is this interpreter). A marked table must
come from a deterministic command; figures of wall time do not belong in a block. The figures
are float32 arithmetic printed to 4 significant digits: on another CPU a last digit may differ,
which ``check`` reports and ``update`` rewrites (a change to review, not a failure of psvrl).
"""

from __future__ import annotations

import argparse
import difflib
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from psvrl.files import atomic_path

__all__ = ["Block", "blocks", "check", "main", "run_block", "update"]

OPEN = re.compile(r"^<!-- results: (?P<command>.+?) -->\s*$")
CLOSE = "<!-- /results -->"
ALLOWED = ("psvrl", "benchmarks")
ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PAGES = ("docs/results/*.md", "docs/adding_a_plant.md")


class ResultsError(ValueError):
    """A page whose markers do not hold together, or a command that may not be run."""


@dataclass(frozen=True)
class Block:
    """One marked table: its page, the line of its opening marker (1-based), its command, its lines."""

    page: Path
    line: int
    command: str
    lines: tuple[str, ...]
    end: int  # index of the closing marker in the page's lines (the content starts at index ``line``)

    def argv(self) -> list[str]:
        """The command as an argument list for this interpreter; a ResultsError if it may not be run."""
        parts = shlex.split(self.command)
        if len(parts) < 3 or parts[0] != "python" or parts[1] != "-m" or parts[2].split(".")[0] not in ALLOWED:
            raise ResultsError(
                f"{self.page}:{self.line}: command {self.command!r} is not allowed: a block's command is "
                f"'python -m MODULE ...' with MODULE under {ALLOWED}"
            )
        return [sys.executable, *parts[1:]]


def blocks(page: Path) -> list[Block]:
    """The marked blocks of ``page``, in order; unclosed or nested markers are a ResultsError."""
    text = page.read_text(encoding="utf-8").splitlines()
    found, open_at = [], None
    for i, line in enumerate(text):
        match = OPEN.match(line)
        if match:
            if open_at is not None:
                raise ResultsError(f"{page}:{i + 1}: a results block opens inside the one of line {open_at[0] + 1}")
            open_at = (i, match["command"].strip())
        elif line.strip() == CLOSE:
            if open_at is None:
                raise ResultsError(f"{page}:{i + 1}: {CLOSE} closes no block")
            (j, command), open_at = open_at, None
            found.append(Block(page, j + 1, command, tuple(text[j + 1 : i]), i))
    if open_at is not None:
        raise ResultsError(f"{page}:{open_at[0] + 1}: the results block is never closed ({CLOSE})")
    return found


def tables(stdout: str) -> list[str]:
    """The Markdown tables of a command's output (its lines that start with ``|``), in order, one
    empty line between two tables."""
    out: list[str] = []
    gap = False
    for line in stdout.splitlines():
        if line.startswith("|"):
            if gap and out:
                out.append("")
            out.append(line.rstrip())
            gap = False
        else:
            gap = True
    return out


def run_block(block: Block, *, cwd: Path = ROOT, timeout: float = 1800.0) -> list[str]:
    """Run ``block``'s command; its table lines. A failed command is a ResultsError with its stderr's tail."""
    proc = subprocess.run(block.argv(), cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False)
    if proc.returncode != 0:
        raise ResultsError(
            f"{block.page}:{block.line}: {block.command!r} exited {proc.returncode}:\n{proc.stderr[-2000:]}"
        )
    lines = tables(proc.stdout)
    if not lines:
        raise ResultsError(f"{block.page}:{block.line}: {block.command!r} printed no Markdown table")
    return lines


def check(pages: list[Path], *, only: str | None = None, cwd: Path = ROOT) -> list[str]:
    """Rerun the blocks of ``pages``; the diffs of those that differ (empty: every block holds)."""
    diffs = []
    for page in pages:
        for block in blocks(page):
            if only is not None and only not in block.command:
                continue
            now = run_block(block, cwd=cwd)
            if list(block.lines) != now:
                diff = difflib.unified_diff(list(block.lines), now, f"{page}:{block.line}", block.command, lineterm="")
                diffs.append("\n".join(diff))
    return diffs


def update(pages: list[Path], *, only: str | None = None, cwd: Path = ROOT) -> int:
    """Write each block's command's tables into it; the number of blocks changed."""
    changed = 0
    for page in pages:
        text = page.read_text(encoding="utf-8").splitlines()
        replaced = []
        for block in blocks(page):
            if only is not None and only not in block.command:
                continue
            now = run_block(block, cwd=cwd)
            if list(block.lines) != now:
                replaced.append((block, now))
        for block, now in reversed(replaced):  # from the end, so the earlier indices hold
            text[block.line : block.end] = now
        if replaced:
            with atomic_path(page) as tmp:
                tmp.write_text("\n".join(text) + "\n", encoding="utf-8")
            changed += len(replaced)
    return changed


# a figure with a decimal point (1.04, 41,990.5, 0.2339), not a percentage (derived, not printed)
NUMBER = re.compile(r"(?<![\w.])-?\d[\d,]*\.\d+(?![\d.]|\s?%)")


def summary_problems(summary: Path, pages: list[Path]) -> list[str]:
    """Rows of ``summary``'s tables (the README's headline results) whose last cell names, in
    backticks, the command of a block of ``pages``: each figure of the row's other cells (a
    number with a decimal point) must appear in that block. The problems found (no run)."""
    by_command = {block.command: block for page in pages for block in blocks(page)}
    problems = []
    for i, line in enumerate(summary.read_text(encoding="utf-8").splitlines()):
        if not line.startswith("|"):
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        commands = re.findall(r"`([^`]+)`", cells[-1]) if cells else []
        block = next((by_command[c] for c in commands if c in by_command), None)
        if block is None:
            continue
        text = " ".join(block.lines)
        shown = {n.replace(",", "") for n in NUMBER.findall(text)}
        missing = [n for cell in cells[:-1] for n in NUMBER.findall(cell) if n.replace(",", "") not in shown]
        if missing:
            problems.append(
                f"{summary}:{i + 1}: {missing} are not in the block of {block.page}:{block.line} ({block.command})"
            )
    return problems


def _pages(names: list[str]) -> list[Path]:
    if names:
        pages = [Path(n) for n in names]
    else:
        pages = sorted({p for pattern in DEFAULT_PAGES for p in ROOT.glob(pattern)})
        if not pages:  # an installed wheel has no docs: nothing checked is not "every block holds"
            raise ResultsError(
                f"no results pages ({', '.join(DEFAULT_PAGES)}) beside psvrl here: give the pages to check"
            )
    missing = [str(p) for p in pages if not p.is_file()]
    if missing:
        raise ResultsError(f"no such page: {missing}")
    return pages


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m psvrl.results", description=__doc__.split("\n\n")[0])
    parser.add_argument("action", choices=("check", "update", "list"))
    parser.add_argument("pages", nargs="*", help="Markdown pages (default: docs/results/*.md, docs/adding_a_plant.md)")
    parser.add_argument("--only", default=None, help="only the blocks whose command contains this text")
    args = parser.parse_args(argv)
    try:
        pages = _pages(args.pages)
        if args.action == "list":
            for page in pages:
                for block in blocks(page):
                    block.argv()  # refused commands are named here too
                    print(f"{page}:{block.line}: {block.command}")
            return 0
        if args.action == "update":
            print(f"updated {update(pages, only=args.only)} block(s)")
            return 0
        diffs = check(pages, only=args.only)
        readme = ROOT / "README.md"
        if not args.pages and readme.is_file():
            diffs += summary_problems(readme, pages)
    except ResultsError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for diff in diffs:
        print(diff)
    print(f"{len(diffs)} block(s) differ from their commands" if diffs else "every block equals its command's output")
    return 1 if diffs else 0


if __name__ == "__main__":
    raise SystemExit(main())
