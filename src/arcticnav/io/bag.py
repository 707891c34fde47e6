"""Recorded traverses: ROS 2 bag (MCAP storage) writer and reader, DESIGN.md "Recorded traverses".

A traverse is a directory::

    DIR/bag/            rosbag2 directory (metadata.yaml + bag.mcap), written with rosbags
    DIR/traverse.yaml   origin, start_ns, camera intrinsics and mounting, GPS rated sigma, message counts,
                        simulator flag, plus the recorder's metadata (resolved sim config) at the top level
    DIR/terrain.tif     true DEM of simulated traverses (io/geotiff.py)

Topics and message types are those of DESIGN.md (see :data:`TOPIC_TYPES`). Every message carries the
absolute stamp ``start_ns + round(t_s * 1e9)`` [ns] in its header and as its bag log time; the truth
messages of a camera frame carry the stamp of its image. Images are RGB in our API and BGR inside
OpenCV's codecs, which is what ROS tools expect of a compressed colour image.

Reading needs no ROS install: :func:`open_traverse` returns a :class:`Traverse`, an iterable of
:class:`~arcticnav.types.Frame` with synchronized sensors; :func:`ground_truth` gives the simulator truth
to evaluation code only. A recording killed before :meth:`TraverseWriter.close` (no ``metadata.yaml``,
no MCAP summary) is made readable again by :func:`recover_traverse`.
"""

from __future__ import annotations

import math
import os
import shutil
import struct
import tempfile
from bisect import bisect_right
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import ReaderError, StoragePlugin, Writer, WriterError
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from arcticnav.geometry import geodetic_to_enu
from arcticnav.types import (
    CameraModel,
    Frame,
    FrameTruth,
    GeodeticOrigin,
    GpsFix,
    ImuSample,
    Odometry,
    Pose,
    VelocityCommand,
)

# --- format constants ---------------------------------------------------------------------------------

BAG_DIRNAME = "bag"
META_FILENAME = "traverse.yaml"
FORMAT_NAME = "arcticnav-traverse"
FORMAT_VERSION = 1
ROSBAG2_VERSION = 9  # rosbag2 metadata version written by rosbags (Jazzy and newer read it)
#: Message definitions come from ROS 2 Jazzy; the types used here are identical in Humble.
TYPESTORE = Stores.ROS2_JAZZY
PNG_COMPRESSION_LEVEL = 1  # zlib level: ~13 ms per 640x480 RGB frame here, level 3 costs 40 % more

TOPIC_IMAGE = "/camera/image/compressed"
TOPIC_CAMERA_INFO = "/camera/camera_info"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_GPS = "/gps/fix"
TOPIC_ODOM = "/odom"
TOPIC_CMD = "/cmd_vel"
TOPIC_IMU = "/imu"
TOPIC_TRUTH_POSE = "/truth/pose"
TOPIC_TRUTH_GROUND = "/truth/ground_mask"
TOPIC_TRUTH_SKY = "/truth/sky_mask"
TOPIC_TRUTH_SLOPE = "/truth/slope"
TOPIC_TRUTH_DEPTH = "/truth/depth"
TRUTH_TOPICS = (TOPIC_TRUTH_POSE, TOPIC_TRUTH_GROUND, TOPIC_TRUTH_SKY, TOPIC_TRUTH_SLOPE, TOPIC_TRUTH_DEPTH)

TOPIC_TYPES: Mapping[str, str] = MappingProxyType(
    {
        TOPIC_IMAGE: "sensor_msgs/msg/CompressedImage",
        TOPIC_CAMERA_INFO: "sensor_msgs/msg/CameraInfo",
        TOPIC_TF_STATIC: "tf2_msgs/msg/TFMessage",
        TOPIC_GPS: "sensor_msgs/msg/NavSatFix",
        TOPIC_ODOM: "nav_msgs/msg/Odometry",
        TOPIC_CMD: "geometry_msgs/msg/TwistStamped",
        TOPIC_IMU: "sensor_msgs/msg/Imu",
        TOPIC_TRUTH_POSE: "geometry_msgs/msg/PoseStamped",
        TOPIC_TRUTH_GROUND: "sensor_msgs/msg/Image",
        TOPIC_TRUTH_SKY: "sensor_msgs/msg/Image",
        TOPIC_TRUTH_SLOPE: "sensor_msgs/msg/Image",
        TOPIC_TRUTH_DEPTH: "sensor_msgs/msg/Image",
    }
)

FRAME_WORLD = "world"  # ENU
FRAME_ODOM = "odom"
FRAME_BASE = "base_link"
FRAME_CAMERA = "camera_optical"

# sensor_msgs constants (values fixed by the message definitions)
_NAVSAT_STATUS_NO_FIX = -1
_NAVSAT_SERVICE_GPS = 1
_COV_UNKNOWN = 0
_COV_DIAGONAL_KNOWN = 2
_COV_KNOWN = 3

#: Keys of traverse.yaml that this module writes; the recorder's metadata may not use them.
RESERVED_KEYS = frozenset(
    {
        "format",
        "format_version",
        "complete",
        "simulator",
        "origin",
        "start_ns",
        "camera_intrinsics",
        "camera_in_base",
        "gps_sigma_rated_m",
        "imu_noise_std_mps2",
        "image_format",
        "message_counts",
        "recovered",
    }
)


def stamp_ns(start_ns: int, t_s: float) -> int:
    """Absolute stamp [ns] of a time ``t_s`` [s] since the traverse start: ``start_ns + round(t_s*1e9)``."""
    t = float(t_s)
    if not math.isfinite(t):
        raise ValueError(f"expected a finite time in seconds, got {t_s!r}")
    return int(start_ns) + int(round(t * 1e9))


# --- writing ------------------------------------------------------------------------------------------


class TraverseWriter:
    """Write a traverse directory (bag + traverse.yaml) incrementally; use it as a context manager.

    Parameters
    ----------
    out_dir
        Traverse directory; created if missing. The bag goes to ``out_dir/bag``.
    origin
        Geodetic origin of the world ENU frame.
    camera
        Pinhole model of the camera; every image must be ``(camera.height_px, camera.width_px, 3)``.
    camera_in_base
        Camera mounting, ``base_link`` -> ``camera_optical`` (REP 103 optical frame), written once on
        ``/tf_static``.
    gps_sigma_m
        Rated 1-sigma horizontal GPS error at HDOP 1 [m]; readers recover HDOP/VDOP from the fix
        covariance with it.
    start_ns
        Absolute stamp of ``t_s = 0`` [ns since the Unix epoch].
    metadata
        Extra keys for traverse.yaml (the resolved sim config: rover geometry, sensor rates and noise).
        Must be YAML-serialisable and must not use :data:`RESERVED_KEYS`.
    jpeg_quality
        None: lossless PNG images; 1-100: JPEG at that quality.
    overwrite
        Replace an existing ``out_dir/bag``.
    imu_noise_std_mps2
        Accelerometer white-noise std per axis [m/s^2] for the ``/imu`` covariance; by default
        ``metadata["imu"]["noise_std_mps2"]`` when present, else unknown (zero covariance).
    compress
        zstd-compress the MCAP chunks (standard MCAP chunk compression, read by rosbags, ROS 2 and
        Foxglove). The truth images are ~3.3 MB raw per 640x480 frame; compression roughly halves them.

    Raises
    ------
    ValueError
        One line naming the path when ``out_dir`` is not writable or ``out_dir/bag`` exists and not
        ``overwrite``; or naming the bad argument.

    Notes
    -----
    rosbags writes 1 MiB chunks as it goes and the bag's index and metadata.yaml on :meth:`close`, which
    the context manager calls on any exception (Ctrl-C included). traverse.yaml is written at the start
    with ``complete: false`` and rewritten on close. A process killed outright leaves a bag without
    metadata.yaml; :func:`recover_traverse` rebuilds it from the chunks on disk.
    """

    def __init__(
        self,
        out_dir: str | Path,
        *,
        origin: GeodeticOrigin,
        camera: CameraModel,
        camera_in_base: Pose,
        gps_sigma_m: float,
        start_ns: int,
        metadata: dict,
        jpeg_quality: int | None = None,
        overwrite: bool = False,
        imu_noise_std_mps2: float | None = None,
        compress: bool = True,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.bag_path = self.out_dir / BAG_DIRNAME
        if jpeg_quality is not None and not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be None (PNG) or 1..100, got {jpeg_quality!r}")
        if not (math.isfinite(float(gps_sigma_m)) and gps_sigma_m >= 0):
            raise ValueError(f"gps_sigma_m must be a finite rated sigma >= 0 [m], got {gps_sigma_m!r}")
        if int(start_ns) != start_ns or start_ns < 0:
            raise ValueError(f"start_ns must be a non-negative integer [ns], got {start_ns!r}")
        clash = RESERVED_KEYS.intersection(metadata)
        if clash:
            raise ValueError(f"metadata must not use the traverse.yaml keys {sorted(clash)}")
        self.origin = origin
        self.camera = camera
        self.camera_in_base = camera_in_base
        self.gps_sigma_m = float(gps_sigma_m)
        self.start_ns = int(start_ns)
        self.metadata = _plain(metadata, "metadata")
        self.jpeg_quality = None if jpeg_quality is None else int(jpeg_quality)
        if imu_noise_std_mps2 is None:
            imu_cfg = self.metadata.get("imu")
            imu_noise_std_mps2 = imu_cfg.get("noise_std_mps2") if isinstance(imu_cfg, dict) else None
        self.imu_noise_std_mps2 = None if imu_noise_std_mps2 is None else float(imu_noise_std_mps2)
        self.counts: dict[str, int] = {}
        self._truth_written = False
        self._closed = False

        _prepare_out_dir(self.out_dir, self.bag_path, overwrite=overwrite)
        self._typestore: Typestore = get_typestore(TYPESTORE)
        self._types = self._typestore.types
        self._bag = Writer(self.bag_path, version=ROSBAG2_VERSION, storage_plugin=StoragePlugin.MCAP)
        if compress:
            self._bag.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        try:
            self._bag.open()
        except (OSError, WriterError) as exc:
            raise ValueError(f"cannot write bag {self.bag_path}: {exc}") from exc
        self._connections: dict[str, Any] = {}
        self._write_meta(complete=False)
        self._write_tf_static()

    # context manager
    def __enter__(self) -> TraverseWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # --- public writers ---------------------------------------------------------------------------

    def write_image(self, t_s: float, image_rgb: NDArray[np.uint8]) -> None:
        """Write one camera frame and its CameraInfo at ``t_s`` [s].

        Parameters
        ----------
        t_s
            Time since the traverse start [s].
        image_rgb
            (H, W, 3) uint8 RGB, H and W those of the camera model.
        """
        ns = self._stamp(t_s)
        h, w = self.camera.height_px, self.camera.width_px
        image = np.asarray(image_rgb)
        if image.shape != (h, w, 3) or image.dtype != np.uint8:
            raise ValueError(f"expected a ({h}, {w}, 3) uint8 RGB image, got {image.shape} {image.dtype}")
        bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        if self.jpeg_quality is None:
            ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION_LEVEL])
            fmt = "png"
        else:
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            fmt = "jpeg"
        if not ok:
            raise ValueError(f"OpenCV could not encode the frame at t={t_s} s as {fmt}")
        header = self._header(ns, FRAME_CAMERA)
        msg = self._types["sensor_msgs/msg/CompressedImage"](
            header=header, format=fmt, data=np.ascontiguousarray(buf.reshape(-1), dtype=np.uint8)
        )
        self._write(TOPIC_IMAGE, msg, ns)
        self._write(TOPIC_CAMERA_INFO, self._camera_info(header), ns)

    def write_gps(self, fix: GpsFix) -> None:
        """Write a GNSS fix on ``/gps/fix``.

        A fix with ``status < 0`` is written as NavSatStatus NO_FIX (-1) with NaN latitude, longitude and
        altitude. ``fix.covariance_enu_m2`` is written as given (ENU, row-major), as DIAGONAL_KNOWN when
        diagonal, KNOWN otherwise, UNKNOWN (zeros) when not finite; readers recover HDOP and VDOP from it
        with ``gps_sigma_m``, so it should be diag((sigma*HDOP)^2, (sigma*HDOP)^2, (sigma*VDOP)^2).
        """
        ns = self._stamp(fix.t_s)
        t = self._types
        no_fix = fix.status < 0
        cov = np.asarray(fix.covariance_enu_m2, dtype=np.float64)
        if cov.shape != (3, 3):
            raise ValueError(f"expected a 3x3 GPS covariance [m^2], got shape {cov.shape}")
        if not np.all(np.isfinite(cov)):
            cov, cov_type = np.zeros((3, 3)), _COV_UNKNOWN
        elif np.count_nonzero(cov - np.diag(np.diag(cov))) == 0:
            cov_type = _COV_DIAGONAL_KNOWN
        else:
            cov_type = _COV_KNOWN
        msg = t["sensor_msgs/msg/NavSatFix"](
            header=self._header(ns, FRAME_BASE),
            status=t["sensor_msgs/msg/NavSatStatus"](
                status=_NAVSAT_STATUS_NO_FIX if no_fix else int(fix.status), service=_NAVSAT_SERVICE_GPS
            ),
            latitude=math.nan if no_fix else float(fix.lat_deg),
            longitude=math.nan if no_fix else float(fix.lon_deg),
            altitude=math.nan if no_fix else float(fix.alt_m),
            position_covariance=cov.reshape(9).copy(),
            position_covariance_type=cov_type,
        )
        self._write(TOPIC_GPS, msg, ns)

    def write_odometry(self, odom: Odometry) -> None:
        """Write wheel odometry on ``/odom`` (frame ``odom``, child ``base_link``, zero covariances)."""
        ns = self._stamp(odom.t_s)
        t = self._types
        msg = t["nav_msgs/msg/Odometry"](
            header=self._header(ns, FRAME_ODOM),
            child_frame_id=FRAME_BASE,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=self._pose(odom.position_m, odom.orientation_wxyz), covariance=np.zeros(36)
            ),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=self._twist(odom.linear_velocity_mps, odom.angular_velocity_radps),
                covariance=np.zeros(36),
            ),
        )
        self._write(TOPIC_ODOM, msg, ns)

    def write_imu(self, sample: ImuSample) -> None:
        """Write an accelerometer sample on ``/imu`` (no orientation, no gyro: covariance[0] = -1)."""
        ns = self._stamp(sample.t_s)
        t = self._types
        acc = np.asarray(sample.linear_acceleration_mps2, dtype=np.float64).reshape(3)
        unavailable = np.zeros(9)
        unavailable[0] = -1.0
        noise_var = 0.0 if self.imu_noise_std_mps2 is None else self.imu_noise_std_mps2**2
        msg = t["sensor_msgs/msg/Imu"](
            header=self._header(ns, FRAME_BASE),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=unavailable.copy(),
            angular_velocity=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
            angular_velocity_covariance=unavailable.copy(),
            linear_acceleration=t["geometry_msgs/msg/Vector3"](x=acc[0], y=acc[1], z=acc[2]),
            linear_acceleration_covariance=np.diag([noise_var] * 3).reshape(9),
        )
        self._write(TOPIC_IMU, msg, ns)

    def write_command(self, cmd: VelocityCommand) -> None:
        """Write a commanded (v, omega) on ``/cmd_vel`` (body frame)."""
        ns = self._stamp(cmd.t_s)
        msg = self._types["geometry_msgs/msg/TwistStamped"](
            header=self._header(ns, FRAME_BASE), twist=self._twist(cmd.linear_mps, cmd.angular_radps)
        )
        self._write(TOPIC_CMD, msg, ns)

    def write_truth(self, truth: FrameTruth) -> None:
        """Write the ground truth of one frame at ``truth.t_s`` (the stamp of its image).

        ``/truth/pose`` (base_link in world ENU), ``/truth/ground_mask`` and ``/truth/sky_mask`` (mono8,
        255 = in class), ``/truth/slope`` [deg] and ``/truth/depth`` [m] (32FC1, NaN where undefined).
        """
        h, w = self.camera.height_px, self.camera.width_px
        for name in ("ground_mask", "sky_mask"):
            arr = getattr(truth, name)
            if arr.shape != (h, w) or arr.dtype != np.bool_:
                raise ValueError(f"expected truth.{name} ({h}, {w}) bool, got {arr.shape} {arr.dtype}")
        for name in ("slope_deg", "depth_m"):
            arr = getattr(truth, name)
            if arr.shape != (h, w) or arr.dtype.kind != "f":
                raise ValueError(f"expected truth.{name} ({h}, {w}) float32, got {arr.shape} {arr.dtype}")
        ns = self._stamp(truth.t_s)
        pose = self._types["geometry_msgs/msg/PoseStamped"](
            header=self._header(ns, FRAME_WORLD),
            pose=self._pose(truth.base_pose.position_m, truth.base_pose.orientation_wxyz),
        )
        self._write(TOPIC_TRUTH_POSE, pose, ns)
        self._write(TOPIC_TRUTH_GROUND, self._image_msg(ns, truth.ground_mask), ns)
        self._write(TOPIC_TRUTH_SKY, self._image_msg(ns, truth.sky_mask), ns)
        self._write(TOPIC_TRUTH_SLOPE, self._image_msg(ns, truth.slope_deg), ns)
        self._write(TOPIC_TRUTH_DEPTH, self._image_msg(ns, truth.depth_m), ns)
        self._truth_written = True

    def close(self) -> None:
        """Close the bag (index + metadata.yaml) and write the final traverse.yaml; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._bag.close()
        self._write_meta(complete=True)

    # --- helpers ----------------------------------------------------------------------------------

    def _stamp(self, t_s: float) -> int:
        if self._closed:
            raise ValueError(f"traverse writer for {self.out_dir} is closed")
        ns = stamp_ns(self.start_ns, t_s)
        if ns < 0:
            raise ValueError(f"t_s={t_s} s lies before the Unix epoch (start_ns={self.start_ns})")
        return ns

    def _write(self, topic: str, msg: object, ns: int) -> None:
        conn = self._connections.get(topic)
        if conn is None:
            qos = _TF_STATIC_QOS if topic == TOPIC_TF_STATIC else ()
            conn = self._bag.add_connection(
                topic, TOPIC_TYPES[topic], typestore=self._typestore, offered_qos_profiles=qos
            )
            self._connections[topic] = conn
        self._bag.write(conn, ns, self._typestore.serialize_cdr(msg, TOPIC_TYPES[topic]))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _header(self, ns: int, frame_id: str) -> object:
        t = self._types
        sec, nanosec = divmod(ns, 1_000_000_000)
        return t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
        )

    def _pose(self, position_m: NDArray[np.float64], orientation_wxyz: NDArray[np.float64]) -> object:
        t = self._types
        p = np.asarray(position_m, dtype=np.float64).reshape(3)
        q = np.asarray(orientation_wxyz, dtype=np.float64).reshape(4)
        return t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=t["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
        )

    def _twist(self, linear_mps: float, angular_radps: float) -> object:
        t = self._types
        vec = t["geometry_msgs/msg/Vector3"]
        return t["geometry_msgs/msg/Twist"](
            linear=vec(x=float(linear_mps), y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=float(angular_radps))
        )

    def _camera_info(self, header: object) -> object:
        c = self.camera
        t = self._types
        return t["sensor_msgs/msg/CameraInfo"](
            header=header,
            height=c.height_px,
            width=c.width_px,
            distortion_model="plumb_bob",
            d=np.zeros(5),
            k=c.matrix.reshape(9),
            r=np.eye(3).reshape(9),
            p=np.hstack([c.matrix, np.zeros((3, 1))]).reshape(12),
            binning_x=0,
            binning_y=0,
            roi=t["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
            ),
        )

    def _image_msg(self, ns: int, array: NDArray[Any]) -> object:
        h, w = array.shape
        if array.dtype == np.bool_:
            data, encoding, step = np.where(array, np.uint8(255), np.uint8(0)), "mono8", w
        else:
            data, encoding, step = np.asarray(array, dtype="<f4"), "32FC1", 4 * w
        return self._types["sensor_msgs/msg/Image"](
            header=self._header(ns, FRAME_CAMERA),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=step,
            data=np.ascontiguousarray(data).view(np.uint8).reshape(-1),
        )

    def _write_tf_static(self) -> None:
        t = self._types
        m = self.camera_in_base
        tf = t["geometry_msgs/msg/TransformStamped"](
            header=self._header(self.start_ns, FRAME_BASE),
            child_frame_id=FRAME_CAMERA,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](
                    x=m.position_m[0], y=m.position_m[1], z=m.position_m[2]
                ),
                rotation=t["geometry_msgs/msg/Quaternion"](
                    x=m.orientation_wxyz[1], y=m.orientation_wxyz[2], z=m.orientation_wxyz[3],
                    w=m.orientation_wxyz[0],
                ),
            ),
        )
        self._write(TOPIC_TF_STATIC, t["tf2_msgs/msg/TFMessage"](transforms=[tf]), self.start_ns)

    def _write_meta(self, *, complete: bool) -> None:
        c = self.camera
        doc: dict[str, Any] = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "complete": complete,
            "simulator": self._truth_written,
            "origin": {
                "lat_deg": float(self.origin.lat_deg),
                "lon_deg": float(self.origin.lon_deg),
                "alt_m": float(self.origin.alt_m),
            },
            "start_ns": self.start_ns,
            "camera_intrinsics": {
                "width_px": int(c.width_px),
                "height_px": int(c.height_px),
                "fx_px": float(c.fx_px),
                "fy_px": float(c.fy_px),
                "cx_px": float(c.cx_px),
                "cy_px": float(c.cy_px),
            },
            "camera_in_base": {
                "parent_frame": FRAME_BASE,
                "child_frame": FRAME_CAMERA,
                "position_m": [float(v) for v in self.camera_in_base.position_m],
                "orientation_wxyz": [float(v) for v in self.camera_in_base.orientation_wxyz],
            },
            "gps_sigma_rated_m": self.gps_sigma_m,
            "imu_noise_std_mps2": self.imu_noise_std_mps2,
            "image_format": "png" if self.jpeg_quality is None else "jpeg",
            "message_counts": dict(self.counts),
        }
        doc.update(self.metadata)
        _write_yaml_atomic(self.out_dir / META_FILENAME, doc)


_TF_STATIC_QOS = (
    Qos(
        history=QosHistory.KEEP_LAST,
        depth=1,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL,
        deadline=QosTime(0, 0),
        lifespan=QosTime(0, 0),
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=QosTime(0, 0),
        avoid_ros_namespace_conventions=False,
    ),
)


def _prepare_out_dir(out_dir: Path, bag_path: Path, *, overwrite: bool) -> None:
    """Create ``out_dir``, check that it is writable and clear (or refuse) an existing bag."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out_dir):
            pass
    except OSError as exc:
        raise ValueError(f"cannot write a traverse to {out_dir}: {exc.strerror or exc}") from exc
    if bag_path.exists() or bag_path.is_symlink():
        if not overwrite:
            raise ValueError(f"{bag_path} exists; pass overwrite=True (--overwrite) to replace it")
        try:
            if bag_path.is_dir() and not bag_path.is_symlink():
                shutil.rmtree(bag_path)
            else:
                bag_path.unlink()
        except OSError as exc:
            raise ValueError(f"cannot remove the existing bag {bag_path}: {exc.strerror or exc}") from exc


def _plain(value: Any, where: str) -> Any:
    """``value`` as plain YAML types (numpy scalars/arrays, tuples and paths converted)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist(), where)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise ValueError(f"{where} = {value!r} ({type(value).__name__}) cannot be written to {META_FILENAME}")


def _write_yaml_atomic(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(yaml.safe_dump(doc, sort_keys=False))
    os.replace(tmp, path)


# --- reading ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Stream:
    """Messages of one sensor topic, sorted by header stamp [ns]."""

    stamps_ns: list[int]
    items: list[Any]

    def between(self, after_ns: int | None, upto_ns: int) -> list[Any]:
        """Items with ``after_ns < stamp <= upto_ns`` (``after_ns`` None: no lower bound)."""
        lo = 0 if after_ns is None else bisect_right(self.stamps_ns, after_ns)
        hi = bisect_right(self.stamps_ns, upto_ns)
        return self.items[lo:hi]


class Traverse:
    """A recorded traverse opened for reading: an iterable of :class:`~arcticnav.types.Frame`.

    Use :func:`open_traverse` to make one.

    Attributes
    ----------
    path
        The traverse directory (the bag's parent).
    bag_path
        The rosbag2 directory.
    origin
        Geodetic origin of the world ENU frame: traverse.yaml's, else the first valid GPS fix.
    camera
        Camera model from the first ``/camera/camera_info`` (else traverse.yaml).
    camera_in_base
        base_link -> camera_optical mounting from ``/tf_static`` (else traverse.yaml).
    metadata
        traverse.yaml as a dict (the writer's fixed keys plus the recorder's metadata); {} if absent.
    start_ns
        Absolute stamp of ``t_s = 0`` [ns]: traverse.yaml's, else the bag's first message.
    gps_sigma_rated_m
        Rated GPS sigma [m] used to recover HDOP/VDOP; NaN if unknown.
    skipped_frames
        Images skipped by the current (or last) iteration because they could not be decoded or did not
        match the camera size.
    skipped_messages
        Sensor messages that could not be deserialized (counted when the sensor topics are loaded).

    Notes
    -----
    Each frame gets the GPS/odometry/IMU/command messages whose header stamp lies in (stamp of the
    previous delivered frame, stamp of this frame]; the first frame also gets everything before it, a
    skipped image's messages go to the next delivered frame, and messages after the last image appear in
    no frame (use :meth:`gps_fixes` etc. for whole topics). ``Frame.index`` is the image's position in
    the bag, so skipped frames leave gaps. The sensor topics are loaded once, on first use, and the
    images are streamed.
    """

    def __init__(self, path: str | Path) -> None:
        self.path, self.bag_path = _resolve(Path(path))
        self.metadata: dict[str, Any] = _read_meta(self.path / META_FILENAME)
        self.skipped_frames = 0
        self.skipped_messages = 0
        self._sensors: dict[str, _Stream] | None = None

        with self._reader() as reader:
            topics = reader.topics
            info = topics.get(TOPIC_IMAGE)
            if info is None or info.msgtype != TOPIC_TYPES[TOPIC_IMAGE]:
                raise ValueError(
                    f"{self.bag_path} is not a traverse: no {TOPIC_IMAGE} topic "
                    f"({TOPIC_TYPES[TOPIC_IMAGE]}); topics: {sorted(topics)}"
                )
            self._n_images = int(info.msgcount)
            self._topics = {name: t.msgtype for name, t in topics.items()}
            bag_start_ns = int(reader.start_time)
            self.camera = self._read_camera(reader)
            self.camera_in_base = self._read_mounting(reader)

        self.start_ns = int(self.metadata.get("start_ns", bag_start_ns))
        sigma = self.metadata.get("gps_sigma_rated_m")
        self.gps_sigma_rated_m = float(sigma) if sigma is not None else math.nan
        origin = self.metadata.get("origin")
        if origin is not None:
            try:
                self.origin = GeodeticOrigin(
                    float(origin["lat_deg"]), float(origin["lon_deg"]), float(origin.get("alt_m", 0.0))
                )
            except (KeyError, TypeError, ValueError, AttributeError) as exc:
                raise ValueError(
                    f"{self.path / META_FILENAME}: origin must be {{lat_deg, lon_deg, alt_m}}, got {origin!r}"
                ) from exc
        else:
            self.origin = self._origin_from_gps()

    def __repr__(self) -> str:
        return f"Traverse({str(self.path)!r}, frames={self._n_images})"

    def __len__(self) -> int:
        """Number of image messages in the bag (including any that turn out undecodable)."""
        return self._n_images

    @property
    def has_truth(self) -> bool:
        """Whether the bag carries simulator ground truth (``/truth/*`` topics)."""
        return any(topic in self._topics for topic in TRUTH_TOPICS)

    def __iter__(self) -> Iterator[Frame]:
        sensors = self._load_sensors()
        self.skipped_frames = 0
        h, w = self.camera.height_px, self.camera.width_px
        prev_ns: int | None = None
        with self._reader() as reader:
            conns = [c for c in reader.connections if c.topic == TOPIC_IMAGE]
            for index, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
                decoded = _decode_compressed(reader, raw, conn.msgtype)
                if decoded is None or decoded[1].shape != (h, w, 3):
                    self.skipped_frames += 1
                    continue
                ns, image = decoded
                yield Frame(
                    index=index,
                    t_s=(ns - self.start_ns) / 1e9,
                    image=image,
                    camera=self.camera,
                    camera_in_base=self.camera_in_base,
                    gps=sensors[TOPIC_GPS].between(prev_ns, ns),
                    odometry=sensors[TOPIC_ODOM].between(prev_ns, ns),
                    imu=sensors[TOPIC_IMU].between(prev_ns, ns),
                    commands=sensors[TOPIC_CMD].between(prev_ns, ns),
                )
                prev_ns = ns if prev_ns is None else max(prev_ns, ns)

    def gps_fixes(self) -> list[GpsFix]:
        """All ``/gps/fix`` messages in stamp order, no-fix messages included (``status`` -1, NaN)."""
        return list(self._load_sensors()[TOPIC_GPS].items)

    def odometry(self) -> list[Odometry]:
        """All ``/odom`` messages in stamp order."""
        return list(self._load_sensors()[TOPIC_ODOM].items)

    def imu(self) -> list[ImuSample]:
        """All ``/imu`` messages in stamp order."""
        return list(self._load_sensors()[TOPIC_IMU].items)

    def commands(self) -> list[VelocityCommand]:
        """All ``/cmd_vel`` messages in stamp order."""
        return list(self._load_sensors()[TOPIC_CMD].items)

    # --- helpers ----------------------------------------------------------------------------------

    @contextmanager
    def _reader(self) -> Iterator[AnyReader]:
        """The bag opened with rosbags; its errors become a ValueError naming the bag."""
        reader = AnyReader([self.bag_path], default_typestore=get_typestore(TYPESTORE))
        try:
            reader.open()
        except (AnyReaderError, OSError) as exc:
            raise ValueError(f"cannot read bag {self.bag_path}: {exc}") from exc
        try:
            yield reader
        finally:
            reader.close()

    def _t_s(self, ns: int) -> float:
        return (ns - self.start_ns) / 1e9

    def _first(self, reader: AnyReader, topic: str) -> Any | None:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            return None
        for conn, _, raw in reader.messages(connections=conns):
            try:
                return reader.deserialize(raw, conn.msgtype)
            except AnyReaderError:
                continue
        return None

    def _read_camera(self, reader: AnyReader) -> CameraModel:
        info = self._first(reader, TOPIC_CAMERA_INFO)
        if info is not None:
            k = np.asarray(info.k, dtype=np.float64)
            return CameraModel(
                int(info.width), int(info.height), float(k[0]), float(k[4]), float(k[2]), float(k[5])
            )
        intr = self.metadata.get("camera_intrinsics")
        if intr is None:
            raise ValueError(
                f"{self.bag_path}: no {TOPIC_CAMERA_INFO} message and no camera_intrinsics in {META_FILENAME}"
            )
        return CameraModel(
            int(intr["width_px"]), int(intr["height_px"]), float(intr["fx_px"]), float(intr["fy_px"]),
            float(intr["cx_px"]), float(intr["cy_px"]),
        )

    def _read_mounting(self, reader: AnyReader) -> Pose:
        tf_msg = self._first(reader, TOPIC_TF_STATIC)
        for tf in getattr(tf_msg, "transforms", []):
            if tf.header.frame_id.lstrip("/") == FRAME_BASE and tf.child_frame_id.lstrip("/") == FRAME_CAMERA:
                tr, rot = tf.transform.translation, tf.transform.rotation
                return Pose(np.array([tr.x, tr.y, tr.z]), np.array([rot.w, rot.x, rot.y, rot.z]))
        mount = self.metadata.get("camera_in_base")
        if mount is None:
            raise ValueError(
                f"{self.bag_path}: no {FRAME_BASE} -> {FRAME_CAMERA} transform on {TOPIC_TF_STATIC} "
                f"and no camera_in_base in {META_FILENAME}"
            )
        return Pose(np.asarray(mount["position_m"]), np.asarray(mount["orientation_wxyz"]))

    def _origin_from_gps(self) -> GeodeticOrigin:
        with self._reader() as reader:
            conns = [c for c in reader.connections if c.topic == TOPIC_GPS]
            for conn, _, raw in reader.messages(connections=conns) if conns else ():
                msg = reader.deserialize(raw, conn.msgtype)
                lla = (msg.latitude, msg.longitude, msg.altitude)
                if msg.status.status >= 0 and all(math.isfinite(v) for v in lla):
                    return GeodeticOrigin(*map(float, lla))
        raise ValueError(f"{self.path}: no {META_FILENAME} with an origin and no valid fix on {TOPIC_GPS}")

    def _load_sensors(self) -> dict[str, _Stream]:
        if self._sensors is not None:
            return self._sensors
        parsers = {
            TOPIC_GPS: self._parse_gps,
            TOPIC_ODOM: self._parse_odom,
            TOPIC_IMU: self._parse_imu,
            TOPIC_CMD: self._parse_cmd,
        }
        collected: dict[str, list[tuple[int, Any]]] = {topic: [] for topic in parsers}
        skipped = 0
        with self._reader() as reader:
            conns = [c for c in reader.connections if c.topic in parsers]
            for conn, _, raw in reader.messages(connections=conns) if conns else ():
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    ns = _header_ns(msg.header)
                    item = parsers[conn.topic](msg, ns)
                except (AnyReaderError, AttributeError, ValueError):
                    skipped += 1
                    continue
                collected[conn.topic].append((ns, item))
        self.skipped_messages = skipped
        streams = {}
        for topic, pairs in collected.items():
            pairs.sort(key=lambda p: p[0])  # stable: equal stamps keep bag order
            streams[topic] = _Stream([p[0] for p in pairs], [p[1] for p in pairs])
        self._sensors = streams
        return streams

    def _parse_gps(self, msg: Any, ns: int) -> GpsFix:
        status = int(msg.status.status)
        lat, lon, alt = float(msg.latitude), float(msg.longitude), float(msg.altitude)
        if status < 0:
            lat = lon = alt = math.nan
        if status >= 0 and math.isfinite(lat) and math.isfinite(lon) and math.isfinite(alt):
            enu = geodetic_to_enu(lat, lon, alt, self.origin).reshape(3)
        else:
            enu = np.full(3, math.nan)
        if int(msg.position_covariance_type) == _COV_UNKNOWN:
            cov = np.full((3, 3), math.nan)
        else:
            cov = np.asarray(msg.position_covariance, dtype=np.float64).reshape(3, 3).copy()
        sigma = self.gps_sigma_rated_m
        with np.errstate(invalid="ignore", divide="ignore"):
            hdop = math.sqrt(cov[0, 0]) / sigma if sigma > 0 and cov[0, 0] >= 0 else math.nan
            vdop = math.sqrt(cov[2, 2]) / sigma if sigma > 0 and cov[2, 2] >= 0 else math.nan
        return GpsFix(
            t_s=self._t_s(ns), lat_deg=lat, lon_deg=lon, alt_m=alt, position_enu_m=enu,
            covariance_enu_m2=cov, hdop=hdop, vdop=vdop, status=status,
        )

    def _parse_odom(self, msg: Any, ns: int) -> Odometry:
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        return Odometry(
            t_s=self._t_s(ns),
            position_m=np.array([p.x, p.y, p.z]),
            orientation_wxyz=np.array([q.w, q.x, q.y, q.z]),
            linear_velocity_mps=float(msg.twist.twist.linear.x),
            angular_velocity_radps=float(msg.twist.twist.angular.z),
        )

    def _parse_imu(self, msg: Any, ns: int) -> ImuSample:
        a = msg.linear_acceleration
        return ImuSample(t_s=self._t_s(ns), linear_acceleration_mps2=np.array([a.x, a.y, a.z]))

    def _parse_cmd(self, msg: Any, ns: int) -> VelocityCommand:
        return VelocityCommand(
            t_s=self._t_s(ns), linear_mps=float(msg.twist.linear.x), angular_radps=float(msg.twist.angular.z)
        )


def open_traverse(path: str | Path) -> Traverse:
    """Open a recorded traverse for reading.

    Parameters
    ----------
    path
        The traverse directory (holding ``bag/`` and ``traverse.yaml``) or its ``bag/`` directory.

    Returns
    -------
    Traverse
        Iterable of :class:`~arcticnav.types.Frame` in time order, with synchronized sensors.

    Raises
    ------
    ValueError
        One line naming the path when it is not a traverse (no rosbag2 metadata, an interrupted
        recording, no ``/camera/image/compressed`` topic, an unreadable bag or traverse.yaml).
    """
    return Traverse(path)


def ground_truth(path: str | Path | Traverse) -> Iterator[FrameTruth]:
    """Simulator ground truth of a traverse, one :class:`~arcticnav.types.FrameTruth` per frame.

    For evaluation code only: the stack never sees ``/truth/*``. Truths come in stamp order, the order
    of the frames, with ``t_s`` equal to their frame's; match them to frames by ``t_s`` where a frame
    may have been skipped. A stamp missing one of the five truth messages (an interrupted recording)
    is left out.

    Parameters
    ----------
    path
        A traverse directory, its bag, or an opened :class:`Traverse`.

    Raises
    ------
    ValueError
        If ``path`` is not a traverse, or its bag has no ``/truth`` topics (not a simulated traverse).
    """
    traverse = path if isinstance(path, Traverse) else open_traverse(path)
    missing = [topic for topic in TRUTH_TOPICS if topic not in traverse._topics]
    if len(missing) == len(TRUTH_TOPICS):
        raise ValueError(f"{traverse.bag_path} has no /truth topics: not a simulated traverse")
    if missing:
        raise ValueError(f"{traverse.bag_path}: truth topics {missing} are missing")
    return _iter_truth(traverse)


def _iter_truth(traverse: Traverse) -> Iterator[FrameTruth]:
    pending: dict[int, dict[str, Any]] = {}
    with traverse._reader() as reader:
        conns = [c for c in reader.connections if c.topic in TRUTH_TOPICS]
        for conn, _, raw in reader.messages(connections=conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                ns = _header_ns(msg.header)
                part = msg.pose if conn.topic == TOPIC_TRUTH_POSE else _image_array(msg)
            except (AnyReaderError, AttributeError, ValueError):
                continue
            parts = pending.setdefault(ns, {})
            parts[conn.topic] = part
            if len(parts) < len(TRUTH_TOPICS):
                continue
            for older in [k for k in pending if k < ns]:  # incomplete groups never complete now
                del pending[older]
            del pending[ns]
            p, q = parts[TOPIC_TRUTH_POSE].position, parts[TOPIC_TRUTH_POSE].orientation
            yield FrameTruth(
                t_s=(ns - traverse.start_ns) / 1e9,
                base_pose=Pose(np.array([p.x, p.y, p.z]), np.array([q.w, q.x, q.y, q.z])),
                ground_mask=parts[TOPIC_TRUTH_GROUND] > 0,
                sky_mask=parts[TOPIC_TRUTH_SKY] > 0,
                slope_deg=parts[TOPIC_TRUTH_SLOPE].astype(np.float32),
                depth_m=parts[TOPIC_TRUTH_DEPTH].astype(np.float32),
            )


def _resolve(path: Path) -> tuple[Path, Path]:
    """(traverse dir, bag dir) of a traverse dir or bag dir; ValueError when neither."""
    for traverse_dir, bag in ((path, path / BAG_DIRNAME), (path.parent, path)):
        if (bag / "metadata.yaml").is_file():
            return traverse_dir, bag
    for bag in (path / BAG_DIRNAME, path):
        if bag.is_dir() and any(bag.glob("*.mcap")):
            raise ValueError(
                f"{bag} has no metadata.yaml: the recording was interrupted; "
                f"run arcticnav.io.bag.recover_traverse({str(path)!r}) to make it readable"
            )
    raise ValueError(
        f"{path} is not a traverse: expected a rosbag2 directory {path / BAG_DIRNAME} with metadata.yaml"
    )


def is_complete(path: str | Path) -> bool:
    """Whether ``path`` holds a traverse whose writer closed cleanly (``complete: true`` and the bag's
    ``metadata.yaml``); False for a missing, unreadable, interrupted or recovered recording."""
    path = Path(path)
    if not (path / BAG_DIRNAME / "metadata.yaml").is_file():
        return False
    try:
        return bool(_read_meta(path / META_FILENAME).get("complete", False))
    except ValueError:
        return False


def _read_meta(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"cannot read {path}: {exc}") from exc
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a YAML mapping, got {type(doc).__name__}")
    return doc


def _header_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _decode_compressed(
    reader: AnyReader, raw: bytes | memoryview, msgtype: str
) -> tuple[int, NDArray[np.uint8]] | None:
    """(stamp [ns], RGB image) of a serialized CompressedImage; None if it cannot be decoded."""
    try:
        msg = reader.deserialize(raw, msgtype)
        buf = np.asarray(msg.data, dtype=np.uint8)
        bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
        if bgr is None or bgr.ndim != 3:
            return None
        return _header_ns(msg.header), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    except (AnyReaderError, AttributeError, ValueError, cv2.error):
        return None


def _image_array(msg: Any) -> NDArray[Any]:
    """(H, W) array of a mono8 or 32FC1 sensor_msgs/Image (a copy)."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.encoding == "mono8":
        return data.reshape(h, step)[:, :w].copy()
    if msg.encoding == "32FC1":
        dtype = ">f4" if msg.is_bigendian else "<f4"
        return data.reshape(h, step)[:, : 4 * w].copy().view(dtype).reshape(h, w).astype(np.float32)
    raise ValueError(f"unsupported truth image encoding {msg.encoding!r}; expected mono8 or 32FC1")


# --- recovery of an interrupted recording ----------------------------------------------------------------

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x03, 0x04, 0x05, 0x06


def recover_traverse(path: str | Path) -> int:
    """Rebuild the bag of a recording that was killed before :meth:`TraverseWriter.close`.

    Reads the complete MCAP chunks that reached the disk (all but at most the last ~1 MiB of messages),
    writes them to a new, closed bag in ``DIR/bag`` and keeps the original file as ``DIR/bag.interrupted``.
    traverse.yaml gets the recovered message counts and ``recovered: true`` (``complete`` stays false).

    Parameters
    ----------
    path
        The traverse directory (or its ``bag/`` directory).

    Returns
    -------
    int
        Number of messages recovered; 0 when the bag was closed properly (nothing is changed then).

    Raises
    ------
    ValueError
        If there is no MCAP file to recover, or it is not an MCAP file.
    """
    path = Path(path)
    traverse_dir, bag = (path.parent, path) if path.name == BAG_DIRNAME else (path, path / BAG_DIRNAME)
    if (bag / "metadata.yaml").is_file():
        return 0
    mcaps = sorted(bag.glob("*.mcap")) if bag.is_dir() else []
    if len(mcaps) != 1:
        raise ValueError(f"{bag}: expected one .mcap file to recover, found {len(mcaps)}")
    schemas, channels, messages = _scan_mcap(mcaps[0])
    keep = traverse_dir / (BAG_DIRNAME + ".interrupted")
    if keep.exists():
        shutil.rmtree(keep)
    bag.rename(keep)
    typestore = get_typestore(TYPESTORE)
    writer = Writer(bag, version=ROSBAG2_VERSION, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    writer.open()
    conns = {}
    counts: dict[str, int] = {}
    for channel_id, (schema_id, topic) in channels.items():
        msgtype = schemas[schema_id][0] if schema_id in schemas else TOPIC_TYPES.get(topic)
        if msgtype not in typestore.types:
            continue  # not a message type this module writes
        qos = _TF_STATIC_QOS if topic == TOPIC_TF_STATIC else ()
        conns[channel_id] = writer.add_connection(
            topic, msgtype, typestore=typestore, offered_qos_profiles=qos
        )
    written = 0
    for channel_id, log_ns, data in messages:
        conn = conns.get(channel_id)
        if conn is None:
            continue
        writer.write(conn, log_ns, data)
        counts[conn.topic] = counts.get(conn.topic, 0) + 1
        written += 1
    writer.close()
    meta_path = traverse_dir / META_FILENAME
    meta = _read_meta(meta_path)
    if meta:
        meta.update(message_counts=counts, recovered=True, complete=False)
        meta["simulator"] = any(topic in counts for topic in TRUTH_TOPICS)
        _write_yaml_atomic(meta_path, meta)
    return written


def _scan_mcap(
    path: Path,
) -> tuple[dict[int, tuple[str, str]], dict[int, tuple[int, str]], list[tuple[int, int, bytes]]]:
    """Schemas, channels and messages of the complete records of a (possibly truncated) MCAP file.

    Returns ``schemas[id] = (name, definition)``, ``channels[id] = (schema_id, topic)`` and messages
    as ``(channel_id, log_time_ns, data)`` in file order. Records are read as the MCAP spec lays them
    out: opcode (u8), length (u64 LE), body; a truncated last record ends the scan.
    """
    from rosbags.rosbag2.storage_mcap import decompress  # rosbags' own chunk decompression (zstd, lz4)

    data = path.read_bytes()
    if not data.startswith(_MCAP_MAGIC):
        raise ValueError(f"{path} is not an MCAP file (bad magic)")
    schemas: dict[int, tuple[str, str]] = {}
    channels: dict[int, tuple[int, str]] = {}
    messages: list[tuple[int, int, bytes]] = []

    def records(buf: bytes | memoryview, pos: int) -> Iterator[tuple[int, memoryview]]:
        view = memoryview(buf)
        while pos + 9 <= len(view):
            op, length = struct.unpack_from("<BQ", view, pos)
            if pos + 9 + length > len(view):
                return  # truncated record: the process died while writing it
            yield op, view[pos + 9 : pos + 9 + length]
            pos += 9 + length

    def string(body: memoryview, pos: int) -> tuple[str, int]:
        (n,) = struct.unpack_from("<I", body, pos)
        return bytes(body[pos + 4 : pos + 4 + n]).decode(), pos + 4 + n

    def handle(op: int, body: memoryview) -> None:
        if op == _OP_SCHEMA:
            (sid,) = struct.unpack_from("<H", body, 0)
            name, pos = string(body, 2)
            _, pos = string(body, pos)  # encoding
            (n,) = struct.unpack_from("<I", body, pos)
            schemas[sid] = (name, bytes(body[pos + 4 : pos + 4 + n]).decode())
        elif op == _OP_CHANNEL:
            cid, sid = struct.unpack_from("<HH", body, 0)
            topic, _ = string(body, 4)
            channels[cid] = (sid, topic)
        elif op == _OP_MESSAGE:
            cid, _, log_ns, _ = struct.unpack_from("<HIQQ", body, 0)
            messages.append((cid, log_ns, bytes(body[22:])))
        elif op == _OP_CHUNK:
            _, _, size, crc = struct.unpack_from("<QQQI", body, 0)
            compression, pos = string(body, 28)
            (n,) = struct.unpack_from("<Q", body, pos)
            payload = bytes(body[pos + 8 : pos + 8 + n])
            inner = decompress(payload, compression, size, crc) if compression else payload
            for inner_op, inner_body in records(inner, 0):
                handle(inner_op, inner_body)

    for op, body in records(data, len(_MCAP_MAGIC)):
        try:
            handle(op, body)
        except (struct.error, UnicodeDecodeError, ValueError, ReaderError):
            break  # a damaged record: keep what came before it
    return schemas, channels, messages


__all__ = [
    "TOPIC_TYPES",
    "Traverse",
    "TraverseWriter",
    "ground_truth",
    "open_traverse",
    "recover_traverse",
    "stamp_ns",
]
