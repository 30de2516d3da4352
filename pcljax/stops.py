"""Stop requests of a host loop: the first SIGINT or SIGTERM asks the loop to stop after
the chunk in progress, a second SIGINT stops it at once; during a compile (in XLA, where
no Python handler runs) both end the process at once."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

from rich.console import Console


@contextlib.contextmanager
def stop_requests(console: Console, notice: str = "stopping after this chunk (a checkpoint "
                  "is saved)") -> Iterator[threading.Event]:
    """An event set by the first SIGINT/SIGTERM (which prints `notice`); the second SIGINT
    interrupts at once. Outside the main thread (where signals cannot be caught) the
    event is never set."""
    requested = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield requested
        return

    def handle(signum, frame):
        if requested.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt
        requested.set()
        console.print(f"[yellow]{notice}; Ctrl-C again to stop at once[/]")

    previous = {s: signal.signal(s, handle) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield requested
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


@contextlib.contextmanager
def stops_at_once() -> Iterator[None]:
    """Meanwhile SIGINT and SIGTERM take their default action, ending the process at
    once: a compile runs in XLA, where no Python handler is called before it returns.
    Outside the main thread nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, signal.SIG_DFL) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
