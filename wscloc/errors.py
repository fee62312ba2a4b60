"""User-facing errors.

A `WsclocError` is bad input or a bad request from the user (a missing file, a malformed
pose, an impossible option).  The command line prints its message without a traceback and
exits with status 2.  Anything else escaping to the command line is a bug.
"""


class WsclocError(Exception):
    """An error caused by the user's input; the message says what was wrong and where."""


def where(path, line: int | None = None) -> str:
    """Format a location for an error message: ``path`` or ``path:line``."""
    return f"{path}:{line}" if line is not None else str(path)
