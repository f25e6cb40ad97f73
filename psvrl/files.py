"""Files: one atomic writer for everything psvrl writes, and the output-path check every CLI runs first.

Every file a command writes goes through :func:`atomic_write` (or :func:`atomic_path` for
writers that want a file name, such as ``torch.save`` or Rerun): the data goes to a
temporary file in the destination folder, which is renamed over the destination only when
complete, so a crash or a refused command never leaves a half-written or truncated file.
Files get the ordinary mode ``0o666 & ~umask`` (``tempfile.mkstemp`` alone makes them private).

:func:`check_output_path` is what the entry points call on ``out=`` before any work, so a
path that cannot be written is refused at once, not after a whole episode ran.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "MAX_CSV_BYTES",
    "OutputPathError",
    "atomic_path",
    "atomic_write",
    "check_input_file",
    "check_input_size",
    "check_output_dir",
    "check_output_path",
    "file_mode",
    "remove_interrupted_writes",
]

# Input CSVs (schedules, ore profiles) above this are refused unread: an episode reads only
# its first rows, and 64 MiB is millions of rows (about 2.5 M of "time_s,h1_sp,h2_sp").
MAX_CSV_BYTES = 64 * 2**20


class OutputPathError(ValueError):
    """An output path that cannot be written: it names the path and why."""


def file_mode() -> int:
    """The mode of an ordinary new file under the process's umask."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on error it is removed.

    The destination's folder must exist (see :func:`check_output_path`); nothing is created
    above it.

    Example:
        >>> with atomic_path("model.pt") as tmp:  # doctest: +SKIP
        ...     torch.save(state, tmp)
    """
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        os.chmod(tmp, file_mode())
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def metrics_json(result: Any) -> str:
    """``result`` as JSON text that any parser reads: a non-finite number (NaN, an infinity; bare
    ``NaN`` is not JSON) becomes ``null``, and ``non_finite`` at the top level lists where each was
    (``"h1.mse"``), so that nothing reads as a number that is not one."""
    where: list[str] = []

    def clean(value: Any, path: str) -> Any:
        if isinstance(value, float) and not math.isfinite(value):
            where.append(path)
            return None
        if isinstance(value, dict):
            return {k: clean(v, f"{path}.{k}" if path else str(k)) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(v, f"{path}[{i}]") for i, v in enumerate(value)]
        return value

    cleaned = clean(result, "")
    if where and isinstance(cleaned, dict):
        cleaned["non_finite"] = where
    return json.dumps(cleaned, indent=2, allow_nan=False)


def atomic_write(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` atomically; returns ``path``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        if isinstance(data, bytes):
            tmp.write_bytes(data)
        else:
            tmp.write_text(data, encoding="utf-8")
    return path


def _probe_writable(folder: Path, what: str, out: str | Path) -> None:
    """Create and remove a file in ``folder`` (``os.access`` passes /proc and read-only mounts for root)."""
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputPathError(f"{what}={str(out)!r}: the folder {str(folder)!r} is not writable")
    try:
        fd, probe_name = tempfile.mkstemp(prefix=".psvrl.", suffix=".probe", dir=folder)
    except OSError as exc:
        raise OutputPathError(
            f"{what}={str(out)!r}: cannot create a file in {str(folder)!r} ({exc.strerror})"
        ) from None
    os.close(fd)
    os.unlink(probe_name)


def check_output_path(out: str | Path, *, what: str = "out", suffixes: tuple[str, ...] = ()) -> Path:
    """Check that ``out`` can be written as a file, before any work is done; returns it as a Path.

    The folder must already exist (a typo in it is refused, not created), be a folder and be
    writable; ``out`` itself must not be a folder. An existing file is fine: it is replaced
    atomically when the command ends.

    Raises:
        OutputPathError: naming ``what``, the value and the reason.
    """
    path = Path(out)
    if not str(out):
        raise OutputPathError(f"{what}='': give a file path")
    if suffixes and path.suffix not in suffixes:
        raise OutputPathError(f"{what}={str(out)!r}: the file must end in {' or '.join(suffixes)}")
    if path.is_dir():
        raise OutputPathError(f"{what}={str(out)!r} is a directory; give a file path inside it")
    parent = path.parent
    # walk up to the first existing ancestor, to say precisely what is wrong
    probe = parent
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if probe != parent:
        if probe.is_dir():
            raise OutputPathError(
                f"{what}={str(out)!r}: the folder {str(parent)!r} does not exist (create it first; psvrl does not "
                "create folders for output files)"
            )
        raise OutputPathError(f"{what}={str(out)!r}: {str(probe)!r} is a file, not a folder")
    if not parent.is_dir():
        raise OutputPathError(f"{what}={str(out)!r}: {str(parent)!r} is not a folder")
    _probe_writable(parent, what, out)
    return path


def check_output_dir(out: str | Path, *, what: str = "out", parents: bool = False) -> Path:
    """Check that ``out`` can be an output folder, before any work is done; returns it as a Path.

    An existing folder must be writable; a new one is created by the command later, in a folder
    that exists (``parents=False``: a typo above it is refused, not created) or, with
    ``parents=True`` (Hydra's run directories, ``outputs/DATE/TIME``), below the first existing
    folder on its path, which must be a folder and writable. Nothing is created here.

    Raises:
        OutputPathError: naming ``what``, the value and the reason.
    """
    path = Path(out)
    if not str(out):
        raise OutputPathError(f"{what}='': give a folder path")
    if path.exists():
        if not path.is_dir():
            raise OutputPathError(f"{what}={str(out)!r} is a file; give a folder")
        _probe_writable(path, what, out)
        return path
    probe = path.parent
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise OutputPathError(f"{what}={str(out)!r}: {str(probe)!r} is a file, not a folder")
    if not parents and probe != path.parent:
        raise OutputPathError(
            f"{what}={str(out)!r}: the folder {str(path.parent)!r} does not exist (create it first; psvrl creates "
            "only the output folder itself)"
        )
    _probe_writable(probe, what, out)
    return path


def check_input_file(path: str | Path, what: str) -> Path:
    """Refuse an input that is not a readable regular file (``ValueError`` naming it and what it is).

    A missing path says "no such file"; a directory, a FIFO, a socket or a device says which it
    is (a FIFO would block the command until something writes to it, a device would be read
    forever), before anything is opened.
    """
    import stat

    path = Path(path)
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise ValueError(f"{what} {str(path)!r}: no such file") from None
    except OSError as exc:
        raise ValueError(f"{what} {str(path)!r}: cannot be read ({exc.strerror})") from None
    if stat.S_ISREG(mode):
        if not os.access(path, os.R_OK):
            raise ValueError(f"{what} {str(path)!r}: the file is not readable")
        return path
    kind = (
        "a directory" if stat.S_ISDIR(mode)
        else "a FIFO (named pipe)" if stat.S_ISFIFO(mode)
        else "a socket" if stat.S_ISSOCK(mode)
        else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
        else "not a regular file"
    )  # fmt: skip
    raise ValueError(f"{what} {str(path)!r} is {kind}; give the path of a CSV file")


def check_input_size(path: str | Path, what: str, limit: int = MAX_CSV_BYTES) -> None:
    """Refuse an input file above ``limit`` bytes before reading it (``ValueError`` naming both)."""
    size = Path(path).stat().st_size
    if size > limit:
        raise ValueError(
            f"{what} {str(path)!r} is {size / 2**20:.1f} MiB; the limit is {limit // 2**20} MiB: keep the rows an "
            "episode needs"
        )


def remove_interrupted_writes(folder: str | Path) -> list[Path]:
    """Remove the temporary files of :func:`atomic_path` that an interrupted write left in ``folder``
    (``.NAME.XXXXXXXX.tmp``: a process killed between creating one and renaming it); returns them.

    Only for a folder one process owns (a resumed run's directory and its checkpoints): another
    process's write in progress would lose its temporary file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for path in sorted(folder.glob(".*.tmp")):
        if path.is_file() and not path.is_symlink():
            path.unlink()
            removed.append(path)
    return removed
