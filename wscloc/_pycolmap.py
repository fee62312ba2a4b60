"""The one way wscloc imports pycolmap.

pycolmap's import installs glog's failure-signal handler, which takes over SIGTERM (and the
crash signals): a `kill` of a running `wscloc` then prints a stack dump and can leave the
process hung instead of stopping it.  The handlers Python had for SIGTERM and SIGINT are put
back after the import, so `kill` and Ctrl-C interrupt wscloc cleanly (finished outputs kept,
the current stage resumable)."""

from __future__ import annotations

import signal
import threading

_RESTORED = (signal.SIGTERM, signal.SIGINT)


def import_pycolmap():
    """``import pycolmap``, keeping this process's SIGTERM / SIGINT handlers."""
    main_thread = threading.current_thread() is threading.main_thread()
    saved = {s: signal.getsignal(s) for s in _RESTORED} if main_thread else {}
    import pycolmap

    for s, handler in saved.items():
        # None: a handler not installed from Python; SIG_DFL then is the closest to "as before"
        signal.signal(s, signal.SIG_DFL if handler is None else handler)
    return pycolmap
