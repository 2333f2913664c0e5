"""The ``--ray`` options shared by ``evaluate``, ``generate`` and ``fit-batch``, and the
``fit-batch`` command itself."""
from __future__ import annotations

import os
import re
import sys

_ADDRESS = re.compile(r"^(auto|local|ray://[^\s]+|[A-Za-z0-9_.\-]+:\d+)$")


#: Memory a local worker of ``--jobs`` is given when the count is chosen for the user: a 256²
#: fit peaked at 0.8 GB resident (``benchmarks/bench_fit.py``, 2026-12-22), so this leaves room
#: for a larger scan and for the driver.
WORKER_BYTES = 2 << 30


def add_cluster_args(p, auto_jobs: bool = False):
    """``--ray [ADDRESS]``, ``--max-retries``, ``--timeout``, ``--jobs``, ``--shared-fs``.

    ``auto_jobs``: ``--jobs`` defaults to :func:`auto_jobs` (one unit per core) instead of 1."""
    g = p.add_argument_group("cluster (Ray)")
    g.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run every unit as a Ray task: no ADDRESS starts a local Ray with this "
                        "machine's cores; 'auto' or 'ray://host:port' joins a running cluster "
                        "(needs pip install 'mi_svbrdf[cluster]')")
    from .common import number_arg
    number_arg(g, "--max-retries", lo=0, hi=100, default=2, metavar="N",
               help="with --ray: retries of a unit whose worker died (default 2)")
    number_arg(g, "--timeout", kind=float, lo=0, lo_open=True, default=None, metavar="S",
               help="a unit running longer than S seconds is stopped and reported as failed")
    number_arg(g, "--jobs", lo=1, hi=256, default=None, metavar="N",
               help="without --ray: run N units at once in local worker processes, each on "
                    "--threads threads (default 1 per unit with N > 1); the results are those of "
                    "one process, since a fit is the same at any thread count (default: "
                    + ("one unit per core, each on one thread, or 1 with --ray or --threads)" if auto_jobs
                       else "1: the units one after another in this process)"))
    p.set_defaults(auto_jobs=auto_jobs)
    g.add_argument("--shared-fs", action="store_true",
                   help="with --ray: every node sees the driver's files at the same paths, so "
                        "inputs are passed as paths and each unit writes its result itself, "
                        "instead of both travelling through Ray's object store")


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def available_memory() -> int | None:
    """Bytes of memory available to new processes (``MemAvailable``), None where unknown."""
    try:
        for line in open("/proc/meminfo"):
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def auto_jobs(cores: int | None = None, memory: int | None = None) -> int:
    """Local worker processes chosen for the user: one per usable core (``cores``), at most one
    per :data:`WORKER_BYTES` of available memory (``memory``, bytes), at least 1."""
    n = usable_cores() if cores is None else int(cores)
    mem = available_memory() if memory is None else int(memory)
    if mem is not None:
        n = min(n, mem // WORKER_BYTES)
    return max(n, 1)


def jobs_of(a) -> int:
    """The ``--jobs`` a command line runs with: as given, else 1 where the command does not
    choose (or with ``--ray``, or with ``--threads``: the user chose the threads of one
    in-process unit), else :func:`auto_jobs`. Stored back into ``a.jobs`` (idempotent)."""
    jobs = getattr(a, "jobs", 1)
    if jobs is None:
        chosen = getattr(a, "auto_jobs", False) and a.ray is None and not getattr(a, "threads", 0)
        jobs = auto_jobs() if chosen else 1
        a.jobs = jobs
    return int(jobs)


def unit_threads(a) -> int:
    """Threads of one unit: ``--threads``, else 1 per Ray task or local worker (``--jobs`` > 1),
    all cores in-process."""
    if getattr(a, "threads", 0):
        return int(a.threads)
    return 1 if a.ray is not None or jobs_of(a) > 1 else (os.cpu_count() or 1)


def check_cluster_args(a):
    """Refuse a bad ``--ray`` address, and ``--ray`` without Ray installed (exit status 2 with
    the install command), before anything is written."""
    from ..cluster.executor import RayMissing, import_ray
    if a.ray is not None and getattr(a, "jobs", None) is not None and a.jobs > 1:
        raise ValueError("--jobs runs units in local processes, --ray as Ray tasks: give one of them")
    if a.ray is None:
        return
    if not _ADDRESS.match(a.ray):
        raise ValueError(f"--ray {a.ray!r}: expected no value, 'auto', 'ray://host:port' or "
                         "'host:port' (put --ray after the positional arguments)")
    try:
        import_ray()
    except RayMissing as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def executor_from_args(a):
    """The executor the command line asks for (see :func:`check_cluster_args`)."""
    from ..cluster.executor import RayMissing, make_executor
    check_cluster_args(a)
    if a.ray is None:
        return make_executor(False, jobs=jobs_of(a), timeout=a.timeout, env={"OMP_WAIT_POLICY": "PASSIVE"})
    try:
        return make_executor(a.ray, max_retries=a.max_retries, timeout=a.timeout,
                             ships_files=not a.shared_fs, env={"OMP_WAIT_POLICY": "PASSIVE"})
    except RayMissing as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def add_fit_batch(sub):
    p = sub.add_parser("fit-batch", help="fit many scans (in-process, or as Ray tasks with --ray)")
    p.add_argument("scans", nargs="+", metavar="SCAN", help="scan folders (or scan.json files)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder: one result folder per scan, and batch.json")
    from .fit import add_fit_args
    add_fit_args(p)
    p.add_argument("--overwrite", action="store_true",
                   help="replace results of other fits (a result of the same scan files and "
                        "settings is skipped: a rerun resumes)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_cluster_args(p)

    def run(a):
        from .fit import build_fit_config
        from ..cluster.batch import fit_batch
        cfg = build_fit_config(a)                 # validates --iters before any work
        threads = unit_threads(a)
        if a.ray is None:
            from .common import setup
            setup(a)
        try:
            with executor_from_args(a) as ex:
                rep = fit_batch(a.scans, a.out, cfg, ex, variant=a.variant, threads=threads,
                                overwrite=a.overwrite, progress=not a.quiet)
        except BaseException as e:
            from .. import interrupts
            if not interrupts.caused(e):
                raise
            raise KeyboardInterrupt(f"interrupted: the scans already fitted are kept in {a.out}; rerun the same "
                                    "command to fit the rest (they are skipped; the scan that was running starts "
                                    "over)") from None
        print(rep.table())
        print(f"{rep.count('fitted')} fitted, {rep.count('skipped')} already there, "
              f"{rep.count('failed')} failed in {rep.seconds:.1f} s; wrote {a.out}/batch.json")
        if rep.count("failed"):          # a unit's failure (a timeout, a bad input) is no bug: exit 2
            print(f"error: {rep.count('failed')} of {len(rep.rows)} scans failed (their reasons are in the "
                  f"table and in {a.out}/batch.json); rerun to retry them", file=sys.stderr)
            return 2
        return 0
    p.set_defaults(func=run)
