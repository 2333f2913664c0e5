"""Run independent units of work in-process or as Ray tasks, with one progress bar.

A :class:`Task` names a picklable top-level function and its arguments; an executor runs a list
of them and hands each :class:`Outcome` to the driver's ``on_done`` callback *in the driver
process*, as it arrives, so the driver writes every result itself (workers need no shared file
system). A failed task is reported in its outcome and never stops the others.

* :class:`InProcessExecutor` (the default) runs the tasks one after another in this process;
* :class:`ProcessExecutor` runs them in N local worker processes, N at a time (``--jobs N``);
* :class:`RayExecutor` runs each as a Ray task asking for ``num_cpus``/``num_gpus``, retried up
  to ``max_retries`` times when its worker process dies, cancelled after ``timeout`` seconds.

Ray is optional (``pip install 'mi_svbrdf[cluster]'``); this module imports it only when a
:class:`RayExecutor` is made. Large inputs shared by several tasks are wrapped in :class:`Shared`:
Ray stores them once in its object store, the in-process executor passes them through.
"""
from __future__ import annotations

import os
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable

#: The message of :class:`RayMissing` (``--ray`` without the extra installed).
INSTALL_HINT = ("--ray needs Ray, an optional extra of mi_svbrdf: pip install 'mi_svbrdf[cluster]' "
                "(or pip install ray==2.60.0)")


class RayMissing(RuntimeError):
    """Ray was asked for but is not installed."""


class UnitsFailed(ValueError):
    """Some units failed for good (the others were run and written); ``failures`` maps each
    failed unit's key to its error."""

    def __init__(self, what: str, failures: dict, total: int):
        self.failures = dict(failures)
        lines = "; ".join(f"{k}: {v}" for k, v in self.failures.items())
        super().__init__(f"{len(self.failures)} of {total} {what} failed ({lines})")


class TaskTimeout(RuntimeError):
    """A task ran longer than its executor's ``timeout``."""


@dataclass
class Task:
    """One unit of work."""

    key: str
    """Unique name, shown in the progress bar and the failure table."""
    fn: Callable
    """Top-level (picklable) function; its return value is the outcome's ``value``."""
    args: tuple = ()
    """Positional arguments; :class:`Shared` values are resolved before the call."""
    kwargs: dict = field(default_factory=dict)
    """Keyword arguments (plain values)."""
    num_cpus: float = 1
    """CPUs the task asks of Ray (its thread count)."""
    num_gpus: float = 0
    """GPUs the task asks of Ray (1 with a CUDA variant)."""


@dataclass
class Outcome:
    """What became of a task."""

    key: str
    """The task's key."""
    ok: bool
    """True when the function returned."""
    value: Any = None
    """Its return value (None on failure)."""
    error: str | None = None
    """One-line reason of a failure."""
    detail: str | None = None
    """Traceback (or Ray's error text) of a failure."""
    seconds: float = 0.0
    """Wall time from submission to completion, as seen by the driver."""
    retries: int = 0
    """Times the task was started again after its worker process died (Ray's retries)."""


class Shared:
    """An input shared by several tasks, made on first use by ``make()`` (e.g. a packed scan
    folder); a Ray executor puts it into the object store once and drops the driver's copy."""

    def __init__(self, make: Callable[[], Any]):
        self._make = make
        self._ref = None

    def resolve(self, put: Callable[[Any], Any]):
        if self._ref is None:
            self._ref = put(self._make())
        return self._ref

    def release(self):
        """Drop the stored value (made again if needed); called once no pending task uses it,
        so that Ray can free it from the object store."""
        self._ref = None


def _release_unused(pending_counts: dict, task):
    """Count down the :class:`Shared` inputs of a finished ``task``; release those now unused."""
    for a in task.args:
        if isinstance(a, Shared):
            pending_counts[id(a)] -= 1
            if pending_counts[id(a)] == 0:
                a.release()


def _shared_counts(tasks) -> dict:
    counts: dict = {}
    for t in tasks:
        for a in t.args:
            if isinstance(a, Shared):
                counts[id(a)] = counts.get(id(a), 0) + 1
    return counts


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}".rstrip(": ")


class _Bar:
    """One tqdm bar over all tasks: done / running / failed, with tqdm's ETA."""

    def __init__(self, total: int, desc: str, enabled: bool):
        from tqdm import tqdm
        self.bar = tqdm(total=total, desc=desc, unit="unit", disable=not enabled, dynamic_ncols=True)
        self.failed = 0
        self.running = 0

    def update(self, done: int = 0):
        self.bar.set_postfix_str(f"running {self.running}, failed {self.failed}", refresh=False)
        self.bar.update(done)
        self.bar.refresh()

    def write(self, text: str):
        self.bar.write(text)

    def close(self):
        self.bar.close()


class Executor:
    """Base class: ``run(tasks, on_done)`` → outcomes in task order."""

    #: True when workers may not see the driver's files (inputs are shipped as bytes).
    ships_files = False

    def run(self, tasks: list, on_done: Callable[[Task, Outcome], None] | None = None,
            progress: bool = True, desc: str = "units", keep_values: bool = True) -> list:
        """Run ``tasks``; ``on_done(task, outcome)`` in this process as each one ends. Returns
        the outcomes in task order, their values dropped after ``on_done`` unless
        ``keep_values`` (a driver that stored each result need not hold them all)."""
        raise NotImplementedError

    def close(self):
        """Release what the executor started (nothing for the in-process one)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _report(bar: _Bar, task: Task, out: Outcome, on_done):
    if not out.ok:
        bar.failed += 1
        bar.write(f"failed: {task.key}: {out.error}")
    if on_done is not None:
        try:
            on_done(task, out)
        except Exception as e:                 # the driver could not store it: a failure too
            if out.ok:
                bar.failed += 1
            out.ok, out.value = False, None
            out.error, out.detail = f"writing the result: {_one_line(e)}", traceback.format_exc()
            bar.write(f"failed: {task.key}: {out.error}")


def _interrupted() -> bool:
    from .. import interrupts
    return interrupts.seen()


class InProcessExecutor(Executor):
    """Run the tasks one after another in this process (no Ray).

    ``timeout`` (seconds, None: none) interrupts a task through ``SIGALRM`` when called from the
    main thread; a task stuck inside one long native call is stopped when that call returns.
    """

    def __init__(self, timeout: float | None = None):
        self.timeout = timeout

    def _call(self, task: Task):
        args = tuple(a.resolve(lambda v: v) if isinstance(a, Shared) else a for a in task.args)
        alarm = (self.timeout and threading.current_thread() is threading.main_thread()
                 and hasattr(signal, "setitimer"))
        if not alarm:
            return task.fn(*args, **task.kwargs)

        why = f"ran past the timeout of {self.timeout:g} s"
        fired = []

        def on_alarm(signum, frame):
            fired.append(True)
            raise TaskTimeout(why)
        old = signal.signal(signal.SIGALRM, on_alarm)
        signal.setitimer(signal.ITIMER_REAL, float(self.timeout))
        try:
            return task.fn(*args, **task.kwargs)
        except TaskTimeout:
            raise
        except Exception as e:          # the timeout, wrapped by native code it landed in (Dr.Jit's
            if fired:                   # frozen-function recording): still the timeout
                raise TaskTimeout(why) from e
            raise
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)

    def run(self, tasks, on_done=None, progress=True, desc="units", keep_values=True):
        bar = _Bar(len(tasks), desc, progress)
        counts = _shared_counts(tasks)
        outs = []
        try:
            for task in tasks:
                bar.running = 1
                bar.update()
                t = time.perf_counter()
                try:
                    out = Outcome(task.key, True, self._call(task))
                except Exception as e:
                    if _interrupted():         # an error raised while unwinding from Ctrl-C
                        raise KeyboardInterrupt from e
                    out = Outcome(task.key, False, None, _one_line(e), traceback.format_exc())
                out.seconds = time.perf_counter() - t
                bar.running = 0
                _report(bar, task, out, on_done)
                _release_unused(counts, task)
                if not keep_values:
                    out.value = None
                outs.append(out)
                bar.update(1)
        finally:
            bar.close()
        return outs


def _worker_env(env: dict):
    """Initializer of a :class:`ProcessExecutor` worker: its environment variables, set before any
    task imports torch or Dr.Jit."""
    os.environ.update(env)


def _call_in_process(timeout, fn, args, kwargs):
    """Body of every :class:`ProcessExecutor` task, in its worker process: ``fn(*args, **kwargs)``
    with the in-process executor's timeout (the worker's main thread runs it)."""
    return InProcessExecutor(timeout=timeout)._call(Task("", fn, args, kwargs))


class ProcessExecutor(Executor):
    """Run the tasks in ``jobs`` worker processes of this machine (no Ray), ``jobs`` at a time.

    The workers are started fresh (``spawn``) with ``env`` added to their environment (as
    :class:`RayExecutor`'s), see the driver's files (``ships_files`` False) and run each task with
    the in-process executor's ``timeout``; the driver hands each outcome to ``on_done`` as it
    arrives. A worker process that dies fails its task and those still queued, with that reason
    (no retry).
    """

    def __init__(self, jobs: int, timeout: float | None = None, env: dict | None = None):
        if int(jobs) < 1:
            raise ValueError(f"ProcessExecutor: jobs must be >= 1, got {jobs}")
        self.jobs, self.timeout, self.env = int(jobs), timeout, dict(env or {})
        self._pool = None

    def _start(self):
        if self._pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor
            self._pool = ProcessPoolExecutor(self.jobs, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_worker_env, initargs=(self.env,))
        return self._pool

    def run(self, tasks, on_done=None, progress=True, desc="units", keep_values=True):
        from concurrent.futures import FIRST_COMPLETED, wait
        bar = _Bar(len(tasks), desc, progress)
        counts = _shared_counts(tasks)
        outs: dict = {}
        pool = self._start()
        try:
            running, t0 = {}, {}
            for i, task in enumerate(tasks):
                args = tuple(a.resolve(lambda v: v) if isinstance(a, Shared) else a for a in task.args)
                fut = pool.submit(_call_in_process, self.timeout, task.fn, args, task.kwargs)
                running[fut], t0[fut] = i, time.perf_counter()
            while running:
                bar.running = min(len(running), self.jobs)
                bar.update()
                done, _ = wait(list(running), timeout=1.0, return_when=FIRST_COMPLETED)
                if _interrupted():
                    raise KeyboardInterrupt
                for fut in done:
                    i = running.pop(fut)
                    task = tasks[i]
                    try:
                        out = Outcome(task.key, True, fut.result())
                    except Exception as e:      # the task's own error, or its worker died
                        out = Outcome(task.key, False, None, _one_line(e), "".join(
                            traceback.format_exception(type(e), e, e.__traceback__)))
                    out.seconds = time.perf_counter() - t0[fut]
                    _report(bar, task, out, on_done)
                    _release_unused(counts, task)
                    if not keep_values:
                        out.value = None
                    outs[i] = out
                    bar.update(1)
        except BaseException:
            self.close(cancel=True)
            raise
        finally:
            bar.close()
        return [outs[i] for i in range(len(tasks))]

    def close(self, cancel: bool = False):
        """Stop the worker processes (``cancel``: drop the tasks not yet started)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=cancel)
            self._pool = None


def import_ray():
    """``import ray``, or :class:`RayMissing` with the install command."""
    try:
        import ray
    except ImportError:
        raise RayMissing(INSTALL_HINT) from None
    return ray


def _call_remote(fn, kwargs, *args):
    """Body of every Ray task: the top-level ``args`` arrive resolved from the object store."""
    return fn(*args, **kwargs)


def _call_counted(attempts, key, fn, kwargs, *args):
    """:func:`_call_remote`, first telling the ``attempts`` actor that an attempt of ``key``
    started (a retry after a dead worker runs this again)."""
    import ray
    ray.get(attempts.start.remote(key))
    return fn(*args, **kwargs)


class _Attempts:
    """A Ray actor counting the attempts of each task (the driver's record of retries)."""

    def __init__(self):
        self.counts = {}

    def start(self, key):
        self.counts[key] = self.counts.get(key, 0) + 1

    def get(self, key):
        return self.counts.get(key, 0)


class RayExecutor(Executor):
    """Run the tasks as Ray tasks.

    Args:
        address: None starts a local Ray instance with this machine's cores (``num_cpus``
            overrides); ``"auto"`` or ``"ray://host:port"`` joins a running cluster. When Ray is
            already initialised in this process (a test's cluster), it is used as it is.
        max_retries: retries of a task whose worker process died (Ray's ``max_retries``);
            exceptions raised by the task itself are not retried (a fit is deterministic).
        timeout: seconds a task may run (from its start on a worker slot) before it is
            cancelled and reported as failed; None: no limit.
        ships_files: True (default) when workers cannot see the driver's files: inputs travel
            through the object store. False on a shared file system (inputs passed as paths).
        num_cpus, object_store_memory: resources of a local instance (ignored when joining).
        env: environment variables of the workers (``runtime_env``).
    """

    def __init__(self, address: str | None = None, max_retries: int = 2, timeout: float | None = None,
                 ships_files: bool = True, num_cpus: int | None = None,
                 object_store_memory: int | None = None, env: dict | None = None):
        ray = import_ray()
        self.ray = ray
        self.max_retries = int(max_retries)
        self.timeout = timeout
        self.ships_files = bool(ships_files)
        self._started = False
        if not ray.is_initialized():
            kw = dict(include_dashboard=False, log_to_driver=True, configure_logging=False,
                      runtime_env={"env_vars": dict(env or {})})
            if address is None:         # "local": a new instance, even if another runs here
                kw.update(address="local", num_cpus=num_cpus or os.cpu_count(),
                          object_store_memory=object_store_memory)
            else:
                kw["address"] = address
            try:
                ray.init(**kw)
            except Exception as e:  # noqa: BLE001 - Ray raises many kinds: one line saying what to set
                raise ClusterError(connect_error(address, e)) from None
            self._started = True
        self._remote = ray.remote(_call_counted)
        self._attempts = None

    def capacity(self, task: Task) -> int:
        """How many tasks shaped like ``task`` the cluster runs at once."""
        res = self.ray.cluster_resources()
        n = int(res.get("CPU", 1) // max(task.num_cpus, 1e-9)) if task.num_cpus else 1 << 30
        if task.num_gpus:
            n = min(n, int(res.get("GPU", 0) // task.num_gpus))
        if n < 1:
            raise ValueError(f"the Ray cluster ({res.get('CPU', 0):g} CPUs, {res.get('GPU', 0):g} GPUs) "
                             f"cannot run a task asking for {task.num_cpus:g} CPUs and {task.num_gpus:g} GPUs")
        return n

    def _submit(self, task: Task):
        args = tuple(a.resolve(self.ray.put) if isinstance(a, Shared) else a for a in task.args)
        opts = dict(num_cpus=task.num_cpus, num_gpus=task.num_gpus, max_retries=self.max_retries,
                    retry_exceptions=False)
        if self._attempts is None:      # takes no CPU: never a unit's slot
            self._attempts = self.ray.remote(_Attempts).options(num_cpus=0).remote()
        return self._remote.options(**opts).remote(self._attempts, task.key, task.fn, task.kwargs, *args)

    def _retries(self, key) -> int:
        try:
            return max(0, int(self.ray.get(self._attempts.get.remote(key), timeout=30)) - 1)
        except Exception:  # noqa: BLE001 - the record is informative: never fail a unit over it
            return 0

    def run(self, tasks, on_done=None, progress=True, desc="units", keep_values=True):
        ray = self.ray
        bar = _Bar(len(tasks), desc, progress)
        counts = _shared_counts(tasks)
        outs: dict = {}
        pending = list(range(len(tasks)))[::-1]
        slots = self.capacity(tasks[0]) if tasks else 1
        running: dict = {}                       # ref -> (task index, submission time)
        try:
            while pending or running:
                # Submit no more than the cluster runs at once: "running" is then what runs, the
                # timeout counts from a task's start, and the driver holds few results at a time.
                while pending and len(running) < slots:
                    i = pending.pop()
                    running[self._submit(tasks[i])] = (i, time.perf_counter())
                bar.running = len(running)
                bar.update()
                wait = 1.0
                if self.timeout:
                    first = min(t for _, t in running.values())
                    wait = max(0.05, min(wait, first + self.timeout - time.perf_counter()))
                ready, _ = ray.wait(list(running), num_returns=1, timeout=wait)
                now = time.perf_counter()
                finished = []
                for ref in ready:
                    i, t0 = running.pop(ref)
                    try:
                        out = Outcome(tasks[i].key, True, ray.get(ref))
                    except Exception as e:
                        cause = getattr(e, "cause", None)
                        err = cause if isinstance(cause, BaseException) else e
                        out = Outcome(tasks[i].key, False, None, _one_line(err), str(e))
                    out.seconds = now - t0
                    out.retries = self._retries(tasks[i].key)
                    finished.append((i, out))
                if self.timeout:
                    for ref, (i, t0) in list(running.items()):
                        if now - t0 > self.timeout:
                            ray.cancel(ref, force=True)
                            running.pop(ref)
                            finished.append((i, Outcome(tasks[i].key, False, None,
                                                        f"TaskTimeout: ran past the timeout of {self.timeout:g} s",
                                                        seconds=now - t0)))
                for i, out in finished:
                    _report(bar, tasks[i], out, on_done)
                    _release_unused(counts, tasks[i])
                    if not keep_values:
                        out.value = None
                    outs[i] = out
                    bar.running = len(running)
                    bar.update(1)
                del finished, ready
        except BaseException:
            for ref in running:
                ray.cancel(ref, force=True)
            raise
        finally:
            bar.close()
        return [outs[i] for i in range(len(tasks))]

    def close(self):
        if self._started:
            self.ray.shutdown()
            self._started = False


class ClusterError(ConnectionError):
    """The driver cannot join the Ray cluster; the message says what to set."""


def connect_error(address, e: BaseException) -> str:
    """One line for a failed ``ray.init``: the address, Ray's first line, and the fix (token
    authentication, which ``ray start`` of Ray 2.60 turns on; ``ray[client]`` for ``ray://``)."""
    first = next((x.strip() for x in str(e).splitlines() if x.strip()), type(e).__name__)
    if len(first) > 200:
        first = first[:197] + "..."
    where = address or "local"
    hint = ("if the cluster uses token authentication, set RAY_AUTH_MODE=token and give this machine "
            "the cluster's token (the file ~/.ray/auth_token copied from the head node, or "
            "RAY_AUTH_TOKEN_PATH=FILE), the same on every node, then retry")
    if str(where).startswith("ray://") and ("client" in str(e).lower() or isinstance(e, ImportError)):
        hint = "ray:// needs Ray's client: pip install 'mi_svbrdf[cluster]' (ray[client]); " + hint
    return f"--ray {where}: cannot join the Ray cluster ({type(e).__name__}: {first}); {hint}"


def make_executor(ray_address: str | None | bool = False, jobs: int = 1, **kw) -> Executor:
    """The executor of a command line: ``ray_address`` False → in-process, or ``jobs`` > 1 local
    worker processes; None or ``"local"`` → a local Ray instance; ``"auto"``/``"ray://…"`` → join
    that cluster."""
    if ray_address is False:
        if jobs > 1:
            return ProcessExecutor(jobs, timeout=kw.get("timeout"), env=kw.get("env"))
        return InProcessExecutor(timeout=kw.get("timeout"))
    addr = None if ray_address in (None, "", "local") else ray_address
    return RayExecutor(addr, **kw)
