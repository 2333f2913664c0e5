"""Folders as values: a unit of work returns its result folder as ``{relative path: bytes}``,
and inputs travel to workers without a shared file system the same way.

:func:`write_folder` is the driver's side: it builds the folder beside its destination and
renames it into place (:func:`mi_svbrdf.io.exr.swap_in_dir`), so a reader sees the whole folder
or none of it.
"""
from __future__ import annotations

import contextlib
import shutil
import tempfile
from pathlib import Path

from ..io import guard
from ..io.exr import swap_in_dir


def pack_folder(folder, include=None, exclude_hidden: bool = True) -> dict:
    """``{posix relative path: bytes}`` of every file under ``folder``.

    ``include``: top-level entries to take (None: all). Hidden folders (``.name``: staging,
    partial or old folders) are left out unless ``exclude_hidden=False``; hidden files (the
    guard's marker) are kept.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: folder not found")
    out = {}
    tops = [folder / n for n in include] if include is not None else sorted(folder.iterdir())
    for top in tops:
        if exclude_hidden and top.is_dir() and top.name.startswith("."):
            continue
        if not top.exists():
            raise FileNotFoundError(f"{top}: not found")
        files = [top] if top.is_file() else sorted(p for p in top.rglob("*") if p.is_file())
        for p in files:
            rel = p.relative_to(folder).as_posix()
            if exclude_hidden and any(part.startswith(".") for part in Path(rel).parts[:-1]):
                continue
            out[rel] = p.read_bytes()
    return out


def _safe(rel: str) -> Path:
    p = Path(rel)
    if p.is_absolute() or ".." in p.parts or not p.parts:
        raise ValueError(f"folder entry {rel!r}: not a relative path inside the folder")
    return p


def _entries(files: dict):
    if "blob" in files and "index" in files and not isinstance(files["blob"], bytes):
        blob = memoryview(files["blob"])
        for rel, (off, n) in files["index"].items():
            yield rel, blob[off:off + n]
    else:
        yield from files.items()


def unpack_folder(files: dict, folder) -> Path:
    """Write ``files`` (from :func:`pack_folder` or :func:`pack_blob`) under ``folder``
    (created); returns it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for rel, data in _entries(files):
        p = folder / _safe(rel)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    return folder


def write_folder(files: dict, out, overwrite: bool = False, finish=None) -> Path:
    """Write ``files`` as the folder ``out`` atomically: assembled in the guard's staging folder
    beside it, ``finish(staging folder)`` called last (e.g. to add the marker), then moved into
    place. An existing ``out`` is replaced only with ``overwrite`` (once the new one is
    complete); the caller has checked it with :func:`mi_svbrdf.io.guard.check_output`."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: exists; pass --overwrite to replace it")
    tmp = guard.staging_dir(out)
    try:
        unpack_folder(files, tmp)
        if finish is not None:
            finish(tmp)
        swap_in_dir(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


@contextlib.contextmanager
def local_folder(ref, sub: str | None = None):
    """A path to work in: ``ref`` itself when it is a path, else (a packed folder) a temporary
    copy removed afterwards. ``sub`` names a sub-folder of it to yield."""
    if isinstance(ref, (str, Path)):
        yield Path(ref) / sub if sub else Path(ref)
        return
    tmp = Path(tempfile.mkdtemp(prefix="mi_svbrdf-unit-"))
    try:
        unpack_folder(ref, tmp)
        yield tmp / sub if sub else tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def scratch_folder():
    """A temporary folder for a unit to write its result into before packing it."""
    tmp = Path(tempfile.mkdtemp(prefix="mi_svbrdf-out-"))
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def pack_blob(paths, root) -> dict:
    """Files as one array: ``{"blob": uint8 array, "index": {rel: (offset, size)}}``, read
    straight into the array (Ray stores a numpy array without a pickled copy, and workers read
    it in place). :func:`unpack_folder` writes it out again."""
    import numpy as np
    sizes = [p.stat().st_size for p in paths]
    blob = np.empty(sum(sizes), np.uint8)
    index, off = {}, 0
    for p, n in zip(paths, sizes):
        with open(p, "rb") as f:
            got = f.readinto(memoryview(blob)[off:off + n])
        if got != n:
            raise OSError(f"{p}: changed while being read")
        index[Path(p).relative_to(root).as_posix()] = (off, n)
        off += n
    return {"blob": blob, "index": index}


def pack_scan(scan_dir) -> dict:
    """A scan folder with every file its ``scan.json`` names (also those outside it, such as a
    benchmark object's ``../gt/``), relative to the files' common folder, as
    ``{"files": <pack_blob>, "scan": rel of the scan folder}``. :func:`local_scan` turns it back
    into a path."""
    import os
    from ..io.scan import load_scan
    scan = load_scan(scan_dir)
    root_scan = Path(scan.root).resolve()
    paths = [root_scan / "scan.json"] + sorted({scan.path(rel) for _, rel in scan.files()})
    common = Path(os.path.commonpath([str(p.parent) for p in paths]))
    return {"files": pack_blob(paths, common), "scan": root_scan.relative_to(common).as_posix()}


@contextlib.contextmanager
def local_scan(ref):
    """The scan folder of ``ref``: a path as it is, or a :func:`pack_scan` value unpacked into a
    temporary folder (removed afterwards)."""
    if isinstance(ref, (str, Path)):
        yield Path(ref)
        return
    with local_folder(ref["files"]) as tmp:
        yield tmp / ref["scan"] if ref["scan"] not in ("", ".") else tmp


class Finish:
    """The last step of writing a result folder (picklable, so a worker can do it): save the
    fingerprint ``fp`` (:mod:`mi_svbrdf.io.fingerprint`) when given, and the guard's marker
    naming ``command`` (and ``info``)."""

    def __init__(self, command: str, info: dict | None = None, fp: dict | None = None):
        self.command, self.info, self.fp = command, info, fp

    def __call__(self, tmp):
        from ..io import fingerprint
        if self.fp is not None:
            fingerprint.save(tmp, self.fp)
        guard.write_marker(tmp, self.command, self.info)


#: Key of the value a unit returns when it wrote its result itself (:func:`write_in_worker`).
WRITTEN = "__written__"


def write_in_worker(unit, dest, finish, overwrite, *args, **kwargs) -> dict:
    """Run ``unit(*args, **kwargs)`` and write the folder it returns to ``dest`` right there (on a
    shared file system, from the worker), atomically, with ``finish`` (see :func:`write_folder`
    for ``overwrite``); returns ``{WRITTEN: dest}``: only a few bytes travel back to the driver."""
    files = unit(*args, **kwargs)
    write_folder(files, dest, overwrite=overwrite, finish=finish)
    return {WRITTEN: str(dest)}
