"""The notebooks (notebooks/*.ipynb) run green under their guard (nbclient, the test's own Python as
the kernel), are stored without outputs, and stop with a clear message where mi_svbrdf is missing.

Each notebook's run time is printed and kept in pytest's cache under ``mi_svbrdf/notebook_seconds``
(``pytest --cache-show 'mi_svbrdf/*'``)."""
import subprocess
import sys
import time
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
#: Largest run time of one notebook under the guard (cell timeout of nbclient, seconds).
CELL_TIMEOUT = 300
_times = {}


def test01_the_four_notebooks_exist():
    assert [p.stem for p in NOTEBOOKS] == ["01_quickstart", "02_capture_your_object",
                                           "03_reproduce_table1", "04_plugin_in_your_scene"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test02_stored_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code
    for c in code:
        assert c.outputs == [] and c.execution_count is None, f"{path.name}: outputs not stripped"
    # the first code cell checks the install, a later one is the guard
    assert "import mi_svbrdf" in code[0].source and "ModuleNotFoundError" in code[0].source
    assert any("PYTEST_CURRENT_TEST" in c.source and "MI_SVBRDF_SMOKE" in c.source for c in code[:3])


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test03_first_cell_fails_clearly_without_the_package(path):
    nb = nbformat.read(path, as_version=4)
    first = next(c for c in nb.cells if c.cell_type == "code").source
    # -I -S: no site-packages, so the editable install of mi_svbrdf is invisible
    r = subprocess.run([sys.executable, "-I", "-S", "-c", first], capture_output=True, text=True,
                       cwd=ROOT / "notebooks", timeout=60)
    assert r.returncode != 0
    assert "mi_svbrdf is not installed" in r.stderr and "make setup" in r.stderr, r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test04_runs_under_the_guard(path, tmp_path, monkeypatch, request):
    from nbclient import NotebookClient
    monkeypatch.setenv("MI_SVBRDF_SMOKE", "1")
    monkeypatch.setenv("MI_SVBRDF_NB_OUT", str(tmp_path))
    monkeypatch.setenv("OMP_WAIT_POLICY", "PASSIVE")
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=CELL_TIMEOUT, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    t = time.time()
    client.execute()
    seconds = time.time() - t
    _times[path.stem] = round(seconds, 1)
    cache = getattr(request.config, "cache", None)      # None under -p no:cacheprovider
    if cache is not None:
        saved = cache.get("mi_svbrdf/notebook_seconds", {})
        saved[path.stem] = round(seconds, 1)
        cache.set("mi_svbrdf/notebook_seconds", saved)
    print(f"\n{path.name}: {seconds:.1f} s")
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "error"]
    assert not errors
    # it wrote its files where the test told it to, and showed at least one figure
    assert (tmp_path / path.stem).is_dir()
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if "data" in o and "image/png" in o.data]
    assert images, f"{path.name} displayed no figure"
