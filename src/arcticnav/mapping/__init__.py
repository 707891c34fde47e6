"""arcticnav.mapping: Gaussian-process terrain maps (thesis chapter 5).

``TerrainGP``, ``SquaredExponential``, ``ElevationObs`` and ``SlopeObs`` are the promised interface
(DESIGN.md); the submodules hold the hyperparameter fit, the observation conversions, the Delaunay
baseline and the tiled solver.
"""

from arcticnav.mapping.gp import (
    ElevationObs,
    GridPrediction,
    SlopeObs,
    SquaredExponential,
    SumKernel,
    TerrainGP,
    grid_axes,
)

__all__ = ["ElevationObs", "GridPrediction", "SlopeObs", "SquaredExponential", "SumKernel", "TerrainGP", "grid_axes"]
