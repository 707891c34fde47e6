"""arcticnav.mapping: Gaussian-process terrain maps (thesis chapter 5).

``TerrainGP``, ``SquaredExponential``, ``ElevationObs`` and ``SlopeObs`` are the promised interface
(DESIGN.md); ``AttitudeBias`` models the rover's along-path attitude error in the slopes; the
submodules hold the hyperparameter fit, the observation conversions, the Delaunay baseline and the tiled
solver.
"""

from arcticnav.mapping.gp import (
    AttitudeBias,
    ElevationObs,
    GridPrediction,
    SlopeObs,
    SquaredExponential,
    SumKernel,
    TerrainGP,
    grid_axes,
)

__all__ = ["AttitudeBias", "ElevationObs", "GridPrediction", "SlopeObs", "SquaredExponential", "SumKernel",
           "TerrainGP", "grid_axes"]
