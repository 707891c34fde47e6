"""arcticnav.localization: GPS-fused FastSLAM with inverse-depth landmarks (thesis chapter 4.3)."""

from arcticnav.localization.particle_filter import (
    ParticleFilter,
    PoseEstimate,
    SlamResult,
    effective_sample_size,
    fit_initial_state,
    localize,
    systematic_resample,
)
from arcticnav.localization.smoother import GpsFusion, fuse_gps

__all__ = [
    "GpsFusion",
    "ParticleFilter",
    "PoseEstimate",
    "SlamResult",
    "effective_sample_size",
    "fit_initial_state",
    "fuse_gps",
    "localize",
    "systematic_resample",
]
