"""Delaunay linear-interpolation baseline (thesis 5.3): defined inside the convex hull only.

The thesis's "trimesh": the Delaunay triangulation of the observation positions, each query inside a
triangle estimated on the plane through its three vertices; NaN outside the convex hull. It takes no
noise variances and no slopes (there is no obvious way to use them).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import ConvexHull, Delaunay, QhullError

from arcticnav.mapping.gp import ElevationObs, grid_axes

FloatArray = NDArray[np.float64]

__all__ = ["TriMesh"]


@dataclass(frozen=True)
class TriMesh:
    """Piecewise-linear interpolant on the Delaunay triangulation of elevation observations.

    Build with :meth:`from_observations`. ``predict`` returns NaN outside the convex hull.
    """

    xy: FloatArray
    z: FloatArray
    triangulation: Delaunay = field(repr=False)

    @classmethod
    def from_observations(cls, elevations: ElevationObs) -> TriMesh:
        """Triangulate the positions of ``elevations`` (needs 3 or more non-collinear points)."""
        if len(elevations) < 3:
            raise ValueError(f"trimesh needs at least 3 elevation observations, got {len(elevations)}")
        try:
            tri = Delaunay(elevations.xy)
        except QhullError as exc:
            raise ValueError(f"cannot triangulate the observations (collinear points?): {str(exc).splitlines()[0]}") from exc
        return cls(elevations.xy.copy(), elevations.z.copy(), tri)

    def predict(self, xy: ArrayLike) -> FloatArray:
        """Linear interpolation at points (Q, 2) [m]; (Q,) elevations [m], NaN outside the hull."""
        q = np.asarray(xy, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 2:
            raise ValueError(f"xy must have shape (Q, 2) [m], got {q.shape}")
        simplex = self.triangulation.find_simplex(q)
        out = np.full(q.shape[0], np.nan)
        ok = simplex >= 0
        t = self.triangulation.transform[simplex[ok]]  # (K, 3, 2): affine map to barycentric coordinates
        b = np.einsum("kij,kj->ki", t[:, :2, :], q[ok] - t[:, 2, :])
        bary = np.column_stack([b, 1.0 - b.sum(1)])
        verts = self.triangulation.simplices[simplex[ok]]
        out[ok] = np.sum(bary * self.z[verts], axis=1)
        return out

    def predict_grid(self, bounds: tuple[float, float, float, float], resolution: float) -> FloatArray:
        """Interpolation on the north-up cell-centre grid of :func:`arcticnav.mapping.gp.grid_axes`."""
        x, y = grid_axes(bounds, resolution)
        xx, yy = np.meshgrid(x, y)
        return self.predict(np.column_stack([xx.ravel(), yy.ravel()])).reshape(y.size, x.size)

    def contains(self, xy: ArrayLike) -> NDArray[np.bool_]:
        """Whether points lie inside the convex hull."""
        return self.triangulation.find_simplex(np.asarray(xy, dtype=np.float64)) >= 0

    def hull(self) -> FloatArray:
        """Convex-hull vertices (K, 2) in counter-clockwise order [m]."""
        h = ConvexHull(self.xy)
        return self.xy[h.vertices].copy()
