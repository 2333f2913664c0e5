"""The output guard: what a command may write, replace and clean up, checked before any long work.

Every command that writes a folder (``fit``, ``scan-from-video``, ``generate``, ``evaluate``,
``demo``, ``train-*``, ``export``) goes through :func:`check_output` first, then builds its
output beside the destination (:func:`staging_dir`) and moves it into place
(:func:`mi_svbrdf.io.exr.swap_in_dir`), leaving a :data:`MARKER` inside::

    from mi_svbrdf.io import guard
    out = guard.check_output(args.out, inputs=[scan_dir], overwrite=args.overwrite,
                             command="fit")                    # refuses before any work
    tmp = guard.staging_dir(out)                                # .OUT.tmp-XXXX, umask honoured
    ...write into tmp...
    guard.write_marker(tmp, "fit", {"scan": str(scan_dir)})    # who wrote it
    swap_in_dir(tmp, out)

The rules (README, "Bad input"):

* the output may never be, contain, or sit inside an input (resolved real paths: symlinks and
  ``..`` count);
* a plain file at the output is refused, and so is a symbolic link at an output that is
  replaced whole (a folder swapped in, a single file): the link would be replaced and its
  target left as it was; a folder the command adds to (``into=True``) is written through a link;
* an existing folder is replaced (``overwrite=True``) only when it holds this tool's
  :data:`MARKER`; any other folder is refused, whatever the flags;
* ``into=True`` is for commands that add to a folder of their own (``generate`` adds objects to
  a set folder, ``evaluate`` fills its output folder): an existing folder is accepted when it is
  empty or holds the marker;
* a folder whose marker names another command is never written into or replaced, and no output
  (folder or file) may sit inside another command's output folder (:func:`check_not_inside_output`);
* a single output file (an image, weights: :func:`check_output_file`) follows the same rules; an
  existing image is replaced only with ``overwrite`` and only when this tool wrote it (its mark:
  :func:`mi_svbrdf.io.exr.is_tool_image`);
* the output's name, with the temporary and staging names derived from it, fits the file
  system's name limit (:func:`check_name_length`), checked before any work;
* leftovers of dead runs into the same output (``.OUT.tmp-*``, ``.OUT.old-*``, and the
  ``.OUT.partial`` checkpoints unless the run resumes from them) are removed by
  :func:`clean_leftovers`.

Folders and files are created with the permissions the user's umask allows, as ``mkdir`` and
``cp`` do (:func:`make_dir`, :func:`honour_umask`). One writer per output is the job of
:mod:`mi_svbrdf.io.lock` (the CLI holds the lock of every output for the whole command).
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

#: File inside every folder this tool writes, naming the command that wrote it.
MARKER = ".mi_svbrdf.json"
#: Value of the marker's ``tool`` key.
TOOL = "mi_svbrdf"


class OutputError(ValueError):
    """An output path that may not be written; the message names it, says why and what to do."""


# ---------------------------------------------------------------------- permissions
def umask() -> int:
    """The process umask (read without changing it for longer than a moment)."""
    m = os.umask(0o022)
    os.umask(m)
    return m


def honour_umask(path, folder: bool | None = None) -> Path:
    """Give ``path`` the mode a plain ``mkdir``/``open`` would (0777/0666 minus the umask).

    ``tempfile`` creates 0700 folders and 0600 files; call this before a staged file or folder
    is moved into place. ``folder=None`` looks at the path."""
    path = Path(path)
    if folder is None:
        folder = path.is_dir()
    os.chmod(path, (0o777 if folder else 0o666) & ~umask())
    return path


def honour_umask_tree(root) -> Path:
    """:func:`honour_umask` on ``root`` and everything below it (links are left alone)."""
    root = Path(root)
    mask = umask()
    for dirpath, _dirnames, filenames in os.walk(root):
        os.chmod(dirpath, 0o777 & ~mask)
        for f in filenames:
            p = os.path.join(dirpath, f)
            if not os.path.islink(p):
                os.chmod(p, 0o666 & ~mask)
    return root


def make_dir(path) -> Path:
    """``mkdir -p`` (the umask applies, as it does for ``mkdir``)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    return path


# ---------------------------------------------------------------------- names beside the output
def partial_dir(out) -> Path:
    """``.OUT.partial`` beside ``out``: the checkpoints of a run in progress (for ``--resume``)."""
    out = Path(out)
    return out.parent / f".{out.name}.partial"


def staging_dir(out) -> Path:
    """A new, empty ``.OUT.tmp-XXXX`` folder beside ``out`` to assemble the output in (umask
    honoured). Move it into place with :func:`mi_svbrdf.io.exr.swap_in_dir`."""
    out = Path(out)
    make_dir(out.parent)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    honour_umask(tmp, folder=True)
    return tmp


def leftovers(out, include_partial: bool = True) -> list:
    """Leftovers of earlier runs into ``out`` whose writer is no longer running, recognised by
    more than their name: ``.OUT.tmp-XXXXXXXX`` (a staging folder, :func:`staging_dir`'s eight
    random characters), ``.OUT.old-PID`` (an output a dead process was replacing: it holds a
    marker) and, when ``include_partial``, ``.OUT.partial`` when it is a checkpoint folder
    (:func:`is_checkpoint_folder`). A file or
    folder of those names that mi-svbrdf did not make is never counted (nor removed)."""
    import re
    out = Path(out)
    parent = out.parent
    if not parent.is_dir():
        return []
    name = re.escape(out.name)
    ours = (re.compile(rf"\.{name}\.tmp-[a-z0-9_]{{8}}"), re.compile(rf"\.{name}\.old-(\d+)"))
    found = []
    for pat, rx in zip((f".{out.name}.tmp-*", f".{out.name}.old-*"), ours):
        for p in parent.glob(pat):
            m = rx.fullmatch(p.name)
            if m is None or p.is_symlink() or not p.is_dir():
                continue
            if m.groups() and (_pid_alive(m.group(1)) or not (p / MARKER).is_file()):
                continue                    # running, or not a replaced output (ours hold a marker)
            found.append(p)
    if include_partial and is_checkpoint_folder(partial_dir(out)):
        found.append(partial_dir(out))
    return sorted(found)


def is_checkpoint_folder(path) -> bool:
    """``path`` is a checkpoint folder a fit made (``.OUT.partial``): a real folder holding the
    fit's ``fingerprint.json`` (or nothing, a fit stopped as it made it) and no marker of a
    command's output."""
    p = Path(path)
    if not p.is_dir() or p.is_symlink() or (p / MARKER).exists():
        return False
    names = {q.name for q in p.iterdir()}
    return not names or "fingerprint.json" in names


def _pid_alive(text: str) -> bool:
    try:
        pid = int(text)
    except ValueError:
        return False
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_leftovers(out, keep_partial: bool = False) -> list:
    """Remove the :func:`leftovers` of dead runs into ``out`` (the ``.OUT.partial`` checkpoints
    too, unless ``keep_partial``, as ``--resume`` wants). Returns what was removed."""
    gone = []
    for p in leftovers(out, include_partial=not keep_partial):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        gone.append(p)
    return gone


# ---------------------------------------------------------------------- the marker
def write_marker(folder, command: str, info: dict | None = None) -> Path:
    """Write :data:`MARKER` into ``folder``: which command (and version) wrote it, and when.
    ``info`` (JSON-serialisable) is kept beside, e.g. the inputs."""
    from ..version import __version__
    folder = Path(folder)
    d = {"tool": TOOL, "command": str(command), "version": __version__,
         "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if info:
        d["info"] = info
    path = folder / MARKER
    path.write_text(json.dumps(d, indent=1, default=str) + "\n")
    honour_umask(path, folder=False)
    return path


def record_files(folder, files) -> Path:
    """Add to the marker of ``folder`` the list of files (relative paths) that its command
    wrote: ``--overwrite`` later replaces only those and keeps whatever a user added."""
    path = Path(folder) / MARKER
    d = json.loads(path.read_text())
    d["files"] = sorted(str(f) for f in files)
    path.write_text(json.dumps(d, indent=1, default=str) + "\n")
    honour_umask(path, folder=False)
    return path


def read_marker(folder) -> dict | None:
    """The marker of ``folder`` as a dict, or None when it has none (or an unreadable one)."""
    p = Path(folder) / MARKER
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) and d.get("tool") == TOOL else None


def is_tool_output(folder) -> bool:
    """True when ``folder`` is a folder this tool wrote (it holds a valid :data:`MARKER`)."""
    return Path(folder).is_dir() and read_marker(folder) is not None


# ---------------------------------------------------------------------- names and nesting
#: Characters the longest name derived from an output's adds to it (``.OUT.tmp-XXXXXXXX``).
DERIVED_EXTRA = 14


def name_max(folder) -> int:
    """The file system's limit on one name in ``folder`` (its nearest existing ancestor)."""
    d = _real(folder)
    while not d.exists() and d != d.parent:
        d = d.parent
    try:
        return int(os.pathconf(d, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


def check_name_length(out, flag: str = "--out", extra: int = DERIVED_EXTRA) -> Path:
    """Refuse an output whose name, or the temporary and staging names derived from it
    (``.OUT.tmp-XXXXXXXX``, ``.OUT.partial``, ``.OUT.lock``), would pass the file system's name
    limit, before any work (not after a whole fit)."""
    out = Path(out)
    n, limit = len(os.fsencode(out.name)), name_max(out.parent)
    if n + extra > limit:
        raise OutputError(f"{flag} {out}: the name is {n} bytes long; the temporary names beside it "
                          f"would pass this file system's limit of {limit} bytes: use at most "
                          f"{limit - extra}")
    return out


def enclosing_output(path) -> tuple:
    """``(folder, marker)`` of the nearest folder above ``path`` that this tool wrote (it holds
    :data:`MARKER`), or ``(None, None)``."""
    real = _real(path)
    for d in real.parents:
        m = read_marker(d) if (d / MARKER).is_file() else None
        if m is not None:
            return d, m
    return None, None


def check_not_inside_output(out, command: str = "", flag: str = "--out", nest: bool = True) -> Path:
    """Refuse an output inside a folder that another command wrote (a fit result, a scan, an
    export ...): that command replaces its folder whole, and its readers trust every file in it.
    A command may write inside its own kind of folder (``demo`` its result, ``fit-batch`` its
    results) unless ``nest`` is False (``generate``: a set inside another set is refused)."""
    folder, marker = enclosing_output(out)
    if folder is not None and (not command or not nest or marker.get("command") != command):
        raise OutputError(f"{flag} {out}: is inside {folder}, the output of '{marker.get('command')}'; "
                          "write somewhere else (a command's output folder is never written into)")
    return Path(out)


def check_apart(out, folder, names=(), flag: str = "--out", folder_flag: str = "--log-dir",
                command: str = "") -> Path:
    """Refuse an output file ``out`` that is the folder ``folder`` the same command writes into,
    or one of the files ``names`` it writes there (compared as resolved real paths): one would
    overwrite the other. Call it before anything is written."""
    real, d = _real(out), _real(folder)
    what = f"'{command}'" if command else "the command"
    if real == d:
        raise OutputError(f"{flag} {out}: is the {folder_flag} folder too; name another file")
    for n in (*names, MARKER):
        if real == _real(Path(folder) / n):
            raise OutputError(f"{flag} {out}: is {Path(folder) / n}, a file {what} writes in "
                              f"{folder_flag}; name another file")
    return Path(out)


# ---------------------------------------------------------------------- the check
def check_output_file(out, inputs=(), flag: str = "--out", suffixes=None, overwrite: bool = False,
                      mine=None, command: str = "") -> Path:
    """Check a single output *file* (weights, an image) before any long work: not a folder,
    not an input, not inside another command's output folder, an allowed suffix, a writable
    folder, a name the file system takes.

    ``mine``: ``path -> bool``, True when this tool wrote the file (a PNG text chunk, an EXR
    header attribute: :func:`mi_svbrdf.io.exr.is_tool_image`). With it, an existing file is
    replaced only with ``overwrite`` and only when ``mine`` says so. Without it, replacing is the
    command's documented job (training writes its weights), so it is allowed."""
    out = Path(out)
    if not str(out).strip():
        raise OutputError(f"{flag} is empty: name a file")
    if suffixes and out.suffix == "" and out.name.lower() in suffixes:
        raise OutputError(f"{flag} {out}: has no file name before {out.name} (a hidden file); name it, e.g. "
                          f"render{out.name.lower()}")
    if suffixes and out.suffix.lower() not in suffixes:
        raise OutputError(f"{flag} {out}: must end in {' or '.join(suffixes)}")
    if out.is_dir():
        raise OutputError(f"{flag} {out}: is a folder; name a file")
    real = _real(out)
    for inp in inputs:
        how = _overlaps(real, _real(inp)) if inp is not None else None
        if how:
            raise OutputError(f"{flag} {out}: {how} the input {inp}; name another file (an input is never "
                              "replaced)")
    check_not_inside_output(out, command, flag)
    if out.is_symlink():
        if not out.exists():
            raise OutputError(f"{flag} {out}: is a broken symbolic link; remove it or name another file")
        raise OutputError(f"{flag} {out}: is a symbolic link (to {os.readlink(out)}); name the file "
                          "itself (a link is never replaced by a file)")
    if mine is not None:
        if out.exists():
            if not mine(out):
                raise OutputError(f"{flag} {out}: exists and was not written by mi-svbrdf; it is never "
                                  "replaced, even with --overwrite: name a new file")
            if not overwrite:
                raise OutputError(f"{flag} {out}: already exists; pass --overwrite to replace it, or name "
                                  "a new file")
    check_name_length(out, flag, extra=10)
    parent = real.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{flag} {out}: cannot write into {parent} (permission denied or not a folder)")
    return out


def is_log_folder(folder, names=("history.json", "summary.json", "loss.png", "loss_curve.png",
                                 "sheet.png", "heldout_sheet.png")) -> bool:
    """A training log folder written before markers existed: only the files training writes."""
    entries = {p.name for p in Path(folder).iterdir() if not p.name.startswith(".")}
    return bool(entries) and entries <= set(names)


def _real(p) -> Path:
    return Path(os.path.realpath(os.path.expanduser(str(p))))


def _overlaps(a: Path, b: Path) -> str | None:
    """How ``a`` (the output) overlaps ``b`` (an input), or None."""
    if a == b:
        return "is"
    if b.is_relative_to(a):
        return "contains"
    if a.is_relative_to(b) and b.is_dir():
        return "is inside"
    return None


def check_output(out, inputs=(), overwrite: bool = False, resume: bool = False,
                 command: str = "", into: bool = False, flag: str = "--out",
                 recognise=None, commands=None, nest: bool = True) -> Path:
    """Check that ``out`` may be written; call it before any long work. Returns ``Path(out)``.

    Args:
        out: the output folder.
        inputs: every file or folder the command reads (scan folder, its frames, the video,
            the collocated image, the mesh ...); ``out`` may not be, contain or sit inside
            any of them (compared as resolved real paths).
        overwrite: an existing output that this tool wrote may be replaced.
        resume: the run continues from ``.OUT.partial`` (an existing result still needs
            ``overwrite``).
        command: the command's name, for messages.
        into: the command adds to the folder (``generate``, ``evaluate``): an existing folder
            is fine when it is empty or this tool wrote it.
        flag: the option that named ``out``, for messages.
        recognise: optional ``folder -> bool``: True accepts an existing folder without a
            marker that the command knows as its own, written before markers existed (a set
            folder for ``generate``; for ``fit``, a folder holding nothing but a result's files:
            :func:`mi_svbrdf.io.result.is_legacy_result`). Keep it strict: one unknown file
            must make it False.
        commands: the commands whose existing output this one may add to or replace
            (default: ``command`` itself). A folder another command wrote is never written
            into or replaced: ``demo --out`` a fit result, ``fit-batch --out`` a result,
            ``fit --out`` an export are refused.
        nest: ``out`` may sit inside an output of ``command`` itself (see
            :func:`check_not_inside_output`); False refuses any enclosing output.

    Raises:
        OutputError: the output may not be written; the message says why and what to do.
    """
    raw = str(out)
    if not raw.strip():
        raise OutputError(f"{flag} is empty: name a folder")
    out = Path(out)
    real = _real(out)
    if real == Path(real.anchor):
        raise OutputError(f"{flag} {raw}: is the root folder; name a new folder")
    for inp in inputs:                  # first: the most specific reason (e.g. SCAN/frames/..)
        if inp is None:
            continue
        how = _overlaps(real, _real(inp))
        if how:
            raise OutputError(f"{flag} {raw}: {how} the input {inp}; write the output somewhere "
                              "else (the input is never replaced)")
    if out.name in ("", ".", "..") or real == _real(Path.cwd()) or _real(Path.cwd()).is_relative_to(real):
        raise OutputError(f"{flag} {raw}: is the current folder or one above it; name a new folder "
                          "(e.g. results/NAME)")
    home = _real(Path.home())
    if real == home or home.is_relative_to(real):
        raise OutputError(f"{flag} {raw}: is your home folder or one above it; name a new folder")
    if out.is_symlink() and not out.exists():
        raise OutputError(f"{flag} {raw}: is a broken symbolic link; remove it or name another folder")
    if out.is_symlink() and not into:
        raise OutputError(f"{flag} {raw}: is a symbolic link (to {os.readlink(out)}); name the folder "
                          "itself (a link is never replaced by a folder)")
    check_not_inside_output(out, command, flag, nest=nest)
    check_name_length(out, flag)
    if out.exists():
        if not out.is_dir():
            raise OutputError(f"{flag} {raw}: is a file, not a folder; name a folder "
                              "(an existing file is never replaced)")
        known = recognise is not None and recognise(out)
        marker = read_marker(out)
        accept = tuple(commands) if commands else ((command,) if command else ())
        if marker is not None and accept and marker.get("command") not in accept:
            raise OutputError(f"{flag} {raw}: is the output of '{marker.get('command')}'; "
                              f"'{command}' never writes into or replaces it: name a new folder")
        mine = marker is not None or (known and not into)
        empty = not any(out.iterdir())
        why = (f"its {MARKER} is unreadable or not mi-svbrdf's" if (out / MARKER).exists()
               else f"no {MARKER}")
        if into:
            if marker is None and (out / MARKER).exists():     # corrupt or foreign: never built on
                raise OutputError(f"{flag} {raw}: {out / MARKER} is unreadable or not mi-svbrdf's, so what "
                                  f"the folder holds is unknown; '{command or 'the command'}' adds nothing to it: "
                                  "name a new folder (or restore the file)")
            if not (mine or empty or known):
                raise OutputError(f"{flag} {raw}: exists and was not written by mi-svbrdf ({why}); "
                                  "name a new or empty folder")
        elif not mine:
            raise OutputError(f"{flag} {raw}: exists and was not written by mi-svbrdf ({why}); "
                              "it is never replaced, even with --overwrite: name a new folder")
        elif not overwrite:
            what = (read_marker(out) or {}).get("command") or "mi-svbrdf"
            raise OutputError(f"{flag} {raw}: already exists (written by '{what}'); pass --overwrite to replace it"
                              + (" or" if resume else ", or") + " name a new folder")
        listed = (marker or {}).get("files")
        for f in listed if isinstance(listed, list) else ():
            if (out / f).is_dir() and not (out / f).is_symlink():
                raise OutputError(f"{flag} {raw}: {out / f} is a folder you made where '{command or 'the command'}' "
                                  "writes a file; move it out of the folder, then rerun")
    parent = real.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{flag} {raw}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{flag} {raw}: cannot write into {parent} (permission denied)")
    if out.exists() and not os.access(real, os.W_OK | os.X_OK):
        raise OutputError(f"{flag} {raw}: cannot write into it (permission denied)")
    return out
