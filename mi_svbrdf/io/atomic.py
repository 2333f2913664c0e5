"""Atomic writes: a file or a folder appears complete or not at all.

Every writer in the package goes through :func:`atomic_write` (files) or :func:`swap_in_dir`
(folders built in a temporary sibling).
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from .guard import honour_umask


def atomic_write(path, write) -> Path:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then rename it into place:
    the file appears complete or not at all."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix="." + path.stem + ".", suffix=path.suffix, dir=path.parent)
    except OSError as e:                # name the file asked for, not the temporary one
        raise type(e)(e.errno, e.strerror, str(path)) from None
    os.close(fd)
    tmp = Path(tmp)
    try:
        write(tmp)
        honour_umask(tmp, folder=False)          # mkstemp made it 0600
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def swap_in_dir(tmp, out) -> Path:
    """Move the finished folder ``tmp`` to ``out`` (same parent), replacing an existing ``out``
    only after the new one is complete: readers see the old folder or the new one, never a mix.

    ``tmp`` gets the umask's permissions first (``tempfile.mkdtemp`` made it 0700). Replacing
    is for outputs the guard (:func:`mi_svbrdf.io.guard.check_output`) has let through.

    ``--overwrite`` replaces only what the command wrote: files a user added to the old ``out``
    are copied into the new one (:func:`keep_user_files`), and the new folder's marker lists the
    files the command wrote."""
    tmp, out = Path(tmp), Path(out)
    if out.is_symlink():                # made while the command ran: the guard refuses one up front
        from .guard import OutputError
        raise OutputError(f"{out}: is a symbolic link; name the folder itself (a link is never "
                          "replaced by a folder)")
    honour_umask(tmp, folder=True)
    keep_user_files(out, tmp)
    if out.exists():
        trash = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, trash)
        os.replace(tmp, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp, out)
    return out


def keep_user_files(out, tmp) -> list:
    """Before ``tmp`` replaces ``out``: copy into ``tmp`` every file of ``out`` that the command
    did not write (not in the ``files`` list of its marker, :data:`mi_svbrdf.io.guard.MARKER`;
    for a folder whose marker has no list, every file ``tmp`` does not hold), then record in
    ``tmp``'s marker (when it has one) the files the command wrote. Returns the kept files
    (relative paths). A kept file that the new output also writes is refused
    (:class:`mi_svbrdf.io.guard.OutputError`): neither is lost."""
    from . import guard
    out, tmp = Path(out), Path(tmp)
    written = sorted(p.relative_to(tmp).as_posix() for p in tmp.rglob("*")
                     if (p.is_file() or p.is_symlink()) and p.name != guard.MARKER)
    kept = []
    if out.is_dir() and not out.is_symlink():
        old = guard.read_marker(out) or {}
        listed = set(old["files"]) if isinstance(old.get("files"), list) else None
        for p in sorted(out.rglob("*")):
            if not (p.is_file() or p.is_symlink()) or p.name == guard.MARKER:
                continue
            rel = p.relative_to(out).as_posix()
            if listed is None:
                if (tmp / rel).exists() or (tmp / rel).is_symlink():
                    continue
            elif rel in listed:
                continue
            elif (tmp / rel).exists():
                raise guard.OutputError(f"{out}: {rel} was added by you, and the new output writes a file "
                                        "of that name: move it out of the folder, then rerun")
            clash = next((q for q in (tmp / rel).parents if q != tmp and q.is_relative_to(tmp) and q.is_file()), None)
            if clash is not None:
                raise guard.OutputError(f"{out}: {clash.relative_to(tmp).as_posix()} is a folder you made where the "
                                        "new output writes a file: move it out of the folder, then rerun")
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(p, tmp / rel, follow_symlinks=False)
            kept.append(rel)
    if (tmp / guard.MARKER).is_file():
        guard.record_files(tmp, written)
    return kept


def json_safe(obj):
    """``obj`` with every NaN or Inf number replaced by None (JSON ``null``): a metric that
    could not be computed is ``null``, never ``NaN`` (which is not JSON). numpy scalars and
    arrays become Python numbers and lists."""
    import math
    import numpy as np
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def json_text(obj, default=None, **kw) -> str:
    """``json.dumps`` of :func:`json_safe` ``(obj)``: always valid JSON (``allow_nan=False``)."""
    import json
    return json.dumps(json_safe(obj), allow_nan=False, default=default, **kw)


def write_json(path, obj, indent: int | None = 1, default=None) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically (NaN and Inf written as ``null``)."""
    return write_text(path, json_text(obj, default=default, indent=indent) + "\n")
