"""Ctrl-C that never lands inside a Dr.Jit kernel.

SIGTERM (``kill``, a batch system's time limit) is handled as Ctrl-C is: the same messages
(what is kept, how to resume), and the exit status 143 instead of 130 (:func:`exit_code`).

A ``KeyboardInterrupt`` raised while Dr.Jit is inside a frozen function or a kernel launch can
surface as a Dr.Jit ``RuntimeError`` (``FlatVariables::assign()`` ...) and leave its state
half-updated. Entry points (the CLI) call :func:`install`; from then on SIGINT

* inside a :func:`deferred` block (the optimisation loops) only sets a flag, and
  :func:`check` raises ``KeyboardInterrupt`` at the next safe point between iterations (a
  second Ctrl-C raises at once);
* elsewhere raises ``KeyboardInterrupt`` as usual, and stays pending, so that an interrupt that
  native code swallowed is raised again by the next :func:`check`.

:func:`seen` tells an error handler that a SIGINT arrived, so that an error Dr.Jit raised
while unwinding from it is reported as the interruption it is. Library code only calls
:func:`check` and :func:`deferred`, which do nothing when no handler is installed.
"""
from __future__ import annotations

import signal
from contextlib import contextmanager

_state = {"installed": False, "depth": 0, "pending": False, "seen": False, "signum": signal.SIGINT}


def _handler(signum, frame):
    _state["seen"] = True
    _state["signum"] = signum
    if _state["depth"] > 0 and not _state["pending"]:
        _state["pending"] = True
        return
    # Raise now, and stay pending: should native code swallow this KeyboardInterrupt (a Python
    # callback inside a Dr.Jit, torch or trimesh call), the next check() raises it again.
    _state["pending"] = True
    raise KeyboardInterrupt


def install():
    """Route SIGINT through this module, forgetting earlier interrupts (call from the main thread
    of an entry point, at the start of each run)."""
    signal.signal(signal.SIGINT, _handler)
    if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, _handler):   # never another tool's handler
        signal.signal(signal.SIGTERM, _handler)
    _state.update(installed=True, pending=False, seen=False, signum=signal.SIGINT)


def exit_code() -> int:
    """The exit status of a run that was interrupted: 128 + the signal (130 Ctrl-C, 143 SIGTERM)."""
    return 128 + int(_state["signum"])


def seen() -> bool:
    """True once a SIGINT (or SIGTERM) has arrived since :func:`install`."""
    return _state["seen"]


def caused(e: BaseException) -> bool:
    """True when ``e`` is, or came from, a Ctrl-C: a ``KeyboardInterrupt``, or an error raised
    after a SIGINT arrived (Dr.Jit unwinding from it). The one test of every "interrupted" message."""
    return isinstance(e, KeyboardInterrupt) or (isinstance(e, Exception) and seen())


def check():
    """Raise ``KeyboardInterrupt`` if a Ctrl-C was deferred: call between iterations."""
    if _state["pending"]:
        _state["pending"] = False
        raise KeyboardInterrupt


def defer_begin():
    """Start deferring Ctrl-C (pair with :func:`defer_end`; :func:`deferred` does both)."""
    _state["depth"] += 1


def defer_end():
    """Stop deferring Ctrl-C (once per :func:`defer_begin`)."""
    _state["depth"] = max(0, _state["depth"] - 1)


@contextmanager
def deferred():
    """Within this block a Ctrl-C waits for the next :func:`check` (or the block's end)."""
    defer_begin()
    try:
        yield
    finally:
        defer_end()
    if _state["depth"] == 0:
        check()
