"""Never lose a user's data: the CLI against bad input, interruptions and kills (issue 11).

Every case runs ``mi-svbrdf`` as a subprocess on a 32² scan with 10 iterations and checks the
exit code (0 done, 2 bad input, 130 interrupted), that stderr holds no traceback but a message
naming the flag or file, and that every input is still there, byte-identical. The fuzz test
drives 200 seeded mutations of ``scan.json`` and the frames through ``fit --check`` in-process
(the same checks a fit makes before its long work) and fits a few of the survivors.
"""
import hashlib
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mi_svbrdf.io.exr import read_exr, write_exr, write_png
from mi_svbrdf.io.guard import MARKER

RES = 32
ITERS = "10,10"


def cli(*args, cwd=None, timeout=300, umask=None):
    """Run ``mi-svbrdf ARGS`` in a fresh interpreter; returns the CompletedProcess."""
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    pre = (lambda: os.umask(umask)) if umask is not None else None
    return subprocess.run([sys.executable, "-m", "mi_svbrdf.cli", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout, preexec_fn=pre)


def start(*args, cwd=None):
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    return subprocess.Popen([sys.executable, "-m", "mi_svbrdf.cli", *map(str, args)], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def tree(folder) -> dict:
    """``{relative path: sha256}`` of every file under ``folder``."""
    folder = Path(folder)
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def refused(r, *names, rc=2):
    """``r`` failed cleanly: exit ``rc``, no traceback, stderr names every one of ``names``."""
    assert r.returncode == rc, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    for n in names:
        assert str(n) in r.stderr, (n, r.stderr[-2000:])
    return r.stderr


def one_line(r):
    """The one non-empty line of stderr (``r``: a CompletedProcess or its stderr)."""
    text = r if isinstance(r, str) else r.stderr
    lines = [x for x in text.splitlines() if x.strip()]
    assert len(lines) == 1, text
    return lines[0]


# session fixtures (read-only sources that the tests copy): under pytest-xdist a module fixture is
# set up anew each time a worker comes back to this module after tests of another
@pytest.fixture(scope="session")
def scan_src(tmp_path_factory):
    from mi_svbrdf.synth.generate import generate_scan
    return generate_scan(0, tmp_path_factory.mktemp("src") / "scan", res=RES)


@pytest.fixture
def scan(tmp_path, scan_src):
    """A private copy of the 32² scan (mtimes kept), and its hashes for the byte-identity checks."""
    d = tmp_path / "scan"
    shutil.copytree(scan_src, d)
    return d


@pytest.fixture(scope="session")
def result_src(tmp_path_factory, scan_src):
    out = tmp_path_factory.mktemp("res") / "result"
    r = cli("fit", scan_src, "--out", out, "--iters", ITERS, "--quiet", "--threads", "1")
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def _edit_scan(scan, fn):
    d = json.loads((scan / "scan.json").read_text())
    fn(d)
    (scan / "scan.json").write_text(json.dumps(d))


# ---------------------------------------------------------------------- the output guard
@pytest.mark.parametrize("target", ["{scan}", "{scan}/frames", "{scan}/gt", "{scan}/scan.json",
                                    "{scan}/../scan", "{link}", "{scan}/result", "."])
def test01_output_never_is_contains_or_sits_inside_an_input(scan, tmp_path, target):
    (tmp_path / "link").symlink_to(scan, target_is_directory=True)
    before = tree(scan)
    out = target.format(scan=scan, link=tmp_path / "link")
    r = cli("fit", scan, "--out", out, "--overwrite", "--iters", ITERS, "--quiet", cwd=scan)
    line = one_line(r)
    refused(r, "--out")
    assert line.startswith("error: ")
    assert tree(scan) == before


def test02_overwrite_replaces_only_what_this_tool_wrote(scan, tmp_path):
    user = tmp_path / "Documents"
    user.mkdir()
    (user / "thesis.txt").write_text("years of work")
    plain = tmp_path / "notes.txt"
    plain.write_text("keep me")
    for out in (user, plain):
        r = cli("fit", scan, "--out", out, "--overwrite", "--iters", ITERS, "--quiet")
        refused(r, str(out))
        one_line(r)
    refused(cli("demo", "--out", user), str(user))
    refused(cli("evaluate", "--data", tmp_path / "data", "--out", user), str(user))
    refused(cli("generate", "--out", user, "--only", "1", "--res", "16"), str(user))
    assert (user / "thesis.txt").read_text() == "years of work" and plain.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["Documents", "notes.txt", "scan"]
    # a result folder written by fit: refused without --overwrite, replaced with it; the umask is honoured
    before = tree(scan)
    out = tmp_path / "result"
    r = cli("fit", scan, "--out", out, "--iters", ITERS, "--quiet", "--threads", "1", umask=0o022)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((out / MARKER).read_text())["command"] == "fit"
    assert stat.S_IMODE(out.stat().st_mode) == 0o755
    assert stat.S_IMODE((out / "diffuse.exr").stat().st_mode) == 0o644
    assert stat.S_IMODE((out / "renders").stat().st_mode) == 0o755
    refused(cli("fit", scan, "--out", out, "--iters", ITERS, "--quiet"), "--overwrite", str(out))
    r = cli("fit", scan, "--out", out, "--iters", ITERS, "--quiet", "--overwrite", "--threads", "1", umask=0o027)
    assert r.returncode == 0, r.stderr[-2000:]
    assert stat.S_IMODE(out.stat().st_mode) == 0o750
    assert stat.S_IMODE((out / "summary.json").stat().st_mode) == 0o640
    assert tree(scan) == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]       # no leftovers
    # a result of a version that wrote no marker: recognised by its files alone, and only then
    (out / MARKER).unlink()
    (out / "my_notes.txt").write_text("mine")
    refused(cli("fit", scan, "--out", out, "--overwrite", "--check"), "not written by mi-svbrdf")
    (out / "my_notes.txt").unlink()
    r = cli("fit", scan, "--out", out, "--overwrite", "--check")
    assert r.returncode == 0 and "ok:" in r.stdout, r.stderr


def test03_scan_from_video_never_replaces_its_sources(scan, tmp_path):
    src = tmp_path / "capture"
    photos = src / "photos"
    for i in range(6):
        write_png(photos / f"IMG_{i}.png", read_exr(scan / "frames" / f"{i:03d}.exr"))
    write_png(src / "col.png", read_exr(scan / "collocated.exr"))
    before = tree(src)
    for out in (src, photos, src / "col.png", tmp_path):
        r = cli("scan-from-video", photos, "--collocated", src / "col.png", "--fov", "60", "--out", out,
                "--overwrite")
        refused(r, "--out")
        one_line(r)
    assert tree(src) == before
    ok = cli("scan-from-video", photos, "--collocated", src / "col.png", "--fov", "60", "--out",
             tmp_path / "newscan")
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert (tmp_path / "newscan" / MARKER).is_file() and tree(src) == before


# ---------------------------------------------------------------------- flags
@pytest.mark.parametrize("args,flag", [
    (["fit", "{scan}", "--res", "0"], "--res"),
    (["fit", "{scan}", "--res", "-1"], "--res"),
    (["fit", "{scan}", "--res", "1"], "--res"),
    (["fit", "{scan}", "--res", "2"], "--res"),
    (["fit", "{scan}", "--res", "12"], "--res"),           # not a divisor of 32: never rounded
    (["fit", "{scan}", "--res", "64"], "--res"),           # larger than the scan
    (["fit", "{scan}", "--threads", "-3"], "--threads"),
    (["fit", "{scan}", "--frames", "0"], "--frames"),
    (["fit", "{scan}", "--frames", "26"], "k = 26"),
    (["fit", "{scan}", "--iters", "ten,5"], "--iters"),
    (["fit", "{scan}", "--iters", "-1,5"], "--iters"),
    (["fit", "{scan}", "--distance", "nan"], "--distance"),
    (["fit", "{scan}", "--init", "magic"], "--init"),
    (["render", "{result}", "--light", "0,0,2", "--spp", "0"], "--spp"),
    (["render", "{result}", "--light", "0,0,2", "--intensity", "nan"], "--intensity"),
    (["render", "{result}", "--light", "0,0,2", "--intensity", "-5"], "--intensity"),
    (["render", "{result}", "--light", "0,0"], "--light"),
    (["render", "{result}", "--light", "0,0,inf"], "--light"),
    (["render-scene", "{result}/scene.xml", "--param", "lx"], "--param"),
    (["render-scene", "{result}/scene.xml", "--spp", "-4"], "--spp"),
    (["scan-from-video", "{scan}/frames", "--collocated", "x.png", "--fov", "60", "--k", "0"], "--k"),
    (["scan-from-video", "{scan}/frames", "--collocated", "x.png", "--fov", "200"], "--fov"),
    (["scan-from-video", "{scan}/frames", "--collocated", "x.png", "--fov", "60", "--width", "3"], "--width"),
    (["scan-from-video", "{scan}/frames", "--collocated", "x.png", "--fov", "60", "--step", "0"], "--step"),
    (["generate", "--res", "8"], "--res"),
    (["generate", "--only", "0"], "--only"),
    (["generate", "--set", "huge"], "--set"),
    (["generate", "--family", "plastic"], "--family"),
])
def test04_every_numeric_flag_is_checked_before_any_work(scan, result_src, tmp_path, args, flag):
    before = tree(scan)
    args = [a.format(scan=scan, result=result_src) for a in args]
    out = tmp_path / ("img.png" if args[0].startswith("render") else "out")
    extra = ["--quiet"] + (["--iters", ITERS] if "--iters" not in args else []) if args[0] == "fit" else []
    r = cli(*args, "--out", out, *extra)
    refused(r, flag)
    assert not out.exists()                    # nothing created, not even an empty folder
    assert tree(scan) == before


def test05_help_lists_the_ranges():
    r = cli("fit", "--help")
    assert r.returncode == 0
    text = " ".join(r.stdout.split())
    for s in ("--res R", "divide the scan's width", "--threads", "allowed: in [0, 1024]", "--restart",
              "--check"):
        assert s in text, s
    assert "allowed: in [1, 65536]" in " ".join(cli("render", "--help").stdout.split())


# ---------------------------------------------------------------------- frames
def test06_negative_frames_are_refused_and_the_noise_floor_clipped(scan, tmp_path):
    f3 = scan / "frames" / "003.exr"
    img = read_exr(f3)
    img[4:12, 4:12] = -0.3                     # a block of negative pixels, the rest valid
    write_exr(f3, img)
    before = tree(scan)
    r = cli("fit", scan, "--out", tmp_path / "r", "--iters", ITERS, "--quiet")
    line = one_line(r)
    refused(r, "frames/003.exr", "negative", "6.25%")
    assert "-0.001" in line
    write_exr(f3, np.full_like(img, -0.2))     # all negative: reported as negative, not "all black"
    r = cli("fit", scan, "--out", tmp_path / "r", "--iters", ITERS, "--quiet")
    assert "negative" in refused(r, "frames/003.exr", "100%") and "black" not in r.stderr
    write_exr(f3, np.where(np.arange(RES)[:, None, None] < 3, -5e-4, read_exr(scan / "frames/004.exr")))
    r = cli("fit", scan, "--out", tmp_path / "r", "--check")   # noise floor: accepted (clipped)
    assert r.returncode == 0 and "ok:" in r.stdout, r.stderr
    assert not (tmp_path / "r").exists() and not list(tmp_path.glob(".r.*"))
    del before


def test07_partial_ground_truth_gives_the_errors_it_can_and_keeps_the_result(scan, tmp_path):
    _edit_scan(scan, lambda d: d.update(gt={"normal": d["gt"]["normal"]}, test=None))
    before = tree(scan)
    out = tmp_path / "r"
    r = cli("fit", scan, "--out", out, "--iters", ITERS, "--quiet", "--threads", "1")
    assert r.returncode == 0, r.stderr[-3000:]
    err = json.loads((out / "summary.json").read_text())["errors"]
    assert err["nrm"] is not None and 0 <= err["nrm"] < 90
    assert err["diff"] is None and err["rou"] is None and err["spe"] is None and err["render"] is None
    assert tree(scan) == before


# ---------------------------------------------------------------------- interruptions and kills
def _wait_for(path: Path, proc, timeout=120.0):
    t = time.time()
    while not path.exists():
        if proc.poll() is not None or time.time() - t > timeout:
            raise AssertionError(f"{path} never appeared: {proc.communicate()[1][-2000:]}")
        time.sleep(0.005)


@pytest.mark.parametrize("delay", [0.0, 1.0])     # in the light search / in the frozen Adam loop
def test08_ctrl_c_is_one_line_and_exit_130_wherever_it_lands(scan, tmp_path, delay):
    out = tmp_path / "r"
    p = start("fit", scan, "--out", out, "--iters", "3000,0", "--quiet", "--threads", "1")
    _wait_for(tmp_path / ".r.partial" / "fingerprint.json", p)   # past the imports: the fit runs
    time.sleep(delay)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err[-3000:]
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err[-3000:]
    assert "interrupted" in lines[0]
    if (tmp_path / ".r.partial").is_dir():
        assert "--resume" in lines[0] and ".r.partial" in lines[0]
    assert not out.exists()


def _interrupted_fit(scan, out, iters="3000,0", sig=signal.SIGINT):
    """``(exit status, stderr)`` of a fit into ``out`` stopped by ``sig`` once its light search
    has written its checkpoint (``.OUT.partial/stage_lights.npz``)."""
    p = start("fit", scan, "--out", out, "--iters", iters, "--quiet", "--threads", "1")
    _wait_for(out.parent / f".{out.name}.partial" / "stage_lights.npz", p)
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    return p.returncode, err


def test09_resume_refuses_other_settings_and_restart_starts_over(scan, tmp_path):
    out = tmp_path / "r"
    rc, _ = _interrupted_fit(scan, out)
    assert rc == 130
    state = tmp_path / ".r.partial"
    kept = tree(state)
    base = ["fit", scan, "--out", out, "--quiet", "--threads", "1"]
    r = cli(*base, "--iters", "3000,0", "--res", "16", "--resume")
    refused(r, "--res", "--restart")
    assert "--res was unset, now 16" in one_line(r)
    refused(cli(*base, "--iters", "3000,0", "--frames", "5", "--resume"), "--frames")
    refused(cli(*base, "--iters", "3001,0", "--resume"), "--iters")
    (scan / "frames" / "007.exr").touch()                      # the scan changed since
    refused(cli(*base, "--iters", "3000,0", "--resume"), "frames/007.exr")
    refused(cli(*base, "--iters", "3000,0"), "--resume", "--restart")   # checkpoints never dropped silently
    assert tree(state) == kept and not out.exists()
    r = cli(*base, "--iters", ITERS, "--restart")
    assert r.returncode == 0, r.stderr[-2000:]
    assert out.is_dir() and not state.exists()


def test10_kill_during_the_final_write_then_the_next_run_succeeds_without_leftovers(scan, tmp_path):
    out = tmp_path / "r"
    for _attempt in range(5):
        p = start("fit", scan, "--out", out, "--iters", ITERS, "--quiet", "--threads", "1")
        t = time.time()
        while not list(tmp_path.glob(".r.tmp-*")) and p.poll() is None and time.time() - t < 120:
            time.sleep(0.002)
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
            p.communicate()
            break
        p.communicate()
        shutil.rmtree(out, ignore_errors=True)
    else:
        pytest.fail("never caught the final write")
    assert p.returncode == -signal.SIGKILL and not out.exists()
    assert list(tmp_path.glob(".r.tmp-*"))                      # the kill left a staging folder
    trash = tmp_path / ".r.old-999999999"                        # and an older dead run its trash:
    trash.mkdir()                                                # the output it was replacing
    (trash / MARKER).write_text(json.dumps({"command": "fit"}))
    r = cli("fit", scan, "--out", out, "--iters", ITERS, "--quiet", "--threads", "1", "--resume")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (out / "summary.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r", "scan"]   # tmp and checkpoints gone


def test11_failures_leave_nothing_behind(scan, tmp_path):
    _edit_scan(scan, lambda d: [f.update(light=None) for f in d["frames"]])
    r = cli("fit", scan, "--out", tmp_path / "r", "--known-lights", "--iters", ITERS, "--quiet")
    refused(r, "--known-lights", "scan.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan"]        # no empty .r.partial
    (tmp_path / ".r.tmp-dead").mkdir()                                     # a dead run's staging folder
    r = cli("fit", scan, "--out", tmp_path / "r", "--iters", ITERS, "--check")
    assert r.returncode == 0, r.stderr[-2000:]                             # --check writes nothing
    assert sorted(p.name for p in tmp_path.iterdir()) == [".r.tmp-dead", "scan"]
    if os.geteuid() != 0:                      # root writes anywhere: the permission case needs a user
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        refused(cli("fit", scan, "--out", ro / "r", "--iters", ITERS, "--quiet"), "permission denied")


# ---------------------------------------------------------------------- render, render-scene
def test12_render_errors_name_the_file(result_src, tmp_path):
    res = tmp_path / "result"
    shutil.copytree(result_src, res)
    (res / "diffuse.exr").unlink()
    refused(cli("render", res, "--light", "0,0,2", "--out", tmp_path / "a.png"), "diffuse.exr")
    (res / "diffuse.exr").write_bytes(b"not an exr")
    line = one_line(refused(cli("render", res, "--light", "0,0,2", "--out", tmp_path / "a.png"), "diffuse.exr"))
    assert line.startswith("error:")
    txt = tmp_path / "env.exr"
    txt.write_text("hello")
    refused(cli("render", result_src, "--envmap", txt, "--out", tmp_path / "a.png"), "env.exr")
    refused(cli("render-scene", tmp_path / "missing.xml", "--out", tmp_path / "a.png"), "missing.xml")
    r = cli("render-scene", result_src / "scene.xml", "--param", "lx=abc", "--out", tmp_path / "a.png")
    one_line(refused(r, "scene.xml"))
    assert not (tmp_path / "a.png").exists()
    r = cli("render", result_src, "--light", "0,0,2", "--spp", "1", "--out", tmp_path / "ok.png")
    assert r.returncode == 0 and (tmp_path / "ok.png").is_file(), r.stderr[-2000:]


# ---------------------------------------------------------------------- generate
def test13_generate_is_bit_reproducible(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        r = cli("generate", "--set", "mini", "--only", "1", "--res", RES, "--out", out)
        assert r.returncode == 0, r.stderr[-2000:]
    ta, tb = tree(a), tree(b)
    ta = {k: v for k, v in ta.items() if not k.endswith(MARKER)}
    tb = {k: v for k, v in tb.items() if not k.endswith(MARKER)}
    assert len(ta) > 400 and ta == tb


# ---------------------------------------------------------------------- fuzz
_PATHS = ["/etc/passwd", "../../outside.exr", "scan.json", "frames", "missing.exr", "", "frames/../../x.exr"]
_VALUES = [None, "x", -1, 0, 1e300, -1e300, [], {}, True, [1, 2], [1, "a", 3], {"file": 3}, 3.5, "linear"]


def _mutate_json(d, rng):
    """One random mutation of a scan.json dict: a key dropped, a value of a wrong type or range,
    a path replaced."""
    def nodes(x, prefix=()):
        if isinstance(x, dict):
            for k, v in x.items():
                yield prefix + (k,), v
                yield from nodes(v, prefix + (k,))
        elif isinstance(x, list):
            for i, v in enumerate(x[:3]):
                yield prefix + (i,), v
                yield from nodes(v, prefix + (i,))
    keys = [k for k, _ in nodes(d)]
    key = keys[rng.integers(len(keys))]
    parent = d
    for k in key[:-1]:
        parent = parent[k]
    kind = rng.integers(3)
    if kind == 0 and isinstance(parent, dict):
        del parent[key[-1]]
    elif kind == 1 or not isinstance(parent[key[-1]], str):
        parent[key[-1]] = _VALUES[rng.integers(len(_VALUES))]
    else:
        parent[key[-1]] = _PATHS[rng.integers(len(_PATHS))]
    return "json " + ".".join(map(str, key)) + f" kind {kind}"


def _mutate_frame(scan, rng):
    i = int(rng.integers(25))
    f = scan / "frames" / f"{i:03d}.exr"
    img = read_exr(f)
    kind = int(rng.integers(6))
    if kind == 0:
        img[rng.integers(RES), rng.integers(RES)] = np.nan
        write_exr(f, img, finite=False)          # a bad scan on purpose
    elif kind == 1:
        y, x = rng.integers(RES - 4, size=2)
        img[y:y + 4, x:x + 4] = -float(rng.uniform(0.002, 1.0))
        write_exr(f, img)
    elif kind == 2:
        write_exr(f, np.zeros((RES // 2, RES, 3), np.float32) + 0.5)
    elif kind == 3:
        data = f.read_bytes()
        f.write_bytes(data[: int(rng.integers(1, len(data)))])
    elif kind == 4:
        f.unlink()
        f.mkdir()
    else:
        write_exr(f, np.zeros_like(img))
    return f"frame {i} kind {kind}"


def test14_fuzz_200_mutations_fit_or_fail_cleanly(scan_src, tmp_path, capsys):
    from mi_svbrdf.cli import main
    rng = np.random.default_rng(20261215)
    passed, codes = [], {}
    for n in range(200):
        work = tmp_path / f"m{n:03d}"
        s = work / "scan"
        shutil.copytree(scan_src, s)
        if rng.random() < 0.6:
            d = json.loads((s / "scan.json").read_text())
            what = _mutate_json(d, rng)
            text = json.dumps(d)
            if rng.random() < 0.1:
                text = text[: int(rng.integers(1, len(text)))]            # truncated file
            (s / "scan.json").write_text(text)
        else:
            what = _mutate_frame(s, rng)
        before = tree(s)
        rc = main(["fit", str(s), "--out", str(work / "out"), "--iters", "3,3", "--check"])
        cap = capsys.readouterr()
        assert rc in (0, 2), (what, rc, cap.err)
        assert "Traceback" not in cap.err and "internal error" not in cap.err, (what, cap.err)
        if rc == 2:
            assert len([x for x in cap.err.splitlines() if x.strip()]) == 1, (what, cap.err)
        assert tree(s) == before and sorted(p.name for p in work.iterdir()) == ["scan"], what
        codes[rc] = codes.get(rc, 0) + 1
        if rc == 0:
            passed.append((s, what))
        else:
            shutil.rmtree(work)
    assert codes.get(2, 0) >= 100 and codes.get(0, 0) >= 10, codes
    # the survivors fit (a few of them, chosen by the seeded generator)
    for i in rng.choice(len(passed), size=min(2, len(passed)), replace=False):
        s, what = passed[i]
        rc = main(["fit", str(s), "--out", str(s.parent / "out"), "--iters", "3,3", "--quiet"])
        cap = capsys.readouterr()
        assert rc in (0, 2) and "Traceback" not in cap.err, (what, rc, cap.err)
        if rc == 0:
            assert (s.parent / "out" / "summary.json").is_file()
        assert sorted(p.name for p in s.parent.iterdir()) in (["out", "scan"], ["scan"]), what


def test15_a_swallowed_or_deferred_ctrl_c_is_raised_at_the_next_check():
    from mi_svbrdf import interrupts
    old = signal.getsignal(signal.SIGINT)
    try:
        interrupts.install()
        try:                                       # native code or an import that eats it
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.1)
        except KeyboardInterrupt:
            pass
        assert interrupts.seen()
        with pytest.raises(KeyboardInterrupt):
            interrupts.check()
        interrupts.check()                         # raised once
        interrupts.install()                       # a new run forgets it
        assert not interrupts.seen()
        with pytest.raises(KeyboardInterrupt):
            with interrupts.deferred():            # inside a loop: waits for the next check
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.1)
                reached = True
                interrupts.check()
        assert reached
    finally:
        signal.signal(signal.SIGINT, old)
        interrupts.install()
        signal.signal(signal.SIGINT, old)


# ---------------------------------------------------------------------- one writer per output (issue 23)
HOLD = """
import sys, time
from mi_svbrdf.io import lock
lock.acquire(sys.argv[1], command="fit")
print("held", flush=True)
time.sleep(120)
"""


def _holder(out):
    """A process that holds the lock of ``out`` (as a running fit does) until killed."""
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True,
                         env=dict(os.environ, OMP_WAIT_POLICY="PASSIVE"))
    assert p.stdout.readline().strip() == "held"
    return p


def test16_a_second_writer_is_refused_and_a_stale_lock_taken_over(scan, tmp_path):
    out = tmp_path / "r"
    state = tmp_path / ".r.partial"
    state.mkdir()
    (state / "fingerprint.json").write_text("{}")              # the running fit's checkpoints
    (state / "stage_lights.npz").write_bytes(b"the holder's")
    kept = tree(state)
    p = _holder(out)
    try:
        for extra in ([], ["--restart"], ["--resume"], ["--overwrite", "--restart"], ["--check"]):
            r = cli("fit", scan, "--out", out, "--iters", ITERS, "--quiet", *extra)
            line = one_line(refused(r, str(out), f"pid {p.pid}", "being written"))
            assert "--resume" not in line                          # never the hint that deletes it
        assert tree(state) == kept and not out.exists()           # --restart deleted nothing
        refused(cli("demo", "--out", out), f"pid {p.pid}")
        refused(cli("render", scan, "--light", "0,0,2", "--out", out), f"pid {p.pid}")
    finally:
        p.kill()
        p.wait()
    assert (tmp_path / ".r.lock").is_file()                        # a kill -9 leaves the file
    shutil.rmtree(state)
    r = cli("fit", scan, "--out", out, "--iters", ITERS, "--check")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "took over the lock" in r.stderr and str(p.pid) in r.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == ["scan"]   # the lock is gone with its run


@pytest.mark.slow
def test17_two_concurrent_fits_of_two_scans_into_one_out(scan, scan_src, tmp_path):
    other = tmp_path / "other"
    from mi_svbrdf.synth.generate import generate_scan
    generate_scan(1, other, res=RES)
    out = tmp_path / "r"
    p = start("fit", scan, "--out", out, "--iters", "3000,0", "--quiet", "--threads", "1")
    try:
        _wait_for(tmp_path / ".r.partial" / "fingerprint.json", p)
        r = cli("fit", other, "--out", out, "--iters", "3000,0", "--quiet", "--threads", "1")
        one_line(refused(r, f"pid {p.pid}", str(out)))
        r = cli("fit", other, "--out", out, "--iters", "3000,0", "--restart")
        refused(r, f"pid {p.pid}")
        assert (tmp_path / ".r.partial" / "fingerprint.json").is_file()
    finally:
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=120)
    assert p.returncode == 130


def _state_for(scan, out, iters=ITERS):
    """The checkpoint folder a ``fit SCAN --out OUT --iters ITERS`` run would make (its fingerprint)."""
    from mi_svbrdf.cli.fit import build_fit_config
    from mi_svbrdf.cli.main import build_parser
    from mi_svbrdf.fit.run import prepare_state
    from mi_svbrdf.io.scan import load_scan
    a = build_parser().parse_args(["fit", str(scan), "--out", str(out), "--iters", iters])
    return prepare_state(load_scan(scan), out, build_fit_config(a))


def test18_corrupt_or_foreign_state_files_are_refused_with_their_path(scan, tmp_path):
    out = tmp_path / "r"
    state = _state_for(scan, out)
    ck = state / "stage_lights.npz"
    base = ["fit", scan, "--out", out, "--iters", ITERS, "--quiet", "--threads", "1", "--resume"]
    ck.write_bytes(b"PK\x03\x04 truncated")                       # a truncated zip
    line = one_line(refused(cli(*base), str(ck), "--restart"))
    assert "internal error" not in line and "not a" in line
    np.savez(tmp_path / "foreign.npz", weights=np.zeros(3))      # somebody else's npz
    shutil.copy(tmp_path / "foreign.npz", ck)
    one_line(refused(cli(*base), str(ck), "--restart"))
    from mi_svbrdf.fit.common import Checkpoint
    ours = Checkpoint(ck)                                         # a checkpoint of another fit
    ours.save(0, {"lights": np.zeros((3, 3))}, [])
    d = np.load(ck)
    np.savez(ck, **{k: d[k] for k in d.files if k != "__owner__"}, __owner__=np.asarray("0" * 32))
    one_line(refused(cli(*base), str(ck), "another fit", "--restart"))
    assert not out.exists()
    # a training state
    log = tmp_path / "log"
    log.mkdir()
    from mi_svbrdf.io.guard import write_marker
    write_marker(log, "train-prior")
    (log / "train_state.pt").write_bytes(b"\x80\x04 not a torch file")
    r = cli("train-prior", "--resume", "--log-dir", log, "--out", tmp_path / "p.pt", "--minutes", "0.01",
            "--no-progress")
    one_line(refused(r, str(log / "train_state.pt")))
    assert not (tmp_path / "p.pt").exists()


def _nan_at(path):
    img = read_exr(path)
    img[5, 5] = np.nan
    write_exr(path, img, finite=False)


@pytest.mark.parametrize("case,named", [
    ("collocated_nan", "collocated.exr"),
    ("mask_empty", "mask.png"),
    ("depth_nan", "depth.exr"),
    ("prior_missing", "missing.pt"),
    ("prior_truncated", "trunc.pt"),
    ("out_name_too_long", "--out"),
])
def test19_check_refuses_every_case_the_fit_refuses(scan, tmp_path, case, named):
    out, extra = tmp_path / "r", []
    if case == "collocated_nan":
        _nan_at(scan / "collocated.exr")
    elif case == "mask_empty":
        from mi_svbrdf.io.exr import write_mask
        write_mask(scan / "gt" / "mask.png", np.zeros((RES, RES), bool))
    elif case == "depth_nan":
        _nan_at(scan / "gt" / "depth.exr")
    elif case == "prior_missing":
        extra = ["--prior", tmp_path / "missing.pt"]
    elif case == "prior_truncated":
        from mi_svbrdf.prior.autoencoder import DEFAULT_WEIGHTS
        (tmp_path / "trunc.pt").write_bytes(Path(DEFAULT_WEIGHTS).read_bytes()[:1000])
        extra = ["--prior", tmp_path / "trunc.pt"]
    else:
        out = tmp_path / ("x" * 245)
    before = sorted(p.name for p in tmp_path.iterdir())
    check = one_line(refused(cli("fit", scan, "--out", out, "--iters", ITERS, "--check", *extra), named))
    fit = one_line(refused(cli("fit", scan, "--out", out, "--iters", ITERS, "--quiet", "--threads", "1",
                               *extra), named))
    assert check == fit                                # the same check, the same refusal
    assert sorted(p.name for p in tmp_path.iterdir()) == before      # nothing written, no leftovers


# ---------------------------------------------------------------------- one output policy (issue 23)
def test20_no_command_writes_onto_an_input_a_user_file_or_another_output(result_src, scan, tmp_path):
    res = tmp_path / "result"
    shutil.copytree(result_src, res)
    before = tree(res)
    for target in ("mask.png", "confidence.exr", "renders/000.png", "new.png"):
        r = cli("render", res, "--light", "0,0,2", "--spp", "1", "--out", res / target, "--overwrite")
        one_line(refused(r, str(res / target)))
    sb = tree(scan)                            # a scan is another command's output, not render's
    r = cli("render", res, "--light", "0,0,2", "--spp", "1", "--out", scan / "frames" / "new.png")
    one_line(refused(r, "frames/new.png", "the output of 'generate'"))
    assert tree(scan) == sb
    # a user's scene: the textures it reads are its inputs
    user = tmp_path / "user"
    (user / "textures").mkdir(parents=True)
    for f in ("diffuse", "specular", "roughness", "detail_normal", "base_normal"):
        shutil.copy(res / f"{f}.exr", user / "textures" / f"{f}.exr")
    shutil.copy(res / "object.ply", user / "object.ply")
    xml = (res / "scene.xml").read_text()
    for f in ("diffuse", "specular", "roughness", "detail_normal", "base_normal"):
        xml = xml.replace(f'value="{f}.exr"', f'value="textures/{f}.exr"')
    (user / "scene.xml").write_text(xml)
    ub = tree(user)
    r = cli("render-scene", user / "scene.xml", "--spp", "1", "--out", user / "textures" / "diffuse.exr",
            "--overwrite")
    one_line(refused(r, "textures/diffuse.exr", "input"))
    # an existing file: never replaced when it is the user's; ours only with --overwrite
    (user / "photo.png").write_bytes(b"my photo")
    ub = tree(user)
    r = cli("render", res, "--light", "0,0,2", "--spp", "1", "--out", user / "photo.png", "--overwrite")
    one_line(refused(r, "photo.png", "not written by mi-svbrdf"))
    img = tmp_path / "img.png"
    assert cli("render", res, "--light", "0,0,2", "--spp", "1", "--out", img).returncode == 0
    refused(cli("render", res, "--light", "0,0,2", "--spp", "1", "--out", img), "--overwrite")
    r = cli("render", res, "--light", "0,0,2", "--spp", "1", "--out", img, "--overwrite")
    assert r.returncode == 0, r.stderr[-2000:]
    r = cli("materials", "--count", "1", "--res", "16", "--out", user / "photo.png", "--overwrite")
    one_line(refused(r, "photo.png"))
    # another command's output folder is never written into or replaced
    r = cli("materials", "--count", "1", "--res", "16", "--maps-out", scan / "frames")
    one_line(refused(r, "--maps-out"))
    one_line(refused(cli("demo", "--out", res, "--iters", ITERS), str(res)))
    one_line(refused(cli("fit-batch", scan, "--out", res, "--iters", ITERS), str(res)))
    one_line(refused(cli("generate", "--set", "mini", "--only", "1", "--res", "16", "--out", res), str(res)))
    assert tree(res) == before and tree(user) == ub


def test21_export_refuses_a_result_with_non_finite_maps(result_src, tmp_path):
    res = tmp_path / "result"
    shutil.copytree(result_src, res)
    spec = read_exr(res / "specular.exr")
    spec[3:5, 3:6] = np.nan                    # 6 texels
    spec[10, 10, 1] = np.inf                   # and one more
    write_exr(res / "specular.exr", spec, finite=False)
    for fmt, out in (("glb", tmp_path / "a.glb"), ("textures", tmp_path / "tex"), ("mitsuba", tmp_path / "mi")):
        r = cli("export", res, "--format", fmt, "--out", out)
        line = one_line(refused(r, "specular.exr", "7 texels", "NaN"))
        assert line.startswith("error:") and not out.exists()
    # and nothing non-finite is written as an image in the first place
    from mi_svbrdf.io.exr import ImageError
    with pytest.raises(ImageError, match="1 of 1024 pixels"):
        write_png(tmp_path / "x.png", np.where(np.arange(RES * RES).reshape(RES, RES, 1) == 7, np.nan, 0.5))
    assert not (tmp_path / "x.png").exists()


@pytest.mark.slow
def test22_a_metric_that_cannot_be_computed_is_null_in_valid_json(scan, tmp_path):
    for f in sorted((scan / "test").glob("*.exr")):     # every test frame NaN: no render error
        write_exr(f, np.full((RES, RES, 3), np.nan, np.float32), finite=False)
    out = tmp_path / "r"
    r = cli("fit", scan, "--out", out, "--iters", ITERS, "--quiet", "--threads", "1")
    assert r.returncode == 0, r.stderr[-2000:]
    text = (out / "summary.json").read_text()

    def no_constant(name):
        raise AssertionError(f"summary.json holds {name}, which is not JSON")
    s = json.loads(text, parse_constant=no_constant)
    assert s["errors"]["render"] is None
    assert s["errors"]["diff"] is not None and np.isfinite(s["errors"]["diff"])


def test23_scene_xml_follows_res_on_both_sides(result_src, tmp_path):
    out = tmp_path / "a.exr"
    r = cli("render-scene", result_src / "scene.xml", "--spp", "1", "--param", "res=64", "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    assert read_exr(out).shape == (64, 64, 3)
    # a non-square camera keeps its aspect ratio
    from mi_svbrdf.io.result import scene_xml
    from mi_svbrdf.render.camera import Camera
    cam = Camera(**json.loads((result_src / "summary.json").read_text())["camera"]).scaled(RES, RES // 2)
    d = tmp_path / "wide"
    d.mkdir()
    for f in result_src.iterdir():
        if f.suffix in (".exr", ".ply"):
            shutil.copy(f, d / f.name)
    (d / "scene.xml").write_text(scene_xml(cam, 1.0, [0, 0, 2]))
    r = cli("render-scene", d / "scene.xml", "--spp", "1", "--param", "res=64", "--out", tmp_path / "b.exr")
    assert r.returncode == 0, r.stderr[-2000:]
    assert read_exr(tmp_path / "b.exr").shape == (32, 64, 3)


def test24_fit_overwrite_never_removes_the_prior_it_reads(result_src, scan, tmp_path):
    # --prior inside a result that --overwrite would replace: refused before any work
    import shutil
    from mi_svbrdf.prior.autoencoder import DEFAULT_WEIGHTS
    out = tmp_path / "r"
    shutil.copytree(result_src, out)
    prior = out / "myprior.pt"
    shutil.copy(DEFAULT_WEIGHTS, prior)
    before = prior.read_bytes()
    for extra in ((), ("--check",)):
        r = cli("fit", scan, "--out", out, "--prior", prior, "--overwrite", "--iters", ITERS, "--quiet", *extra)
        refused(r, "--out")
        assert prior.read_bytes() == before


# ---------------------------------------------------------------------- every command keeps fit's promises
def test25_overwrite_replaces_only_images_the_same_command_wrote(result_src, scan, tmp_path):
    from mi_svbrdf.io.exr import check_image_output, image_command
    from mi_svbrdf.io.guard import OutputError
    user = tmp_path / "copy"                   # a copied scan frame and gt map: marked, but no command's
    user.mkdir()
    shutil.copy(scan / "frames" / "000.exr", user / "000.exr")
    shutil.copy(scan / "gt" / "diffuse.exr", user / "diffuse.exr")
    before = tree(user)
    r = cli("render", result_src, "--light", "0,0,2", "--spp", "1", "--out", user / "000.exr", "--overwrite")
    assert "not by 'render'" in one_line(refused(r, str(user / "000.exr")))
    r = cli("render-scene", result_src / "scene.xml", "--spp", "1", "--out", user / "diffuse.exr", "--overwrite")
    one_line(refused(r, str(user / "diffuse.exr"), "not by 'render-scene'"))
    assert tree(user) == before
    img = np.full((4, 4, 3), 0.5, np.float32)
    for cmd in ("render", "render-scene", "materials"):
        for ext in (".png", ".exr"):
            p = tmp_path / f"{cmd}{ext}"
            (write_exr if ext == ".exr" else write_png)(p, img, command=cmd)
            assert image_command(p) == cmd
            check_image_output(p, overwrite=True, command=cmd)          # its own image: replaced
            for other in {"render", "render-scene", "materials"} - {cmd}:
                with pytest.raises(OutputError, match=f"written by mi-svbrdf '{cmd}', not by '{other}'"):
                    check_image_output(p, overwrite=True, command=other, suffixes=(".png", ".exr"))
    write_png(tmp_path / "plain.png", img)                              # a frame, a map: no command
    with pytest.raises(OutputError, match="not by 'render'"):
        check_image_output(tmp_path / "plain.png", overwrite=True, command="render")


def test26_overwrite_replaces_only_the_files_the_command_wrote(result_src, scan, tmp_path):
    res = tmp_path / "r"
    shutil.copytree(result_src, res)
    (res / "notes.txt").write_text("mine")
    (res / "renders" / "mine.png").write_bytes(b"my render")
    (res / "stale.png").write_bytes(b"an output of an older run")      # listed in the marker: fit's
    m = json.loads((res / MARKER).read_text())
    assert "diffuse.exr" in m["files"] and MARKER not in m["files"]
    m["files"].append("stale.png")
    (res / MARKER).write_text(json.dumps(m))
    r = cli("fit", scan, "--out", res, "--iters", ITERS, "--quiet", "--threads", "1", "--overwrite")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (res / "notes.txt").read_text() == "mine" and (res / "renders" / "mine.png").read_bytes() == b"my render"
    assert not (res / "stale.png").exists()
    m = json.loads((res / MARKER).read_text())
    assert "notes.txt" not in m["files"] and "renders/mine.png" not in m["files"]
    # the same rule for an export folder (and every folder swapped in: scan-from-video, fit-batch)
    out = tmp_path / "mi"
    assert cli("export", res, "--format", "mitsuba", "--out", out).returncode == 0
    (out / "readme.md").write_text("my notes")
    r = cli("export", res, "--format", "mitsuba", "--out", out, "--overwrite")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (out / "readme.md").read_text() == "my notes" and (out / "scene.xml").is_file()
    # a user's file where the new output writes one of that name: refused, neither is lost
    from mi_svbrdf.io.atomic import swap_in_dir
    from mi_svbrdf.io.guard import OutputError, staging_dir, write_marker
    tmp = staging_dir(out)
    (tmp / "readme.md").write_text("the command's")
    write_marker(tmp, "export")
    with pytest.raises(OutputError, match="readme.md was added by you"):
        swap_in_dir(tmp, out)
    assert (out / "readme.md").read_text() == "my notes"
    shutil.rmtree(tmp)


def test27_training_weights_are_replaced_only_with_overwrite_and_only_their_own(result_src, tmp_path, capsys):
    import torch
    from mi_svbrdf.cli import main
    from mi_svbrdf.cli.common import check_weights_out
    from mi_svbrdf.io.guard import OutputError
    prior, init, user = tmp_path / "prior.pt", tmp_path / "init.pt", tmp_path / "user.pt"
    torch.save({"format": "mi_svbrdf.prior/1"}, prior)
    torch.save({"format": "mi_svbrdf.init_net/1"}, init)
    user.write_bytes(b"my weights")
    with pytest.raises(OutputError, match="pass --overwrite"):
        check_weights_out(prior, "train-prior", "mi_svbrdf.prior/1")
    check_weights_out(prior, "train-prior", "mi_svbrdf.prior/1", overwrite=True)
    for p, cmd, fmt in ((user, "train-prior", "mi_svbrdf.prior/1"), (init, "train-prior", "mi_svbrdf.prior/1"),
                        (prior, "train-init", "mi_svbrdf.init_net/1")):
        with pytest.raises(OutputError, match=f"not weights that '{cmd}' wrote"):
            check_weights_out(p, cmd, fmt, overwrite=True)
    log = tmp_path / "log"
    assert main(["train-prior", "--minutes", "0.01", "--out", str(prior), "--log-dir", str(log), "--no-progress"]) == 2
    assert "--overwrite" in capsys.readouterr().err and not log.exists()
    assert main(["train-init", "--minutes", "0.01", "--out", str(user), "--log-dir", str(log), "--overwrite",
                 "--cache", str(tmp_path / "c"), "--no-generate"]) == 2
    assert "user.pt" in capsys.readouterr().err and not log.exists()
    # --cache is an output too: never a fit result; --samples at least one batch, at parse time
    before = tree(result_src)
    assert main(["train-init", "--out", str(tmp_path / "new.pt"), "--log-dir", str(log),
                 "--cache", str(result_src), "--no-generate"]) == 2
    assert "--cache" in capsys.readouterr().err and tree(result_src) == before and not log.exists()
    assert main(["train-init", "--samples", "1", "--out", str(tmp_path / "new.pt")]) == 2
    assert "--samples" in capsys.readouterr().err


def test28_generate_refuses_a_set_made_with_other_settings_or_holding_a_broken_object(tmp_path):
    out = tmp_path / "set"
    r = cli("generate", "--set", "mini", "--only", "1", "--res", "16", "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    info = json.loads((out / MARKER).read_text())["info"]
    assert info["res"] == 16 and info["frames"] == "exr" and info["seed"] == 0
    before = tree(out)
    for extra, named in ((["--res", "32"], "--res 16, now 32"), (["--res", "16", "--png"], "--png"),
                         (["--res", "16", "--seed", "1"], "--seed 0, now 1")):
        r = cli("generate", "--set", "mini", "--only", "1", "--out", out, *extra)
        one_line(refused(r, str(out), named))
    assert tree(out) == before
    # a set written before its marker recorded the settings: the objects tell
    m = json.loads((out / MARKER).read_text())
    m["info"] = {"set": "mini", "seed": 0}
    (out / MARKER).write_text(json.dumps(m))
    from mi_svbrdf.io.guard import OutputError
    from mi_svbrdf.synth.generate import GenerateConfig, check_set_folder, set_info
    from mi_svbrdf.synth.protocol import ProtocolConfig
    obj = next(p for p in out.iterdir() if p.is_dir())
    with pytest.raises(OutputError, match=f"{obj.name} was made with --res 16"):
        check_set_folder(out, set_info("mini", 0, GenerateConfig(protocol=ProtocolConfig(res=32))), [obj])
    with pytest.raises(OutputError, match="--png"):
        check_set_folder(out, set_info("mini", 0, GenerateConfig(protocol=ProtocolConfig(res=16),
                                                                frame_format="png")), [obj])
    (obj / "dense400" / "frames" / "007.exr").unlink()               # a broken object
    r = cli("generate", "--set", "mini", "--only", "1", "--res", "16", "--out", out)
    one_line(refused(r, obj.name, "incomplete or broken", "007.exr"))


def test29_export_validates_lights_mesh_and_xml_before_copying(result_src, tmp_path):
    from mi_svbrdf.io.export import ExportError, export_mitsuba
    cases = [("lights.json", "{not json", "lights.json: not valid JSON"),
             ("lights.json", '{"positions": [[0, 0, 2]], "intensity": NaN}', "lights.json: not valid JSON"),
             ("lights.json", '{"positions": [[0, 0, 2]], "intensity": -1}', "'intensity' must be"),
             ("lights.json", '{"positions": [[0, 0]], "intensity": 3}', "'positions' must be"),
             ("object.ply", "ply\nformat ascii 1.0\nend_header\n", "object.ply"),
             ("scene.xml", "<scene version='3.0.0'>", "scene.xml: not a readable XML"),
             ("lights.xml", "<html/>", "lights.xml: not a Mitsuba scene")]
    for name, text, match in cases:
        res = tmp_path / "r"
        shutil.rmtree(res, ignore_errors=True)
        shutil.copytree(result_src, res)
        (res / name).write_text(text)
        with pytest.raises(ExportError, match=match):
            export_mitsuba(res, tmp_path / "mi")
        assert not (tmp_path / "mi").exists()
    # the error for a malformed lights.json names it, for every format (issue 23 item 11)
    res = tmp_path / "r"
    (res / "lights.json").write_text("{not json")
    (res / "object.ply").write_bytes((result_src / "object.ply").read_bytes())
    r = cli("export", res, "--format", "glb", "--out", tmp_path / "a.glb")
    assert one_line(refused(r, str(res / "lights.json"))).startswith("error:")


def test30_prior_eval_json_writes_null_for_a_metric_that_cannot_be_computed(tmp_path, capsys, monkeypatch):
    import mi_svbrdf.prior.evaluate as pe
    from mi_svbrdf.cli import main
    monkeypatch.setattr(pe, "evaluate_folder", lambda *a, **k: {"count": 1, "normal_deg": float("nan"),
                                                               "trivial": {"normal_deg": float("inf")}})
    assert main(["prior-eval", str(tmp_path), "--json"]) == 0

    def no_constant(name):
        raise AssertionError(f"prior-eval --json printed {name}, which is not JSON")
    d = json.loads(capsys.readouterr().out, parse_constant=no_constant)
    assert d == {"count": 1, "normal_deg": None, "trivial": {"normal_deg": None}}


def test31_a_zero_normal_is_exported_as_the_mesh_normal_with_a_warning(result_src, tmp_path):
    import cv2
    res = tmp_path / "r"
    shutil.copytree(result_src, res)
    from mi_svbrdf.io.exr import read_mask
    mask = read_mask(res / "mask.png")
    cj, ci = (int(round(x.mean())) for x in np.nonzero(mask))          # well inside the object
    pick = (np.full(5, cj), np.arange(ci - 2, ci + 3))
    assert mask[pick].all()
    n = read_exr(res / "normal.exr")
    n[pick] = 0.0
    write_exr(res / "normal.exr", n)
    out = tmp_path / "tex"
    r = cli("export", res, "--format", "textures", "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "5 object texels have a zero normal" in r.stderr and "normal.exr" in r.stderr
    png = cv2.imread(str(out / "normal.png"), cv2.IMREAD_UNCHANGED)[..., ::-1]
    assert (png[pick][:, 2] == 255).all() and np.isin(png[pick][:, :2], (127, 128)).all()
    assert json.loads((out / "material.json").read_text())["counts"]["texels_zero_normal"] == 5


def test32_render_and_render_scene_errors_are_one_line(result_src, tmp_path):
    r = cli("render-scene", result_src / "scene.xml", "--spp", "1", "--param", "res=0", "--out", tmp_path / "a.png")
    line = one_line(refused(r, "scene.xml", "res=0"))
    assert "internal error" not in line
    res = tmp_path / "r"
    shutil.copytree(result_src, res)
    _nan_at(res / "diffuse.exr")
    r = cli("render", res, "--light", "0,0,2", "--spp", "1", "--out", tmp_path / "b.png")
    assert "1 texels are NaN" in one_line(refused(r, str(res / "diffuse.exr")))
    r = cli("render-scene", res / "scene.xml", "--spp", "1", "--out", tmp_path / "b.png")
    line = one_line(refused(r, "scene.xml", "NaN"))
    assert "File " not in line and "Traceback" not in line               # Mitsuba's message, no traceback
    env = tmp_path / "env.exr"
    write_exr(env, np.ones((8, 16, 3), np.float32))
    for extra, named in ((["--light", "0,0,2"], "--light"), (["--intensity", "3"], "--intensity")):
        r = cli("render", result_src, "--envmap", env, *extra, "--out", tmp_path / "c.png")
        one_line(refused(r, "--envmap", named))
    assert not any((tmp_path / f).exists() for f in ("a.png", "b.png", "c.png"))


def test33_fit_batch_refuses_a_bad_scan_at_once_and_a_failed_unit_is_exit_2(scan, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(scan, bad)
    _nan_at(bad / "collocated.exr")
    out = tmp_path / "b"
    r = cli("fit-batch", scan, bad, "--out", out, "--iters", ITERS, "--quiet", "--threads", "1")
    one_line(refused(r, str(bad), "collocated.exr", "NaN"))
    assert not out.exists()
    r = cli("fit-batch", scan, "--out", out, "--iters", ITERS, "--quiet", "--threads", "1", "--timeout", "0.01")
    err = refused(r, "1 of 1 scans failed", str(out / "batch.json"))
    assert "internal error" not in err
    assert "ran past the timeout of 0.01 s" in json.loads((out / "batch.json").read_text())["rows"][0]["error"]


def test34_scan_json_refuses_misspelt_keys_and_non_finite_numbers(scan):
    from mi_svbrdf.io.scan import ScanError, load_scan
    good = (scan / "scan.json").read_text()

    def edit(fn):
        d = json.loads(good)
        fn(d)
        (scan / "scan.json").write_text(json.dumps(d))
    cases = [(lambda d: d.update(colorspce=d.pop("colorspace")), "unknown key 'colorspce'; did you mean 'colorspace'"),
             (lambda d: d.update(intensty=3.0), "did you mean 'intensity'"),
             (lambda d: d["frames"][0].update(lihgt=d["frames"][0].pop("light")),
              "unknown key 'frames[0].lihgt'; did you mean 'light'"),
             (lambda d: d["camera"].update(fovdeg=60), "unknown key 'camera.fovdeg'; did you mean 'fov_deg'"),
             (lambda d: d["gt"].update(difuse=d["gt"]["diffuse"]), "unknown key 'gt.difuse'; did you mean 'diffuse'")]
    for fn, match in cases:
        edit(fn)
        with pytest.raises(ScanError, match=match.replace("[", r"\[").replace("]", r"\]")) as e:
            load_scan(scan)
        assert str(scan / "scan.json") in str(e.value)
    edit(lambda d: d.update(note={"made_by": "me"}))                     # other keys: kept as metadata
    assert load_scan(scan).extra["note"] == {"made_by": "me"}
    for bad, token in (('"intensity": NaN', "NaN"), ('"intensity": 1e400', "1e400"),
                       ('"intensity": -Infinity', "-Infinity")):
        text = good.replace('"intensity": ' + json.dumps(json.loads(good)["intensity"]), bad)
        assert text != good
        (scan / "scan.json").write_text(text)
        with pytest.raises(ScanError, match=f"line {text[:text.index(bad)].count(chr(10)) + 1}: {token} is not"):
            load_scan(scan)


def test35_evaluate_locks_its_data_folder(tmp_path):
    data = tmp_path / "data"
    p = _holder(data)
    try:
        r = cli("evaluate", "--set", "mini", "--quick", "--data", data, "--out", tmp_path / "e", "--init-rows")
        one_line(refused(r, "--data", str(data), f"pid {p.pid}"))
    finally:
        p.kill()
        p.wait()
    assert not (tmp_path / "e").exists()


def test36_resume_and_restart_together_are_refused(scan, tmp_path):
    out = tmp_path / "r"
    state = _state_for(scan, out)
    (state / "ckpt_latent.npz").write_bytes(b"kept")
    kept = tree(state)
    for extra in ((), ("--check",)):
        r = cli("fit", scan, "--out", out, "--iters", ITERS, "--quiet", "--resume", "--restart", *extra)
        line = one_line(refused(r, "--resume", "--restart"))
        assert "internal error" not in line
    assert tree(state) == kept and not out.exists()          # neither continued nor discarded


@pytest.mark.parametrize("case", ["ckpt_truncated", "ckpt_foreign", "variant"])
def test37_check_refuses_a_bad_checkpoint_and_an_unknown_variant(scan, tmp_path, case):
    out, extra = tmp_path / "r", ["--resume"]
    if case == "variant":
        extra, named = ["--variant", "no_such_variant"], "--variant"
    else:
        state = _state_for(scan, out)
        ck = named = state / "ckpt_latent.npz"
        if case == "ckpt_truncated":
            ck.write_bytes(b"PK\x03\x04 truncated")
        else:
            np.savez(ck, weights=np.zeros(3))                   # somebody else's npz
    before = tree(tmp_path)
    check = one_line(refused(cli("fit", scan, "--out", out, "--iters", ITERS, "--check", *extra), named))
    fit = one_line(refused(cli("fit", scan, "--out", out, "--iters", ITERS, "--quiet", "--threads", "1",
                               *extra), named))
    assert check == fit and "internal error" not in check   # the same check, the same refusal
    assert tree(tmp_path) == before and not out.exists()


def test38_check_reads_the_initializers_from_the_registry(scan_src):
    from mi_svbrdf.fit.latent import LatentConfig
    from mi_svbrdf.fit.pipeline import FitConfig, preflight
    from mi_svbrdf.initializers import INITIALIZERS, register_initializer
    from mi_svbrdf.io.scan import load_scan
    s = load_scan(scan_src)
    with pytest.raises(ValueError, match="--init 'mine': unknown initializer"):
        preflight(s, FitConfig(init="mine", latent=LatentConfig(iterations=0)))
    image = INITIALIZERS["image"]
    register_initializer("mine", image.fn, image.config_class, description="a test's")
    try:
        inputs, _ = preflight(s, FitConfig(init="mine", latent=LatentConfig(iterations=0)))
        assert len(inputs.frames) == s.num_frames
    finally:
        del INITIALIZERS["mine"]


def _set_intensity(res, value):
    d = json.loads((res / "lights.json").read_text())
    d["intensity"] = value
    (res / "lights.json").write_text(json.dumps(d))


@pytest.mark.parametrize("value", [-3, 0, "NaN"])
def test39_a_non_positive_intensity_in_lights_json_is_refused_by_render_and_export(result_src, tmp_path, value):
    res = tmp_path / "r"
    shutil.copytree(result_src, res)
    if value == "NaN":
        text = (res / "lights.json").read_text()
        d = json.loads(text)
        (res / "lights.json").write_text(text.replace(json.dumps(d["intensity"]), "NaN"))
        assert "NaN" in (res / "lights.json").read_text()
    else:
        _set_intensity(res, value)
    before = tree(res)
    line = one_line(refused(cli("render", res, "--light", "0,0,2", "--spp", "1", "--out", tmp_path / "a.png"),
                            str(res / "lights.json")))
    assert "internal error" not in line
    if value != "NaN":
        assert "'intensity' must be a finite positive number" in line
        for fmt, out in (("textures", tmp_path / "tex"), ("glb", tmp_path / "a.glb"), ("mitsuba", tmp_path / "mi")):
            r = cli("export", res, "--format", fmt, "--out", out)
            assert "'intensity' must be" in one_line(refused(r, str(res / "lights.json"))), fmt
            assert not out.exists()
    assert tree(res) == before and not (tmp_path / "a.png").exists()


def _object_texels(res, n):
    """``n`` object texels of a result (rows, columns), well inside its mask."""
    from mi_svbrdf.io.exr import read_mask
    mask = read_mask(res / "mask.png")
    cj, ci = (int(round(x.mean())) for x in np.nonzero(mask))
    pick = (np.full(n, cj), np.arange(ci - n // 2, ci - n // 2 + n))
    assert mask[pick].all()
    return pick


def test40_export_and_render_refuse_negative_or_zero_map_values_naming_the_file(result_src, tmp_path):
    res = tmp_path / "r"
    half = (slice(0, RES // 2),)                                 # the top half: object and background
    for name, where, value, named in (("roughness", half, -5.0, f"{RES // 2 * RES} texels are negative"),
                                      ("diffuse", 3, -0.1, "3 texels are negative"),
                                      ("roughness", 4, 0.0, "4 object texels with a zero roughness")):
        shutil.rmtree(res, ignore_errors=True)
        shutil.copytree(result_src, res)
        img = read_exr(res / f"{name}.exr")
        img[where if isinstance(where, tuple) else _object_texels(res, where)] = value
        write_exr(res / f"{name}.exr", img)
        before = tree(res)
        for fmt, out in (("textures", tmp_path / "tex"), ("glb", tmp_path / "a.glb"), ("mitsuba", tmp_path / "mi")):
            line = one_line(refused(cli("export", res, "--format", fmt, "--out", out), str(res / f"{name}.exr")))
            assert named in line and "refusing to export" in line, (fmt, line)
            assert not out.exists()
        line = one_line(refused(cli("render", res, "--light", "0,0,2", "--spp", "1", "--out", tmp_path / "a.png"),
                                str(res / f"{name}.exr")))
        assert named in line and not (tmp_path / "a.png").exists()
        assert tree(res) == before


def test41_a_texture_value_computed_as_nan_is_refused_never_written_as_black(result_src):
    from mi_svbrdf.io.export import ExportError, build_export, texture_images
    _, em = build_export(result_src)
    texture_images(em)                                           # the result as it is: fine
    em.normal_tangent[_object_texels(result_src, 2)] = np.nan    # e.g. a degenerate tangent frame
    with pytest.raises(ExportError, match="2 texels of a texture computed from the maps are NaN"):
        texture_images(em)


def test42_training_out_is_never_a_file_of_its_log_dir_and_refusals_write_nothing(tmp_path, capsys):
    from mi_svbrdf.cli import main
    log = tmp_path / "log"
    for out in (log / "train_state.pt", tmp_path / "x" / ".." / "log" / "train_state.pt"):   # the same file
        assert main(["train-prior", "--steps", "1", "--minutes", "0.05", "--threads", "1", "--no-progress",
                     "--out", str(out), "--log-dir", str(log)]) == 2
        err = capsys.readouterr().err
        named = log / "train_state.pt"            # an --out through '..' is named as the file it is
        assert one_line(err).startswith(f"error: --out {named}: is {log / 'train_state.pt'}, a file 'train-prior' "
                                        "writes in --log-dir"), err
        assert not log.exists()
    # --resume without a state, train-init on an empty cache: refused before a marker is written
    assert main(["train-prior", "--resume", "--minutes", "0.01", "--no-progress", "--out", str(tmp_path / "p.pt"),
                 "--log-dir", str(log)]) == 2
    assert "no training state" in one_line(capsys.readouterr().err) and not log.exists()
    cache = tmp_path / "cache"
    assert main(["train-init", "--no-generate", "--minutes", "0.01", "--out", str(tmp_path / "i.pt"),
                 "--log-dir", str(log), "--cache", str(cache)]) == 2
    assert "no cached samples" in one_line(capsys.readouterr().err)
    assert not log.exists() and not cache.exists()
    assert main(["train-init", "--no-generate", "--minutes", "0.01", "--out", str(tmp_path / "x.pt"),
                 "--log-dir", str(tmp_path / "x.pt"), "--cache", str(cache)]) == 2
    assert "is the --log-dir folder too" in one_line(capsys.readouterr().err)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test43_every_json_printer_prints_valid_json_for_a_metric_that_cannot_be_computed(tmp_path, capsys, monkeypatch):
    import mi_svbrdf.cli.evaluate as ce
    import mi_svbrdf.cli.init_eval as ie
    import mi_svbrdf.evaluation.wild as ew
    from mi_svbrdf.cli import main
    nan = float("nan")
    monkeypatch.setattr(ce, "init_rows", lambda cfg: [{"object": "o", "render": nan, "diff": np.float32(0.5)}])
    monkeypatch.setattr(ce, "init_rows_markdown", lambda rows: "| table |")
    monkeypatch.setattr(ce, "run_evaluation", lambda *a, **k: {"rows": [{"render": nan}], "failed": [],
                                                                "fig8": False})
    monkeypatch.setattr(ce, "table_markdown", lambda rows: "| table |")
    monkeypatch.setattr(ew, "run_wild", lambda cfg, *a, **k: {"rows": [{"render": float("inf")}],
                                                                "means": {"render": nan}})
    monkeypatch.setattr(ew, "wild_markdown", lambda res: "| table |")
    monkeypatch.setattr(ie, "evaluate", lambda *a, **k: {"mean": {"image": {"diff": nan, "rou": nan, "spe": nan,
                                                                             "nrm": nan, "seconds": 0.0}}})

    def no_constant(name):
        raise AssertionError(f"--json printed {name}, which is not JSON")
    base = ["evaluate", "--set", "mini", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "e"),
            "--json", "--threads", "1"]
    for argv, key, want in ((base + ["--init-rows"], "init_rows", [{"object": "o", "render": None, "diff": 0.5}]),
                            (base, "rows", [{"render": None}]),
                            (["evaluate", "--set", "wild", "--data", str(tmp_path / "wild"), "--out",
                              str(tmp_path / "w"), "--json"], "means", {"render": None})):
        assert main(argv) == 0, capsys.readouterr().err
        last = capsys.readouterr().out.strip().splitlines()[-1]
        assert json.loads(last, parse_constant=no_constant)[key] == want, argv
    assert ie.main(["--objects", "0", "--init", "image"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads(last, parse_constant=no_constant) == {"image": {"diff": None, "rou": None, "spe": None,
                                                                       "nrm": None, "seconds": 0.0}}


def test44_a_symlinked_out_is_refused_where_the_output_is_replaced_whole(result_src, scan, tmp_path):
    real = tmp_path / "real"
    shutil.copytree(result_src, real)
    link = tmp_path / "lnk"
    link.symlink_to(real, target_is_directory=True)
    before = tree(real)
    r = cli("fit", scan, "--out", link, "--overwrite", "--iters", ITERS, "--quiet", "--threads", "1")
    assert "is a symbolic link" in one_line(refused(r, "--out", str(link)))
    assert link.is_symlink() and os.readlink(link) == str(real) and tree(real) == before
    mi = tmp_path / "mi"
    assert cli("export", result_src, "--format", "mitsuba", "--out", mi).returncode == 0
    (tmp_path / "milink").symlink_to(mi, target_is_directory=True)
    r = cli("export", result_src, "--format", "mitsuba", "--out", tmp_path / "milink", "--overwrite")
    one_line(refused(r, "is a symbolic link"))
    img = tmp_path / "img.png"
    assert cli("render", result_src, "--light", "0,0,2", "--spp", "1", "--out", img).returncode == 0
    (tmp_path / "imglink.png").symlink_to(img)
    r = cli("render", result_src, "--light", "0,0,2", "--spp", "1", "--out", tmp_path / "imglink.png", "--overwrite")
    one_line(refused(r, "is a symbolic link"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["img.png", "imglink.png", "lnk", "mi", "milink", "real",
                                                          "scan"]
    # a folder a command adds to is written through a link; a link made while a command ran is
    # never replaced by the swap
    from mi_svbrdf.io import guard
    from mi_svbrdf.io.atomic import swap_in_dir
    (tmp_path / "logs").mkdir()
    (tmp_path / "loglink").symlink_to(tmp_path / "logs", target_is_directory=True)
    guard.check_output(tmp_path / "loglink", command="train-prior", into=True, flag="--log-dir")
    tmp = guard.staging_dir(link)
    with pytest.raises(guard.OutputError, match="is a symbolic link"):
        swap_in_dir(tmp, link)
    assert link.is_symlink() and tree(real) == before


def test45_a_flag_value_starting_with_a_minus_gets_a_clear_message(scan, result_src, tmp_path):
    r = cli("fit", scan, "--out", tmp_path / "r", "--iters", "-5,10")
    err = refused(r, "--iters")
    assert "argument --iters: expected two integers 'LATENT,REFINE' in [0, 1000000], got -5,10" in err
    assert "expected one argument" not in err
    r = cli("render", result_src, "--light", "-1,0,2", "--out", tmp_path / "a.png")
    assert "argument --light: -1,0,2 starts with '-', so it reads as an option: write --light=-1,0,2" in refused(r)
    assert "expected one argument" in refused(cli("fit", scan, "--out", tmp_path / "r", "--iters"), "--iters")
    assert not (tmp_path / "r").exists() and not (tmp_path / "a.png").exists()


def test46_a_truncated_exr_is_one_line_without_the_library_s_messages(result_src, tmp_path):
    res = tmp_path / "r"
    shutil.copytree(result_src, res)
    for k in ("normal", "base_normal", "detail_normal"):
        with open(res / f"{k}.exr", "r+b") as f:
            f.truncate(500)
    r = cli("export", res, "--format", "textures", "--out", tmp_path / "tex")
    assert "not a readable EXR file" in one_line(refused(r, str(res / "normal.exr")))
    assert r.stdout == "" and "EXR_ERR" not in r.stderr
    r = cli("render", res, "--light", "0,0,2", "--spp", "1", "--out", tmp_path / "a.png")
    one_line(refused(r, "normal.exr"))
    assert r.stdout == ""


def test47_a_corrupt_video_is_one_line_without_ffmpeg_s_messages(scan, tmp_path):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(np.random.default_rng(47).integers(0, 256, 20000, dtype=np.uint8).tobytes())
    col = tmp_path / "col.png"
    write_png(col, read_exr(scan / "collocated.exr"))
    r = cli("scan-from-video", bad, "--collocated", col, "--fov", "60", "--out", tmp_path / "s")
    assert "not a readable video" in one_line(refused(r, str(bad)))
    assert "moov" not in r.stderr and r.stdout == ""
    assert not (tmp_path / "s").exists()


def test48_an_albedo_above_one_is_refused_by_export_and_render(result_src, tmp_path):
    res = tmp_path / "r"
    for name, value, n in (("specular", 50.0, 3), ("diffuse", 1.01, 2)):
        shutil.rmtree(res, ignore_errors=True)
        shutil.copytree(result_src, res)
        img = read_exr(res / f"{name}.exr")
        assert img.max() <= 1.0                                   # what a fit writes
        img[_object_texels(res, n)] = value
        write_exr(res / f"{name}.exr", img)
        before = tree(res)
        for fmt, out in (("textures", tmp_path / "tex"), ("glb", tmp_path / "a.glb"), ("mitsuba", tmp_path / "mi")):
            line = one_line(refused(cli("export", res, "--format", fmt, "--out", out), str(res / f"{name}.exr")))
            assert f"{n} texels are above 1" in line and "refusing to export" in line, (fmt, line)
            assert not out.exists()
        line = one_line(refused(cli("render", res, "--light", "0,0,2", "--spp", "1", "--out", tmp_path / "a.png"),
                                str(res / f"{name}.exr")))
        assert f"{n} texels are above 1" in line and not (tmp_path / "a.png").exists()
        assert tree(res) == before


def test49_an_envmap_with_negative_or_non_finite_pixels_is_refused(result_src, tmp_path):
    env = tmp_path / "env.exr"
    for value, named in ((-5.0, "3 of 1024 pixels are negative"), (np.nan, "3 of 1024 pixels are NaN or Inf"),
                         (np.inf, "3 of 1024 pixels are NaN or Inf")):
        img = np.full((RES, RES, 3), 0.5, np.float32)
        img[0, :3, 1] = value
        write_exr(env, img, finite=False)
        r = cli("render", result_src, "--envmap", env, "--spp", "1", "--out", tmp_path / "a.exr")
        assert named in one_line(refused(r, "--envmap", str(env)))
        assert not (tmp_path / "a.exr").exists()


def test50_a_checkpoint_of_another_kind_is_refused_as_a_prior(scan, tmp_path):
    from mi_svbrdf.initializers.learned.model import DEFAULT_WEIGHTS
    r = cli("fit", scan, "--out", tmp_path / "o", "--prior", DEFAULT_WEIGHTS, "--check")
    line = one_line(refused(r, str(DEFAULT_WEIGHTS), "--prior"))
    assert "the learned initializer's weights" in line and "internal error" not in line
    r = cli("fit", scan, "--out", tmp_path / "o", "--prior", DEFAULT_WEIGHTS, "--iters", ITERS, "--quiet",
            "--threads", "1")
    assert "the learned initializer's weights" in one_line(refused(r, str(DEFAULT_WEIGHTS)))
    r = cli("prior-eval", tmp_path, "--weights", DEFAULT_WEIGHTS)
    line = one_line(refused(r, str(DEFAULT_WEIGHTS), "name another --weights"))
    assert "--prior" not in line
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    assert "name another --weights" in one_line(refused(cli("prior-eval", tmp_path, "--weights", junk), str(junk)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.pt", "scan"]


def test51_generate_never_writes_a_set_inside_another_command_s_output(result_src, tmp_path):
    synth = tmp_path / "synth"
    args = ("--set", "mini", "--only", "1", "--res", "16")
    assert cli("generate", *args, "--out", synth).returncode == 0
    before = tree(synth)
    scan = next(p for p in synth.iterdir() if p.is_dir())
    for out in (scan / "more", synth / "more", synth / "new" / "deeper"):
        line = one_line(refused(cli("generate", *args, "--out", out), "--out", str(out)))
        assert "the output of 'generate'" in line, line
        assert not out.exists()
    assert tree(synth) == before
    res = tmp_path / "r"
    shutil.copytree(result_src, res)
    assert "the output of 'fit'" in one_line(refused(cli("generate", *args, "--out", res / "more")))
    assert not (res / "more").exists()
    assert cli("generate", *args, "--out", synth).returncode == 0          # adding to the set itself: fine


def test52_a_checkpoint_holding_nan_is_refused_naming_the_file_and_restart(scan, tmp_path):
    from mi_svbrdf.fit.common import Checkpoint
    out = tmp_path / "r"
    ck = _state_for(scan, out) / "stage_lights.npz"
    Checkpoint(ck).save(0, {"lights": np.full((3, 3), np.nan), "intensity": np.float64(1.0)}, [])
    before = tree(tmp_path)
    for extra in (["--quiet", "--threads", "1"], ["--check"]):
        r = cli("fit", scan, "--out", out, "--iters", ITERS, "--resume", *extra)
        line = one_line(refused(r, str(ck), "--restart"))
        assert "9 values of 'lights' are NaN or Inf" in line and "internal error" not in line, line
    assert tree(tmp_path) == before and not out.exists()


def test53_a_foreign_or_truncated_marker_is_named_as_such_not_as_missing(scan, tmp_path, result_src):
    plain, foreign, cut = tmp_path / "plain", tmp_path / "foreign", tmp_path / "cut"
    plain.mkdir()
    (plain / "data.bin").write_text("precious")
    foreign.mkdir()
    (foreign / "data.bin").write_text("precious")
    (foreign / MARKER).write_text(json.dumps({"tool": "othertool", "command": "bake", "files": ["data.bin"]}))
    shutil.copytree(result_src, cut)
    with open(cut / MARKER, "r+b") as f:
        f.truncate(50)
    before = tree(tmp_path)
    for out, want in ((plain, f"(no {MARKER})"), (foreign, f"its {MARKER} is unreadable or not mi-svbrdf's"),
                      (cut, f"its {MARKER} is unreadable or not mi-svbrdf's")):
        r = cli("fit", scan, "--out", out, "--overwrite", "--iters", ITERS, "--quiet", "--threads", "1")
        line = one_line(refused(r, str(out)))
        assert want in line and "was not written by mi-svbrdf" in line, line
    assert tree(tmp_path) == before


def test54_known_lights_all_at_one_place_or_inside_the_object_are_refused(scan, tmp_path):
    before = tree(scan)
    assert cli("fit", scan, "--out", tmp_path / "o", "--known-lights", "--check").returncode == 0
    for light, named in ((lambda i: [0.0, 0.0, 0.0], "every frame's 'light' is at the same position"),
                         (lambda i: [0.01 * i, 0.0, 0.0],
                          "frames[0].light [0.0, 0.0, 0.0] lies inside the bounding box")):
        _edit_scan(scan, lambda d: [f.update(light=light(i)) for i, f in enumerate(d["frames"])])
        for extra in (["--check"], ["--iters", ITERS, "--quiet", "--threads", "1"]):
            r = cli("fit", scan, "--out", tmp_path / "o", "--known-lights", *extra)
            line = one_line(refused(r, str(scan / "scan.json"), "--known-lights"))
            assert named in line, line
        assert not (tmp_path / "o").exists()
    assert set(tree(scan)) == set(before)


def test55_fit_demo_and_fit_batch_never_write_inside_another_command_s_output(result_src, scan, tmp_path):
    res = tmp_path / "r"
    shutil.copytree(result_src, res)
    before = tree(res)
    for cmd in (("fit", scan, "--quiet"), ("fit", scan, "--check"), ("fit-batch", scan, "--quiet"), ("demo",)):
        for out in (res / "renders" / "new", res / "more"):
            r = cli(*cmd, "--out", out, "--iters", ITERS, "--threads", "1")
            line = one_line(refused(r, "--out", str(out)))
            assert f"is inside {res}, the output of 'fit'" in line, line
            assert not out.exists()
    assert tree(res) == before


@pytest.mark.parametrize("name,value,named", [("specular.exr", 50.0, "texels are above 1 (up to 50"),
                                              ("diffuse.exr", 5.0, "texels are above 1 (up to 5"),
                                              ("roughness.exr", -0.5, "has negative values")])
def test56_render_scene_refuses_albedo_above_one_or_negative_roughness_naming_the_file(
        result_src, tmp_path, name, value, named):
    res = tmp_path / "r"
    shutil.copytree(result_src, res)
    a = read_exr(res / name)
    a.reshape(-1, a.shape[-1] if a.ndim == 3 else 1)[: a.size // (2 * (a.shape[-1] if a.ndim == 3 else 1))] = value
    write_exr(res / name, a)
    before = tree(tmp_path)
    r = cli("render-scene", res / "scene.xml", "--spp", "1", "--out", tmp_path / "a.exr")
    refused(r, str(res / name), named)
    assert tree(tmp_path) == before and not (tmp_path / "a.exr").exists()


def test57_known_lights_behind_the_object_are_warned_about_not_refused(scan, tmp_path):
    r = cli("fit", scan, "--out", tmp_path / "o", "--known-lights", "--check")
    assert r.returncode == 0 and "warning" not in r.stderr, r.stderr[-2000:]
    _edit_scan(scan, lambda d: [f.update(light=[f["light"][0], f["light"][1], -f["light"][2]]) for f in d["frames"]])
    n = len(json.loads((scan / "scan.json").read_text())["frames"])
    r = cli("fit", scan, "--out", tmp_path / "o", "--known-lights", "--check")
    assert r.returncode == 0, r.stderr[-2000:]
    line = one_line(r)
    assert line.startswith("warning:") and str(scan / "scan.json") in line, line
    assert f"{n} of {n} frames' lights lie behind the object" in line, line
    assert not (tmp_path / "o").exists()


def test58_a_wrong_size_result_mask_is_refused_naming_the_file_and_both_sizes(result_src, tmp_path):
    import cv2
    res = tmp_path / "r"
    shutil.copytree(result_src, res)
    m = cv2.imread(str(res / "mask.png"), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(res / "mask.png"), cv2.resize(m, (RES // 2, RES // 2), interpolation=cv2.INTER_NEAREST))
    before = tree(tmp_path)
    for cmd in (["export", res, "--format", "textures", "--out", tmp_path / "tex"],
                ["export", res, "--out", tmp_path / "m.glb"],
                ["render", res, "--light", "0,0,2", "--spp", "1", "--out", tmp_path / "a.exr"]):
        line = one_line(refused(cli(*cmd), str(res / "mask.png")))
        assert f"{RES // 2}x{RES // 2} does not match diffuse.exr's {RES}x{RES}" in line, line
    assert tree(tmp_path) == before


def test59_prior_eval_refuses_a_material_folder_missing_a_map(tmp_path):
    maps = tmp_path / "maps"
    assert cli("materials", "--count", "2", "--res", "16", "--out", tmp_path / "s.png",
               "--maps-out", maps).returncode == 0
    first = sorted(p for p in maps.iterdir() if p.is_dir())[0]
    (first / "diffuse.exr").unlink()
    before = tree(tmp_path)
    line = one_line(refused(cli("prior-eval", maps), str(first), "missing diffuse.exr"))
    assert "internal error" not in line, line
    assert tree(tmp_path) == before


def test60_render_refuses_a_light_inside_the_object_naming_the_mesh(result_src, tmp_path):
    import trimesh
    v = np.asarray(trimesh.load(str(result_src / "object.ply"), force="mesh", process=False).vertices)
    centre = ",".join(f"{x:.6f}" for x in (v.min(0) + v.max(0)) / 2)
    before = tree(tmp_path)
    line = one_line(refused(cli("render", result_src, "--light", centre, "--spp", "1", "--out", tmp_path / "a.exr"),
                            "--light", str(result_src / "object.ply"), "inside the object"))
    assert "internal error" not in line, line
    assert tree(tmp_path) == before
    r = cli("render", result_src, "--light", "0,0,2", "--spp", "1", "--out", tmp_path / "ok.exr")
    assert r.returncode == 0 and (tmp_path / "ok.exr").is_file(), r.stderr[-2000:]


def test61_render_refuses_to_write_a_black_image_when_the_light_lights_nothing_seen(result_src, tmp_path):
    import re
    xml = (result_src / "scene.xml").read_text()
    o, t = (np.array([float(x) for x in re.search(fr'{k}="([^"]+)"', xml).group(1).split(",")])
            for k in ("origin", "target"))
    behind = ",".join(f"{x:.6f}" for x in t + 10 * (t - o))     # far behind the object, on the view axis
    before = tree(tmp_path)
    line = one_line(refused(cli("render", result_src, "--light", behind, "--spp", "1", "--out", tmp_path / "a.exr"),
                            "the image is black", str(tmp_path / "a.exr")))
    assert "not written" in line, line
    assert tree(tmp_path) == before


@pytest.mark.parametrize("cmd,why", [
    (["render-scene", "{res}/scene.xml", "--param", "intensity=-1"], "negative radiance"),
    (["render-scene", "{res}/scene.xml", "--param", "lx=0", "--param", "ly=0", "--param", "lz=0"], "is black"),
    (["render", "{res}", "--light", "0,0,1", "--intensity", "3.4e38"], "--intensity beyond float32"),
])
def test62_render_and_render_scene_never_write_a_negative_black_or_overflowed_image(result_src, tmp_path, cmd, why):
    before = tree(tmp_path)
    args = [c.format(res=result_src) for c in cmd] + ["--spp", "1", "--out", tmp_path / "a.exr"]
    line = one_line(refused(cli(*args), why, str(tmp_path / "a.exr")))
    assert line.startswith(f"error: {cmd[0]}:") and "not written" in line, line
    assert tree(tmp_path) == before


def test63_ctrl_c_of_fit_batch_says_what_is_kept_and_how_to_go_on(scan, tmp_path):
    out = tmp_path / "b"
    p = start("fit-batch", scan, "--out", out, "--iters", "3000,0", "--quiet", "--threads", "1")
    _wait_for(out, p)
    time.sleep(3.0)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err[-3000:]
    line = one_line(err)
    assert "interrupted" in line and str(out) in line and "rerun the same command" in line, line


@pytest.mark.parametrize("image,maps", [("--out", "s.png"), ("--hist", "h.png"), ("--out", "m")])
def test64_materials_refuses_maps_out_at_or_around_its_image_before_writing(tmp_path, image, maps):
    png = tmp_path / ("m/s.png" if maps == "m" else maps)
    r = cli("materials", "--count", "2", "--res", "16", image, png, "--maps-out", tmp_path / maps)
    line = one_line(refused(r, image, "--maps-out", str(png)))
    assert line.startswith("error: ") and ("name the same path" in line or "is inside --maps-out" in line), line
    assert r.stdout == "" and sorted(tmp_path.iterdir()) == []


def test65_scan_from_video_onto_its_existing_scan_is_refused_before_the_video_is_read(scan, tmp_path):
    from mi_svbrdf.io.video import write_video
    frames = [read_exr(p) for p in sorted((scan / "frames").glob("*.exr"))]
    gain = [np.array([1.0 + 0.5 * (i % 2), 1.0, 1.0 + 0.5 * (i % 3 == 0)]) * (0.5 + i / len(frames))
            for i in range(len(frames))]            # auto exposure, auto white balance: warned
    video = write_video([np.clip(f * g, 0, 1) for f, g in zip(frames, gain)], tmp_path / "v.mp4", fps=10)
    col = tmp_path / "col.png"
    write_png(col, read_exr(scan / "collocated.exr"))
    out = tmp_path / "sc"
    first = cli("scan-from-video", video, "--collocated", col, "--fov", "60", "--out", out)
    assert first.returncode == 0 and (out / MARKER).is_file(), first.stderr[-2000:]
    assert "warning:" in first.stderr, first.stderr[-2000:]
    before = tree(tmp_path)
    t = time.time()
    r = cli("scan-from-video", video, "--collocated", col, "--fov", "60", "--out", out)
    line = one_line(refused(r, "--out", str(out), "already exists", "--overwrite"))
    assert line.startswith("error: ") and "warning" not in r.stderr and r.stdout == "", r.stderr
    assert time.time() - t < 30 and tree(tmp_path) == before


def test66_train_init_names_a_truncated_cache_shard_and_how_to_render_it_again(tmp_path):
    from mi_svbrdf.initializers.learned.data import KEYS, TRAIN_POOL_SEED, VAL_POOL_SEED, shard_path
    from mi_svbrdf.io.guard import write_marker
    cache = tmp_path / "cache"
    cache.mkdir()
    write_marker(cache, "train-init")
    for seed, shard in ((TRAIN_POOL_SEED, 0), (VAL_POOL_SEED, 0), (VAL_POOL_SEED, 1)):
        np.savez(shard_path(cache, seed, shard), **{k: np.zeros((2, 1)) for k in (*KEYS, "index")})
    cut = shard_path(cache, VAL_POOL_SEED, 0)
    with open(cut, "r+b") as f:
        f.truncate(50)
    before = tree(tmp_path)
    for extra in (["--no-generate"], []):       # rendering keeps a shard already there: named up front too
        r = cli("train-init", "--samples", "16", "--minutes", "0.01", "--no-progress", "--cache", cache,
                "--log-dir", tmp_path / "log", "--out", tmp_path / "i.pt", *extra)
        line = one_line(refused(r, str(cut), "not a readable sample shard", "delete it"))
        assert line.startswith("error: ") and "without --no-generate" in line, line
        assert tree(tmp_path) == before and not (tmp_path / "log").exists() and not (tmp_path / "i.pt").exists()


def test67_ctrl_c_of_train_prior_says_whether_a_state_was_kept_and_how_to_resume(tmp_path):
    log, state = tmp_path / "log", tmp_path / "log" / "train_state.pt"
    args = ("train-prior", "--minutes", "3", "--threads", "1", "--no-progress", "--out", tmp_path / "p.pt",
            "--log-dir", log)

    def interrupt(p, wait):
        wait()
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
        assert p.returncode == 130, err[-3000:]
        return one_line(err)

    p = start(*args, "--steps", "4000")
    line = interrupt(p, lambda: (_wait_for(log / MARKER, p), time.sleep(1.0)))    # past the imports
    assert line == "interrupted before the first checkpoint; nothing was kept", line
    assert not state.exists() and not (tmp_path / "p.pt").exists()
    r = cli(*args, "--steps", "1")                                                  # a saved state
    assert r.returncode == 0 and state.is_file(), r.stderr[-2000:]
    p = start(*args, "--steps", "4000", "--resume")
    line = interrupt(p, lambda: time.sleep(10.0))          # in the pool's setup or the training loop
    assert line.startswith("interrupted:") and str(state) in line and "--resume" in line, line
    assert state.is_file()


def test70_export_glb_refuses_a_symlinked_out_even_to_its_own_glb(result_src, tmp_path):
    real, link = tmp_path / "real.glb", tmp_path / "lnk.glb"
    assert cli("export", result_src, "--out", real).returncode == 0
    link.symlink_to(real.name)
    before = tree(tmp_path)
    line = one_line(refused(cli("export", result_src, "--out", link, "--overwrite"), str(link), "symbolic link"))
    assert "internal error" not in line, line
    assert link.is_symlink() and tree(tmp_path) == before


def test71_an_out_that_resolves_to_the_scan_is_refused_as_the_scan(scan, tmp_path):
    line = one_line(refused(cli("fit", scan, "--out", f"{scan}/frames/..", "--check"), "the input"))
    assert "current folder" not in line, line


def test72_no_command_writes_inside_a_folder_another_running_command_is_writing(scan, tmp_path):
    out = tmp_path / "o"
    p = start("fit", scan, "--out", out, "--iters", "3000,0", "--quiet", "--threads", "1")
    try:
        _wait_for(tmp_path / ".o.lock", p)
        before = tree(tmp_path)
        line = one_line(refused(cli("fit", scan, "--out", out / "sub", "--iters", ITERS, "--threads", "1"),
                                str(out / "sub"), f"pid {p.pid}"))
        assert "is inside" in line, line
        assert not (out / "sub").exists() and set(tree(tmp_path)) <= set(before) | {".o.partial/fingerprint.json"}
    finally:
        p.kill()
        p.communicate(timeout=60)


def test73_a_fit_whose_scan_changes_while_it_runs_writes_no_result(scan, tmp_path):
    out = tmp_path / "r"
    p = start("fit", scan, "--out", out, "--iters", "400,0", "--quiet", "--threads", "1")
    _wait_for(tmp_path / ".r.partial" / "fingerprint.json", p)
    frame = sorted((scan / "frames").iterdir())[0]
    os.utime(frame, (time.time() + 5, time.time() + 5))        # another command rewrote a frame
    _, err = p.communicate(timeout=300)
    assert p.returncode == 2, err[-3000:]
    line = one_line(err)
    assert "changed while it was being fitted" in line and frame.name in line and "--restart" in line, line
    assert not out.exists()


def test74_render_never_writes_a_png_that_8_bits_make_black(result_src, tmp_path):
    before = tree(tmp_path)
    line = one_line(refused(cli("render", result_src, "--light", "0,0,2", "--intensity", "1e-30", "--spp", "1",
                                "--out", tmp_path / "a.png"), "black as an 8-bit PNG", "--intensity", ".exr"))
    assert "not written" in line, line
    assert tree(tmp_path) == before
    r = cli("render", result_src, "--light", "0,0,2", "--intensity", "1e-30", "--spp", "1", "--out", tmp_path / "a.exr")
    assert r.returncode == 0, r.stderr[-2000:]


def test75_demo_replaces_an_earlier_demo_only_with_overwrite_and_honours_res(tmp_path):
    out = tmp_path / "dm"
    assert cli("demo", "--out", out, "--res", "16", "--iters", "2,2", "--threads", "1").returncode == 0
    (out / "notes.txt").write_text("mine")
    before = tree(out)
    line = one_line(refused(cli("demo", "--out", out, "--res", "32", "--iters", "2,2", "--threads", "1"),
                            str(out / "result"), "--overwrite"))
    assert "earlier demo" in line, line
    assert tree(out) == before
    r = cli("demo", "--out", out, "--res", "32", "--iters", "2,2", "--threads", "1", "--overwrite")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((out / "scan" / "scan.json").read_text())["camera"]["width"] == 32
    assert (out / "notes.txt").read_text() == "mine"


def test76_distance_beyond_float32_s_reach_is_refused_at_parse_time(scan, tmp_path):
    for cmd in (["fit", scan, "--out", tmp_path / "o", "--init", "image", "--distance", "1e30", "--check"],):
        line = refused(cli(*cmd), "--distance").strip().splitlines()[-1]      # argparse: usage, then the error
        assert "--distance" in line and "1e30" in line, line
    assert not (tmp_path / "o").exists()


def test77_a_folder_made_where_an_export_writes_a_file_is_refused_before_the_export(result_src, tmp_path):
    tex = tmp_path / "tex"
    assert cli("export", result_src, "--format", "textures", "--out", tex).returncode == 0
    name = sorted(p.name for p in tex.iterdir() if p.suffix == ".png")[0]
    (tex / name).unlink()
    (tex / name).mkdir()
    (tex / name / "n.txt").write_text("keep")
    before = tree(tmp_path)
    line = one_line(refused(cli("export", result_src, "--format", "textures", "--out", tex, "--overwrite"),
                            str(tex / name), "is a folder you made"))
    assert ".tmp-" not in line, line
    assert tree(tmp_path) == before


def test78_render_names_a_hidden_out_name_and_the_intensity_of_a_black_exr(result_src, tmp_path):
    line = one_line(refused(cli("render", result_src, "--light", "0,0,2", "--out", tmp_path / ".png"), "no file name"))
    assert "must end in" not in line, line
    line = one_line(refused(cli("render", result_src, "--light", "0,0,2", "--intensity", "1e-45", "--spp", "1",
                                "--out", tmp_path / "a.exr"), "is black", "--intensity"))
    assert not list(tmp_path.iterdir())


def test79_a_native_library_s_messages_during_a_probe_are_dropped(capfd):
    from mi_svbrdf.io.exr import quiet_native_output
    with quiet_native_output(keep=False):
        os.write(2, b"[ERROR] could not open codec h264_v4l2m2m\n")
    with quiet_native_output():
        os.write(2, b"kept\n")
    err = capfd.readouterr().err
    assert "ERROR" not in err and "kept" in err, err


def test80_threads_far_beyond_the_cores_are_warned_about(scan, tmp_path, capsys, variant):
    import argparse
    import drjit as dr
    import torch
    from mi_svbrdf.cli.common import setup
    cores = len(os.sched_getaffinity(0))
    before = dr.thread_count(), torch.get_num_threads()
    try:                                          # the fit's own setup warns
        setup(argparse.Namespace(variant=variant, threads=4 * cores + 1))
    finally:
        dr.set_thread_count(before[0])
        torch.set_num_threads(before[1])
    assert capsys.readouterr().err.startswith("warning: --threads")
    r = cli("fit", scan, "--out", tmp_path / "o", "--iters", ITERS, "--check", "--threads", 4 * cores + 1)
    assert r.returncode == 0, r.stderr[-2000:]                  # --check warns as the fit does (setup())
    line = one_line(r)
    assert line.startswith("warning: --threads") and f"{cores} cores" in line, line
    r = cli("fit", scan, "--out", tmp_path / "p", "--iters", ITERS, "--check", "--threads", 4 * cores)
    assert r.returncode == 0 and "warning" not in r.stderr, r.stderr[-2000:]


def test81_export_refuses_an_ior_so_near_1_that_the_specular_factors_blow_up(result_src, tmp_path):
    line = refused(cli("export", result_src, "--out", tmp_path / "a.glb", "--ior", "1.0000001"),
                   "--ior").strip().splitlines()[-1]                # argparse: usage, then the error
    assert "1.05" in line, line
    assert not list(tmp_path.iterdir())
    assert "allowed" in cli("export", "--help").stdout.split("--ior IOR")[-1][:300]


def test82_a_distance_far_from_the_camera_s_is_warned_about_and_a_nan_frame_names_its_scan(scan, tmp_path):
    r = cli("fit", scan, "--out", tmp_path / "o", "--init", "image", "--distance", "1e6", "--check")
    assert r.returncode == 0, r.stderr[-2000:]
    line = one_line(r)
    assert line.startswith("warning: --distance") and str(scan / "scan.json") in line, line
    r = cli("fit", scan, "--out", tmp_path / "o", "--init", "image", "--distance", "2.5", "--check")
    assert r.returncode == 0 and "warning" not in r.stderr, r.stderr
    frame = sorted((scan / "frames").glob("*.exr"))[0]
    write_exr(frame, np.full((RES, RES, 3), np.nan, np.float32), finite=False)
    one_line(refused(cli("fit", scan, "--out", tmp_path / "o", "--check"), str(frame), "NaN"))


@pytest.mark.slow
def test83_init_rows_of_other_objects_never_replace_an_earlier_table(tmp_path):
    data = tmp_path / "set"
    assert cli("generate", "--set", "mini", "--res", "32", "--only", "2", "--out", data).returncode == 0
    ev = tmp_path / "ev"
    base = ["evaluate", "--set", "mini", "--data", data, "--init-rows", "--no-fig8", "--threads", "1", "--out", ev]
    assert cli(*base, "--objects", "0").returncode == 0
    first = tree(ev)
    assert cli(*base, "--objects", "1").returncode == 0
    after = tree(ev)
    assert all(after.get(k) == v for k, v in first.items() if k.startswith("init_rows")), (first, after)
    assert {"init_rows_objects-0.json", "init_rows_objects-1.json"} <= set(after)


@pytest.fixture
def same_named_scans(scan_src, tmp_path):
    """Two copies of the scan, both named ``s`` (tmp/a/s and tmp/b/s), and fit-batch's flags."""
    a, b = tmp_path / "a" / "s", tmp_path / "b" / "s"
    shutil.copytree(scan_src, a)
    shutil.copytree(scan_src, b)
    return a, b, ["--iters", ITERS, "--threads", "1", "--quiet"]


def test84_a_fit_batch_with_fewer_scans_keeps_the_earlier_results_on_record(same_named_scans, tmp_path):
    a, b, base = same_named_scans
    out = tmp_path / "batch"
    assert cli("fit-batch", a, b, "--out", out, *base).returncode == 0
    first = json.loads((out / "batch.json").read_text())["rows"]
    folders = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert folders == ["a_s", "b_s"], folders
    # a alone keeps its result's name (a_s, not s): nothing is fitted again
    r = cli("fit-batch", a, "--out", out, *base)
    assert r.returncode == 0, r.stderr[-2000:]
    saved = json.loads((out / "batch.json").read_text())
    assert [(Path(x["result"]).name, x["status"]) for x in saved["rows"]] == [("a_s", "skipped")], saved
    recorded = {r["result"] for r in saved["rows"]} | {r["result"] for r in saved.get("other_results", [])}
    assert {r["result"] for r in first} <= recorded, (first, saved)
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == folders


def test85_a_scan_of_the_same_name_as_another_s_result_gets_its_own_folder(same_named_scans, tmp_path):
    a, b, base = same_named_scans
    out = tmp_path / "batch"
    assert cli("fit-batch", a, "--out", out, *base).returncode == 0
    kept = tree(out / "s")
    r = cli("fit-batch", b, "--out", out, *base)
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["b_s", "s"]
    assert tree(out / "s") == kept
    marker = json.loads((out / "b_s" / MARKER).read_text())
    assert marker["info"]["scan"] == str(b.resolve()), marker


def test86_a_field_of_view_no_pinhole_has_is_refused_before_the_fit(scan, tmp_path):
    from mi_svbrdf.render import FOV_MAX_DEG
    r = cli("scan-from-video", scan / "frames", "--collocated", "x.png", "--fov", FOV_MAX_DEG + 10, "--out",
            tmp_path / "s")
    refused(r, "--fov", f"{FOV_MAX_DEG:g}")
    _edit_scan(scan, lambda d: d["camera"].update(fov_deg=FOV_MAX_DEG + 10))
    for extra in (["--check"], ["--iters", ITERS, "--quiet"]):
        line = one_line(refused(cli("fit", scan, "--out", tmp_path / "r", *extra), "camera.fov_deg",
                                str(scan / "scan.json")))
        assert f"{FOV_MAX_DEG:g}" in line, line
    assert not (tmp_path / "r").exists()


def test87_a_mask_of_another_object_than_the_mesh_is_refused_naming_both(scan, tmp_path):
    import cv2
    d = json.loads((scan / "scan.json").read_text())
    mask_file, mesh_file = scan / d["mask"], scan / d["mesh"]
    m = cv2.imread(str(mask_file), cv2.IMREAD_UNCHANGED)
    ok = cli("fit", scan, "--out", tmp_path / "r", "--check")
    assert ok.returncode == 0, ok.stderr[-2000:]
    m[:] = 0
    m[RES // 2, RES // 2] = 255                                  # one pixel of the object
    cv2.imwrite(str(mask_file), m)
    for extra in (["--check"], ["--iters", ITERS, "--quiet"]):
        line = one_line(refused(cli("fit", scan, "--out", tmp_path / "r", *extra), d["mask"], d["mesh"]))
        assert "1 object pixels" in line and "overlap" in line, line
    assert not (tmp_path / "r").exists() and mesh_file.is_file()


def test88_export_says_when_it_clamps_alpha_to_the_model_s_range(result_src, tmp_path):
    import cv2
    res = tmp_path / "r"
    shutil.copytree(result_src, res)
    plain = cli("export", res, "--format", "textures", "--out", tmp_path / "t0")
    assert plain.returncode == 0 and "alpha outside" not in plain.stderr, plain.stderr[-2000:]
    img = read_exr(res / "roughness.exr")
    pick = _object_texels(res, 5)
    img[pick] = 5.0
    write_exr(res / "roughness.exr", img)
    r = cli("export", res, "--format", "textures", "--out", tmp_path / "t")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "5 object texels have an alpha outside" in r.stderr and str(res / "roughness.exr") in r.stderr, r.stderr
    alpha = cv2.imread(str(tmp_path / "t" / "alpha.png"), cv2.IMREAD_UNCHANGED)
    assert (alpha[pick] == 65535).all()
    r = cli("export", res, "--format", "mitsuba", "--out", tmp_path / "m")     # a copy: said so
    assert r.returncode == 0, r.stderr[-2000:]
    assert "5 object texels have an alpha outside" in r.stderr and "copied as they are" in r.stderr, r.stderr


def test89_ctrl_c_of_materials_leaves_maps_out_as_it_was(tmp_path):
    out = tmp_path / "mm"
    assert cli("materials", "--count", "3", "--res", "16", "--maps-out", out).returncode == 0
    before = tree(out)
    p = start("materials", "--count", "4000", "--res", "128", "--maps-out", out, "--overwrite")
    t = time.time()
    while not any(x.name.startswith(".mm.tmp-") for x in tmp_path.iterdir()):
        assert p.poll() is None and time.time() - t < 120, p.communicate()[1][-2000:]
        time.sleep(0.01)
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err[-2000:]
    assert tree(out) == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["mm"]


def test90_evaluate_names_an_incomplete_object_and_exits_2_when_a_cell_fails(tmp_path):
    data = tmp_path / "set"
    assert cli("generate", "--set", "mini", "--res", "32", "--only", "2", "--out", data).returncode == 0
    obj = next(p for p in data.iterdir() if p.is_dir() and p.name.startswith("01_"))
    shutil.rmtree(obj / "uniform25")
    r = cli("evaluate", "--set", "mini", "--data", data, "--objects", "1", "--no-fig8", "--quick", "--threads", "1",
            "--out", tmp_path / "ev")
    line = one_line(refused(r, "--data", obj.name, "uniform25"))
    assert "incomplete" in line and f"remove {obj}" in line, line
    # a frame of object 0 truncated: its cells fail, named, and the command exits 2 (as fit-batch)
    zero = next(p for p in data.iterdir() if p.is_dir() and p.name.startswith("00_"))
    for scan in ("uniform25", "dense400"):                       # every cell fails before its fit
        frame = sorted((zero / scan / "frames").iterdir())[3]
        frame.write_bytes(frame.read_bytes()[:100])
    r = cli("evaluate", "--set", "mini", "--data", data, "--objects", "0", "--no-fig8", "--quick", "--threads", "1",
            "--out", tmp_path / "ev0")
    err = refused(r, "cells failed")
    assert str(frame.name) in r.stdout + err, (r.stdout[-2000:], err[-2000:])
    assert ("fig6.png" in r.stdout) == (tmp_path / "ev0" / "fig6.png").is_file(), r.stdout[-500:]   # says what it wrote


def test91_render_scene_counts_a_texture_named_through_a_param_as_its_input(result_src, tmp_path):
    res = tmp_path / "r"
    shutil.copytree(result_src, res)
    xml = (res / "scene.xml").read_text()
    assert 'value="diffuse.exr"' in xml
    i = xml.index(">", xml.index("<scene")) + 1
    body = xml[i:].replace('value="diffuse.exr"', 'value="$dtex"')
    xml = xml[:i] + '\n    <default name="dtex" value="diffuse.exr"/>' + body
    scene = res / "scene.xml"
    scene.write_text(xml)
    out = tmp_path / "d3.exr"
    first = cli("render-scene", scene, "--spp", "1", "--out", out)
    assert first.returncode == 0, first.stderr[-2000:]
    before = out.read_bytes()
    r = cli("render-scene", scene, "--spp", "1", "--param", f"dtex={out}", "--out", out, "--overwrite")
    one_line(refused(r, str(out), "input"))
    assert out.read_bytes() == before
    # the scene's own <default> naming the file counts too
    scene.write_text(xml.replace('<default name="dtex" value="diffuse.exr"/>', f'<default name="dtex" value="{out}"/>'))
    r = cli("render-scene", scene, "--spp", "1", "--out", out, "--overwrite")
    one_line(refused(r, str(out), "input"))
    assert out.read_bytes() == before


def test92_render_refuses_a_result_whose_normals_have_no_direction(result_src, tmp_path):
    res = tmp_path / "r"
    shutil.copytree(result_src, res)
    img = read_exr(res / "base_normal.exr")
    pick = _object_texels(res, 3)
    img[pick] = 0.0
    write_exr(res / "base_normal.exr", img)
    env = tmp_path / "env.exr"
    write_exr(env, np.full((8, 16, 3), 0.5, np.float32))
    for how in (["--light", "0,0,2"], ["--envmap", env]):
        line = one_line(refused(cli("render", res, *how, "--spp", "1", "--out", tmp_path / "o.exr"),
                                str(res / "base_normal.exr")))
        assert "3 object texels have a zero-length normal" in line, line
    assert not (tmp_path / "o.exr").exists()


def test93_generate_refuses_a_set_holding_a_truncated_frame_naming_it(tmp_path):
    data = tmp_path / "set"
    base = ["generate", "--set", "mini", "--res", "32", "--only", "2", "--out", data]
    assert cli(*base).returncode == 0
    assert cli(*base).returncode == 0                               # complete: nothing to do
    frame = sorted((data / "00_composed" / "uniform25" / "frames").iterdir())[3]
    frame.write_bytes(frame.read_bytes()[: frame.stat().st_size // 2])
    before = tree(data)
    line = one_line(refused(cli(*base), str(frame), "00_composed"))
    assert "remove" in line, line
    assert tree(data) == before


def test94_an_out_through_dot_dot_makes_no_stray_folder_and_shares_the_lock(scan, tmp_path):
    n = tmp_path / "n"
    n.mkdir()
    r = cli("fit", scan, "--out", f"{n}/x/../r", "--iters", ITERS, "--quiet", "--threads", "1")
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(p.name for p in n.iterdir()) == ["r"]
    p = start("fit", scan, "--out", n / "s", "--iters", "3000,0", "--quiet", "--threads", "1")
    _wait_for(n / ".s.lock", p)
    try:
        for extra in (["--check"], ["--iters", ITERS, "--quiet"]):
            refused(cli("fit", scan, "--out", f"{n}/s/../s", *extra), "is being written by", str(n / ".s.lock"))
        assert not (n / "s").exists()                      # no stray folder for the running fit to trip on
    finally:
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=120)


def test95_a_variant_the_fit_cannot_use_is_refused_by_check_and_by_the_fit(scan, tmp_path):
    import drjit as dr
    bad = ["scalar_rgb", "llvm_ad_spectral"] + ([] if dr.has_backend(dr.JitBackend.CUDA) else ["cuda_ad_rgb"])
    for v in bad:
        for extra in (["--check"], ["--iters", ITERS, "--quiet"]):
            line = one_line(refused(cli("fit", scan, "--out", tmp_path / "r", "--variant", v, *extra), "--variant", v))
            assert "llvm_ad_rgb" in line, line
    assert not (tmp_path / "r").exists() and not list(tmp_path.glob(".r.*"))


def test96_a_mesh_with_nan_vertices_is_refused_naming_the_scan_and_the_file(scan, tmp_path):
    import trimesh
    d = json.loads((scan / "scan.json").read_text())
    ply = scan / d["mesh"]
    m = trimesh.load(str(ply), process=False)
    v = np.array(m.vertices)
    v[3] = np.nan
    m.vertices = v
    m.export(str(ply))
    for extra in (["--check"], ["--iters", ITERS, "--quiet"]):
        line = one_line(refused(cli("fit", scan, "--out", tmp_path / "r", *extra), str(scan / "scan.json"), str(ply)))
        assert "NaN" in line, line


def test97_materials_removes_a_killed_run_s_staging_folder(tmp_path):
    stale = tmp_path / ".mm.tmp-k3j9x0qa"                       # staging_dir's 8 random characters
    stale.mkdir()
    (stale / "0000_x").mkdir()
    r = cli("materials", "--count", "2", "--res", "16", "--maps-out", tmp_path / "mm")
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mm"]


def test98_overwrite_says_when_it_discards_the_checkpoints_of_an_interrupted_fit(scan, tmp_path):
    out = tmp_path / "r"
    _interrupted_fit(scan, out)
    assert any(x.name != "fingerprint.json" for x in (tmp_path / ".r.partial").iterdir())
    r = cli("fit", scan, "--out", out, "--iters", ITERS, "--quiet", "--threads", "1", "--overwrite")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "discarding the checkpoints" in r.stderr and "--resume" in r.stderr, r.stderr


def test99_files_named_like_leftovers_or_locks_but_not_ours_are_never_removed(scan, tmp_path):
    n = tmp_path / "n"
    n.mkdir()
    mine = {n / ".w.tmp-backup" / "notes.txt": "a", n / ".w.old-2024" / "keep.txt": "b"}
    for f, text in mine.items():
        f.parent.mkdir()
        f.write_text(text)
    r = cli("fit", scan, "--out", n / "w", "--iters", ITERS, "--quiet", "--threads", "1")
    assert r.returncode == 0, r.stderr[-2000:]
    assert all(f.read_text() == t for f, t in mine.items())
    (n / ".y.partial").mkdir()
    (n / ".y.partial" / "notes.txt").write_text("mine")
    for extra in ([], ["--restart"], ["--overwrite"]):
        line = one_line(refused(cli("fit", scan, "--out", n / "y", "--iters", ITERS, "--quiet", *extra),
                                str(n / ".y.partial")))
        assert "did not make it" in line, line
    assert (n / ".y.partial" / "notes.txt").read_text() == "mine"
    (n / ".z.lock").write_text("my notes")
    line = one_line(refused(cli("fit", scan, "--out", n / "z", "--iters", ITERS, "--quiet"), str(n / ".z.lock")))
    assert "did not write it" in line, line
    assert (n / ".z.lock").read_text() == "my notes"


@pytest.mark.parametrize("cmd", [
    ["render", "{res}", "--light", "0,0,2", "--intensity", "1e30"],
    ["render-scene", "{res}/scene.xml", "--param", "intensity=1e30"],
])
def test100_a_png_that_8_bits_make_white_is_refused_and_an_exr_keeps_the_radiance(result_src, tmp_path, cmd):
    from mi_svbrdf.io.exr import png_clipped
    before = tree(tmp_path)
    args = [c.format(res=result_src) for c in cmd] + ["--spp", "1"]
    line = one_line(refused(cli(*args, "--out", tmp_path / "a.png"), "white as an 8-bit PNG", ".exr"))
    assert line.startswith(f"error: {cmd[0]}:") and "not written" in line, line
    assert tree(tmp_path) == before
    r = cli(*args, "--out", tmp_path / "a.exr")
    assert r.returncode == 0, r.stderr[-2000:]
    img = read_exr(tmp_path / "a.exr")
    assert np.isfinite(img).all() and png_clipped(img) == 1.0 and img.max() > 1e20
    r = cli(*args[:-4], "--spp", "1", "--out", tmp_path / "b.png")
    assert r.returncode == 0, r.stderr[-2000:]                  # the default light: a PNG as usual


@pytest.mark.parametrize("res", ["20000", "100000000"])
def test101_a_film_larger_than_8192_squared_is_refused_before_rendering(result_src, tmp_path, res):
    from mi_svbrdf.render.scene_file import FILM_MAX_SIDE
    line = one_line(refused(cli("render-scene", result_src / "scene.xml", "--param", f"res={res}", "--spp", "1",
                                "--out", tmp_path / "a.exr"), f"{res}x{res} pixels", f"{FILM_MAX_SIDE}x{FILM_MAX_SIDE}",
                            "--param res="))
    assert str(result_src / "scene.xml") in line and not (tmp_path / "a.exr").exists()


@pytest.mark.parametrize("case", ["nan_frame", "corrupt_marker"])
def test102_generate_adds_nothing_to_a_set_with_a_nan_frame_or_an_unreadable_marker(tmp_path, case):
    data = tmp_path / "set"
    base = ["generate", "--set", "mini", "--res", "32", "--only", "1", "--out", data]
    assert cli(*base).returncode == 0
    if case == "nan_frame":
        named = sorted((data / "00_composed" / "uniform25" / "frames").iterdir())[2]
        write_exr(named, np.full((32, 32, 3), np.nan, np.float32), finite=False)
        why = "NaN or Inf"
    else:
        named = data / MARKER
        named.write_text('{"tool": "mi_svbrdf", "comm')                  # truncated
        why = "unreadable"
    before = tree(data)
    line = one_line(refused(cli(*base[:-3], "2", "--out", data), str(named), why))
    assert "internal error" not in line, line
    assert tree(data) == before                                     # no object added, nothing changed


def test103_sigterm_mid_fit_says_what_is_kept_like_ctrl_c_and_exits_143(scan, tmp_path):
    out = tmp_path / "r"
    rc, err = _interrupted_fit(scan, out, iters="3000,10", sig=signal.SIGTERM)
    assert rc == 143, err[-3000:]
    line = one_line(err)
    assert "interrupted" in line and str(tmp_path / ".r.partial") in line and "--resume" in line, line
    assert not out.exists()


def test104_a_folder_where_a_file_belongs_and_an_unreadable_fingerprint_are_named_as_such(scan, result_src,
                                                                                            tmp_path):
    line = one_line(refused(cli("render-scene", result_src, "--out", tmp_path / "a.exr"), str(result_src)))
    assert "is a folder, not a scene file" in line, line
    state = _state_for(scan, tmp_path / "r")
    np.savez(state / "stage_lights.npz", x=np.zeros(1))
    (state / "fingerprint.json").write_text('{"settings": ')
    line = one_line(refused(cli("fit", scan, "--out", tmp_path / "r", "--iters", ITERS, "--resume", "--quiet"),
                            str(state)))
    assert "fingerprint.json is unreadable" in line and "--restart" in line, line
    _edit_scan(scan, lambda d: d["frames"][0].update(file="frames"))
    line = one_line(refused(cli("fit", scan, "--check", "--out", tmp_path / "x"), "frames[0].file"))
    assert "is a folder, not a file" in line, line


def test105_a_fit_of_no_iterations_writes_its_result_without_a_library_warning(scan, tmp_path):
    r = cli("fit", scan, "--out", tmp_path / "r", "--iters", "0,0", "--quiet", "--threads", "1")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Warning" not in r.stderr and (tmp_path / "r" / "loss.png").is_file(), r.stderr[-2000:]


def test106_8_bit_frames_in_a_linear_scan_are_refused_naming_the_frame(scan, tmp_path):
    frames = sorted((scan / "frames").glob("*.exr"))
    for f in frames:                                  # the frames as 8-bit PNGs, colorspace still "linear"
        write_png(f.with_suffix(".png"), read_exr(f))
    _edit_scan(scan, lambda d: [x.update(file=x["file"].replace(".exr", ".png")) for x in d["frames"]])
    for extra in (["--check"], ["--iters", ITERS, "--quiet", "--threads", "1"]):
        line = one_line(refused(cli("fit", scan, "--out", tmp_path / "r", *extra), str(frames[0].with_suffix(".png"))))
        assert "8-bit" in line and '"colorspace": "srgb"' in line, line
    assert not (tmp_path / "r").exists()
    _edit_scan(scan, lambda d: d.update(colorspace="srgb"))
    assert cli("fit", scan, "--out", tmp_path / "r", "--check").returncode == 0


def test107_render_scene_takes_the_scene_s_samples_and_refuses_a_count_out_of_range(result_src, tmp_path):
    for spp in ("0", "100000000"):
        line = one_line(refused(cli("render-scene", result_src / "scene.xml", "--param", f"spp={spp}",
                                    "--out", tmp_path / "a.exr"), f"spp={spp}", "1 to 65536"))
        assert "--spp" in line, line
    assert not (tmp_path / "a.exr").exists()
    for name, extra in (("p1", ["--param", "spp=1"]), ("s1", ["--spp", "1"]), ("p2", ["--param", "spp=2"])):
        assert cli("render-scene", result_src / "scene.xml", *extra, "--out", tmp_path / f"{name}.exr").returncode == 0
    img = {k: read_exr(tmp_path / f"{k}.exr") for k in ("p1", "s1", "p2")}
    assert np.array_equal(img["p1"], img["s1"]) and not np.array_equal(img["p1"], img["p2"])


def test108_a_folder_or_nothing_where_a_file_or_result_belongs_is_named_as_such(scan, tmp_path):
    from mi_svbrdf.evaluation.table1 import failed_advice
    (scan / "scan.json").rename(scan / "scan.txt")
    (scan / "scan.json").mkdir()
    one_line(refused(cli("fit", scan, "--out", tmp_path / "r", "--check"), "is a folder, not the scan's JSON file"))
    (scan / "scan.json").rmdir()
    (scan / "scan.txt").rename(scan / "scan.json")
    (tmp_path / "somedir").mkdir()
    one_line(refused(cli("fit", scan, "--out", tmp_path / "r", "--iters", ITERS, "--quiet", "--prior",
                         tmp_path / "somedir"), "--prior", "is a folder, not a weights file"))
    for cmd in (["export", tmp_path / "nothere", "--out", tmp_path / "n.glb"],
                ["render", tmp_path / "nothere", "--light", "0,0,2", "--out", tmp_path / "n.png"]):
        one_line(refused(cli(*cmd), f"{tmp_path / 'nothere'}: folder not found"))
    one_line(refused(cli("scan-from-video", scan / "frames", "--collocated", scan / "frames", "--fov", "60", "--out",
                         tmp_path / "sv"), "is a folder, not an image file"))
    advice = failed_advice({"Opt_2/00": "TaskTimeout: ran past the timeout of 1 s"})
    assert "raise --timeout" in advice and "fix their scans" not in advice
    advice = failed_advice({"a": "ScanError: x", "b": "TaskTimeout: ran past the timeout of 1 s"})
    assert "fix their scans (1 ran past --timeout" in advice


def test109_a_coarse_factor_that_does_not_divide_the_scan_is_refused_by_fit_check(scan, tmp_path):
    # the 32² scan: 3 does not divide 32 (the coarse maps would not upsample back); 2 does
    line = one_line(refused(cli("fit", scan, "--out", tmp_path / "r", "--coarse", "10", "--coarse-factor", "3",
                                "--check"), "--coarse-factor", "the fit's 32x32 must be a multiple of it"))
    assert "32 // 3 = 10" in line, line
    assert not (tmp_path / "r").exists()
    assert cli("fit", scan, "--out", tmp_path / "r", "--coarse", "10", "--check").returncode == 0
