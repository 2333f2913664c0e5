"""``python -m mi_svbrdf.cli``: the ``mi-svbrdf`` console script."""
from .main import entry

entry()
