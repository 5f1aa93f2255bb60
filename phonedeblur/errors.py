"""The one error hierarchy of phonedeblur.

Every message names what it is about: the file, topic, frame index, sample index or time.
"""


class PhonedeblurError(Exception):
    """Base of every error raised on purpose by phonedeblur."""


class ValidationError(PhonedeblurError, ValueError):
    """Data given to a model type is malformed (shape, order, non-finite values)."""


class RecordingError(PhonedeblurError):
    """A recording cannot be read or written as the recording format says."""


class UnsupportedVersionError(RecordingError):
    """A recording was written by a format version this reader does not understand."""


class GyroCoverageError(PhonedeblurError):
    """The gyro does not cover a requested time window (outside its span or a gap)."""


class SyncError(PhonedeblurError):
    """Gyro-camera synchronisation failed or is too uncertain to be used."""


class LinkError(PhonedeblurError):
    """The live link failed (port, framing, protocol version)."""


class ImportFormatError(PhonedeblurError):
    """A third-party recording to import is not what its format says."""


class AlignmentError(PhonedeblurError):
    """A helper frame could not be registered to the main frame (no usable homography)."""


class Cancelled(PhonedeblurError):
    """A long operation was cancelled by its caller's ``cancel()`` callback."""


__all__ = [
    "AlignmentError", "Cancelled", "GyroCoverageError", "ImportFormatError", "LinkError", "PhonedeblurError",
    "RecordingError", "SyncError", "UnsupportedVersionError", "ValidationError"
]
