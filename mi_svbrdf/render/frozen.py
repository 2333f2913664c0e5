"""Calling ``dr.freeze`` recordings with Python's cyclic garbage collector paused.

A collection that starts inside a frozen function's call (while Dr.Jit records or replays it)
finalises unrelated Python objects there, and those may release Dr.Jit variables in the middle
of the recording. One CI run (session 16) aborted with "Fatal Python error: Aborted" while the
collector ran inside :meth:`mi_svbrdf.render.DeferredRenderer.loss_grad`'s frozen kernel.
:func:`call_frozen` defers any collection until the call returns; reference counting still
frees everything that is not in a cycle at once.
"""
from __future__ import annotations

import gc


def call_frozen(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` with the cyclic collector paused for the call (restored after,
    also on an exception; left alone when the caller had paused it)."""
    if not gc.isenabled():
        return fn(*args, **kwargs)
    gc.disable()
    try:
        return fn(*args, **kwargs)
    finally:
        gc.enable()
