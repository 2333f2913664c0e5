"""The fit stages: initialisation (:mod:`.init`), light search, latent-space inverse rendering,
per-pixel refinement, the classic baseline and the pipeline that chains them."""
