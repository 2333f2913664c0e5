"""Specular start searches stored under a key of everything they depend on, so that fits which
would run the same search run it once.

The Table 1 evaluation's Opt_2 and Classic cells of one object search from the same frames,
geometry, initial maps, lights and settings (:func:`~mi_svbrdf.fit.specular_search.search_specular`
is a pure function of those, bit for bit at any thread count), and the search is most of a
Classic cell's time. A resumed ``fit`` keeps its search in its state folder the same way.

The key hashes the search's actual inputs, not their file names: the frames as fitted, the
G-buffer, the shadow geometry, the initial maps, the lights, the flash intensity, the saturation
rule, the search settings and the package's code (:func:`~mi_svbrdf.provenance.code_digest`).
A stored search is reused only under the same key, so a change to any of them recomputes it.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..render import SVBRDFMaps
from .specular_search import SpecularSearchConfig, SpecularSearchResult


def search_key(problem, maps: SVBRDFMaps, lights, intensity: float, config: SpecularSearchConfig,
               known_lights: bool, geometry) -> str:
    """sha256 (32 hex digits) of the inputs of ``search_specular(problem, maps, lights, intensity,
    config, known_lights)``; ``geometry`` is the ``(vertices, faces)`` the problem's scene was
    built from (its shadow casters, and what the held-back frames' light search traces)."""
    from ..provenance import code_digest
    h = hashlib.sha256()

    def add(name, value):
        h.update(name.encode())
        if isinstance(value, np.ndarray):
            a = np.ascontiguousarray(value)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        else:
            h.update(json.dumps(value, sort_keys=True, default=str).encode())

    gb = problem.gbuffer
    add("code", code_digest())
    add("camera", asdict(problem.camera))
    add("images", np.asarray(problem.images, np.float32))
    add("mask", np.asarray(gb.mask))
    add("positions", np.asarray(gb.positions_np(), np.float32))
    add("normals", np.asarray(gb.normals_np(), np.float32))
    add("shadows", bool(problem.cast_shadows))
    # the geometry always counts: the held-back decision's light search traces it anew
    add("vertices", np.asarray(geometry[0], np.float32))
    add("faces", np.asarray(geometry[1], np.int64))
    add("saturation", asdict(problem.saturation))
    add("fixed", None if problem.fixed_lights is None else np.asarray(problem.fixed_lights, bool))
    add("intensity", [float(intensity), float(problem.intensity), bool(problem.intensity_known)])
    add("lights", np.asarray(lights, np.float64))
    for name, v in maps.to_arrays().items():
        add(f"map_{name}", np.asarray(v, np.float32))
    add("config", asdict(config))
    add("known_lights", bool(known_lights))
    return h.hexdigest()[:32]


class StartCache:
    """A folder of stored searches, one ``specular_search_<key>.npz`` each, written atomically as a
    :class:`~mi_svbrdf.fit.common.Checkpoint` (so that ``fit --resume``, which checks every
    checkpoint of its folder, accepts it; in a folder with a fit's fingerprint it also records
    that fit as its owner). A file that cannot be read is treated as absent and rewritten."""

    def __init__(self, folder):
        self.folder = Path(folder)

    def path(self, key: str) -> Path:
        return self.folder / f"specular_search_{key}.npz"

    def load(self, key: str) -> SpecularSearchResult | None:
        """The search stored under ``key``, or None."""
        return load_search(self.path(key), key)

    def store(self, key: str, result: SpecularSearchResult) -> Path:
        """Write ``result`` under ``key``."""
        return save_search(self.path(key), result, key)


def load_search(path, key: str | None = None) -> SpecularSearchResult | None:
    """The search saved in ``path`` (by :func:`save_search`), or None when there is none, it
    cannot be read, or it was saved under another ``key`` (None: any key, for a fit's own saved
    search, which a resumed fit reuses like its other stages)."""
    from .common import Checkpoint, CheckpointError
    try:
        got = Checkpoint(path).load()
        if got is None:
            return None
        arrays = dict(got[1])
        meta = json.loads(arrays.pop("meta").tobytes().decode())
        if meta.pop("key") != key and key is not None:
            return None
        maps = SVBRDFMaps.from_arrays({k[4:]: v for k, v in arrays.items() if k.startswith("map_")})
    except (CheckpointError, ValueError, KeyError, TypeError, AttributeError):
        return None
    meta["scores"] = [tuple(s) for s in meta["scores"]]
    return SpecularSearchResult(maps=maps, **meta)


def save_search(path, result: SpecularSearchResult, key: str) -> Path:
    """Write ``result`` (with the ``key`` of its inputs) to ``path``, atomically."""
    from .common import Checkpoint
    meta = {"key": key, "specular": result.specular, "roughness": result.roughness,
            "scores": [list(s) for s in result.scores], "mean_specular": result.mean_specular,
            "mean_roughness": result.mean_roughness, "metal": result.metal, "held_back": result.held_back}
    blob = np.frombuffer(json.dumps(meta, default=_plain).encode(), np.uint8)
    arrays = {f"map_{k}": v for k, v in result.maps.to_arrays().items()}
    Checkpoint(Path(path)).save(0, dict(meta=blob, **arrays), [])
    return Path(path)


def _plain(x):
    """numpy scalars and arrays as JSON numbers and lists."""
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
