"""A byte-exact picture of a directory tree, for tests that a refused command changed nothing."""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path

BIG = 8 * 2**20  # bytes


def snapshot(root: str | Path) -> dict[str, tuple]:
    """``{relative path: (kind, mode, sha256 or None)}`` of every file, folder and link under ``root``.

    Folders and files count (a new empty folder is a change, and so is a changed mode);
    modification times do not (a file rewritten with the same bytes is the same file), except
    for files above ``BIG`` bytes, which are compared by size and modification time.
    """
    root = Path(root)
    out: dict[str, tuple] = {}
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            path = Path(folder) / name
            rel = str(path.relative_to(root))
            info = path.lstat()
            if stat.S_ISLNK(info.st_mode):
                out[rel] = ("link", os.readlink(path), None)
            elif stat.S_ISDIR(info.st_mode):
                out[rel] = ("dir", stat.S_IMODE(info.st_mode), None)
            elif not stat.S_ISREG(info.st_mode):  # a FIFO, socket or device: reading it would block
                out[rel] = ("special", stat.S_IFMT(info.st_mode), stat.S_IMODE(info.st_mode))
            elif info.st_size > BIG:  # size and time stand in for the bytes of a large file
                out[rel] = ("file", stat.S_IMODE(info.st_mode), (info.st_size, info.st_mtime_ns))
            else:
                out[rel] = ("file", stat.S_IMODE(info.st_mode), hashlib.sha256(path.read_bytes()).hexdigest())
    return out


def changes(before: dict[str, tuple], after: dict[str, tuple]) -> list[str]:
    """What differs between two snapshots, one line a path (empty when nothing changed)."""
    lines = [f"added {p}" for p in sorted(set(after) - set(before))]
    lines += [f"removed {p}" for p in sorted(set(before) - set(after))]
    lines += [f"changed {p}" for p in sorted(set(before) & set(after)) if before[p] != after[p]]
    return lines
