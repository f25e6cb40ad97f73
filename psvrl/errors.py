"""How a command reports a bug: the traceback, then one line saying it is a bug (exit status 1).

Refused input is :mod:`psvrl.cli`'s (one line, exit 2); what a command does not refuse is not
the user's fault, and the message says so. No psvrl import here, so that every module may use it.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import NoReturn, TypeVar

__all__ = ["TaskPackageError", "bug", "reporting_bugs"]


class TaskPackageError(RuntimeError):
    """An installed task package (entry point group ``psvrl.tasks``) that cannot be loaded: not a
    bug of psvrl nor of the command line; commands print its message and exit 1.

    It may be raised while a command's module is imported (its config registration lists the
    tasks), before any ``main`` can catch it: creating one installs a ``sys.excepthook`` that
    prints such an error uncaught as one line (other exceptions go to the hook before it).
    """

    def __init__(self, *args: object) -> None:
        super().__init__(*args)
        previous = sys.excepthook
        if getattr(previous, "_psvrl_task_package", False):
            return

        def hook(kind, value, tb) -> None:
            if isinstance(value, TaskPackageError):
                print(f"error: {value}", file=sys.stderr)
            else:
                previous(kind, value, tb)

        hook._psvrl_task_package = True
        sys.excepthook = hook


T = TypeVar("T")


def bug() -> NoReturn:
    """Print the exception being handled as a bug of psvrl (its traceback, then one line saying so); exit 1."""
    import traceback

    exc = sys.exc_info()[1]
    if isinstance(exc, TaskPackageError):
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(1)
    traceback.print_exc()
    kind = type(exc).__name__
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
