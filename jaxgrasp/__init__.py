"""jaxgrasp: grasp robustness (PCR, PGR) of underactuated compliant hands in JAX."""

from jaxgrasp._cache import enable_compilation_cache
from jaxgrasp._distributed import process_shard
from jaxgrasp._grasp import Grasp, contact_frames, grasp_matrix, make_grasp
from jaxgrasp._prepare import stack
from jaxgrasp._result import QualityResult, SmoothResult, Status
from jaxgrasp._smooth import all_configurations
from jaxgrasp._squeeze import Squeeze, squeeze
from jaxgrasp.quality import (
    EXACT_NC_LIMIT,
    SMOOTH_NC_LIMIT,
    configuration_quality,
    internal_force_basis,
    pcr,
    pgr,
    pgr_smooth,
)
from jaxgrasp._params import QualityParams
from jaxgrasp._setup import setup
from jaxgrasp._validate import validate
from jaxgrasp import design, hands, measures, objects, quality

__version__ = "0.1.0"

__all__ = [
    "EXACT_NC_LIMIT",
    "Grasp",
    "QualityParams",
    "QualityResult",
    "SMOOTH_NC_LIMIT",
    "SmoothResult",
    "Squeeze",
    "Status",
    "all_configurations",
    "configuration_quality",
    "contact_frames",
    "design",
    "enable_compilation_cache",
    "grasp_matrix",
    "hands",
    "internal_force_basis",
    "make_grasp",
    "measures",
    "objects",
    "pcr",
    "pgr",
    "pgr_smooth",
    "quality",
    "process_shard",
    "setup",
    "squeeze",
    "stack",
    "validate",
]
