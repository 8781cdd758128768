"""profusion_live: robust dense RGB-D reconstruction (PROFusion: pose regression + randomized optimization + TSDF)."""
from profusion_live.errors import ProfusionError
from profusion_live.frame import Intrinsics, RGBDFrame

__version__ = "0.1.0"
__all__ = ["Intrinsics", "RGBDFrame", "ProfusionError", "__version__"]
