"""Errors of the EV3 bridge core (codec, transports, link).

Every failure that comes from the wire or the brick is one of these, so callers (the motor driver
node, the emulator) can count a drop and stop the motor without catching anything broader.
"""


class Ev3Error(Exception):
    """Base class of all EV3 bridge errors."""


class ProtocolError(Ev3Error, ValueError):
    """A frame or parameter does not follow the EV3 direct-command protocol (length, type,
    encoding)."""


class CounterMismatchError(ProtocolError):
    """A reply echoes a message counter other than the one of the outstanding command."""

    def __init__(self, expected: int, received: int) -> None:
        super().__init__(f'reply counter {received} does not match command counter {expected}')
        self.expected = expected
        self.received = received


class ReplyStatusError(ProtocolError):
    """The brick answered DIRECT_REPLY_ERROR (0x04) or an unknown status byte."""

    def __init__(self, counter: int, status: int) -> None:
        super().__init__(f'direct command {counter} replied status 0x{status:02X} '
                         '(not DIRECT_REPLY 0x02)')
        self.counter = counter
        self.status = status


class TransportError(Ev3Error, OSError):
    """The byte link to the brick failed: cannot open, closed by the peer, I/O error."""


class TransportTimeoutError(TransportError, TimeoutError):
    """No (complete) answer from the brick within the deadline."""


class TransportUnavailableError(TransportError):
    """The transport cannot be used on this machine (e.g. the hidapi module is not installed)."""


class LinkError(Ev3Error, RuntimeError):
    """A link-level operation was refused (e.g. exchange while disconnected)."""
