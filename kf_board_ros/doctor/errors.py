"""Errors of the model doctor (each message names the input or step that failed)."""


class DoctorError(ValueError):
    """Base class: the diagnosis cannot proceed with the inputs given."""


class EffectError(DoctorError):
    """An unknown effect id or an invalid effect magnitude."""


class DiagnosisError(DoctorError):
    """A step of the diagnosis (fit, simulation, prediction) failed."""


class ReportWriteError(OSError):
    """The report files could not be written."""
