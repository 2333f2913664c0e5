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
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def check_variant(name: str):
    """Refuse a ``--variant`` this Mitsuba build does not have, one that is not an RGB
    autodiff variant (the fit and the svbrdf plugins need ``*_ad_rgb``), or one whose Dr.Jit
    backend this machine lacks (``cuda_*`` without a CUDA device), without selecting it."""
    import drjit as dr
    import mitsuba as mi
    usable = [v for v in mi.variants() if v.endswith("_ad_rgb")]
    if name not in mi.variants():
        raise ValueError(f"--variant {name!r}: not available (have: {', '.join(usable)})")
    if name not in usable:
        raise ValueError(f"--variant {name!r}: mi-svbrdf needs an RGB autodiff variant: one of {', '.join(usable)}")
    backend = dr.JitBackend.CUDA if name.startswith("cuda") else dr.JitBackend.LLVM if name.startswith("llvm") else None
    if backend is not None and not dr.has_backend(backend):
        raise ValueError(f"--variant {name!r}: this machine has no {backend.name} backend for Dr.Jit "
                         f"({'no CUDA device' if backend == dr.JitBackend.CUDA else 'no LLVM library'}); "
                         "use llvm_ad_rgb")
    return mi


def set_variant(name: str = "llvm_ad_rgb"):
    """Select the Mitsuba variant for a CLI run and register the plugins."""
    mi = check_variant(name)
    mi.set_variant(name)
    import mi_svbrdf
    mi_svbrdf.register()
    return mi


# ------------------------------------------------------------------------------ the parser
class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` (its sub-command parsers too) whose message for a value that
    starts with ``-`` says what is wrong with it: argparse reads ``--iters -5,10`` or ``--light
    -1,0,2`` as a flag followed by an option and says only "expected one argument". The flag's
    own check of the value is reported when it refuses it, otherwise the ``--flag=VALUE``
    spelling that passes it."""

    def __init__(self, *args, **kwargs):
        self.flag_actions = {}                 # before argparse adds --help
        self.given_args = []
        super().__init__(*args, **kwargs)

    def add_argument(self, *args, **kwargs):
        action = super().add_argument(*args, **kwargs)
        for flag in action.option_strings:
            self.flag_actions[flag] = action
        return action

    def parse_known_args(self, args=None, namespace=None):
        import sys
        self.given_args = [str(x) for x in (sys.argv[1:] if args is None else args)]
        return super().parse_known_args(args, namespace)

    def error(self, message):
        super().error(self.explain(message))

    def explain(self, message: str) -> str:
        """``message``, or for "argument --F: expected one argument" followed on the command line
        by a value that starts with ``-``, what is wrong with that value."""
        import re
        m = re.fullmatch(r"argument (\S+): expected one argument", message)
        if not m:
            return message
        flags = m.group(1).split("/")
        args = self.given_args
        i = next((j for j, x in enumerate(args) if x in flags), None)
        if i is None or i + 1 >= len(args) or not re.match(r"-\.?\d", args[i + 1]):
            return message
        flag, value = args[i], args[i + 1]
        action = self.flag_actions.get(flag)
        check = getattr(action, "type", None)
        if callable(check):
            try:
                check(value)
            except (argparse.ArgumentTypeError, TypeError, ValueError) as e:
                why = str(e)
                return f"argument {flag}: {why}" + ("" if value in why else f", got {value}")
        return (f"argument {flag}: {value} starts with '-', so it reads as an option: write "
                f"{flag}={value}")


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


def check_image_out(out, inputs=(), overwrite: bool = False, command: str = "", flag: str = "--out"):
    """The output guard for an image (:func:`mi_svbrdf.io.exr.check_image_output`): .exr or
    .png, never an input, never inside another command's output folder, an existing file
    replaced only with ``--overwrite`` and only when mi-svbrdf wrote it."""
    from ..io.exr import check_image_output
    return check_image_output(out, inputs=inputs, overwrite=overwrite, flag=flag, command=command)


def weights_format(path) -> str | None:
    """The ``format`` entry of a torch checkpoint file (``"mi_svbrdf.prior/1"``,
    ``"mi_svbrdf.init_net/1"``), None when the file is not such a checkpoint (read with
    ``weights_only=True``: nothing is unpickled)."""
    import warnings
    try:
        import torch
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - any unreadable file is not ours
        return None
    fmt = ck.get("format") if isinstance(ck, dict) else None
    return fmt if isinstance(fmt, str) else None


def check_weights_out(out, command: str, fmt: str, overwrite: bool = False, flag: str = "--out"):
    """The output guard for training weights (``--out X.pt``): the rules of
    :func:`mi_svbrdf.io.guard.check_output_file`, and an existing file is replaced only with
    ``overwrite`` and only when it is a checkpoint that ``command`` writes (its ``format`` is
    ``fmt``); a user's file, or another command's weights, is never replaced."""
    from pathlib import Path
    from ..io import guard
    guard.check_output_file(out, suffixes=(".pt",), command=command, flag=flag)
    p = Path(out)
    if p.is_symlink() and not p.exists():
        raise guard.OutputError(f"{flag} {out}: is a broken symbolic link; remove it or name another file")
    if p.exists():
        if weights_format(p) != fmt:
            raise guard.OutputError(f"{flag} {out}: exists and is not weights that '{command}' wrote; it is "
                                    "never replaced, even with --overwrite: name a new file")
        if not overwrite:
            raise guard.OutputError(f"{flag} {out}: already exists; pass --overwrite to replace it, or name "
                                    "a new file")
    return p


def warn_threads(args):
    """Warn (on stderr) about ``--threads`` beyond 4 times the cores this process may use."""
    if getattr(args, "threads", 0):
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        if args.threads > 4 * cores:
            print(f"warning: --threads {args.threads} on {cores} cores: that many threads make the run much slower, "
                  "not faster (the result is the same at any thread count); 0 uses every core", file=sys.stderr)


def setup(args):
    """Pick ``args.variant`` and, when ``args.threads`` is set, the Dr.Jit and torch thread counts
    (warning about too many: :func:`warn_threads`)."""
    mi = set_variant(args.variant)
    if getattr(args, "threads", 0):
        warn_threads(args)
        import drjit as dr
        import torch
        dr.set_thread_count(args.threads)
        torch.set_num_threads(args.threads)
    return mi


#: Options that name what a command writes: each is locked for the whole run (``evaluate
#: --data``, whose default depends on ``--set``, is locked by the command itself).
OUTPUT_OPTIONS = ("out", "log_dir", "maps_out", "hist", "cache")


def lock_outputs(args, stack):
    """Hold the lock (:mod:`mi_svbrdf.io.lock`) of every output ``args`` names, in ``stack``
    (a :class:`contextlib.ExitStack`), for the whole command: a second writer into the same
    output is refused at once, naming the running one. An output the guard will refuse anyway
    (an empty name, a missing or read-only folder, a name too long, a place inside another
    command's output) is left to the guard's message, and no lock file is made there."""
    for key in OUTPUT_OPTIONS:
        val = getattr(args, key, None)
        if isinstance(val, str) and ".." in Path(val).parts:
            # 'a/b/../c' is a/c: named so from here on, so that no command makes the folder 'a/b'
            # on its way (a stray folder could stop another run writing a/b) and one lock covers both
            head, tail = os.path.split(val.rstrip(os.sep) or val)
            val = os.path.realpath(val) if tail in ("", ".", "..") else \
                os.path.join(os.path.realpath(head or "."), tail)
            setattr(args, key, val)
        lock_output(val, getattr(args, "command", ""), stack, flag="--" + key.replace("_", "-"))


def lock_output(val, command: str, stack, flag: str = "--out"):
    """Hold the lock of the one output ``val`` in ``stack`` (see :func:`lock_outputs`)."""
    from pathlib import Path
    from ..io import guard, lock
    if not isinstance(val, str) or not val.strip():
        return
    out = Path(val)
    lock.check_no_writer_above(out, flag)
    if out.name in ("", ".", "..") or not out.parent.is_dir():
        return
    if len(os.fsencode(out.name)) + guard.DERIVED_EXTRA > guard.name_max(out.parent):
        return
    if not os.access(out.parent, os.W_OK | os.X_OK):
        return
    folder, marker = guard.enclosing_output(out)
    if folder is not None and marker.get("command") != command:
        return                          # inside another command's output: the guard refuses it
    try:
        stack.enter_context(lock.hold(out, command=command, flag=flag))
    except lock.LockError:
        raise
    except OSError:
        return
