"""How a command reports a bug: the traceback, then one line saying it is a bug (exit status 1).

Refused input is :mod:`psvrl.cli`'s (one line, exit 2); what a command does not refuse is not
the user's fault, and the message says so. No psvrl import here, so that every module may use it.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import NoReturn, TypeVar

__all__ = ["bug", "reporting_bugs"]

T = TypeVar("T")


def bug() -> NoReturn:
    """Print the exception being handled as a bug of psvrl (its traceback, then one line saying so); exit 1."""
    import traceback

    traceback.print_exc()
    kind = type(sys.exc_info()[1]).__name__
    print(
        f"error: psvrl failed with an unexpected {kind} (the traceback above): this is a bug in psvrl, not a "
        "refusal of your input; please report it with the command line",
        file=sys.stderr,
    )
    sys.exit(1)


def reporting_bugs(main: Callable[..., T]) -> Callable[..., T]:
    """Wrap a command's ``main``: an exception it does not refuse itself is reported by :func:`bug`."""

    @functools.wraps(main)
    def entry(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except Exception:  # noqa: BLE001
            bug()

    return entry
