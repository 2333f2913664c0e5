"""Fingerprints of a run's inputs and settings, so that ``--resume`` only continues a run that
would have produced the same arrays.

A fingerprint is a JSON-able dict::

    {"inputs": {"scan.json": [size, mtime_ns], "frames/000.exr": [size, mtime_ns], ...},
     "settings": {"frames": 25, "resolution": 128, "latent.iterations": 1000, ...}}

(or, with ``content=True``, ``[size, "sha256:<hex>"]`` per file: what ``evaluate`` records in
its cells, so that the same data in another folder or on another machine matches).

:func:`save` writes it into a checkpoint folder; :func:`check` compares the one there with the
current run's and raises :class:`ResumeError` naming every setting (by its flag when known) and
input file that differs::

    fp = fingerprint.of_scan(scan, settings=config.to_dict())
    fingerprint.check(state_dir, fp, flags={"resolution": "--res"})   # before any long work
    fingerprint.save(state_dir, fp)
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

#: File name of the fingerprint inside a checkpoint folder.
FILENAME = "fingerprint.json"


class ResumeError(ValueError):
    """Checkpoints that do not match the run asked for; the message names what differs."""


def flatten(d: dict, prefix: str = "") -> dict:
    """``{"latent": {"iterations": 5}}`` → ``{"latent.iterations": 5}`` (lists and scalars kept,
    everything JSON-normalised so that saved and fresh fingerprints compare equal)."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = json.loads(json.dumps(v, default=str))
    return out


def of_files(root, files, content: bool = False) -> dict:
    """``{relative path: [size, mtime_ns]}`` of ``files`` (relative to ``root``); a missing file
    is recorded as None. With ``content``, ``[size, "sha256:<hex>"]`` instead: the same bytes in
    another folder, copied or generated on another machine, give the same fingerprint."""
    root = Path(root)
    out = {}
    for rel in files:
        try:
            st = os.stat(root / rel)
            out[str(rel)] = [int(st.st_size), _sha256(root / rel) if content else int(st.st_mtime_ns)]
        except OSError:
            out[str(rel)] = None
    return out


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()


def by_content(inputs: dict) -> bool:
    """Whether an ``inputs`` fingerprint holds content digests (:func:`of_files` with
    ``content``) rather than modification times."""
    return isinstance(inputs, dict) and any(isinstance(v, list) and len(v) == 2 and isinstance(v[1], str)
                                            for v in inputs.values())


def of_scan(scan, settings: dict, content: bool = False) -> dict:
    """The fingerprint of a fit of ``scan`` (a :class:`~mi_svbrdf.io.scan.Scan` loaded from a
    folder) with ``settings`` (a nested dict of everything that shapes the arrays or the
    result, e.g. ``FitConfig.to_dict()``); ``content``: see :func:`of_files`."""
    files = ["scan.json"] + [rel for _, rel in scan.files()]
    return {"inputs": of_files(scan.root, files, content), "settings": flatten(settings)}


def save(state_dir, fp: dict) -> Path:
    """Write ``fp`` into ``state_dir`` (atomically)."""
    state_dir = Path(state_dir)
    state_dir.mkdir(parents=True, exist_ok=True)
    path = state_dir / FILENAME
    tmp = path.with_name(f".{FILENAME}.{os.getpid()}")
    tmp.write_text(json.dumps(fp, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)
    return path


def load(state_dir) -> dict | None:
    """The fingerprint saved in ``state_dir``, or None."""
    try:
        return json.loads((Path(state_dir) / FILENAME).read_text())
    except (OSError, ValueError):
        return None


def differences(saved: dict, current: dict, flags: dict | None = None) -> list:
    """Human-readable differences between two fingerprints: settings first (named by their
    flag when ``flags`` maps a setting key to one), then input files."""
    flags = flags or {}
    out = []
    s0, s1 = saved.get("settings", {}), current.get("settings", {})
    for k in sorted(set(s0) | set(s1)):
        if s0.get(k) != s1.get(k):
            name = flags.get(k, k)
            out.append(f"{name} was {_show(s0.get(k))}, now {_show(s1.get(k))}")
    f0, f1 = saved.get("inputs", {}), current.get("inputs", {})
    changed = [k for k in sorted(set(f0) | set(f1)) if f0.get(k) != f1.get(k)]
    for k in changed[:5]:
        what = "added" if k not in f0 else ("removed" if k not in f1 or f1[k] is None else "changed")
        out.append(f"input {k} {what}")
    if len(changed) > 5:
        out.append(f"{len(changed) - 5} more input files changed")
    return out


def _show(v) -> str:
    return "unset" if v is None else json.dumps(v)


def check(state_dir, current: dict, flags: dict | None = None, restart_hint: str = "--restart"):
    """Raise :class:`ResumeError` unless the checkpoints in ``state_dir`` were written with the
    fingerprint ``current``. The message names every differing setting and input."""
    saved = load(state_dir)
    if not isinstance(saved, dict):
        why = (f"their {FILENAME} is unreadable (truncated or not JSON)" if (Path(state_dir) / FILENAME).exists()
               else f"the checkpoints have no {FILENAME} (an older or foreign run)")
        raise ResumeError(f"{state_dir}: {why}; cannot tell what they were computed from: pass {restart_hint} "
                          "to start over")
    diff = differences(saved, current, flags)
    if diff:
        raise ResumeError(f"{state_dir}: cannot resume, the checkpoints were made with other settings: "
                          + "; ".join(diff) + f". Rerun with the original settings, or pass {restart_hint} "
                          "to start over")
