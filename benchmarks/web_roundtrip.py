"""The exported .glb in a web viewer (issue 27): three.js in headless Chromium.

For each result and export profile the script exports the .glb (with ``--light``), serves it
with a page that loads it with three.js's GLTFLoader (on 127.0.0.1 only), and has headless
Chromium render it from the glb's camera under the glb's point light (KHR_lights_punctual):
a float render target (linear radiance, no tone mapping), black background, one fragment per
pixel centre (no antialiasing), WebGL on Chromium's software rasteriser. The page posts the
pixels and a PNG of its on-screen canvas (sRGB output, as a viewer shows it) back to the
server. The render is compared with ``mi-svbrdf render --light <camera origin>`` over the mask
eroded by one pixel where three.js drew the object: relative L1 and per-channel ratio.

Needs Debian's ``chromium`` and npm's ``three`` (0.187.0) in .tools/: ``scripts/setup_web.sh``.
Each case is rendered with the ``specular`` and ``core`` profiles and each ``--layering``,
and as ``specular ext. off``: the specular profile with KHR_materials_specular and
KHR_materials_ior removed from the file (what a viewer without those extensions shows).

    nice -n 10 .venv/bin/python benchmarks/web_roundtrip.py --demo DEMO/result
        [--dielectric RESULT] [--out /tmp/web_roundtrip] [--shot docs/web_roundtrip.png] [--json]
"""
from __future__ import annotations

import argparse
import base64
import http.server
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
THREE = ROOT / ".tools" / "node_modules" / "three"

PAGE = """<!doctype html><html><head><meta charset="utf-8"><style>body{margin:0;background:#000}</style>
<script type="importmap">{"imports": {"three": "./three/build/three.module.js",
 "three/addons/": "./three/examples/jsm/"}}</script></head><body>
<script type="module">
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
const job = await (await fetch("job.json")).json();
if (job.no_geometry_roughness) {   // diagnostic: three.js's specular anti-aliasing off
  THREE.ShaderChunk.lights_physical_fragment = THREE.ShaderChunk.lights_physical_fragment.replace(
    "material.roughness += geometryRoughness;", "");
}
const post = (name, body) => fetch("/post/" + name, {method: "POST", body});
try {
  const gltf = await new GLTFLoader().loadAsync(job.glb);
  const W = job.width, H = job.height;
  const renderer = new THREE.WebGLRenderer({antialias: false, preserveDrawingBuffer: true, alpha: true});
  renderer.setPixelRatio(1);
  renderer.setSize(W, H);
  renderer.toneMapping = THREE.NoToneMapping;
  renderer.setClearColor(0x000000, 0);
  document.body.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.add(gltf.scene);
  const cam = gltf.cameras[0];
  cam.aspect = W / H;
  cam.updateProjectionMatrix();
  let lights = 0;
  gltf.scene.traverse((o) => { if (o.isLight) lights += 1; });
  const rt = new THREE.WebGLRenderTarget(W, H, {type: THREE.FloatType});
  renderer.setRenderTarget(rt);
  renderer.render(scene, cam);
  const px = new Float32Array(W * H * 4);
  renderer.readRenderTargetPixels(rt, 0, 0, W, H, px);
  renderer.setRenderTarget(null);
  renderer.render(scene, cam);
  const info = {three: THREE.REVISION, lights, materials: []};
  gltf.scene.traverse((o) => { if (o.isMesh) info.materials.push(o.material.type); });
  await post("pixels", px.buffer);
  await post("canvas", renderer.domElement.toDataURL("image/png"));
  await post("info", JSON.stringify(info));
} catch (e) {
  await post("error", String(e && e.stack || e));
}
</script></body></html>
"""


class _Handler(http.server.SimpleHTTPRequestHandler):
    posted: dict = {}

    def log_message(self, *a):
        pass

    def do_POST(self):
        n = int(self.headers.get("Content-Length", 0))
        _Handler.posted[self.path.rsplit("/", 1)[-1]] = self.rfile.read(n)
        self.send_response(200)
        self.end_headers()


def render_in_chromium(site: Path, job: dict, timeout: float = 120.0) -> dict:
    """Serve ``site`` on 127.0.0.1 and let headless Chromium render ``job``; returns what the
    page posted (``pixels``, ``canvas``, ``info`` or ``error``)."""
    (site / "job.json").write_text(json.dumps(job))
    _Handler.posted = {}
    handler = lambda *a, **k: _Handler(*a, directory=str(site), **k)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    port = server.server_address[1]
    th = threading.Thread(target=server.serve_forever, daemon=True)
    th.start()
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        raise SystemExit("chromium not found: apt-get install -y chromium")
    profile = tempfile.mkdtemp(prefix="mi_svbrdf_chromium_")
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--no-first-run", f"--user-data-dir={profile}",
           "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--window-size=%d,%d" % (job["width"], job["height"]),
           f"http://127.0.0.1:{port}/index.html"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    try:
        while time.time() - t0 < timeout:
            if "error" in _Handler.posted or "info" in _Handler.posted:
                break
            if proc.poll() is not None:
                break
            time.sleep(0.2)
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        server.shutdown()
        shutil.rmtree(profile, ignore_errors=True)
    if "error" in _Handler.posted:
        raise SystemExit(f"three.js page failed: {_Handler.posted['error'].decode()[:2000]}")
    if "info" not in _Handler.posted:
        err = proc.stderr.read()[-2000:] if proc.stderr else ""
        raise SystemExit(f"chromium posted nothing in {timeout:.0f} s: {err}")
    return dict(_Handler.posted, seconds=round(time.time() - t0, 1))


def strip_specular(glb: Path, out: Path):
    """A copy of ``glb`` without KHR_materials_specular / KHR_materials_ior (a viewer that
    ignores them: metallic 0, F0 = 0.04)."""
    import pygltflib
    doc = pygltflib.GLTF2().load_binary(str(glb))
    for m in doc.materials:
        m.extensions = {k: v for k, v in (m.extensions or {}).items()
                        if k not in ("KHR_materials_specular", "KHR_materials_ior")}
    doc.extensionsUsed = [e for e in doc.extensionsUsed if e not in ("KHR_materials_specular", "KHR_materials_ior")]
    doc.save_binary(str(out))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", default=None, help="the demo's result folder (coloured metal)")
    ap.add_argument("--dielectric", default=None, help="a fitted dielectric result folder")
    ap.add_argument("--out", default="/tmp/web_roundtrip", help="work folder (kept)")
    ap.add_argument("--spp", type=int, default=16, help="mi-svbrdf render samples per pixel (default 16)")
    ap.add_argument("--shot", default=None, help="write a sheet of the canvases here (e.g. docs/web_roundtrip.png)")
    ap.add_argument("--no-geometry-roughness", action="store_true",
                    help="diagnostic: remove three.js's 'roughness += geometryRoughness' (specular anti-aliasing)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    sys.path.insert(0, os.path.dirname(__file__))
    import numpy as np
    import common
    from blender5_roundtrip import compare, make_constant, object_pixels, our_render
    if not (THREE / "build" / "three.module.js").is_file():
        raise SystemExit(f"{THREE}: missing (scripts/setup_web.sh)")
    common.setup()
    from mi_svbrdf.io.export import ExportConfig, export_glb
    from mi_svbrdf.io.result import load_result
    work = Path(a.out)
    work.mkdir(parents=True, exist_ok=True)
    site = work / "site"
    site.mkdir(exist_ok=True)
    (site / "index.html").write_text(PAGE)
    if not (site / "three").exists():
        (site / "three").symlink_to(THREE)
    cases = common.roundtrip_cases(a.demo, a.dielectric, work, make_constant)
    # (profile, --layering): rgb is the default; on the core profile max = rgb (F0 0.04 is grey)
    variants = [("specular", "none"), ("specular", "rgb"), ("specular", "max"), ("specular ext. off", "rgb"),
                ("core", "none"), ("core", "rgb")]
    report = {"date": common.today(), "machine": common.machine(), "spp": a.spp,
              "no_geometry_roughness": a.no_geometry_roughness, "results": {}}
    rows = []
    for kind, result in cases:
        r = load_result(result)
        cam = r["summary"]["camera"]
        m = r["mask"]
        short = kind.split()[0]
        ours = our_render(result, cam["origin"], work / f"ours_{short}.exr", a.spp)
        entry = {"result": str(result), "k_d_mean": r["diffuse"][m].mean(0).round(4).tolist(),
                 "k_s_mean": r["specular"][m].mean(0).round(4).tolist(), "profiles": {}}
        imgs = [("mi-svbrdf render", ours)]
        for prof, lay in variants:
            tag = f"{prof}, {lay}"
            fname = f"{short}_{prof.replace(' ', '_').replace('.', '')}_{lay}.glb"
            glb = site / fname
            cfg = ExportConfig(profile="core" if prof == "core" else "specular", light=True, layering=lay)
            export_glb(result, glb, cfg, overwrite=True)
            if prof == "specular ext. off":
                strip_specular(glb, glb)
            got = render_in_chromium(site, {"glb": fname, "width": cam["width"], "height": cam["height"],
                                            "no_geometry_roughness": a.no_geometry_roughness})
            W, H = cam["width"], cam["height"]
            px = np.frombuffer(got["pixels"], np.float32).reshape(H, W, 4)[::-1]
            rgb, al = px[..., :3], px[..., 3]
            np.save(work / f"three_{fname[:-4]}.npy", px)
            sel = object_pixels(m, al)
            info = json.loads(got["info"])
            rec = compare(ours, rgb, sel)
            rec.update({"three": info["three"], "lights": info["lights"], "materials": info["materials"],
                        "seconds": got["seconds"]})
            png = base64.b64decode(got["canvas"].decode().split(",", 1)[1])
            (work / f"canvas_{fname[:-4]}.png").write_bytes(png)
            entry["profiles"][tag] = rec
            if lay == "rgb":
                imgs.append((f"three.js: {prof}", rgb))
        rows.append((kind, imgs))
        report["results"][kind] = entry
    return common.finish_roundtrip(
        work, report, rows, f"exported .glb (with --light) in three.js r{info['three']} (headless Chromium, "
        "software WebGL) beside mi-svbrdf render, light at the camera", a.shot, a.json,
        lambda kind, tag, rec: f"{kind:14s} {tag:24s} rel L1 {rec['rel_l1']:.3f} ratio "
        + "/".join(f"{x:.3f}" for x in rec["ratio_rgb"]) + f"  ({rec['materials']})")


if __name__ == "__main__":
    main()
