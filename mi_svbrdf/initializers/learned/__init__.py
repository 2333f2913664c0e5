"""The learned single-image initializer (the role of Li et al. 2018 in the paper).

- :mod:`.model`: the U-Net :class:`~.model.InitNet`, its input preparation and weight I/O;
- :mod:`.data`: training samples (synthetic collocated renders with ground truth) and their cache;
- :mod:`.train`: time-budgeted training (``mi-svbrdf train-init``);
- :mod:`.initializer`: the ``learned`` entry of :data:`mi_svbrdf.initializers.builtin.INITIALIZERS`;
- :mod:`.evaluate`: Init-row figures on the benchmark objects and the real-photo contact sheet.

Nothing here imports torch at package import; see ``MODEL_CARD.md`` for the shipped weights.
"""
