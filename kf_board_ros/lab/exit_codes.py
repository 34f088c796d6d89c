"""Exit status of the lab's commands (virtual_lab, real_lab) from the exception that ended a
stage: one table per command, read like ``except`` clauses (the first row that matches)."""
from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

from kf_board_ros.lab.errors import Interrupted

T = TypeVar('T')

BAD_INPUT = 2
STAGE_FAILED = 3
INTERRUPTED = 130


@dataclasses.dataclass(frozen=True)
class ExitCode:
    """The exit ``status`` for the exceptions ``errors``, their message on stderr as
    '<command>: ' + ``template`` with ``{err}`` the exception."""

    errors: tuple[type[BaseException], ...]
    status: int
    template: str

    def message(self, command: str, err: BaseException) -> str:
        """The stderr line of ``err`` for ``command``."""
        return f'{command}: ' + self.template.format(err=err)


def bad_input(*errors: type[BaseException]) -> ExitCode:
    """Bad options or inputs: 'error: ...', status 2."""
    return ExitCode(errors, BAD_INPUT, 'error: {err}')


def stage_failed(*errors: type[BaseException]) -> ExitCode:
    """A stage failed (a child died, a tool failed, an output is missing): status 3."""
    return ExitCode(errors, STAGE_FAILED, 'FAILED: {err}')


# Ctrl-C / SIGTERM during a run: every child is stopped, status 130
STOPPED = ExitCode((Interrupted,), INTERRUPTED, '{err}: stopping every child')


def guarded(command: str, table: Sequence[ExitCode], call: Callable[[], T]
            ) -> tuple[int, T | None]:
    """(0, call()), or (its status, None) when ``call`` raises an exception of the table's
    rows, whose message is printed on stderr. Other exceptions propagate."""
    try:
        return 0, call()
    except tuple(e for row in table for e in row.errors) as err:
        row = next(r for r in table if isinstance(err, r.errors))
        print(row.message(command, err), file=sys.stderr, flush=True)
        return row.status, None


def usage_error(command: str, message: Any) -> int:
    """Print '<command>: error: <message>' on stderr; return the bad-input status (2)."""
    print(f'{command}: error: {message}', file=sys.stderr, flush=True)
    return BAD_INPUT
