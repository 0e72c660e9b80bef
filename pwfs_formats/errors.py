"""The one exception of the format readers: a bad model, calibration or dataset directory."""


class FormatError(ValueError):
    """A bad input directory; str() is one line naming the file (and the field)."""


class MissingFile(FormatError, FileNotFoundError):
    """A required file is absent. Also a FileNotFoundError, so callers that only know the
    operating system's error still catch it."""
