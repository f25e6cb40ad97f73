"""How every command refuses bad input: one line on stderr naming what is wrong, exit status 2.

The entry points (``psvrl.train``, ``evaluate``, ``record``, the run-directory guard) raise
``ValueError`` (a bad setting or file, :class:`~psvrl.envs.schedules.ScheduleError` among
them) or :class:`~psvrl.checkpoint.CheckpointError`; :func:`refusing` turns either into
:func:`refuse`, so a refused command never ends in a traceback.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import NoReturn, TypeVar

from psvrl.checkpoint import CheckpointError
from psvrl.errors import bug, reporting_bugs

__all__ = ["REFUSED", "bug", "check_overrides", "refuse", "refusing", "reporting_bugs", "with_override_check"]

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
    except Exception:  # noqa: BLE001 (not an input psvrl refuses: a bug, said as one)
        bug()


def check_overrides(argv: list[str]) -> None:
    """Refuse, with the remedy, a Hydra override that Hydra's grammar rejects for a non-ASCII character.

    Hydra's lexer takes letters outside ASCII only inside quotes (``out='é.json'``); unquoted it
    prints a lexer error that names neither the character nor the fix. Every other parse error is
    left to Hydra, whose message names the override.
    """
    overrides = [a for a in argv if "=" in a and not a.startswith("-")]
    if not overrides or all(a.isascii() for a in overrides):
        return
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    parser = OverridesParser.create()
    for arg in overrides:
        if arg.isascii():
            continue
        try:
            parser.parse_overrides([arg])
        except OverrideParseException:
            key, _, value = arg.partition("=")
            odd = "".join(dict.fromkeys(c for c in arg if not c.isascii()))
            refuse(
                f"override {arg!r}: Hydra reads the non-ASCII character(s) {odd!r} only inside quotes; write "
                f"{key}='{value}' (in a shell: \"{key}='{value}'\")"
            )


def with_override_check(main: Callable[..., T]) -> Callable[..., T]:
    """Wrap a ``@hydra.main`` entry point: :func:`check_overrides` on ``sys.argv`` before Hydra parses it."""

    @functools.wraps(main)
    def entry(*args, **kwargs):
        if not args and not kwargs:
            check_overrides(sys.argv[1:])
        return main(*args, **kwargs)

    return entry
