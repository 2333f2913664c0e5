"""Stage 1 of the fit: initial geometry and SVBRDF from the collocated image.

- :mod:`.builtin`: the ``image`` and ``geometry`` initializers, their inputs, results and the
  :data:`INITIALIZERS` registry;
- :mod:`.learned`: the learned single-image initializer (network, data, training, evaluation),
  registered as ``learned``.
"""
from .builtin import INITIALIZERS, InitInputs, InitResult, initialize, register_initializer
from .learned import initializer as _learned  # noqa: F401  (registers "learned")

__all__ = ["INITIALIZERS", "InitInputs", "InitResult", "initialize", "register_initializer"]
