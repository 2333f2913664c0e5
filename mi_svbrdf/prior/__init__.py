"""The learned SVBRDF latent space: a convolutional auto-encoder s = D(z) (torch).

``load_prior()`` gives the shipped model; ``model.encode`` / ``model.decode`` move between maps
``(B, 10, H, W)`` and latents ``(B, C, H/8, W/8)``. See ``MODEL_CARD.md``.
"""
from mi_svbrdf.prior.autoencoder import (DEFAULT_WEIGHTS, MAP_CHANNELS, AEConfig, SVBRDFAutoencoder,
                                         load_prior, maps_to_tensor, material_to_tensor, save_prior,
                                         tensor_to_maps)

__all__ = ["DEFAULT_WEIGHTS", "MAP_CHANNELS", "AEConfig", "SVBRDFAutoencoder", "load_prior",
           "maps_to_tensor", "material_to_tensor", "save_prior", "tensor_to_maps"]
