"""The benchmark driver (issue 5): Table 1 rows, cache, figures, JSON (tiny settings)."""
import json

import numpy as np
import pytest

from mi_svbrdf.evaluation.table1 import COLUMNS, PAPER_TABLE1, ROWS, EvalConfig, run_evaluation, table_markdown


#: (lower, upper) bound of every row's error at these tiny settings: half the smallest and 1.5x the
#: largest value over the five rows, measured 2026-12-17 after the specular search began to keep
#: its best probe's normals and to polish it (diff 0.037-0.074, rou 0.049-0.284, spe 0.021-0.070,
#: nrm 3.2-13.0°, render 0.031-0.073); Opt_2 / Opt_3 light 0.138 / 0.103 (the bound below is the
#: one measured 2026-12-15, 1.5x of 0.155).
TINY_BOUNDS = {"diff": (0.0183, 0.111), "rou": (0.0244, 0.427), "spe": (0.0105, 0.105), "nrm": (1.6, 19.5),
               "render": (0.0156, 0.110)}
TINY_LIGHT_MAX = 0.233

# one worker for the module under pytest-xdist, and the tiny evaluation below (about 35 s) a
# session fixture, so that it is computed once: not once per worker, nor again whenever that
# worker returns to this module after tests of another (a module fixture is then set up anew)
pytestmark = pytest.mark.xdist_group("evaluate")


@pytest.fixture(scope="session")
def tiny_eval(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    cfg = EvalConfig(objects=(15,), data=str(root / "data"), out=str(root / "out"), res=32,
                     iters=(10, 20), classic_iters=20, k=5, init="geometry", fig8_k=(2,),
                     fig8_iters=(5, 5), progress=False)
    return cfg, run_evaluation(cfg)


@pytest.mark.slow
def test01_rows_and_columns(tiny_eval):
    cfg, res = tiny_eval
    assert set(res["rows"]) == set(ROWS)
    for r in ROWS:
        assert set(res["rows"][r]) == set(COLUMNS)
        for c, (lo, hi) in TINY_BOUNDS.items():
            v = res["rows"][r][c]
            assert v is not None and np.isfinite(v) and lo < v < hi, (r, c, v)
    assert res["rows"]["Opt_1"]["light"] is None and res["rows"]["Init"]["light"] is None
    assert res["rows"]["Opt_2"]["light"] is not None and res["rows"]["Opt_3"]["render"] is not None
    assert res["rows"]["Opt_2"]["light"] < TINY_LIGHT_MAX and res["rows"]["Opt_3"]["light"] < TINY_LIGHT_MAX
    # even at these tiny settings (32², 10 + 20 iterations) known lights improve k_d
    assert res["rows"]["Opt_1"]["diff"] < res["rows"]["Init"]["diff"]


@pytest.mark.slow
def test02_outputs_and_cache(tiny_eval, capsys):
    from pathlib import Path
    cfg, res = tiny_eval
    out = Path(cfg.out)
    for f in ("table1.md", "table1.json", "fig6.png", "fig8.png"):
        assert (out / f).is_file(), f
    runs = list((out / "runs").rglob("*.json"))
    assert len(runs) == 4 + 2               # 4 table fits + Fig. 8 (1 k x 2 methods)
    saved = json.loads((out / "table1.json").read_text())
    assert saved["rows"]["Opt_2"]["diff"] == pytest.approx(res["rows"]["Opt_2"]["diff"])
    # a rerun reuses every cached fit
    mtimes = {p: p.stat().st_mtime for p in runs}
    run_evaluation(cfg)
    assert all(p.stat().st_mtime == t for p, t in mtimes.items())
    md = table_markdown(res["rows"])
    assert "Opt_3 (paper)" in md and f"{PAPER_TABLE1['Opt_1']['diff']:.4f}" in md


@pytest.mark.slow
def test03_init_rows_for_every_initializer(tiny_eval):
    from mi_svbrdf.evaluation.table1 import init_rows, init_rows_markdown
    from mi_svbrdf.initializers.builtin import INITIALIZERS
    cfg, res = tiny_eval
    rows = init_rows(cfg)
    assert set(rows) == set(INITIALIZERS) >= {"geometry", "image", "learned"}
    for r in rows.values():
        assert all(np.isfinite(r[c]) for c in ("diff", "rou", "spe", "nrm", "render")) and r["light"] is None
    # the geometry initializer's row is the Init row of the table (same objects, same maps)
    assert rows["geometry"]["diff"] == pytest.approx(res["rows"]["Init"]["diff"], rel=1e-6)
    assert "| learned |" in init_rows_markdown(rows)


def test04_cells_are_keyed_by_the_prior_weights(tmp_path):
    """Other weights (or the shipped file changing) never reuse a cached latent cell; the
    Classic baseline, which uses no prior, keeps its cache."""
    import shutil
    from mi_svbrdf.cli import main
    from mi_svbrdf.evaluation.table1 import cell_spec
    from mi_svbrdf.prior.autoencoder import DEFAULT_WEIGHTS, V2_WEIGHTS
    copy = tmp_path / "same.pt"
    shutil.copyfile(DEFAULT_WEIGHTS, copy)
    other = V2_WEIGHTS
    base = EvalConfig(out=str(tmp_path / "out"))
    cache = {p: cell_spec("data/synth/00_x/uniform25", EvalConfig(out=base.out, prior=p), "Opt_2")[2]
             for p in (None, str(copy), str(other))}
    assert cache[None] != cache[str(other)] and cache[str(copy)] != cache[str(other)]
    assert cell_spec("s/uniform25", base, "Opt_2", method="classic")[0].get("prior_sha1") is None
    assert main(["evaluate", "--prior", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "o"),
                 "--data", str(tmp_path / "d")]) == 2
    assert not (tmp_path / "o").exists() and not (tmp_path / "d").exists()


def test05_evaluate_cli_takes_a_prior_file(tmp_path, capsys):
    import shutil
    from mi_svbrdf.cli import main
    from mi_svbrdf.prior.autoencoder import V2_WEIGHTS
    w = tmp_path / "mine.pt"
    shutil.copyfile(V2_WEIGHTS, w)
    assert main(["evaluate", "--set", "mini", "--objects", "0", "--init-rows", "--prior", str(w),
                 "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), "--json"]) == 0
    assert "image" in json.loads(capsys.readouterr().out.strip().splitlines()[-1])["init_rows"]
    (tmp_path / "bad.pt").write_bytes(b"no")
    assert main(["evaluate", "--prior", str(tmp_path / "bad.pt"), "--out", str(tmp_path / "o2"),
                 "--data", str(tmp_path / "d2")]) == 2
    assert "bad.pt" in capsys.readouterr().err and not (tmp_path / "o2").exists()


@pytest.mark.slow
def test06_table_from_committed_cells(tiny_eval, tmp_path, capsys):
    """A table built in parts: the cell files alone (copied elsewhere, as committed under docs/)
    give the table ``run_evaluation`` gave, and a folder that mixes code is refused."""
    import shutil
    from pathlib import Path
    from mi_svbrdf.evaluation.table1 import table_from_runs
    cfg, res = tiny_eval
    runs = tmp_path / "runs"
    shutil.copytree(Path(cfg.out) / "runs", runs)
    t = table_from_runs(runs)
    for r in ROWS:
        for c in COLUMNS:
            assert t["rows"][r][c] == res["rows"][r][c], (r, c)
    assert t["complete"] == ["15_bunny"] and t["counts"]["Opt_3"] == 1 and t["counts"]["Init"] == 1
    assert t["code"] is not None
    # the benchmark script prints the same table
    import importlib.util
    script = Path(__file__).parents[1] / "benchmarks" / "full_table.py"
    spec = importlib.util.spec_from_file_location("full_table", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(["--runs", str(runs), "--json"])
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rows"] == json.loads(json.dumps(t["rows"]))
    md = mod.markdown(t)           # the rows with their object counts, the paper's over 21
    assert "| Error | objects | diff |" in md and "| Opt_3 (ours) | 1 | " in md and "| Opt_3 (paper) | 21 | " in md
    assert md.replace("| 1 | ", "| ").replace("| 21 | ", "| ").replace("| objects ", "").replace(
        "|---|---", "|---", 1) == table_markdown(t["rows"])
    # a cell of other code is refused, naming both files
    f = next(p for p in runs.rglob("Opt_1*.json"))
    cell = json.loads(f.read_text())
    cell["spec"]["code"] = "0" * 16
    f.write_text(json.dumps(cell))
    with pytest.raises(ValueError, match="other code"):
        table_from_runs(runs)


@pytest.mark.slow
def test07_classic_reuses_opt2s_specular_search_bit_for_bit(tiny_eval, tmp_path):
    """Opt_2 and Classic search the same start (same frames, lights and settings): the Classic
    cell takes Opt_2's stored search, and its row equals, to the last bit, the row of the same
    cell computed without the store. The cells of other inputs do not reuse it, and a stored
    file that cannot be read is computed again."""
    from pathlib import Path
    from mi_svbrdf.evaluation.table1 import cell_spec, compute_cell, starts_folder
    from mi_svbrdf.fit.start_cache import StartCache
    cfg, res = tiny_eval
    runs = Path(cfg.out) / "runs" / "15_bunny"
    cells = {p.name.split("_latent")[0].split("_classic")[0]: json.loads(p.read_text())
             for p in runs.glob("*.json") if not p.name.startswith("Fig8")}
    assert set(cells) == {"Opt_1", "Opt_2", "Opt_3", "Classic"}
    assert cells["Classic"]["search_reused"] is True
    assert not any(cells[m]["search_reused"] for m in ("Opt_1", "Opt_2", "Opt_3"))
    # the Classic cell without the store: the same search, computed
    scan_dir = Path(cfg.data) / "15_bunny" / "uniform25"
    spec, fc, _ = cell_spec(scan_dir, cfg, "Classic", method="classic")
    fresh = compute_cell(scan_dir, spec, fc, "Classic", method="classic")
    assert fresh["search_reused"] is False
    assert fresh["row"] == cells["Classic"]["row"]
    # an unreadable stored search is absent (and rewritten by the next fit)
    folder = Path(starts_folder(cfg))
    stored = sorted(folder.glob("specular_search_*.npz"))
    assert len(stored) >= 3                          # Opt_1, Opt_2 (= Classic), Opt_3 at least
    key = stored[0].stem.split("_")[-1]
    bad = StartCache(tmp_path)
    bad.path(key).write_bytes(b"not an npz")
    assert bad.load(key) is None
    good = StartCache(folder).load(key)
    assert good is not None and good.maps is not None
    # a file under another key's name is refused
    bad.path("0" * 32).write_bytes(stored[0].read_bytes())
    assert bad.load("0" * 32) is None


@pytest.mark.slow
def test08_cells_are_keyed_by_the_scans_content_not_its_folder_or_times(tiny_eval, tmp_path):
    """The same data in another folder, copied without its modification times (as on another
    machine), reuses every cell; a cell recorded with modification times (older caches) is
    reused while they match; one changed byte in a frame changes that file's digest (and so
    makes the cells of that scan stale)."""
    import shutil
    from dataclasses import replace
    from pathlib import Path
    from mi_svbrdf.io import fingerprint
    from mi_svbrdf.io.scan import load_scan
    cfg, _ = tiny_eval
    data, out = tmp_path / "data", tmp_path / "out"
    shutil.copytree(cfg.data, data, copy_function=shutil.copyfile)     # new times, same bytes
    shutil.copytree(Path(cfg.out) / "runs", out / "runs")
    runs = sorted((out / "runs").rglob("*.json"))
    for f in runs:
        inputs = json.loads(f.read_text())["inputs"]
        assert fingerprint.by_content(inputs) and next(iter(inputs.values()))[1].startswith("sha256:")
    mtimes = {p: p.stat().st_mtime_ns for p in runs}
    run_evaluation(replace(cfg, data=str(data), out=str(out)))
    assert all(p.stat().st_mtime_ns == t for p, t in mtimes.items())
    # older cells (times, not digests) are reused while the times match
    for f in runs:
        cell = json.loads(f.read_text())
        cell["inputs"] = fingerprint.of_scan(load_scan(data / cell["spec"]["scan"]), {})["inputs"]
        assert not fingerprint.by_content(cell["inputs"])
        f.write_text(json.dumps(cell))
    mtimes = {p: p.stat().st_mtime_ns for p in runs}
    run_evaluation(replace(cfg, data=str(data), out=str(out)))
    assert all(p.stat().st_mtime_ns == t for p, t in mtimes.items())
    # the digest sees a changed byte, and only in that file
    scan_dir = data / json.loads(runs[0].read_text())["spec"]["scan"]
    fresh = fingerprint.of_scan(load_scan(scan_dir), {}, content=True)["inputs"]
    frame = scan_dir / "frames" / "000.exr"
    raw = bytearray(frame.read_bytes())
    raw[-1] ^= 1
    frame.write_bytes(bytes(raw))
    changed = fingerprint.of_scan(load_scan(scan_dir), {}, content=True)["inputs"]
    assert changed["frames/000.exr"] != fresh["frames/000.exr"]
    assert {k: v for k, v in changed.items() if k != "frames/000.exr"} == \
        {k: v for k, v in fresh.items() if k != "frames/000.exr"}


def test09_perturbation_floor_statistics():
    """``benchmarks/perturbation_floor.py``'s summary: per object the mean and spread over the
    copies, the spread of one fit's mean over the objects, and the paired variant − default
    difference with its standard error (known values)."""
    import importlib.util
    from pathlib import Path
    script = Path(__file__).parents[1] / "benchmarks" / "perturbation_floor.py"
    spec = importlib.util.spec_from_file_location("perturbation_floor", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    row = lambda v: {c: v for c in mod.COLUMNS}
    fits = {("default", "a", 0): row(1.0), ("default", "a", 1): row(3.0),      # mean 2, std √2
            ("default", "b", 0): row(4.0), ("default", "b", 1): row(4.0),      # mean 4, std 0
            ("variant", "a", 0): row(2.0), ("variant", "a", 1): row(4.0),      # +1
            ("variant", "b", 0): row(5.0), ("variant", "b", 1): row(5.0)}      # +1
    out = mod.summarise(fits, ["default", "variant"], ["a", "b"])
    a = out["per_object"]["default"]["a"]["diff"]
    assert a["mean"] == 2.0 and a["std"] == pytest.approx(np.sqrt(2)) and a["n"] == 2
    m = out["mean"]["default"]["diff"]
    assert m["mean"] == 3.0
    assert m["one_fit_spread"] == pytest.approx(np.sqrt(2) / 2)            # √(2 + 0) / 2 objects
    assert m["std_error"] == pytest.approx(np.sqrt(2 / 2) / 2)             # √(2/2 + 0) / 2
    p = out["paired"]["diff"]
    assert p["difference"] == pytest.approx(1.0) and p["relative"] == pytest.approx(1 / 3)
    assert p["std_error"] == pytest.approx(np.sqrt(1 + 1) / 2)             # (2/2 + 2/2 + 0 + 0) per pair
    assert p["z"] == pytest.approx(1.0 / (np.sqrt(2) / 2))
    # one folder holds several variants: each is named by its JSON's digest, whatever the key order
    v1, v2 = {"refine": {"lr_final": 0.05, "iterations": 10}}, {"refine": {"iterations": 10, "lr_final": 0.05}}
    assert mod.variant_digest(v1) == mod.variant_digest(v2) != mod.variant_digest({"refine": {"lr_final": 0.1}})
