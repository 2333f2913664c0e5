"""Old import paths of modules that moved in the 0.2 reorganisation, kept for one release.

``import mi_svbrdf.fit.init`` (and every other path in :data:`MOVED`) still works: it warns with
a :class:`DeprecationWarning` and returns the module at its new path (the same module object, so
registries and isinstance checks are shared). No file lives at the old path.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

#: old dotted path → new dotted path.
MOVED = {
    "mi_svbrdf.cli_export": "mi_svbrdf.cli.export",
    "mi_svbrdf.cli_fit": "mi_svbrdf.cli.fit",
    "mi_svbrdf.cluster.cli": "mi_svbrdf.cli.cluster",
    "mi_svbrdf.evaluate": "mi_svbrdf.evaluation.table1",
    "mi_svbrdf.metrics": "mi_svbrdf.evaluation.metrics",
    "mi_svbrdf.fit.init": "mi_svbrdf.initializers.builtin",
    "mi_svbrdf.init": "mi_svbrdf.initializers.learned",
    "mi_svbrdf.init.cli": "mi_svbrdf.cli.train_init",
    "mi_svbrdf.init.data": "mi_svbrdf.initializers.learned.data",
    "mi_svbrdf.init.evaluate": "mi_svbrdf.initializers.learned.evaluate",
    "mi_svbrdf.init.initializer": "mi_svbrdf.initializers.learned.initializer",
    "mi_svbrdf.init.model": "mi_svbrdf.initializers.learned.model",
    "mi_svbrdf.init.train": "mi_svbrdf.initializers.learned.train",
}


class MovedModuleFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Resolves the old paths in :data:`MOVED` to the modules at their new paths."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self, is_package=True)

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        new = MOVED[module.__name__]
        warnings.warn(f"{module.__name__} moved to {new}; the old path goes away in the next release",
                      DeprecationWarning, stacklevel=2)
        # importlib returns what sys.modules holds under the old name after exec_module.
        sys.modules[module.__name__] = importlib.import_module(new)


def install() -> None:
    """Put the finder first on ``sys.meta_path`` (idempotent)."""
    if not any(isinstance(f, MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, MovedModuleFinder())
