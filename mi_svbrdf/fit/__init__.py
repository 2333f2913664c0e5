"""The fit stages: initialisation (:mod:`.init`), light search (:mod:`.lights`), latent-space
inverse rendering (:mod:`.latent`), per-pixel refinement and the classic baseline
(:mod:`.refine`), and the pipeline that chains them (:mod:`.pipeline`)."""
from ..initializers.builtin import INITIALIZERS, InitInputs, InitResult, initialize, register_initializer
from .latent import LatentConfig, latent_stage
from .lights import LightSearchConfig, LightSearchResult, search_lights
from .optim import Adam
from .pipeline import FitConfig, FitResult, fit_scan, prepare_inputs
from .refine import ClassicConfig, RefineConfig, classic, refine

__all__ = ["INITIALIZERS", "InitInputs", "InitResult", "initialize", "register_initializer",
           "LatentConfig", "latent_stage", "LightSearchConfig", "LightSearchResult",
           "search_lights", "Adam", "FitConfig", "FitResult", "fit_scan", "prepare_inputs",
           "ClassicConfig", "RefineConfig", "classic", "refine"]


def _register_learned() -> None:
    """Register the ``learned`` initializer (mi_svbrdf.initializers.learned; torch is imported only when it runs)."""
    from ..initializers.learned import initializer  # noqa: F401  (registers itself)


_register_learned()
