"""Stop signals as Ctrl-C: while a command runs, SIGTERM (and whatever else it names) raises
KeyboardInterrupt, so the command's own clean-up runs and its exit code can say which signal came."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


@contextlib.contextmanager
def signals_interrupt(signums: tuple[int, ...], received: list[int]) -> Iterator[None]:
    """While the block runs, each of `signums` appends itself to `received` and raises KeyboardInterrupt;
    the previous handlers come back after it. Outside the main thread, where no handler can be set,
    nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: object) -> None:
        received.append(signum)
        raise KeyboardInterrupt

    previous = {signum: signal.signal(signum, interrupt) for signum in signums}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
