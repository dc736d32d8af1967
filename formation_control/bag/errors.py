"""The exceptions of the bag layer."""

__all__ = ['BagError', 'BagWriteError']


class BagError(Exception):
    """A bag cannot be opened or written (missing, not MCAP, unsupported, ...)."""


class BagWriteError(OSError):
    """Writing a bag failed (a full disk): what was written before stays readable."""

    def __init__(self, path, cause, dropped=0, what=None):
        self.cause = cause
        self.dropped = dropped
        reason = cause.strerror or str(cause)
        super().__init__(cause.errno, f"cannot write {what or 'the bag'} in '{path}': {reason}")
