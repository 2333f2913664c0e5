"""The entry point of a unit of work in a worker process (or in the driver, in-process).

:func:`run_unit` is what every executor task calls: it selects the Mitsuba variant and the
Dr.Jit/torch thread counts the unit asks for, then calls the unit. Like the CLI, and unlike the
library, it may set the variant: a fresh Ray worker has none. Setting both thread counts on every
call keeps a unit's numbers the same wherever it runs.
"""
from __future__ import annotations

import os


def setup_worker(variant: str | None, threads: int):
    """Variant + plugins + thread counts for one unit (idempotent). ``variant`` None keeps the
    active one; ``threads`` 0 keeps the current thread counts."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")   # before torch's first import
    import mitsuba as mi
    if variant is None:
        if mi.variant() is None:
            raise RuntimeError("run_unit: no Mitsuba variant is active and none was given")
        variant = mi.variant()
    if mi.variant() != variant:
        if variant not in mi.variants():
            raise ValueError(f"variant {variant!r} is not available on this worker "
                             f"(have: {', '.join(mi.variants())})")
        mi.set_variant(variant)
    import mi_svbrdf
    mi_svbrdf.register()
    if threads:
        import drjit as dr
        import torch
        dr.set_thread_count(int(threads))
        if torch.get_num_threads() != int(threads):
            torch.set_num_threads(int(threads))


def run_unit(unit, variant: str | None, threads: int, *args, **kwargs):
    """``unit(*args, **kwargs)`` after :func:`setup_worker` (``variant``, ``threads``)."""
    setup_worker(variant, threads)
    return unit(*args, **kwargs)
