"""Rotations (Hamilton quaternions, w x y z), frame conventions, ENU <-> geodetic conversion, and two
plain helpers on metric grids and points (:func:`in_box`, :func:`hillshade`).

The world frame of a traverse is a local transverse Mercator projection centred on its geodetic origin
(DESIGN.md): its x, y are east and north in metres and agree with a tangent-plane ENU frame to a few
millimetres over a few kilometres; z is altitude above the origin's altitude.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS, Transformer

from arcticnav.types import GeodeticOrigin

FloatArray = NDArray[np.float64]

#: Rotation from the camera optical frame (x right, y down, z forward) to the body frame (x forward,
#: y left, z up) for a camera looking straight ahead: columns are the optical axes in body coordinates.
R_BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def wrap_angle(angle_rad: ArrayLike) -> FloatArray:
    """Angles [rad] wrapped to [-pi, pi)."""
    return (np.asarray(angle_rad, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def quat_normalize(q: ArrayLike) -> FloatArray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_multiply(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton product a * b (broadcasts over leading axes)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_to_matrix(q: ArrayLike) -> FloatArray:
    """Rotation matrix R (child -> parent) of a unit quaternion (w, x, y, z); shape (..., 3, 3)."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def matrix_to_quat(r: ArrayLike) -> FloatArray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a 3x3 rotation matrix (Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = quat_normalize(q)
    return q if q[0] >= 0 else -q


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """Quaternion of intrinsic z-y'-x'' (yaw, then pitch, then roll) rotations, ROS's RPY convention."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_to_euler(q: ArrayLike) -> FloatArray:
    """(roll, pitch, yaw) in radians of a quaternion, inverse of :func:`quat_from_euler`."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def local_crs(origin: GeodeticOrigin) -> CRS:
    """Local transverse Mercator CRS (WGS84, scale 1) centred on ``origin``: the world x, y."""
    return CRS.from_proj4(
        f"+proj=tmerc +lat_0={origin.lat_deg:.10f} +lon_0={origin.lon_deg:.10f} +k=1 "
        "+x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
    )


@lru_cache(maxsize=16)
def _transformers(origin: GeodeticOrigin) -> tuple[Transformer, Transformer]:
    crs = local_crs(origin)
    forward = Transformer.from_crs(CRS.from_epsg(4326), crs, always_xy=True)
    inverse = Transformer.from_crs(crs, CRS.from_epsg(4326), always_xy=True)
    return forward, inverse


def geodetic_to_enu(
    lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike, origin: GeodeticOrigin
) -> FloatArray:
    """WGS84 latitude, longitude (degrees) and altitude (m) to world ENU (..., 3) in metres."""
    forward, _ = _transformers(origin)
    x, y = forward.transform(np.asarray(lon_deg, dtype=float), np.asarray(lat_deg, dtype=float))
    z = np.asarray(alt_m, dtype=float) - origin.alt_m
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def enu_to_geodetic(enu_m: ArrayLike, origin: GeodeticOrigin) -> FloatArray:
    """World ENU (..., 3) in metres to (..., 3) of (lat_deg, lon_deg, alt_m)."""
    enu = np.asarray(enu_m, dtype=np.float64)
    _, inverse = _transformers(origin)
    lon, lat = inverse.transform(enu[..., 0], enu[..., 1])
    return np.stack([lat, lon, enu[..., 2] + origin.alt_m], axis=-1)


def path_distance(points: ArrayLike) -> FloatArray:
    """(N,) distance travelled along the polyline ``points`` (N, D) from its first point, in its units
    (``[0.0]`` for an empty polyline, so that ``[-1]`` is always its length)."""
    p = np.asarray(points, dtype=np.float64)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def in_box(xy: ArrayLike, box: tuple[float, float, float, float]) -> NDArray[np.bool_]:
    """(N,) True where the points ``xy`` (N, 2) lie in ``box = (xmin, xmax, ymin, ymax)`` (edges included)."""
    p = np.asarray(xy, dtype=np.float64)
    return (p[:, 0] >= box[0]) & (p[:, 0] <= box[1]) & (p[:, 1] >= box[2]) & (p[:, 1] <= box[3])


def hillshade(z: ArrayLike, cell_m: float, *, azimuth_deg: float = 315.0, altitude_deg: float = 40.0) -> FloatArray:
    """Lambertian hillshade in [0, 1] of a height grid whose rows run south to north (row 0 south; flip a
    north-up raster before and after), lit from ``azimuth_deg`` (clockwise from north) at ``altitude_deg``."""
    dzdy, dzdx = np.gradient(np.asarray(z, dtype=np.float64), cell_m)
    az, alt = np.radians(azimuth_deg), np.radians(altitude_deg)
    light = np.array([np.sin(az) * np.cos(alt), np.cos(az) * np.cos(alt), np.sin(alt)])
    normal = np.stack([-dzdx, -dzdy, np.ones_like(dzdx)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    return np.clip(normal @ light, 0.0, 1.0)
