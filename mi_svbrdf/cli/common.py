"""What every command shares: the process settings of a CLI run, the Mitsuba variant, threads.

Importing this module (every ``mi_svbrdf.cli`` module does) sets ``OMP_WAIT_POLICY=PASSIVE``
unless the user set it: torch's OpenMP threads busy-wait after each parallel region by default;
in a fit they then steal the cores from the Dr.Jit kernels that run right after every decoder
call (measured: the decoder's forward+backward at 128² went from 62 ms to 1.25 s with a second
process running), and on a shared machine spinning made 2-thread prior training ~4x slower than
1 thread. It must be set before torch is first imported, so it lives here, in the entry point,
and never in library code.
"""
from __future__ import annotations

import argparse
import math
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def set_variant(name: str = "llvm_ad_rgb"):
    """Select the Mitsuba variant for a CLI run and register the plugins."""
    import mitsuba as mi
    if name not in mi.variants():
        raise SystemExit(f"error: --variant {name!r} is not available (have: {', '.join(mi.variants())})")
    mi.set_variant(name)
    import mi_svbrdf
    mi_svbrdf.register()
    return mi


# ------------------------------------------------------------------------------ numeric flags
def _number(kind, lo=None, hi=None, lo_open=False, name=None):
    """An argparse ``type`` for a finite ``kind`` (int or float) in [lo, hi] (or (lo, hi] with
    ``lo_open``): the flag is refused at parse time with its range."""
    def parse(text):
        try:
            v = kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'} "
                                             f"{describe_range(lo, hi, lo_open)}, got {text!r}") from None
        if (not math.isfinite(v) or (lo is not None and (v <= lo if lo_open else v < lo))
                or (hi is not None and v > hi)):
            raise argparse.ArgumentTypeError(f"must be {describe_range(lo, hi, lo_open)}, got {text!r}")
        return v
    parse.__name__ = name or kind.__name__
    return parse


def describe_range(lo=None, hi=None, lo_open=False) -> str:
    """``">= 1"``, ``"in [1, 64]"``, ``"> 0"`` ... for help texts and messages."""
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f"<= {hi:g}"
    return "finite"


def number_arg(p, *flags, kind=int, lo=None, hi=None, lo_open=False, help="", **kw):
    """``p.add_argument`` for a numeric flag validated at parse time; its range joins ``help``."""
    rng = describe_range(lo, hi, lo_open)
    return p.add_argument(*flags, type=_number(kind, lo, hi, lo_open), help=f"{help} (allowed: {rng})".strip(), **kw)


def vec3_type(text):
    """argparse ``type`` for ``X,Y,Z`` (three finite numbers)."""
    try:
        v = [float(x) for x in str(text).split(",")]
    except ValueError:
        v = []
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"expected three finite numbers 'X,Y,Z', got {text!r}")
    return tuple(v)


def param_type(text):
    """argparse ``type`` for ``NAME=VALUE`` (an XML ``<default>`` override)."""
    name, eq, value = str(text).partition("=")
    if not eq or not name.strip() or not name.strip().replace("_", "").isalnum() or value == "":
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE (e.g. lx=1.5), got {text!r}")
    return name.strip(), value


#: Upper bound of --threads (a typo guard; Dr.Jit and torch would accept more).
MAX_THREADS = 1024


def threads_arg(p, default=0, help="Dr.Jit/torch threads (0: all cores)"):
    number_arg(p, "--threads", lo=0, hi=MAX_THREADS, default=default, help=help)


def check_image_out(out, inputs=()):
    """Refuse an output image that is an input, a folder, or has an unknown suffix."""
    from pathlib import Path
    out = Path(out)
    if out.suffix.lower() not in (".exr", ".png"):
        raise ValueError(f"--out {out}: the image must end in .exr or .png")
    if out.is_dir():
        raise ValueError(f"--out {out}: is a folder; name an image file")
    for i in inputs:
        if i is not None and Path(os.path.realpath(i)) == Path(os.path.realpath(out)):
            raise ValueError(f"--out {out}: is the input {i}; name another file")


def load_scene_file(mi, path, **params):
    """``mi.load_file`` whose errors name the file (Mitsuba's parser message, first lines)."""
    try:
        return mi.load_file(str(path), **params)
    except Exception as e:
        msg = " ".join(str(e).split())
        raise SceneError(f"{path}: cannot load the scene: {msg}") from None


class SceneError(ValueError):
    """A scene XML Mitsuba's parser refused; the message names the file."""


def setup(args):
    """Pick ``args.variant`` and, when ``args.threads`` is set, the Dr.Jit and torch thread counts."""
    mi = set_variant(args.variant)
    if getattr(args, "threads", 0):
        import drjit as dr
        import torch
        dr.set_thread_count(args.threads)
        torch.set_num_threads(args.threads)
    return mi
