"""How every command refuses bad input: one line on stderr naming what is wrong, exit status 2.

The entry points (``psvrl.train``, ``evaluate``, ``record``, the run-directory guard) raise
``ValueError`` (a bad setting or file, :class:`~psvrl.envs.schedules.ScheduleError` among
them) or :class:`~psvrl.checkpoint.CheckpointError`; :func:`refusing` turns either into
:func:`refuse`, so a refused command never ends in a traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import NoReturn, TypeVar

from psvrl.checkpoint import CheckpointError

__all__ = ["REFUSED", "refuse", "refusing"]

# What a command refuses with a message instead of a traceback.
REFUSED: tuple[type[BaseException], ...] = (ValueError, CheckpointError)

T = TypeVar("T")


def refuse(message: str) -> NoReturn:
    """Print ``error: message`` on stderr and exit with status 2."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def refusing(fn: Callable[..., T], *args, on_refusal: Callable[[], None] | None = None) -> T:
    """``fn(*args)``; a :data:`REFUSED` exception becomes :func:`refuse` (after ``on_refusal``)."""
    try:
        return fn(*args)
    except REFUSED as exc:
        if on_refusal is not None:
            on_refusal()
        refuse(str(exc))
