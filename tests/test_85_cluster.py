"""Scale-out (issue 15): units of work run in-process, on local Ray and on a simulated 2-node
Ray cluster give the same bytes; a dying worker is retried, a failing unit is reported without
stopping the others, an interrupted batch resumes, and ``--ray`` without Ray says how to install it.

Everything is tiny (32² scans, a few iterations) and Ray runs with 2 CPUs and a 200 MB object
store so that it fits a shared 2-core machine; every Ray instance is shut down by its fixture.
"""
import functools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mi_svbrdf.cluster.batch import fit_batch, fit_unit, result_state
from mi_svbrdf.cluster.executor import InProcessExecutor, ProcessExecutor, RayExecutor, Task
from mi_svbrdf.evaluation.table1 import EvalConfig, run_evaluation
from mi_svbrdf.fit.latent import LatentConfig
from mi_svbrdf.fit.pipeline import FitConfig
from mi_svbrdf.fit.refine import ClassicConfig, RefineConfig
from mi_svbrdf.io import fingerprint
from mi_svbrdf.io.result import MAP_FILES
from mi_svbrdf.io.scan import load_scan
from mi_svbrdf.synth.generate import GenerateConfig, generate_scan, generate_set
from mi_svbrdf.synth.protocol import ProtocolConfig

#: In a child pytest (tests/conftest.py), so that a crash of Ray's driver threads cannot end the
#: suite; and on one pytest-xdist worker, one after another (Ray instances never overlap).
pytestmark = [pytest.mark.own_process, pytest.mark.xdist_group("ray")]

RES = 32
OBJECT_STORE = 200 * 1024 ** 2
FIT = FitConfig(latent=LatentConfig(iterations=4), refine=RefineConfig(iterations=4),
                classic=ClassicConfig(iterations=4))
WORKER_ENV = {"OMP_WAIT_POLICY": "PASSIVE"}


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("scans")
    return [str(generate_scan(i, root / f"s{i}", res=RES)) for i in range(3)]


@pytest.fixture(scope="module")
def objects(tmp_path_factory):
    """Two benchmark-layout objects (gt/, uniform25/, dense400/) at 32²."""
    data = tmp_path_factory.mktemp("data")
    generate_set("mini", 0, data, GenerateConfig(protocol=ProtocolConfig(res=RES)), only=2, progress=False)
    return data


@pytest.fixture(scope="module")
def in_process(scans, tmp_path_factory):
    """fit-batch of the 3 scans in-process, one thread per unit (the reference bytes)."""
    out = tmp_path_factory.mktemp("ref") / "out"
    rep = fit_batch(scans, out, FIT, InProcessExecutor(), threads=1, progress=False)
    assert rep.count("fitted") == 3
    return out


def ship_this_module():
    """The units below live in this test module, which Ray workers cannot import: pickle them
    by value."""
    from ray import cloudpickle
    cloudpickle.register_pickle_by_value(sys.modules[__name__])


@pytest.fixture
def local_ray():
    import ray
    ship_this_module()
    for attempt in (1, 2):      # a saturated machine can miss Ray's start-up deadline once
        try:
            ray.init(address="local", num_cpus=2, object_store_memory=OBJECT_STORE, include_dashboard=False,
                     runtime_env={"env_vars": WORKER_ENV}, configure_logging=False)
            break
        except Exception:
            ray.shutdown()
            if attempt == 2:
                raise
    try:
        yield ray
    finally:
        ray.shutdown()


def maps_equal(a, b) -> list:
    """Names of the map files whose bytes differ between result folders a and b."""
    return [k for k in MAP_FILES if (Path(a) / f"{k}.exr").read_bytes() != (Path(b) / f"{k}.exr").read_bytes()]


# ---------------------------------------------------------------- units injected by the tests
def exit_once(flag, scan, config):
    """Kills its worker process the first time (flag file absent), then fits normally."""
    if not os.path.exists(flag):
        Path(flag).write_text("died once")
        os._exit(1)
    return fit_unit(scan, config)


def fail_on(bad_name, flag_dir, scan, config):
    """Fails for good on the scan named ``bad_name``; kills its worker once on ``s0``."""
    name = Path(scan).name
    if name == bad_name:
        raise RuntimeError(f"unit {name} always fails")
    if name == "s0":
        return exit_once(os.path.join(flag_dir, "s0.flag"), scan, config)
    return fit_unit(scan, config)


def stop_after_first(calls, scan, config):
    """Fits the first scan, then interrupts the driver (as Ctrl-C would) on the second."""
    calls.append(Path(scan).name)
    if len(calls) == 2:
        raise KeyboardInterrupt
    return fit_unit(scan, config)


def counting(calls, scan, config):
    calls.append(Path(scan).name)
    return fit_unit(scan, config)


def on_node(scan, config):
    """fit_unit, plus the id of the Ray node it ran on as an extra file."""
    import ray
    files = fit_unit(scan, config)
    files["node.txt"] = ray.get_runtime_context().get_node_id().encode()
    return files


def sleep_for(seconds):
    time.sleep(seconds)
    return seconds


def boom():
    raise ValueError("boom")


def env_var(name):
    return os.environ.get(name)


# ---------------------------------------------------------------- tests
def test01_in_process_executor_reports_failures_and_timeouts_without_stopping():
    tasks = [Task("a", sleep_for, (0.01,)), Task("b", boom), Task("c", sleep_for, (5.0,)),
             Task("d", sleep_for, (0.02,))]
    seen = []
    outs = InProcessExecutor(timeout=0.5).run(tasks, on_done=lambda t, o: seen.append(t.key), progress=False)
    assert [o.ok for o in outs] == [True, False, False, True] and seen == ["a", "b", "c", "d"]
    assert outs[1].error == "ValueError: boom" and "Traceback" in outs[1].detail
    assert "timeout" in outs[2].error and outs[2].seconds < 2.0
    assert outs[3].value == 0.02


def test02_without_ray_the_in_process_path_works_and_ray_says_how_to_install(scans, tmp_path, monkeypatch, capsys):
    from mi_svbrdf.cli import main
    monkeypatch.setitem(sys.modules, "ray", None)            # import ray -> ImportError
    out = tmp_path / "b"
    rc = main(["fit-batch", scans[0], "--out", str(out), "--iters", "2,2", "--threads", "1", "--quiet"])
    assert rc == 0 and (out / "s0" / "summary.json").is_file()
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["fit-batch", scans[0], "--out", str(tmp_path / "c"), "--iters", "2,2", "--ray"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "pip install 'mi_svbrdf[cluster]'" in err and not (tmp_path / "c").exists()
    for cmd in (["evaluate", "--ray", "--out", str(tmp_path / "e")],
                ["generate", "--ray", "--out", str(tmp_path / "g")]):
        with pytest.raises(SystemExit) as e:
            main(cmd)
        assert e.value.code == 2 and not (tmp_path / cmd[-1]).exists()


def test03_interrupted_batch_resumes_with_only_the_missing_units(scans, in_process, tmp_path):
    out = tmp_path / "out"
    calls = []
    with pytest.raises(KeyboardInterrupt):
        fit_batch(scans, out, FIT, InProcessExecutor(), threads=1, progress=False,
                  unit=functools.partial(stop_after_first, calls))
    # nothing half-written: the first result whole, no other entry but the report (and marker)
    assert sorted(p.name for p in out.iterdir()) == [".mi_svbrdf.json", "batch.json", "s0"]
    fp = fingerprint.of_scan(load_scan(scans[0]), FIT.to_dict())
    assert result_state(out / "s0", fp) == ("done", [])
    assert fingerprint.load(out / "s0") == fp
    rows = {Path(r["result"]).name: r["status"] for r in json.loads((out / "batch.json").read_text())["rows"]}
    assert rows == {"s0": "fitted", "s1": "not run", "s2": "not run"}
    calls = []
    rep = fit_batch(scans, out, FIT, InProcessExecutor(), threads=1, progress=False,
                    unit=functools.partial(counting, calls))
    assert calls == ["s1", "s2"]
    assert [r["status"] for r in rep.rows] == ["skipped", "fitted", "fitted"]
    # the rerun keeps the first run's rows (issue 23): s0's timing is not lost to "skipped"
    saved = {Path(r["result"]).name: r for r in json.loads((out / "batch.json").read_text())["rows"]}
    assert saved["s0"]["status"] == "skipped" and saved["s0"]["earlier"][-1]["status"] == "fitted"
    assert saved["s0"]["earlier"][-1]["seconds"] > 0
    assert [e["status"] for e in saved["s1"]["earlier"]] == ["not run"]
    for s in ("s0", "s1", "s2"):
        assert maps_equal(out / s, in_process / s) == [], s
    # other settings: an error before any work, unless overwrite
    other = FitConfig(latent=LatentConfig(iterations=3), refine=RefineConfig(iterations=4))
    with pytest.raises(FileExistsError, match="latent.iterations was 4, now 3"):
        fit_batch(scans, out, other, InProcessExecutor(), threads=1, progress=False,
                  unit=functools.partial(counting, calls))
    assert calls == ["s1", "s2"]


def test03b_a_failed_connection_is_one_line_saying_what_to_set():
    from mi_svbrdf.cluster.executor import ClusterError, connect_error
    msg = connect_error("10.0.0.1:6379", RuntimeError("Failed to connect to GCS\n  at ...\n  more"))
    assert "\n" not in msg and msg.startswith("--ray 10.0.0.1:6379: cannot join")
    assert "RAY_AUTH_MODE=token" in msg and "auth_token" in msg and "Failed to connect to GCS" in msg
    msg = connect_error("ray://head:10001", ImportError("ray.client needs grpcio"))
    assert "ray[client]" in msg and "RAY_AUTH_MODE=token" in msg
    assert issubclass(ClusterError, OSError)              # the CLI's exit 2, one line


def test04_local_ray_evaluate_equals_in_process_bit_for_bit(objects, tmp_path, local_ray):
    kw = dict(set="mini", objects=(0, 1), data=str(objects), res=None, iters=(4, 4), classic_iters=4,
              k=5, init="geometry", fig8=False, progress=False, keep_maps=True)
    ref = run_evaluation(EvalConfig(out=str(tmp_path / "inproc"), **kw), InProcessExecutor(),
                         variant="llvm_ad_rgb", threads=1)
    with RayExecutor(ships_files=True) as ex:       # joins the fixture's 2-CPU instance
        ray_res = run_evaluation(EvalConfig(out=str(tmp_path / "ray"), **kw), ex,
                                 variant="llvm_ad_rgb", threads=1)
    assert ref["failed"] == {} and ray_res["failed"] == {}
    assert ray_res["rows"] == ref["rows"] and ray_res["per_object"] == ref["per_object"]
    a = sorted((tmp_path / "inproc" / "runs").rglob("*.npz"))
    b = sorted((tmp_path / "ray" / "runs").rglob("*.npz"))
    assert len(a) == len(b) == 8                     # 2 objects x 4 cells
    for fa, fb in zip(a, b):
        assert fa.name == fb.name
        ma, mb = np.load(fa), np.load(fb)
        assert set(ma.files) >= {"diffuse", "specular", "roughness", "normal", "lights"}
        for k in ma.files:
            assert np.array_equal(ma[k], mb[k]), (fa.name, k)
    # resume check: a rerun reuses every cell, also after a file was touched (the cells are keyed
    # by the files' content), and computes again those whose scan files changed since
    from mi_svbrdf.io.exr import read_exr, write_exr
    runs = sorted((tmp_path / "inproc" / "runs").rglob("*.json"))
    before = {p: p.stat().st_mtime_ns for p in runs}
    frame = next(objects.glob("00_*")) / "uniform25" / "frames" / "000.exr"
    os.utime(frame, ns=(frame.stat().st_atime_ns, frame.stat().st_mtime_ns + 10 ** 9))
    again = run_evaluation(EvalConfig(out=str(tmp_path / "inproc"), **kw), InProcessExecutor(),
                           variant="llvm_ad_rgb", threads=1)
    assert all(p.stat().st_mtime_ns == before[p] for p in runs)
    assert again["rows"] == ref["rows"]
    original = frame.read_bytes()
    img = read_exr(frame)
    img[0, 0] += 1e-3
    write_exr(frame, img)
    try:
        run_evaluation(EvalConfig(out=str(tmp_path / "inproc"), **kw), InProcessExecutor(),
                       variant="llvm_ad_rgb", threads=1)
    finally:
        frame.write_bytes(original)              # the module's scans stay as they were
    redone = sorted(p.name.split("_")[0] + "/" + p.parent.name for p in runs if p.stat().st_mtime_ns != before[p])
    assert redone == ["Classic/00_composed", "Opt/00_composed", "Opt/00_composed"]


def test05_dead_worker_is_retried_and_a_failing_unit_does_not_stop_the_others(scans, in_process, tmp_path, local_ray):
    out = tmp_path / "out"
    flags = tmp_path / "flags"
    flags.mkdir()
    with RayExecutor(max_retries=2, ships_files=False) as ex:
        rep = fit_batch(scans, out, FIT, ex, threads=1, progress=False,
                        unit=functools.partial(fail_on, "s2", str(flags)))
    status = {Path(r["result"]).name: r for r in rep.rows}
    assert (flags / "s0.flag").is_file()                        # the first attempt died ...
    assert status["s0"]["status"] == "fitted" and maps_equal(out / "s0", in_process / "s0") == []
    assert status["s1"]["status"] == "fitted"
    assert status["s2"]["status"] == "failed" and "always fails" in status["s2"]["error"]
    assert not (out / "s2").exists()
    saved = json.loads((out / "batch.json").read_text())
    assert [r["status"] for r in saved["rows"]] == ["fitted", "fitted", "failed"]
    # the retry is on record (issue 23): s0's worker died once, the others never
    assert [r["retries"] for r in saved["rows"]] == [1, 0, 0]
    assert "retried 1x" in rep.table()
    # a unit past the per-task timeout is cancelled and reported; the other one completes
    # (a 20 s timeout: a fresh worker on a loaded 2-core machine took more than 3 s to start)
    with RayExecutor(timeout=20.0) as ex:
        outs = ex.run([Task("slow", sleep_for, (120.0,)), Task("quick", sleep_for, (0.1,))], progress=False)
    assert not outs[0].ok and "timeout" in outs[0].error and outs[0].seconds < 60
    assert outs[1].ok and outs[1].value == 0.1


def test06_simulated_two_node_cluster_runs_fit_batch_with_the_same_bytes(scans, in_process, tmp_path):
    import ray
    from ray.cluster_utils import Cluster
    ship_this_module()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "object_store_memory": OBJECT_STORE // 2})
    try:
        cluster.add_node(num_cpus=1, object_store_memory=OBJECT_STORE // 2)
        ray.init(address=cluster.address, runtime_env={"env_vars": WORKER_ENV}, configure_logging=False)
        assert len([n for n in ray.nodes() if n["Alive"]]) == 2
        out = tmp_path / "out"
        with RayExecutor(address=cluster.address) as ex:      # files shipped via the object store
            rep = fit_batch(scans, out, FIT, ex, threads=1, progress=False, unit=on_node)
        assert [r["status"] for r in rep.rows] == ["fitted"] * 3
        nodes = {(out / s / "node.txt").read_text() for s in ("s0", "s1", "s2")}
        assert len(nodes) == 2, "both nodes ran units"
        for s in ("s0", "s1", "s2"):
            assert maps_equal(out / s, in_process / s) == [], s
    finally:
        ray.shutdown()
        cluster.shutdown()


def test07_generate_on_local_ray_writes_the_same_objects(tmp_path, local_ray):
    cfg = GenerateConfig(protocol=ProtocolConfig(res=RES))
    a = generate_set("mini", 0, tmp_path / "a", cfg, only=2, progress=False,
                     executor=InProcessExecutor(), variant="llvm_ad_rgb", threads=1)
    with RayExecutor() as ex:                         # objects come back as bytes
        b = generate_set("mini", 0, tmp_path / "b", cfg, only=2, progress=False,
                         executor=ex, variant="llvm_ad_rgb", threads=1)
    assert [p.name for p in a] == [p.name for p in b] == ["00_composed", "01_composed"]
    fa = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    fb = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert fa == fb and len(fa) > 2 * 400
    differ = [str(f) for f in fa if f.name != ".mi_svbrdf.json"
              and (tmp_path / "a" / f).read_bytes() != (tmp_path / "b" / f).read_bytes()]
    assert differ == []


def wraps_the_alarm():
    """A unit whose native code turns the timeout's exception into its own (as Dr.Jit's frozen
    function recording does)."""
    try:
        time.sleep(5.0)
    except Exception as e:
        raise RuntimeError("record(): error encountered while recording a frozen function") from e


def test08_a_timeout_wrapped_by_native_code_is_still_reported_as_the_timeout():
    outs = InProcessExecutor(timeout=0.3).run([Task("w", wraps_the_alarm), Task("q", sleep_for, (0.01,))],
                                              progress=False)
    assert not outs[0].ok and "timeout of 0.3 s" in outs[0].error and "record()" not in outs[0].error
    assert outs[1].ok


def test09_process_executor_runs_units_side_by_side_and_reports_failures_and_timeouts():
    # --jobs N: local worker processes, N at a time; outcomes in task order, each handed to
    # on_done in the driver as it arrives; a failure or a timeout stops only its own unit.
    tasks = [Task("a", sleep_for, (0.01,)), Task("b", boom), Task("c", sleep_for, (30.0,)),
             Task("d", sleep_for, (0.02,)), Task("e", env_var, ("MI_SVBRDF_TEST_ENV",))]
    seen = []
    t = time.perf_counter()
    with ProcessExecutor(2, timeout=2.0, env={"MI_SVBRDF_TEST_ENV": "set"}) as ex:
        outs = ex.run(tasks, on_done=lambda t, o: seen.append(t.key), progress=False)
    assert time.perf_counter() - t < 25.0                       # c was stopped, not waited for
    assert [o.key for o in outs] == ["a", "b", "c", "d", "e"] and sorted(seen) == ["a", "b", "c", "d", "e"]
    assert [o.ok for o in outs] == [True, False, False, True, True]
    assert outs[1].error == "ValueError: boom" and "Traceback" in outs[1].detail
    assert "timeout of 2 s" in outs[2].error
    assert outs[3].value == 0.02
    assert outs[4].value == "set" and "MI_SVBRDF_TEST_ENV" not in os.environ    # the workers' alone
    with pytest.raises(ValueError, match="jobs"):
        ProcessExecutor(0)


def test10_evaluate_with_jobs_equals_in_process_bit_for_bit(objects, tmp_path, capsys, monkeypatch):
    from mi_svbrdf.cli import main
    kw = dict(set="mini", objects=(0, 1), data=str(objects), res=None, iters=(4, 4), classic_iters=4,
              k=5, init="geometry", fig8=False, progress=False, keep_maps=True)
    ref = run_evaluation(EvalConfig(out=str(tmp_path / "inproc"), **kw), InProcessExecutor(),
                         variant="llvm_ad_rgb", threads=1)
    with ProcessExecutor(2) as ex:
        got = run_evaluation(EvalConfig(out=str(tmp_path / "jobs"), **kw), ex, variant="llvm_ad_rgb", threads=1)
    assert ref["failed"] == {} and got["failed"] == {}
    assert got["rows"] == ref["rows"] and got["per_object"] == ref["per_object"]
    a = sorted((tmp_path / "inproc" / "runs").rglob("*.npz"))
    b = sorted((tmp_path / "jobs" / "runs").rglob("*.npz"))
    assert len(a) == len(b) == 8
    for fa, fb in zip(a, b):
        ma, mb = np.load(fa), np.load(fb)
        assert all(np.array_equal(ma[k], mb[k]) for k in ma.files), fa.name
    # generate --jobs 2 goes through the worker processes too, and writes what one process writes
    used = []
    real = ProcessExecutor.run

    def spy(self, tasks, *a, **k):
        used.append(len(tasks))
        return real(self, tasks, *a, **k)
    import mi_svbrdf.cluster.executor as executor_mod
    monkeypatch.setattr(executor_mod.ProcessExecutor, "run", spy)
    gen = ["generate", "--set", "mini", "--only", "1", "--res", "16"]
    assert main(gen + ["--out", str(tmp_path / "g1")]) == 0
    assert main(gen + ["--jobs", "2", "--out", str(tmp_path / "g2")]) == 0
    assert used == [1]
    f1 = sorted(p.relative_to(tmp_path / "g1") for p in (tmp_path / "g1").rglob("*.exr"))
    assert f1 and all((tmp_path / "g1" / f).read_bytes() == (tmp_path / "g2" / f).read_bytes() for f in f1)
    # the command line: --jobs with --ray is refused before anything is written
    assert main(["evaluate", "--jobs", "2", "--ray", "--out", str(tmp_path / "both")]) == 2
    assert "--jobs" in capsys.readouterr().err and not (tmp_path / "both").exists()
    assert main(["evaluate", "--jobs", "0", "--out", str(tmp_path / "none")]) == 2
    assert "--jobs" in capsys.readouterr().err and not (tmp_path / "none").exists()


def test11_evaluate_runs_one_local_worker_per_core_unless_told_otherwise(monkeypatch):
    """``evaluate`` without ``--jobs`` runs one single-thread worker per core (capped by memory);
    ``--threads`` or ``--ray`` keep one unit at a time, and the other commands keep 1."""
    from mi_svbrdf.cli import cluster as C
    from mi_svbrdf.cli.main import build_parser
    p = build_parser()
    monkeypatch.setattr(C, "usable_cores", lambda: 4)
    monkeypatch.setattr(C, "available_memory", lambda: 100 * C.WORKER_BYTES)

    def jobs_threads(*argv):
        a = p.parse_args(list(argv))
        return C.jobs_of(a), C.unit_threads(a)
    assert jobs_threads("evaluate") == (4, 1)
    assert jobs_threads("evaluate", "--set", "wild") == (4, 1)
    assert jobs_threads("evaluate", "--threads", "2") == (1, 2)
    assert jobs_threads("evaluate", "--ray") == (1, 1)
    assert jobs_threads("evaluate", "--jobs", "3") == (3, 1)
    assert jobs_threads("evaluate", "--jobs", "1") == (1, os.cpu_count())
    assert jobs_threads("generate")[0] == 1 and jobs_threads("fit-batch", "s", "--out", "o")[0] == 1
    monkeypatch.setattr(C, "available_memory", lambda: 3 * C.WORKER_BYTES + 1)
    assert jobs_threads("evaluate") == (3, 1)          # one worker per WORKER_BYTES available
    monkeypatch.setattr(C, "available_memory", lambda: C.WORKER_BYTES // 2)
    assert jobs_threads("evaluate") == (1, os.cpu_count())     # at least one: in-process
    monkeypatch.setattr(C, "available_memory", lambda: None)
    assert jobs_threads("evaluate") == (4, 1)          # memory unknown: the cores decide
    monkeypatch.undo()
    assert 1 <= C.auto_jobs() <= C.usable_cores() <= (os.cpu_count() or 1)
    meminfo = C.available_memory()
    assert meminfo is None or meminfo > 0
