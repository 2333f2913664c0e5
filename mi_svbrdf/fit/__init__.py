"""The fit stages: initialisation (:mod:`mi_svbrdf.initializers`), light search (:mod:`.lights`), latent-space
inverse rendering (:mod:`.latent`), per-pixel refinement and the classic baseline
(:mod:`.refine`), and the pipeline that chains them (:mod:`.pipeline`)."""
from ..initializers import INITIALIZERS, InitInputs, InitResult, initialize, register_initializer
from .latent import LatentConfig, latent_stage
from .lights import LightSearchConfig, LightSearchResult, search_lights
from .optim import Adam
from .pipeline import FitConfig, FitResult, fit_scan, prepare_inputs
from .refine import ClassicConfig, RefineConfig, classic, refine

__all__ = ["INITIALIZERS", "InitInputs", "InitResult", "initialize", "register_initializer",
           "LatentConfig", "latent_stage", "LightSearchConfig", "LightSearchResult",
           "search_lights", "Adam", "FitConfig", "FitResult", "fit_scan", "prepare_inputs",
           "ClassicConfig", "RefineConfig", "classic", "refine"]
