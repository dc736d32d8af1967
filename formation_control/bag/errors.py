"""The one exception of the bag layer."""

__all__ = ['BagError']


class BagError(Exception):
    """A bag cannot be opened or written (missing, not MCAP, unsupported, ...)."""
