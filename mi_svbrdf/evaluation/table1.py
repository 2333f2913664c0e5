"""The synthetic benchmark: the paper's Table 1, Fig. 6 and Fig. 8 on the ``benchmark`` set.

For every benchmark object (generated first when missing) :func:`run_evaluation` runs

* **Init**: the initializer alone;
* **Opt_1**: the latent pipeline with the known uniform-25 lights;
* **Opt_2**: the latent pipeline with unknown lights on the uniform 25 frames;
* **Opt_3**: the latent pipeline with unknown lights on 25 frames picked by k-means from the
  dense 400;
* **Classic**: the classic inverse rendering baseline (eq. 6) on the uniform 25 frames, unknown
  lights;

and averages diff / rou / spe (RMSE), nrm (degrees), Render (RMSE under the 16 test lights) and
Light (mean distance) over the objects. Fig. 8 repeats the latent pipeline and the baseline with
k ∈ {1, 2, 5, 10, 15, 25, 50} key frames. Every fit is cached as JSON under ``out/runs`` with
its settings, so an interrupted evaluation resumes and a changed setting recomputes.

``quick`` is the documented 2-core protocol: 6 objects (4 composed, 2 meshes: indices 0, 3, 7,
11, 15, 17), fitted at 128² (the 256² scans area-downsampled), 1000 latent + 1000 refinement
iterations (the paper's refinement count; measured on object 00 with known lights, 1000 instead
of 400 refinement iterations took diff 0.111 → 0.076 and nrm 3.79° → 2.24°), the baseline capped
at 1500, and Fig. 8 on one object (15, the bunny) at 500 + 500 iterations.
"""
from __future__ import annotations

import functools
import hashlib
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write, json_text, write_text

#: The paper's Table 1 (25 images).
PAPER_TABLE1 = {
    "Init": {"diff": 0.0811, "rou": 0.1652, "spe": 0.1096, "nrm": 19.47, "render": 0.0976, "light": None},
    "Opt_1": {"diff": 0.0189, "rou": 0.0729, "spe": 0.0706, "nrm": 1.2235, "render": 0.0548, "light": None},
    "Opt_2": {"diff": 0.0200, "rou": 0.0716, "spe": 0.0706, "nrm": 1.3001, "render": 0.0549, "light": 0.0398},
    "Opt_3": {"diff": 0.0267, "rou": 0.1048, "spe": 0.0732, "nrm": 2.1573, "render": 0.0545, "light": 0.0448},
}
ROWS = ("Init", "Opt_1", "Opt_2", "Opt_3", "Classic")
COLUMNS = ("diff", "rou", "spe", "nrm", "render", "light", "rou_corr", "relight_wide")
#: Column titles of :func:`table_markdown`.
TITLES = {"diff": "diff", "rou": "rou", "spe": "spe", "nrm": "nrm [deg]", "render": "Render",
          "light": "Light", "rou_corr": "rou_corr", "relight_wide": "relight_wide"}
FIG8_K = (1, 2, 5, 10, 15, 25, 50)


@dataclass
class EvalConfig:
    """Settings of :func:`run_evaluation`."""

    prior: str | None = None
    """Auto-encoder weights of the latent stage (None: the shipped ones). The cells' caches are
    keyed by the weights' content, so other weights never reuse a cached cell."""
    share: int = 6
    """Basis materials sharing k_s and α in the refinement (0: per pixel; see
    :class:`mi_svbrdf.fit.sharing.SharingConfig`)."""
    saturated: str = "censor"
    """Saturated pixels in the loss: ``censor`` or ``drop`` (:attr:`FitConfig.saturated`)."""

    set: str = "benchmark"
    """Named object set of :mod:`mi_svbrdf.synth.generate`."""
    data: str = "data/synth"
    """Folder of the generated scans (missing ones are generated)."""
    out: str = "eval"
    """Output folder: table1.md/json, fig6.png, fig8.png, runs/ cache."""
    seed: int = 0
    """Seed of the set."""
    objects: tuple | None = None
    """Indices of the objects to evaluate (None: all of the set)."""
    res: int | None = None
    """Fit resolution (None: the scans' 256²)."""
    iters: tuple = (6000, 1000)
    """Latent and refinement iterations."""
    classic_iters: int = 4000
    """Upper bound of the baseline's iterations (it stops earlier when the loss stalls)."""
    k: int = 25
    """Key frames of Opt_3."""
    init: str = "image"
    """Initializer (the paper initialises from I_col alone: ``image``; ``geometry`` uses the
    scan's mesh)."""
    fig8: bool = True
    """Also run the Fig. 8 sweep over k."""
    fig8_k: tuple = FIG8_K
    """The k values of Fig. 8."""
    fig8_objects: tuple | None = None
    """Objects of the Fig. 8 sweep (None: the same as ``objects``)."""
    fig8_iters: tuple | None = None
    """Latent and refinement iterations of the Fig. 8 fits (None: ``iters``)."""
    progress: bool = True
    """Show progress bars."""
    keep_maps: bool = False
    """Also keep every cell's fitted maps (and lights) as ``runs/<object>/<cell>.npz``."""
    share_starts: bool = True
    """Store every cell's specular start search in ``<out>/starts`` and reuse it in the cells
    whose search has the same inputs (:mod:`mi_svbrdf.fit.start_cache`: an object's Classic
    cell reuses its Opt_2 search); the results are the same bits either way."""

    @classmethod
    def quick(cls, **kw) -> "EvalConfig":
        """The 2-core protocol (≈30 minutes): see the module docstring."""
        base = dict(objects=(0, 3, 7, 11, 15, 17), res=128, iters=(1000, 1000), classic_iters=1500,
                    fig8_objects=(15,), fig8_iters=(500, 500))
        base.update(kw)
        return cls(**base)


@functools.lru_cache(maxsize=8)
def _weights_digest(path) -> str:
    from ..prior.autoencoder import DEFAULT_WEIGHTS
    f = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not f.is_file():
        raise FileNotFoundError(f"prior weights not found: {f}")
    return hashlib.sha1(f.read_bytes()).hexdigest()


def _key(d: dict) -> str:
    return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]


def ensure_objects(cfg: EvalConfig, executor=None, variant: str | None = None, threads: int = 0) -> list:
    """Folders of the chosen objects, generating the missing ones (resumable, atomic); with an
    ``executor`` (:mod:`mi_svbrdf.cluster.executor`) each missing object is a unit of work."""
    from ..synth.generate import (GenerateConfig, check_set_folder, generate_object, generate_objects, make_object,
                                  set_objects)
    items = set_objects(cfg.set)
    chosen = items if cfg.objects is None else [items[i] for i in cfg.objects]
    out = Path(cfg.data)
    check_set_folder(out, {}, [out / f"{index:02d}_{kind}" for index, kind in chosen], flag="--data")
    out.mkdir(parents=True, exist_ok=True)
    if executor is not None:
        return generate_objects(chosen, cfg.seed, out, GenerateConfig(), executor, variant, threads,
                                cfg.progress)
    folders = []
    for index, kind in chosen:
        folder = out / f"{index:02d}_{kind}"
        if not folder.exists():
            print(f"generating {folder}")
            obj = make_object(cfg.seed, kind, GenerateConfig(), name=folder.name, index=index)
            generate_object(obj, folder, GenerateConfig())
        folders.append(folder)
    return folders


def _fit_config(cfg: EvalConfig, known: bool, frames, iters):
    """A cell's fit settings. Without the α check: it changes no map, so no row (it only
    writes ``confidence.exr``'s B, which Table 1 does not score; the wild set does)."""
    from ..fit.alpha_check import AlphaCheckConfig
    from ..fit.latent import LatentConfig
    from ..fit.pipeline import FitConfig
    from ..fit.refine import ClassicConfig, RefineConfig
    from ..fit.sharing import SharingConfig
    return FitConfig(alpha_check=AlphaCheckConfig(enabled=False),
                     init=cfg.init, frames=frames, known_lights=known, resolution=cfg.res,
                     saturated=cfg.saturated, prior=cfg.prior, latent=LatentConfig(iterations=iters[0]),
                     refine=RefineConfig(iterations=iters[1], sharing=SharingConfig(materials=cfg.share)),
                     classic=ClassicConfig(iterations=cfg.classic_iters))


def _light_curve(res, gt_lights):
    """Mean light error at the start and end of each stage (Fig. 6)."""
    if gt_lights is None:
        return None
    gl = gt_lights[res.frame_indices]
    curve = [("search", float(np.linalg.norm(res.lights_init - gl, axis=1).mean()))]
    for r in res.records:
        if r.lights:
            curve.append((r.name, float(np.linalg.norm(np.asarray(r.lights[-1]) - gl, axis=1).mean())))
    return curve


@dataclass(frozen=True)
class Cell:
    """One fit of the benchmark: a scan of an object, a mode of Table 1 (or ``Fig8``), its k,
    method and iterations."""

    scan_dir: str
    """The scan folder (``<object>/uniform25`` or ``<object>/dense400``)."""
    mode: str
    """``Opt_1`` | ``Opt_2`` | ``Opt_3`` | ``Classic`` | ``Fig8``."""
    k: int | None = None
    """Key frames (None: every frame)."""
    method: str = "latent"
    """``latent`` or ``classic``."""
    iters: tuple | None = None
    """Latent and refinement iterations (None: the config's)."""

    @property
    def name(self) -> str:
        return f"{Path(self.scan_dir).parent.name} {self.mode}" + \
            (f" {self.method} k={self.k}" if self.mode == "Fig8" else "")


def cell_spec(scan_dir, cfg: EvalConfig, mode: str, k: int | None = None, method: str = "latent",
              iters=None) -> tuple:
    """``(spec, FitConfig, cache file)`` of one cell: the cache is keyed by the spec's content,
    the scan named by its object and scan folder (not its absolute path: the same data elsewhere
    reuses the cell; :func:`run_cells` checks the scan's files), the settings and the digest of
    the code that computes it (:func:`~mi_svbrdf.provenance.code_digest`)."""
    from ..provenance import code_digest
    iters = tuple(iters or cfg.iters)
    known = mode == "Opt_1"
    fc = _fit_config(cfg, known, k, iters)
    scan = Path(scan_dir)
    spec = {"scan": f"{scan.parent.name}/{scan.name}", "mode": mode, "method": method, "k": k, "fit": fc.to_dict(),
            "code": code_digest()}
    if method == "latent":
        spec["prior_sha1"] = _weights_digest(cfg.prior)
    cache = Path(cfg.out) / "runs" / Path(scan_dir).parent.name / f"{mode}_{method}_k{k}_{_key(spec)}.json"
    return spec, fc, cache


def run_one(scan_dir, cfg: EvalConfig, mode: str, k: int | None = None, method: str = "latent",
            iters=None) -> dict:
    """One cached fit; returns its metric row (plus the Init row and the light curve)."""
    spec, fc, cache = cell_spec(scan_dir, cfg, mode, k, method, iters)
    if cache.is_file():
        return json.loads(cache.read_text())
    out = compute_cell(scan_dir, spec, fc, mode, method, cfg.progress, start_cache=starts_folder(cfg))
    _store_cell(cache, out)
    return out


def starts_folder(cfg: EvalConfig) -> str | None:
    """The evaluation's store of specular start searches (:mod:`mi_svbrdf.fit.start_cache`):
    the Opt_2 and Classic cells of an object run the same search, and the second reuses it
    (None with :attr:`EvalConfig.share_starts` off)."""
    return str((Path(cfg.out) / "starts").resolve()) if cfg.share_starts else None


def compute_cell(scan, spec: dict, fc, mode: str, method: str = "latent", progress: bool = False,
                 keep_maps: bool = False, start_cache=None) -> dict:
    """The unit of work of a benchmark cell: fit ``scan`` (a folder, or a packed scan from
    :func:`mi_svbrdf.cluster.folders.pack_scan`) with ``fc`` and return the cell's cache
    content; with ``keep_maps`` also its fitted maps under ``"maps"`` (arrays). ``start_cache``:
    the folder of shared specular start searches (:func:`starts_folder`; None: none)."""
    from ..cluster.folders import local_scan
    with local_scan(scan) as scan_dir:
        return _compute_cell(scan_dir, spec, fc, mode, method, progress, keep_maps, start_cache)


def _store_cell(cache: Path, out: dict):
    maps = out.pop("maps", None)
    if maps is not None:
        atomic_write(cache.with_suffix(".npz"), lambda tmp: np.savez_compressed(tmp, **maps))
    write_text(cache, json_text(out, indent=1, default=float))


def _compute_cell(scan_dir, spec, fc, mode, method, progress, keep_maps, start_cache) -> dict:
    from .errors import result_errors
    from ..fit.pipeline import fit_scan
    from ..io.scan import load_scan
    known = mode == "Opt_1"
    scan = load_scan(scan_dir)
    t = time.time()
    res = fit_scan(scan, fc, progress=progress, method=method, start_cache=start_cache)
    row = result_errors(res, scan)
    if known:
        row["light"] = None
    init_row = None
    if mode in ("Opt_1", "Opt_2"):
        init_row = result_errors(replace(res, maps=res.init_maps), scan)   # the Init row: same fit, initial maps
        init_row["light"] = None
    out = {"row": row, "init": init_row, "seconds": time.time() - t, "fit_seconds": res.seconds,
           "lights_curve": _light_curve(res, scan.lights()), "spec": spec,
           "frame_indices": list(map(int, res.frame_indices)),
           "search_reused": bool((res.specular_search or {}).get("reused"))}
    if keep_maps:
        out["maps"] = {k: np.asarray(v) for k, v in res.maps.items()}
        out["maps"]["lights"] = np.asarray(res.lights)
    return out


def mean_rows(rows: list) -> dict:
    """Column means of metric rows, skipping missing rows and None entries."""
    out = {}
    for c in COLUMNS:
        vals = [r[c] for r in rows if r is not None and r.get(c) is not None]
        out[c] = float(np.mean(vals)) if vals else None
    return out


def table_from_runs(runs, modes=("Opt_1", "Opt_2", "Opt_3", "Classic")) -> dict:
    """Table 1 from the cell files under the ``runs`` folders (each ``<object>/<cell>.json``, as
    :func:`run_cells` writes them), computing nothing: the way a table built in parts over
    several sessions or machines is read back.

    Every cell must come from the same code and weights (``spec["code"]``, ``spec["prior_sha1"]``)
    and, per mode, the same fit settings; a folder that mixes them raises ``ValueError`` naming
    two files that differ. Fig. 8 cells are skipped. Returns ``rows`` (means over the objects that
    have the cell; Init from Opt_2), ``per_object`` (``{object: {row: metrics}}``), ``counts``
    (objects per row), ``complete`` (objects with every mode), ``code``, ``prior_sha1`` and
    ``seconds`` (summed cell time per mode)."""
    files = sorted(f for r in ([runs] if isinstance(runs, (str, Path)) else runs)
                   for f in Path(r).glob("*/*.json"))
    first, per, seconds = {}, {}, {m: 0.0 for m in modes}
    for f in files:
        try:
            cell = json.loads(f.read_text())
            spec, row = cell["spec"], cell["row"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{f}: not a cell of mi-svbrdf evaluate ({type(e).__name__}: {e})") from None
        mode = spec["mode"]
        if mode not in modes:
            continue
        for what, value in (("code", spec.get("code")), ("prior_sha1", spec.get("prior_sha1")),
                            (f"{mode} settings", spec.get("fit"))):
            if what == "prior_sha1" and spec.get("method") != "latent":
                continue
            seen = first.setdefault(what, (value, f))
            if seen[0] != value:
                raise ValueError(f"{f} and {seen[1]}: cells of other {what.replace('_sha1', ' weights')}; "
                                 "a table is built from the cells of one code, weights and settings")
        obj = spec["scan"].split("/")[0]
        entry = per.setdefault(obj, {})
        if mode in entry:
            raise ValueError(f"{f}: a second {mode} cell of {obj}")
        entry[mode] = row
        if mode == "Opt_2" and cell.get("init") is not None:
            entry["Init"] = cell["init"]
        seconds[mode] += float(cell.get("seconds", 0.0))
    names = ("Init",) + tuple(modes)
    rows = {r: mean_rows([per[o].get(r) for o in per]) for r in names}
    return {"rows": rows, "per_object": {o: per[o] for o in sorted(per)},
            "counts": {r: sum(r in per[o] for o in per) for r in names},
            "complete": sorted(o for o in per if all(m in per[o] for m in modes)),
            "code": first.get("code", (None,))[0], "prior_sha1": first.get("prior_sha1", (None,))[0],
            "seconds": seconds}


def table_cells(cfg: EvalConfig, folders) -> list:
    """The Table 1 cells of every object: Opt_1, Opt_2, Opt_3 and Classic."""
    cells = []
    for f in folders:
        uni, dense = str(Path(f) / "uniform25"), str(Path(f) / "dense400")
        cells += [Cell(uni, "Opt_1"), Cell(uni, "Opt_2"), Cell(dense, "Opt_3", k=cfg.k),
                  Cell(uni, "Classic", method="classic")]
    return cells


def _fig8_folders(cfg: EvalConfig, folders) -> list:
    chosen = folders if cfg.fig8_objects is None else \
        [f for f in folders if int(Path(f).name.split("_")[0]) in set(cfg.fig8_objects)]
    return chosen or folders[:1]


def fig8_cells(cfg: EvalConfig, folders) -> list:
    """The Fig. 8 cells: every k, latent and classic, on the Fig. 8 objects."""
    iters = tuple(cfg.fig8_iters or cfg.iters)
    return [Cell(str(Path(f) / "dense400"), "Fig8", k=k, method=m, iters=iters)
            for m in ("latent", "classic") for k in cfg.fig8_k for f in _fig8_folders(cfg, folders)]


def run_cells(cfg: EvalConfig, cells, executor=None, variant: str | None = None, threads: int = 0) -> dict:
    """Fit the ``cells`` whose cache is missing or stale as units of ``executor`` (default
    in-process, one after another) and write each cache file as it arrives. Returns
    ``{cell name: error}`` of the cells that failed (the others are run regardless).

    A cache is keyed by the cell's settings; it also records the SHA-256 of every scan file
    (:func:`mi_svbrdf.io.fingerprint.of_scan` with ``content``), and a cache whose scan files
    changed since is computed again. The same data in another folder or on another machine
    reuses it; older caches, which recorded the files' modification times, are reused while
    those match."""
    from tqdm import tqdm
    from ..cluster.executor import InProcessExecutor, Shared, Task
    from ..cluster.folders import pack_scan
    from ..cluster.worker import run_unit
    from ..io import fingerprint
    from ..io.scan import load_scan
    executor = executor or InProcessExecutor()
    gpu = 1 if (variant or "").startswith("cuda") else 0
    shared, caches, tasks, inputs = {}, {}, [], {}

    def files_of(scan_dir, content=True):
        if (scan_dir, content) not in inputs:
            inputs[scan_dir, content] = fingerprint.of_scan(load_scan(scan_dir), {}, content)["inputs"]
        return inputs[scan_dir, content]
    for c in cells:
        spec, fc, cache = cell_spec(c.scan_dir, cfg, c.mode, c.k, c.method, c.iters)
        if c.name in caches:
            continue
        if cache.is_file():
            saved = json.loads(cache.read_text()).get("inputs")
            # (older caches have none, or the files' modification times instead of their digests)
            if saved is None or saved == files_of(c.scan_dir, fingerprint.by_content(saved)):
                continue
        if executor.ships_files:      # the scan (and its ../gt) travels once per scan folder
            arg = shared.setdefault(c.scan_dir, Shared(lambda p=c.scan_dir: pack_scan(p)))
        else:
            arg = c.scan_dir
        caches[c.name] = (cache, files_of(c.scan_dir))
        tasks.append(Task(c.name, run_unit, (compute_cell, variant, threads, arg, spec, fc, c.mode,
                                             c.method, False, cfg.keep_maps, starts_folder(cfg)),
                          num_cpus=max(threads, 1), num_gpus=gpu))

    def store(task, outcome):
        if not outcome.ok:
            return
        cache, files = caches[task.key]
        outcome.value["inputs"] = files
        _store_cell(cache, outcome.value)
        if cfg.progress:
            r = outcome.value["row"]
            tqdm.write(f"{task.key:28s} " + " ".join(f"{c} {format_value(r.get(c), c)}"
                                                   for c in COLUMNS) + f"  ({outcome.seconds:.0f} s)")
    outs = executor.run(tasks, on_done=store, progress=cfg.progress, desc="evaluate", keep_values=False)
    return {o.key: o.error for o in outs if not o.ok}


def _cached_cell(scan_dir, cfg: EvalConfig, mode: str, k: int | None = None, method: str = "latent",
                 iters=None):
    """A cell's cache content, None when it failed (not written)."""
    cache = cell_spec(scan_dir, cfg, mode, k, method, iters)[2]
    return json.loads(cache.read_text()) if cache.is_file() else None


def run_evaluation(cfg: EvalConfig, executor=None, variant: str | None = None, threads: int = 0) -> dict:
    """Run the benchmark; writes table1.md/json, fig6.png, fig8.png into ``cfg.out``.

    Every cell (one fit) is a unit of work of ``executor`` (default: in-process, one after
    another; a :class:`~mi_svbrdf.cluster.executor.RayExecutor` runs them as Ray tasks), with
    the Mitsuba ``variant`` (None: the active one) and ``threads`` (0: unchanged) of each unit.
    A cell that fails is listed under ``"failed"`` (and in table1.md) and left out of the means.
    """
    t0 = time.time()
    folders = ensure_objects(cfg, executor, variant, threads) if executor is not None else ensure_objects(cfg)
    cells = table_cells(cfg, folders) + (fig8_cells(cfg, folders) if cfg.fig8 else [])
    failed = run_cells(cfg, cells, executor, variant, threads)

    def _cached(scan_dir, cfg, mode, k=None, method="latent", iters=None):
        if Cell(str(scan_dir), mode, k, method, iters).name in failed:   # (a stale cache stays out)
            return None
        return _cached_cell(scan_dir, cfg, mode, k, method, iters)
    per = {r: [] for r in ROWS}
    curves = []
    for f in folders:
        uni, dense = f / "uniform25", f / "dense400"
        o1 = _cached(uni, cfg, "Opt_1")
        o2 = _cached(uni, cfg, "Opt_2")
        o3 = _cached(dense, cfg, "Opt_3", k=cfg.k)
        oc = _cached(uni, cfg, "Classic", method="classic")
        per["Init"].append(o2 and o2["init"])
        per["Opt_1"].append(o1 and o1["row"])
        per["Opt_2"].append(o2 and o2["row"])
        per["Opt_3"].append(o3 and o3["row"])
        per["Classic"].append(oc and oc["row"])
        if o2 and o2["lights_curve"]:
            curves.append(o2["lights_curve"])
    rows = {r: mean_rows(per[r]) for r in ROWS}
    fig8 = None
    if cfg.fig8:
        fig8 = run_fig8(cfg, folders, cell=_cached)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {"rows": rows, "paper": PAPER_TABLE1, "objects": [f.name for f in folders],
              "per_object": {r: per[r] for r in ROWS}, "fig8": fig8, "config": asdict(cfg),
              "failed": failed, "seconds": time.time() - t0}
    write_text(out / "table1.json", json_text(result, indent=1, default=float))
    write_text(out / "table1.md", table_markdown(rows) + failed_markdown(failed))
    result["figures"] = []
    if curves:
        plot_fig6(curves, out / "fig6.png")
        result["figures"].append("fig6.png")
    if fig8:
        plot_fig8(fig8, out / "fig8.png")
        result["figures"].append("fig8.png")
    return result


def init_rows(cfg: EvalConfig, folders=None, names=None) -> dict:
    """The Init row of every initializer (no optimisation) on the uniform scans.

    Returns ``{initializer: row}`` with the Table 1 columns (Render under the test lights with
    the initial maps; Light is None). Cheap: one initialisation per object and initializer.
    """
    from .errors import result_errors
    from ..initializers.builtin import INITIALIZERS
    from ..fit.pipeline import FitResult, initial_maps, initialise, prepare_inputs
    from ..io.scan import load_scan
    from ..render import trace_gbuffer
    folders = folders if folders is not None else ensure_objects(cfg)
    names = list(names or INITIALIZERS)
    out = {}
    for name in names:
        rows = []
        for f in folders:
            scan = load_scan(f / "uniform25")
            fc = _fit_config(cfg, False, None, (0, 0))
            fc.init = name
            inputs = prepare_inputs(scan, fc)
            scene, init, geometry, _ = initialise(inputs, fc)
            gb = trace_gbuffer(scene, inputs.camera)
            maps = initial_maps(gb, init)
            res = FitResult(camera=inputs.camera, mask=gb.mask, maps=maps, init_maps=maps,
                            lights=np.zeros((len(inputs.frame_indices), 3)), lights_init=np.zeros((0, 3)),
                            intensity=init.intensity, frame_files=inputs.frame_files,
                            frame_indices=inputs.frame_indices, records=[], seconds={},
                            geometry=geometry, frames=inputs.frames, config=fc.to_dict())
            row = result_errors(res, scan)
            row["light"] = None
            rows.append(row)
        out[name] = mean_rows(rows)
    return out


def init_rows_markdown(rows: dict) -> str:
    lines = ["| Init | diff | rou | spe | nrm [deg] | Render |", "|---|---|---|---|---|---|"]
    for name, v in rows.items():
        lines.append(f"| {name} | " + " | ".join(format_value(v[c], c)
                                                 for c in ("diff", "rou", "spe", "nrm", "render")) + " |")
    p = PAPER_TABLE1["Init"]
    lines.append("| paper (Li et al.) | " + " | ".join(format_value(p[c], c)
                                                    for c in ("diff", "rou", "spe", "nrm", "render")) + " |")
    return "\n".join(lines) + "\n"


def run_fig8(cfg: EvalConfig, folders, cell=None) -> dict:
    """Errors against the number of key frames k, latent pipeline vs classic (Fig. 8).

    ``cell(scan_dir, cfg, mode, k=, method=, iters=)`` gives a cell's cache content (default
    :func:`run_one`, which fits missing cells in-process; None content: a failed cell)."""
    cell = cell or run_one
    chosen = _fig8_folders(cfg, folders)
    iters = cfg.fig8_iters or cfg.iters
    out = {"k": list(cfg.fig8_k), "objects": [f.name for f in chosen], "latent": {}, "classic": {}}
    for method in ("latent", "classic"):
        for k in cfg.fig8_k:
            rows = [cell(f / "dense400", cfg, "Fig8", k=k, method=method, iters=iters) for f in chosen]
            out[method][str(k)] = mean_rows([r and r["row"] for r in rows])
    return out


def format_value(v, column: str) -> str:
    """A Table 1 entry as the tables print it: degrees with 2 decimals, the rest with 4, "-" for
    None."""
    return "-" if v is None else (f"{v:.2f}" if column == "nrm" else f"{v:.4f}")


def failed_markdown(failed: dict) -> str:
    """The failed cells under the table (empty when none failed)."""
    if not failed:
        return ""
    return ("\nFailed cells (left out of the means):\n\n" +
            "".join(f"- {k}: {v}\n" for k, v in failed.items()))


def failed_advice(failed: dict) -> str:
    """One line for cells that failed: how many, and what to do (a cell past ``--timeout`` needs a
    longer one, not a fixed scan)."""
    timed_out = sum("timeout" in str(v) for v in failed.values())
    fix = ("raise --timeout (or leave it out)" if timed_out == len(failed) else
           "fix their scans" + (f" ({timed_out} ran past --timeout: raise it)" if timed_out else ""))
    return (f"{len(failed)} cells failed (listed above; their rows are missing from the table); {fix} and "
            "rerun: the other cells are kept")


def table_markdown(rows: dict, counts: dict | None = None) -> str:
    """Table 1 as markdown, ours beside the paper's. With ``counts`` (``{row: objects}``, as
    :func:`table_from_runs` gives), an "objects" column says how many objects each row averages,
    and our rows of no object are left out (the paper's stay)."""
    n = "" if counts is None else "objects | "
    lines = [f"| Error | {n}" + " | ".join(TITLES[c] for c in COLUMNS) + " |",
             "|---" * (len(COLUMNS) + 1 + (counts is not None)) + "|"]
    for r in ROWS:
        if counts is None and r not in rows:
            continue
        if r in rows and (counts is None or counts.get(r)):
            ours = "" if counts is None else f"{counts[r]} | "
            lines.append(f"| {r} (ours) | {ours}" + " | ".join(format_value(rows[r][c], c) for c in COLUMNS) + " |")
        if r in PAPER_TABLE1:
            paper = "" if counts is None else "21 | "
            lines.append(f"| {r} (paper) | {paper}" + " | ".join(format_value(PAPER_TABLE1[r].get(c), c)
                                                                 for c in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def plot_fig6(curves: list, path):
    """Light error per stage (Fig. 6): one line per object and the mean."""
    from matplotlib.figure import Figure
    fig = Figure(figsize=(5, 3.2), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    labels = [s for s, _ in curves[0]]
    arr = np.array([[v for _, v in c] for c in curves if len(c) == len(labels)])
    for row in arr:
        ax.plot(range(len(labels)), row, color="0.7", lw=0.8)
    ax.plot(range(len(labels)), arr.mean(0), color="C0", lw=2, marker="o", label="mean")
    ax.set_xticks(range(len(labels)), labels)
    ax.set_ylabel("light position error")
    ax.set_title("Fig. 6: light error per stage (Opt_2)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)


def plot_fig8(fig8: dict, path):
    """Errors against k (Fig. 8), latent pipeline against the classic baseline."""
    from matplotlib.figure import Figure
    ks = fig8["k"]
    fig = Figure(figsize=(12, 2.8), dpi=100)
    for i, c in enumerate(("diff", "rou", "spe", "nrm", "render")):
        ax = fig.add_subplot(1, 5, i + 1)
        for method, style in (("latent", "-o"), ("classic", "--s")):
            ys = [fig8[method][str(k)][c] for k in ks]
            ax.plot(ks, [np.nan if y is None else y for y in ys], style, label=method, ms=3)
        ax.set_xscale("log")
        ax.set_xticks(ks, [str(k) for k in ks], fontsize=7)
        ax.set_title(c + (" [deg]" if c == "nrm" else ""))
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=7)
    fig.suptitle("Fig. 8: errors against the number of key frames k")
    fig.tight_layout()
    fig.savefig(path)
