"""The package's import graph: no cycles, no private names taken from another module, imports
that point down the layers of :data:`LAYERS` only, and no import of the CLI from the library, the
benchmarks or the notebooks.

The graph is read from the source with ``ast`` (nothing is imported), and it counts every import
statement, also the lazy ones inside functions: a lazy import still ties the two modules
together. ``from X import a`` is an edge to the module ``X.a`` when that is a module of the
package, else to ``X``. Importing ``a.b.c`` runs the ``__init__`` of ``a.b`` first, so it is also
an edge to every parent package of ``a.b.c`` that is not a parent of the importing module itself
(whose ``__init__`` is already running): that is how ``fit/__init__`` → ``init.initializer`` →
``fit.init`` was a cycle.

Set ``MI_SVBRDF_IMPORT_ROOT`` to check another copy of the package (how the report shows that
the test fails on a deliberate cycle).
"""
from __future__ import annotations

import ast
import os
from pathlib import Path

import pytest

ROOT = Path(os.environ.get("MI_SVBRDF_IMPORT_ROOT", Path(__file__).resolve().parents[1] / "mi_svbrdf"))
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"

#: The package's layers, lowest first, as module names relative to the package (the longest
#: matching prefix places a module; ``""`` is the package's ``__init__``; ``"=name"`` is the
#: module ``name`` alone, not what lies below it: a package whose ``__init__`` imports nothing).
#: A module may import its own layer and the layers below it, never one above.
LAYERS = [
    ("leaf utilities", ["version", "provenance", "imaging", "interrupts", "threads", "training", "segment",
                        "io", "io.atomic", "io.exr", "io.fingerprint", "io.guard", "io.tangents",
                        "io.video", "=evaluation", "evaluation.metrics", "cluster", "cluster.executor"]),
    ("model", ["model"]),
    ("render", ["render", "emitters", "bsdfs", ""]),
    ("scan input and output", ["io.scan", "io.capture", "io.result", "io.export", "keyframes"]),
    ("scale-out infrastructure", ["cluster.folders", "cluster.worker"]),
    ("synthetic data", ["synth"]),
    ("estimation", ["fit", "prior", "initializers", "evaluation.errors"]),
    ("evaluation and batch fits", ["evaluation", "cluster.batch"]),
    ("command line", ["cli"]),
]

def module_files(root: Path) -> dict:
    """``{dotted module name: path}`` of every ``.py`` file under the package folder ``root``."""
    out = {}
    for p in sorted(root.rglob("*.py")):
        parts = list(p.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    base = base[:len(base) - (node.level - 1)] if node.level > 1 else base
    return ".".join(base + ([node.module] if node.module else []))


def import_graph(root: Path):
    """(edges ``{module: {module: line}}``, private imports ``[(module, line, text)]``)."""
    files = module_files(root)
    pkg = root.name
    edges, private = {m: {} for m in files}, []

    def add(mod, target, line):
        edges[mod].setdefault(target, line)
        parts = target.split(".")
        for i in range(1, len(parts)):
            parent = ".".join(parts[:i])
            if parent in files and not (mod == parent or mod.startswith(parent + ".")):
                edges[mod].setdefault(parent, line)

    for mod, path in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        is_pkg = path.name == "__init__.py"
        bound = {}                       # local name → package module it is bound to
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name == pkg or a.name.startswith(pkg + "."):
                        target = a.name
                        while target not in files and "." in target:
                            target = target.rsplit(".", 1)[0]
                        add(mod, target, node.lineno)
                        if a.asname:
                            bound[a.asname] = target
            elif isinstance(node, ast.ImportFrom):
                src = _resolve(mod, is_pkg, node)
                if not (src == pkg or src.startswith(pkg + ".")):
                    continue
                for a in node.names:
                    sub = f"{src}.{a.name}"
                    if sub in files:
                        add(mod, sub, node.lineno)
                        bound[a.asname or a.name] = sub
                        continue
                    add(mod, src, node.lineno)
                    if _is_private(a.name) and src != mod:
                        private.append((mod, node.lineno, f"from {src} import {a.name}"))
        for node in ast.walk(tree):      # module._name on a module bound by an import
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in bound and _is_private(node.attr)
                    and bound[node.value.id] != mod):
                private.append((mod, node.lineno, f"{node.value.id}.{node.attr} ({bound[node.value.id]})"))
        edges[mod].pop(mod, None)
    return edges, private


def find_cycles(edges: dict) -> list:
    """Every strongly connected component of more than one module, as a cycle path."""
    index, low, stack, on, sccs, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                sccs.append(comp)

    for v in sorted(edges):
        if v not in index:
            visit(v)
    cycles = []
    for comp in sccs:                    # one concrete cycle through the component, for the message
        comp = set(comp)
        start = min(comp)
        path, seen, v = [start], {start}, start
        while True:
            nxt = sorted(w for w in edges[v] if w in comp)
            w = next((w for w in nxt if w == start), None) or next((w for w in nxt if w not in seen), nxt[0])
            path.append(w)
            if w == start or w in seen:
                break
            seen.add(w)
            v = w
        cycles.append(" -> ".join(f"{a} (line {edges[a].get(b, '?')})" if b else a
                                  for a, b in zip(path, path[1:] + [None]))
                      + f"   [tangled: {', '.join(sorted(comp))}]")
    return cycles


def test01_package_found():
    """The walk sees the package (a wrong root would make the other tests pass vacuously)."""
    files = module_files(ROOT)
    assert len(files) >= 40, f"{ROOT}: only {len(files)} modules found"
    edges, _ = import_graph(ROOT)
    assert sum(len(v) for v in edges.values()) >= 100


def test02_no_import_cycles():
    cycles = find_cycles(import_graph(ROOT)[0])
    assert not cycles, "import cycles:\n  " + "\n  ".join(cycles)


def test03_no_private_names_across_modules():
    _, private = import_graph(ROOT)
    assert not private, "private names taken from another module:\n  " + "\n  ".join(
        f"{m}:{line}: {text}" for m, line, text in private)


def test04_nothing_imports_the_cli():
    """The CLI is the top layer: no library module imports it."""
    edges, _ = import_graph(ROOT)
    cli = ROOT.name + ".cli"
    up = [f"{m} -> {t} (line {line})" for m, ts in edges.items() if not (m == cli or m.startswith(cli + "."))
          for t, line in ts.items() if t == cli or t.startswith(cli + ".")]
    assert not up, "library modules importing the CLI:\n  " + "\n  ".join(up)


def layer_of(module: str, pkg: str, layers=LAYERS):
    """``(index, name)`` of the layer of ``module`` (dotted, with the package name), or None."""
    rel = module[len(pkg) + 1:] if module.startswith(pkg + ".") else ("" if module == pkg else None)
    if rel is None:
        return None
    best = None
    for i, (name, prefixes) in enumerate(layers):
        for p in prefixes:
            if p.startswith("="):
                hit, p = rel == p[1:], p[1:]
            else:
                hit = rel == p or (p and rel.startswith(p + ".")) or (not p and not rel)
            if hit:
                if best is None or len(p) > best[2]:
                    best = (i, name, len(p))
    return None if best is None else best[:2]


def upward_imports(root: Path, layers=LAYERS) -> tuple:
    """(modules without a layer, ``["a -> b (line n): layer -> higher layer"]``)."""
    edges, _ = import_graph(root)
    pkg = root.name
    unplaced = sorted(m for m in edges if layer_of(m, pkg, layers) is None)
    up = []
    for m, ts in sorted(edges.items()):
        lm = layer_of(m, pkg, layers)
        for t, line in sorted(ts.items()):
            lt = layer_of(t, pkg, layers)
            if lm is not None and lt is not None and lt[0] > lm[0]:
                up.append(f"{m} -> {t} (line {line}): {lm[1]} -> {lt[1]}")
    return unplaced, up


def test05_checker_sees_lazy_cycles_and_private_names(tmp_path):
    """The checker itself: a cycle through a lazy import and a private import are both found."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from ..c import g\n")
    (pkg / "c.py").write_text("import pkg.a\nfrom .a import _hidden\n")
    edges, private = import_graph(pkg)
    cycles = find_cycles(edges)
    assert len(cycles) == 1 and all(m in cycles[0] for m in ("pkg.a", "pkg.sub.b", "pkg.c"))
    assert [p[2] for p in private] == ["from pkg.a import _hidden"]
    (pkg / "c.py").write_text("def g():\n    pass\n")
    assert find_cycles(import_graph(pkg)[0]) == []
    (pkg / "sub" / "__init__.py").write_text("from . import b\n")     # sub/__init__ -> b -> c
    (pkg / "c.py").write_text("from .sub.b import f\n")           # c -> sub.b, so c -> sub too
    (pkg / "sub" / "b.py").write_text("def f():\n    from .. import c\n")
    cycles = find_cycles(import_graph(pkg)[0])
    assert len(cycles) == 1 and "pkg.sub " in cycles[0] + " " and "pkg.c" in cycles[0]


def test06_imports_point_down_the_layers():
    unplaced, up = upward_imports(ROOT)
    assert not unplaced, "modules in no layer of LAYERS (place them):\n  " + "\n  ".join(unplaced)
    assert not up, "imports that point up the layers:\n  " + "\n  ".join(up)


def _code_of(path: Path) -> str:
    """The Python source of a ``.py`` file, or the code cells of a notebook (IPython's ``%`` and
    ``!`` lines left out)."""
    if path.suffix != ".ipynb":
        return path.read_text(encoding="utf-8")
    import json
    cells = json.loads(path.read_text(encoding="utf-8")).get("cells", [])
    return "\n".join("".join(c.get("source", "")) for c in cells if c.get("cell_type") == "code")


def cli_imports(folder: Path, pkg: str = "mi_svbrdf") -> list:
    """``["file:line: module"]`` for every import of ``pkg.cli`` (or below) in the ``.py`` files
    and notebooks of ``folder``, lazy imports included."""
    cli, found = pkg + ".cli", []
    for path in sorted([*folder.rglob("*.py"), *folder.rglob("*.ipynb")]):
        if ".ipynb_checkpoints" in path.parts:
            continue
        code = "\n".join("" if x.lstrip().startswith(("%", "!")) else x for x in _code_of(path).splitlines())
        for node in ast.walk(ast.parse(code, filename=str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            hit = next((n for n in names if n == cli or n.startswith(cli + ".")), None)
            if hit is not None:
                found.append(f"{path.relative_to(folder)}:{node.lineno}: {hit}")
    return found


@pytest.mark.parametrize("folder", [BENCHMARKS, NOTEBOOKS], ids=["benchmarks", "notebooks"])
def test07_benchmarks_and_notebooks_do_not_import_the_cli(folder):
    """The benchmarks and the notebooks are library callers: what they need lives in the library."""
    assert folder.is_dir()
    found = cli_imports(folder)
    assert not found, f"{folder.name} importing the CLI:\n  " + "\n  ".join(found)


def test08_layer_checker_sees_an_upward_import(tmp_path):
    """The checker itself: a lazy upward import, a CLI import (in the package, a benchmark and a
    notebook) and an unplaced module are found."""
    pkg = tmp_path / "pkg"
    for d in ("low", "high", "cli"):
        (pkg / d).mkdir(parents=True)
        (pkg / d / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "high" / "a.py").write_text("from ..low import b\n")
    (pkg / "low" / "b.py").write_text("def f():\n    from ..high import a\n")
    layers = [("low", ["", "low"]), ("high", ["high"]), ("cli", ["cli"])]
    unplaced, up = upward_imports(pkg, layers)
    assert unplaced == [] and [u.split(" (")[0] for u in up] == ["pkg.low.b -> pkg.high",
                                                                 "pkg.low.b -> pkg.high.a"]
    (pkg / "low" / "b.py").write_text("import pkg.cli\n")
    assert [u.split(" (")[0] for u in upward_imports(pkg, layers)[1]] == ["pkg.low.b -> pkg.cli"]
    (pkg / "low" / "b.py").write_text("")
    (pkg / "other.py").write_text("")
    assert upward_imports(pkg, layers) == (["pkg.other"], [])
    bench = tmp_path / "bench"                       # a benchmark's lazy import of the CLI
    bench.mkdir()
    (bench / "b.py").write_text("def f():\n    from mi_svbrdf.cli.fit import x\n")
    (bench / "n.ipynb").write_text('{"cells": [{"cell_type": "code", "source": ["%matplotlib inline\\n", '
                                   '"import mi_svbrdf.cli.main"]}]}')
    assert cli_imports(bench) == ["b.py:2: mi_svbrdf.cli.fit", "n.ipynb:2: mi_svbrdf.cli.main"]


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
