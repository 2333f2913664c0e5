"""What a cached result (an evaluation cell, a shared specular start search) depends on besides
its inputs and settings: the package's code and weights, as one digest stored in (and checked
against) every cached result."""
from __future__ import annotations

import functools
import hashlib
from pathlib import Path


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """sha1 (16 hex digits) of the package's Python sources and shipped weights, by their paths
    inside the package (so the same code in another folder or on another machine has the same
    digest)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha1()
    for f in sorted([*root.rglob("*.py"), *root.rglob("weights/*.pt")]):
        h.update(f.relative_to(root).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]
