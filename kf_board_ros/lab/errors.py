"""Errors of the virtual lab (process side)."""
from __future__ import annotations


class LabError(RuntimeError):
    """Base class of the lab's errors; the message says what went wrong and where."""


class ChildStartError(LabError):
    """A child process could not be started (bad module, exec failure, duplicate name)."""


class ChildDiedError(LabError):
    """A child exited while the lab still needed it (name, exit code, last output lines)."""

    def __init__(self, name: str, command: str, returncode: int | None,
                 last_lines: list[str], context: str = '', role: str = '') -> None:
        self.name = name
        self.role = role
        self.command = command
        self.returncode = returncode
        self.last_lines = list(last_lines)
        how = describe_returncode(returncode)
        where = f' while {context}' if context else ''
        tail = '\n'.join(f'    | {line}' for line in self.last_lines) or '    | (no output)'
        what = f' ({role})' if role else ''
        super().__init__(f"child '{name}'{what} died unexpectedly{where} ({how}); command: "
                         f'{command}\n'
                         f'  last output of {name}:\n{tail}')


class ChildFailedError(LabError):
    """A run-to-completion child (identify, doctor) exited with a non-zero status."""

    def __init__(self, name: str, command: str, returncode: int | None,
                 last_lines: list[str]) -> None:
        self.name = name
        self.returncode = returncode
        self.last_lines = list(last_lines)
        tail = '\n'.join(f'    | {line}' for line in self.last_lines) or '    | (no output)'
        super().__init__(f"'{name}' failed ({describe_returncode(returncode)}); command: "
                         f'{command}\n  last output of {name}:\n{tail}')


class ChildTimeoutError(LabError):
    """A child did not reach an expected state (ready line, exit) in time."""


class Interrupted(LabError):
    """The lab received SIGINT or SIGTERM; every child has been (or is being) stopped."""

    def __init__(self, signum: int) -> None:
        import signal
        self.signum = signum
        super().__init__(f'interrupted by {signal.Signals(signum).name}')


class TruthError(LabError, ValueError):
    """The hidden truth of the lab cannot be built (bad effect id, bad parameters file)."""


class StageError(LabError):
    """A pipeline stage did not produce its output (the message names the stage and the file)."""


def describe_returncode(returncode: int | None) -> str:
    """Human description of a Popen return code (negative = killed by a signal)."""
    import signal
    if returncode is None:
        return 'still running'
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f'signal {-returncode}'
        return f'killed by {name}'
    return f'exit code {returncode}'
