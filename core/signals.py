"""Ctrl-C and SIGTERM during a write: deferred to points where stopping is safe.

Python runs a signal's handler between two bytecodes, wherever they are. In the middle of a write
that can be inside a callback of a storage library: h5py calls back into Python for every read,
write and seek of the file object an HDF5 file is written through, and for object cleanup. A
KeyboardInterrupt raised there cannot propagate: the library prints "Exception ignored", carries
on with a half-written file, and the process may finish with status 0 or crash at exit.

So while a dataset file is written (`deferred_signals`, entered by `atomic_path`), SIGINT and
SIGTERM only note their arrival. Writers call `deliver_pending` between chunks, where the
handler that was in place before is run (for Ctrl-C: a KeyboardInterrupt) so that the temporary
file is removed as after any failure, and `atomic_path` calls it once more just before the rename,
so that a write interrupted at its very end leaves nothing either. A signal whose disposition was
to be ignored stays ignored; one whose default action ends the process (SIGTERM outside the
command line) ends it, after the temporary file is removed.

Signals can only be handled in the main thread: elsewhere the deferral does nothing.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

DEFERRED = (signal.SIGINT, signal.SIGTERM)


class SignalExit(BaseException):
    """A deferred signal whose default action ends the process: raised at a safe point so that
    cleanup runs, then the signal is raised again with its default action."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


class _Deferral:
    """The handlers in place before the deferral, and the signals that arrived since."""

    def __init__(self) -> None:
        self.previous: dict[int, Any] = {s: signal.getsignal(s) for s in DEFERRED}
        self.pending: list[int] = []

    def note(self, signum: int, frame: FrameType | None) -> None:
        self.pending.append(signum)

    def deliver(self) -> None:
        """Run the earlier handler of each signal that arrived (first to last)."""
        while self.pending:
            signum = self.pending.pop(0)
            handler = self.previous[signum]
            if handler == signal.SIG_IGN:
                continue
            if callable(handler):
                handler(signum, None)
            else:  # SIG_DFL (or a handler not set from Python): the default action
                self.pending.clear()
                raise SignalExit(signum)


_active: _Deferral | None = None


@contextmanager
def deferred_signals() -> Iterator[None]:
    """Defer SIGINT and SIGTERM until `deliver_pending` or the end of the block, whichever comes
    first. Nested blocks share the outermost deferral; outside the main thread nothing is
    deferred."""
    global _active
    if _active is not None or threading.current_thread() is not threading.main_thread():
        yield
        return
    deferral = _Deferral()
    for signum in DEFERRED:
        signal.signal(signum, deferral.note)
    _active = deferral
    try:
        yield
        deferral.deliver()
    except SignalExit as exc:
        _restore(deferral)
        signal.raise_signal(exc.signum)  # the default action: the process ends here
        raise
    finally:
        _restore(deferral)


def _restore(deferral: _Deferral) -> None:
    global _active
    _active = None
    for signum, handler in deferral.previous.items():
        signal.signal(signum, handler if handler is not None else signal.SIG_DFL)


def deliver_pending() -> None:
    """At a safe point of a write: act on the signals that arrived (see the module docstring)."""
    if _active is not None:
        _active.deliver()


def _interrupt(signum: int, frame: FrameType | None) -> None:
    """SIGTERM as Ctrl-C, in the process that installed it; a child forked from it that did not
    set a handler of its own takes the default action, as it would have without this one."""
    if os.getpid() != _owner_pid:
        signal.signal(signum, signal.SIG_DFL)
        signal.raise_signal(signum)
        return
    raise KeyboardInterrupt


_owner_pid = 0


def sigterm_as_interrupt() -> Callable[[], None]:
    """Make SIGTERM stop the command line as Ctrl-C does (a KeyboardInterrupt: partial files
    removed, exit 130); returns the function that puts the earlier handler back. Nothing
    changes outside the main thread."""
    global _owner_pid
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    _owner_pid = os.getpid()
    previous = signal.signal(signal.SIGTERM, _interrupt)

    def restore() -> None:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)

    return restore
