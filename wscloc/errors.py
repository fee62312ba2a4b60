"""User-facing errors.

A `WsclocError` is bad input or a bad request from the user (a missing file, a malformed
pose, an impossible option).  The command line prints its message without a traceback and
exits with status 2.  An OSError (a missing file, a read-only folder, a full disk) is printed
the same way, with the path it names.  Anything else escaping to the command line is a bug.
"""


class WsclocError(Exception):
    """An error caused by the user's input; the message says what was wrong and where."""


def where(path, line: int | None = None) -> str:
    """Format a location for an error message: ``path`` or ``path:line``."""
    return f"{path}:{line}" if line is not None else str(path)


def os_error_text(error: OSError) -> str:
    """One line for an OSError: the path(s) it names and the system's reason."""
    names = [str(n) for n in (error.filename, error.filename2) if n is not None]
    reason = error.strerror or str(error)
    return f"{' -> '.join(names)}: {reason}" if names else reason
