"""SIGTERM for the bridge's commands: stop at once and unwind (the `finally` blocks flush the
trace and close the transport), exit status 128 + 15.

The handler raises `Terminated` where the main thread is. Where that is inside a C callback
(pymunk's debug drawing while PushT renders, cffi) the exception is printed and dropped, so the
handler also records the request, and the step loop calls `check()` once a step.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

EXIT_STATUS = 128 + signal.SIGTERM

_requested = threading.Event()


class Terminated(BaseException):
    """SIGTERM arrived. A BaseException, as KeyboardInterrupt: `except Exception` clean-up paths
    (a video writer's fallback, a library's) must not swallow it."""


def on_sigterm(signum: int, frame: FrameType | None) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not interrupt the clean-up
    _requested.set()
    raise Terminated(f"signal {signum}")


def requested() -> bool:
    return _requested.is_set()


def check() -> None:
    """Raises `Terminated` if SIGTERM arrived (also when its first raise was dropped)."""
    if _requested.is_set():
        raise Terminated(f"signal {signal.SIGTERM.value}")


def clear() -> None:
    """Forgets a request (a command that runs in-process again, e.g. in tests)."""
    _requested.clear()
