"""Thread counts inside library code, scoped: the caller's settings are back when a call returns.

Library functions take a thread count as a parameter (a config field) and apply it only for
their own duration; only the entry points (``mi_svbrdf.cli``) set process-wide counts.
"""
from __future__ import annotations

from contextlib import contextmanager


@contextmanager
def torch_threads(n: int):
    """Run the block with ``n`` torch intra-op threads (``n <= 0``: leave torch's setting)."""
    if not n or n <= 0:
        yield
        return
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)
