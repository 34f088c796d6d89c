"""Errors of the identification package (each message names the input that is wrong)."""


class IdentError(ValueError):
    """Base class: identification cannot proceed with the inputs given."""


class DataError(IdentError):
    """The experiment data is unusable (missing/empty stream, NaN, unsorted stamps, too short)."""


class CalibrationError(IdentError):
    """A calibration (pulley) take or its hanging mass is unusable."""


class FitError(IdentError):
    """A fit specification is invalid (unknown parameter, bad bounds) or the fit failed."""
