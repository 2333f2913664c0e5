"""Shared test setup.

The variant is chosen once per session: ``llvm_ad_rgb`` by default, or the one named by the
environment variable ``MI_SVBRDF_TEST_VARIANT`` (e.g. ``cuda_ad_rgb`` on a GPU machine). Tests
never depend on the order they run in; random inputs come from the seeded ``rng`` fixture.
"""
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")   # see mi_svbrdf/cli/common.py

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

VARIANT = os.environ.get("MI_SVBRDF_TEST_VARIANT", "llvm_ad_rgb")
mi.set_variant(VARIANT)
dr.set_thread_count(int(os.environ.get("MI_SVBRDF_THREADS", "2")))

import mi_svbrdf  # noqa: E402

mi_svbrdf.register()

#: Folder with the shared test data when the checkout sits next to ../shared (CI has it).
SHARED = os.path.normpath(os.path.join(os.path.dirname(__file__), "..", "..", "shared"))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def variant():
    return VARIANT


@pytest.fixture(scope="module", autouse=True)
def variant_caches_flushed():
    """The variant, with Dr.Jit's kernel and memory caches flushed after each test module, so
    that no module runs on kernels or allocations another one left behind."""
    yield VARIANT
    if os.environ.get("MI_SVBRDF_TEST_KEEP_CACHES"):
        return
    dr.sync_thread()
    dr.flush_kernel_cache()
    dr.flush_malloc_cache()


# ------------------------------------------------------------------ tests in a child process
# Ray's driver runs C++ threads inside the test process, and a crash there (an abort in its core
# worker, seen once in CI) would end the whole suite with no test named. Modules marked
# ``own_process`` therefore run in a child pytest: their results are reported here as usual, and
# a child killed by a signal is run once more for the tests it did not finish, with the crash
# shown as a warning (in the warnings summary, also under pytest-xdist). A test that fails is
# never rerun.

#: Set in the child: the file its reports go to, one JSON line each (``pytest_runtest_logreport``).
REPORT_LOG = "MI_SVBRDF_TEST_REPORT_LOG"
#: The most seconds one child may run.
CHILD_TIMEOUT_S = 1800


def pytest_configure(config):
    config.addinivalue_line("markers", "own_process: the module's tests run in a child pytest, whose crash "
                                       "cannot end the suite (see tests/conftest.py)")
    config.stash[_RESULTS] = {}


_RESULTS = pytest.StashKey[dict]()


@pytest.hookimpl(trylast=True)
def pytest_runtest_logreport(report):
    path = os.environ.get(REPORT_LOG)
    if path:                                     # in a child: hand the report to the parent
        import json
        cfg = _CHILD_CONFIG[0]
        data = cfg.hook.pytest_report_to_serializable(config=cfg, report=report)
        with open(path, "a") as fh:
            fh.write(json.dumps(data) + "\n")


_CHILD_CONFIG = []


@pytest.hookimpl(tryfirst=True)
def pytest_sessionstart(session):
    _CHILD_CONFIG[:] = [session.config]


def _run_child(config, nodeids: list) -> tuple[dict, object]:
    """Run ``nodeids`` in a child pytest; ``({nodeid: [report data]}, CompletedProcess)``."""
    import json
    import subprocess
    import sys
    import tempfile
    with tempfile.TemporaryDirectory(prefix="mi_svbrdf_child_") as tmp:
        log = os.path.join(tmp, "reports.jsonl")
        env = {**os.environ, REPORT_LOG: log}
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--rootdir", str(config.rootpath),
               *nodeids]
        try:
            proc = subprocess.run(cmd, cwd=config.rootpath, env=env, capture_output=True, text=True,
                                  stdin=subprocess.DEVNULL,  # an xdist worker talks to its controller on stdin
                                  timeout=CHILD_TIMEOUT_S)
        except subprocess.TimeoutExpired as e:
            proc = subprocess.CompletedProcess(cmd, -9, e.stdout or "", (e.stderr or "") +
                                               f"\n[child pytest stopped after {CHILD_TIMEOUT_S} s]")
        got = {}
        if os.path.exists(log):
            with open(log) as fh:
                for line in fh:
                    data = json.loads(line)
                    got.setdefault(data["nodeid"], []).append(data)
    return got, proc


def _crash_excerpt(text: str) -> str:
    """What tells a crash apart: the lines before Python's "Fatal Python error" (a native
    library's own message, e.g. Ray's "Check failed") and the stack under it (the test that
    ran), else the output's end."""
    at = text.find("Fatal Python error")
    return text[max(0, at - 2000):at + 3000] if at >= 0 else text[-5000:]


def _finished(reports: list) -> bool:
    return any(r.get("when") == "teardown" for r in reports)


def _plain_id(item) -> str:
    """The node id a child pytest knows ``item`` by: pytest-xdist's ``--dist loadgroup`` appends
    ``@<group>`` of an ``xdist_group`` mark to the id, which a fresh pytest cannot collect."""
    nid = item.nodeid
    mark = item.get_closest_marker("xdist_group")
    if mark is not None:
        group = mark.args[0] if mark.args else mark.kwargs.get("name", "")
        if group and nid.endswith("@" + group):
            return nid[:-len(group) - 1]
    return nid


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_protocol(item, nextitem):
    if os.environ.get(REPORT_LOG) or item.get_closest_marker("own_process") is None:
        return None
    config = item.config
    results = config.stash[_RESULTS]
    if item.nodeid not in results:               # the first of its module: run them all at once
        mine = [i for i in item.session.items
                if i.path == item.path and i.get_closest_marker("own_process") is not None]
        child = {_plain_id(i): i.nodeid for i in mine}      # child's id -> ours
        ids = list(child.values())
        got, proc = _run_child(config, list(child))
        got = {child.get(k, k): v for k, v in got.items()}
        left = [i for i in ids if not _finished(got.get(i, []))]
        if left and proc.returncode < 0:        # killed by a signal: once more for the rest
            import warnings
            warnings.warn(pytest.PytestWarning(
                f"{left[0]}: the child pytest died of signal {-proc.returncode}; the tests it had not finished "
                f"ran again in a fresh child. Its output around the crash:\n"
                f"{_crash_excerpt(proc.stdout + proc.stderr)}"), stacklevel=2)
            for i in left:
                got.pop(i, None)
            plain = {v: k for k, v in child.items()}
            again, proc = _run_child(config, [plain[i] for i in left])
            got.update({child.get(k, k): v for k, v in again.items()})
        for i in ids:
            results[i] = (got.get(i, []), proc)
    reports, proc = results[item.nodeid]
    item.ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
    for data in reports:
        rep = config.hook.pytest_report_from_serializable(config=config, data=data)
        rep.nodeid = item.nodeid                 # (the child's id lacks xdist's @group)
        if isinstance(rep.longrepr, list):       # a skip's (path, line, reason), a list after JSON
            rep.longrepr = tuple(rep.longrepr)
        item.ihook.pytest_runtest_logreport(report=rep)
    if not _finished(reports):
        rep = pytest.TestReport(item.nodeid, item.location, {}, "failed",
                                f"the child pytest ended (exit status {proc.returncode}) before this test "
                                f"finished; its output ends:\n{(proc.stdout + proc.stderr)[-6000:]}", "call")
        item.ihook.pytest_runtest_logreport(report=rep)
    item.ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
    return True

