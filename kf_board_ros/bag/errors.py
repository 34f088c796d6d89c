"""Exceptions of the bag subpackage.

Every error names the bag (and the file or topic) it is about, so a user reading only the
message knows which recording is bad and why.
"""


class BagError(ValueError):
    """Base class: a recording cannot be used as asked."""


class BagReadError(BagError):
    """The bag (a file in it) does not exist, is not a rosbag2 bag, is truncated or corrupt."""


class BagCheckError(BagError):
    """The bag was read but its content fails validation (see ``report``)."""

    def __init__(self, message: str, report: object = None) -> None:
        super().__init__(message)
        self.report = report


class BagWriteError(OSError):
    """A bag cannot be created or written (path exists, unwritable, disk full, file too big)."""
