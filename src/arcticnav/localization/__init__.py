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

__all__ = [
    "ParticleFilter",
    "PoseEstimate",
    "SlamResult",
    "effective_sample_size",
    "fit_initial_state",
    "localize",
    "systematic_resample",
]
