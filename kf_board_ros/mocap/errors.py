"""Exception types of the mocap subpackage (NatNet stream, Motive CSV takes)."""


class MocapError(Exception):
    """Base class of every error raised by kf_board_ros.mocap."""


class NatNetError(MocapError, ValueError):
    """A NatNet packet is malformed (truncated, wrong counts, wrong id, NaN, oversize)."""


class UnsupportedVersionError(NatNetError):
    """The NatNet bitstream version is outside what the codec parses (3.0 .. 4.x)."""


class NatNetTransportError(MocapError, OSError):
    """A socket of the NatNet client or emulator could not be opened or used."""


class MotiveCsvError(MocapError, ValueError):
    """A Motive CSV export is malformed or uses an option this importer does not support."""


class ConversionError(MocapError, RuntimeError):
    """Converting a take (and an encoder log) to a bag failed."""
