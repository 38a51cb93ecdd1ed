"""The one exception tree of endoar.

Messages name the argument, the expected value and the actual one.
`ShapeError` is also a `ValueError`, so `except ValueError` keeps working.
"""


class EndoarError(Exception):
    """Base class of every error endoar raises on purpose."""


class ShapeError(EndoarError, ValueError):
    """An array has the wrong shape, dtype or non-finite values."""


class FrameError(EndoarError, ValueError):
    """A transform is not a valid rigid transform, or frames of a composition do not meet."""


class CalibrationError(EndoarError):
    """Input cannot determine a calibration (degenerate motion, rank deficiency, too few poses)."""


class RegistrationError(EndoarError):
    """Input cannot determine a registration (too few or collinear points, no overlap)."""


class DeviceError(EndoarError):
    """A device or stream failed (disconnect, malformed message, dropout)."""


class DataError(EndoarError, ValueError):
    """A file or record is missing, truncated or malformed."""
