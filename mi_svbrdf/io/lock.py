"""One writer per output: an advisory lock beside every output folder or file a command writes.

The lock is the file ``.OUT.lock`` beside ``OUT`` (so it covers ``OUT`` itself, its checkpoints
``.OUT.partial`` and its staging folders ``.OUT.tmp-*``), held with :func:`fcntl.flock` for the
whole run. It holds the holder's pid and command line, so that a second writer is refused at
once with one line naming the running process::

    from mi_svbrdf.io import lock
    with lock.hold(out, command="fit"):        # LockError (exit 2) when another run holds it
        ...write out, .out.partial ...

The kernel releases a ``flock`` when its process ends, however it ends (``kill -9`` included):
a lock file left by a dead process is taken over, with a note on stderr. The file is removed
when the lock is released. Within one process the lock is re-entrant (``fit`` takes it in the
CLI, and :func:`mi_svbrdf.fit.run.run_fit` again for library callers).
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shlex
import sys
import time
from pathlib import Path

#: Suffix of the lock file beside an output (``.OUT.lock``).
SUFFIX = ".lock"

_HELD: dict = {}          # real path of the lock file -> [fd, depth]


class LockError(ValueError):
    """The output is being written by another running process; the message names it."""


def lock_path(out) -> Path:
    """``.OUT.lock`` beside ``out``."""
    out = Path(out)
    return out.parent / f".{out.name}{SUFFIX}"


def _key(path: Path) -> str:
    return os.path.join(os.path.realpath(path.parent), path.name)


def read_holder(out) -> dict | None:
    """What the lock file of ``out`` says about its holder (``pid``, ``command``, ``started``),
    or None when there is none or it is unreadable."""
    try:
        d = json.loads(lock_path(out).read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def _describe(holder: dict | None) -> str:
    if not holder:
        return "another process"
    cmd = holder.get("command") or "?"
    return f"pid {holder.get('pid', '?')} ('{cmd}', since {holder.get('started', '?')})"


def _alive(pid) -> bool:
    try:
        os.kill(int(pid), 0)
    except (ValueError, TypeError, ProcessLookupError):
        return False
    except PermissionError:
        return True
    return True


def acquire(out, command: str = "", flag: str = "--out", quiet: bool = False, record: bool = True):
    """Take the lock of ``out`` (re-entrant within a process); returns a token for
    :func:`release`. Raises :class:`LockError` at once when another process holds it.
    ``record=False`` leaves the file's content alone."""
    path = lock_path(out)
    key = _key(path)
    if key in _HELD:
        _HELD[key][1] += 1
        return key
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(20):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise type(e)(e.errno, e.strerror, str(path)) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise LockError(f"{flag} {out}: is being written by {_describe(read_holder(out))}; wait for "
                            f"it to finish or stop it (lock {path})") from None
        except OSError:             # a file system without flock: fall back on the pid alone
            holder = read_holder(out)
            if holder and holder.get("pid") != os.getpid() and _alive(holder.get("pid")):
                os.close(fd)
                raise LockError(f"{flag} {out}: is being written by {_describe(holder)}; wait for it "
                                f"to finish or stop it (lock {path})") from None
        try:                        # the file we locked is still the one at the path
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:                # released and removed meanwhile: lock the new one
            os.close(fd)
            continue
        break
    else:
        raise LockError(f"{flag} {out}: cannot take the lock {path} (it keeps being replaced)")
    old = os.read(fd, 4096)
    prev = None
    if old.strip():
        try:
            prev = json.loads(old)
        except ValueError:
            prev = None
        if not (isinstance(prev, dict) and "pid" in prev):   # not ours: never truncated
            os.close(fd)
            raise LockError(f"{flag} {out}: {path} has the name of its lock file, but mi-svbrdf did not "
                            "write it; move it out of the way, then rerun")
    if not record:
        _HELD[key] = [fd, 1, path]
        return key
    if prev is not None and not quiet:
        print(f"note: took over the lock of {_describe(prev)} "
              f"on {out}: that process is no longer running", file=sys.stderr)
    line = shlex.join(["mi-svbrdf", *sys.argv[1:]] if command else sys.argv)
    info = {"pid": os.getpid(), "command": line if len(line) <= 300 else line[:297] + "...",
            "tool_command": command, "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, (json.dumps(info) + "\n").encode())
    _HELD[key] = [fd, 1, path]
    return key


def release(token):
    """Release a lock taken by :func:`acquire` (the file is removed at the last release)."""
    entry = _HELD.get(token)
    if entry is None:
        return
    entry[1] -= 1
    if entry[1] > 0:
        return
    fd, _, path = _HELD.pop(token)
    try:
        if os.fstat(fd).st_ino == os.stat(path).st_ino:
            os.unlink(path)          # while still holding it: a waiting process re-opens
    except OSError:
        pass
    os.close(fd)


@contextlib.contextmanager
def hold(out, command: str = "", flag: str = "--out", quiet: bool = False):
    """Hold the lock of ``out`` for the ``with`` block (see :func:`acquire`)."""
    token = acquire(out, command, flag, quiet)
    try:
        yield lock_path(out)
    finally:
        release(token)


def held_elsewhere(out) -> dict | None:
    """The holder (as :func:`read_holder`, ``{}`` when unreadable) of the lock of ``out`` when
    another process holds it now, else None. Only probes: the lock file is left as it is."""
    path = lock_path(out)
    if _key(path) in _HELD or not path.is_file():
        return None
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return read_holder(out) or {}
    except OSError:
        return None
    finally:
        os.close(fd)                # closing drops a lock we took
    return None


def check_no_writer_above(out, flag: str = "--out"):
    """Refuse ``out`` when a folder above it is being written by another running process (its
    ``.DIR.lock`` is held): that run replaces its folder whole and would find, or lose, ``out``."""
    real = Path(os.path.realpath(os.path.expanduser(str(out))))
    for d in real.parents:
        if d == d.parent:
            break
        holder = held_elsewhere(d)
        if holder is not None:
            raise LockError(f"{flag} {out}: is inside {d}, which {_describe(holder)} is writing; write "
                            "somewhere else, or wait for it to finish")
