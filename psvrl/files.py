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
    "check_input_size",
    "check_output_path",
    "file_mode",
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
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputPathError(f"{what}={str(out)!r}: the folder {str(parent)!r} is not writable")
    # /proc, read-only mounts and the like pass os.access for root: try to create a file there
    try:
        fd, probe_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=parent)
    except OSError as exc:
        raise OutputPathError(
            f"{what}={str(out)!r}: cannot create a file in {str(parent)!r} ({exc.strerror})"
        ) from None
    os.close(fd)
    os.unlink(probe_name)
    return path


def check_input_size(path: str | Path, what: str, limit: int = MAX_CSV_BYTES) -> None:
    """Refuse an input file above ``limit`` bytes before reading it (``ValueError`` naming both)."""
    size = Path(path).stat().st_size
    if size > limit:
        raise ValueError(
            f"{what} {str(path)!r} is {size / 2**20:.1f} MiB; the limit is {limit // 2**20} MiB: keep the rows an "
            "episode needs"
        )
