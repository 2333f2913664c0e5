"""The ``mi-svbrdf`` command line: the top layer. Nothing in the library imports it.

- :mod:`.main`: the parser, the small commands and :func:`main` (the console script);
- :mod:`.fit`: ``fit``, ``render``, ``demo`` and ``evaluate``;
- :mod:`.train_init`: ``train-init``.
"""
from .main import build_parser, entry, main, set_variant

__all__ = ["build_parser", "entry", "main", "set_variant"]
