"""The one error type users catch. A subclass of ValueError so `except ValueError` works too."""


class PdgpError(ValueError):
    """Invalid input or an unusable file; the message names the argument and what was expected."""
