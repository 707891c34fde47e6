"""Round trips of the recorded-traverse format (arcticnav.io.bag): write a synthetic traverse, read it."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from arcticnav.geometry import enu_to_geodetic, geodetic_to_enu, quat_from_euler
from arcticnav.io import Traverse, TraverseWriter, ground_truth, open_traverse
from arcticnav.io import bag as bagmod
from arcticnav.types import (
    CameraModel,
    FrameTruth,
    GeodeticOrigin,
    GpsFix,
    ImuSample,
    Odometry,
    Pose,
    VelocityCommand,
)

ORIGIN = GeodeticOrigin(58.55, -134.45, 1100.0)
CAMERA = CameraModel(64, 48, 55.0, 56.0, 31.5, 23.5)
MOUNT = Pose(np.array([0.3, 0.0, 0.4]), np.array([0.5, -0.5, 0.5, -0.5]))
SIGMA_M = 4.0
START_NS = 1_700_000_000_123_456_789
N_FRAMES = 12
FRAME_TIMES_S = [0.1 + 0.2 * j for j in range(N_FRAMES)]  # 5 Hz, first image after the first messages
METADATA = {
    "world": "hummocky",
    "seed": 3,
    "imu": {"rate_hz": 50.0, "noise_std_mps2": 0.05},
    "rover": {"mass_kg": 9.0},
}


@dataclass
class Written:
    """What the synthetic recording wrote, for comparison with what is read back."""

    images: list[np.ndarray]
    gps: list[GpsFix]
    odom: list[Odometry]
    imu: list[ImuSample]
    cmds: list[VelocityCommand]
    truth: list[FrameTruth]


def _fix(t_s: float, enu: np.ndarray, hdop: float, *, valid: bool = True) -> GpsFix:
    vdop = 1.6 * hdop
    cov = np.diag([(SIGMA_M * hdop) ** 2, (SIGMA_M * hdop) ** 2, (SIGMA_M * vdop) ** 2])
    if not valid:
        nan3 = np.full(3, np.nan)
        nan33 = np.full((3, 3), np.nan)
        return GpsFix(t_s, math.nan, math.nan, math.nan, nan3, nan33, math.nan, math.nan, status=-1)
    lat, lon, alt = enu_to_geodetic(enu, ORIGIN)
    return GpsFix(t_s, lat, lon, alt, enu, cov, hdop, vdop, 0)


def write_synthetic(out: Path, *, jpeg_quality: int | None = None, truth: bool = True, **kwargs) -> Written:
    rng = np.random.default_rng(42)
    w = Written([], [], [], [], [], [])
    # 1 Hz GPS (one outage), 20 Hz odometry, 50 Hz IMU, 10 Hz commands; some stamps equal image stamps
    # (0.1, 0.3, ...) and some lie after the last image (2.3 s)
    for k in range(4):
        w.gps.append(_fix(float(k), np.array([10.0 * k, -3.0 * k, 0.5 * k]), 1.0 + 0.1 * k, valid=k != 1))
    for k in range(52):
        yaw = 0.02 * k
        w.odom.append(
            Odometry(k * 0.05, np.array([0.03 * k, 0.01 * k, 0.0]), quat_from_euler(0.0, 0.0, yaw), 0.6, 0.1)
        )
    for k in range(125):
        w.imu.append(ImuSample(k * 0.02, np.array([0.1, -0.2, 9.81]) + rng.normal(0, 0.05, 3)))
    for k in range(26):
        w.cmds.append(VelocityCommand(k * 0.1, 0.6, 0.05 * k))
    with TraverseWriter(
        out, origin=ORIGIN, camera=CAMERA, camera_in_base=MOUNT, gps_sigma_m=SIGMA_M, start_ns=START_NS,
        metadata=METADATA, jpeg_quality=jpeg_quality, **kwargs,
    ) as writer:
        for fix in w.gps:
            writer.write_gps(fix)
        for o in w.odom:
            writer.write_odometry(o)
        for s in w.imu:
            writer.write_imu(s)
        for c in w.cmds:
            writer.write_command(c)
        for j, t_s in enumerate(FRAME_TIMES_S):
            # smooth image plus noise, so that JPEG is lossy yet close
            yy, xx = np.mgrid[0:48, 0:64]
            base = 120 + 60 * np.sin(xx / 9.0 + j) * np.cos(yy / 7.0)
            noisy = base[..., None] + [0, 20, 40] + rng.normal(0, 3, (48, 64, 3))
            img = np.clip(noisy, 0, 255).astype(np.uint8)
            w.images.append(img)
            writer.write_image(t_s, img)
            if truth:
                ground = np.zeros((48, 64), bool)
                ground[20 + j :, :] = True
                slope = rng.normal(0, 5, (48, 64)).astype(np.float32)
                slope[~ground] = np.nan
                depth = rng.uniform(1, 50, (48, 64)).astype(np.float32)
                depth[~ground] = np.nan
                ft = FrameTruth(
                    t_s, Pose(np.array([0.1 * j, 0.2, 1.0]), quat_from_euler(0.01 * j, -0.02, 0.3)),
                    ground, ~ground, depth, slope,
                )
                w.truth.append(ft)
                writer.write_truth(ft)
    return w


@pytest.fixture(scope="module")
def png_traverse(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Written]:
    out = tmp_path_factory.mktemp("png") / "trav"
    return out, write_synthetic(out)


def _ns(t_s: float) -> int:
    return START_NS + round(t_s * 1e9)


def _expected_frame(t_s: float) -> int | None:
    """Index of the frame a message at t_s belongs to: the first image with stamp >= the message's."""
    for j, ft in enumerate(FRAME_TIMES_S):
        if _ns(t_s) <= _ns(ft):
            return j
    return None


def test_images_bit_exact_and_frame_metadata(png_traverse: tuple[Path, Written]) -> None:
    out, w = png_traverse
    trav = open_traverse(out)
    assert isinstance(trav, Traverse)
    assert len(trav) == N_FRAMES
    frames = list(trav)
    assert trav.skipped_frames == 0
    assert [f.index for f in frames] == list(range(N_FRAMES))
    for f, img, t_s in zip(frames, w.images, FRAME_TIMES_S, strict=True):
        assert f.image.dtype == np.uint8 and f.image.shape == (48, 64, 3)
        np.testing.assert_array_equal(f.image, img)  # PNG is lossless and RGB stays RGB
        assert abs(f.t_s - t_s) < 1e-9
        assert f.camera == CAMERA
        np.testing.assert_allclose(f.camera_in_base.position_m, MOUNT.position_m, atol=1e-12)
        np.testing.assert_allclose(f.camera_in_base.orientation_wxyz, MOUNT.orientation_wxyz, atol=1e-12)
    assert trav.camera == CAMERA
    assert trav.origin == ORIGIN
    assert trav.start_ns == START_NS
    # the bag path works too
    assert len(open_traverse(out / "bag")) == N_FRAMES


def test_messages_assigned_to_the_right_frames(png_traverse: tuple[Path, Written]) -> None:
    out, w = png_traverse
    frames = list(open_traverse(out))
    for attr, written in (("gps", w.gps), ("odometry", w.odom), ("imu", w.imu), ("commands", w.cmds)):
        got = [(j, round(m.t_s, 6)) for j, f in enumerate(frames) for m in getattr(f, attr)]
        want = [(_expected_frame(m.t_s), round(m.t_s, 6)) for m in written]
        want = [pair for pair in want if pair[0] is not None]
        assert got == want, attr
        n_dropped = sum(_expected_frame(m.t_s) is None for m in written)
        assert n_dropped > 0, attr  # the synthetic traverse has messages after the last image
    # boundary: odometry at exactly an image stamp belongs to that frame, the next one to the next frame
    assert abs(frames[1].odometry[-1].t_s - FRAME_TIMES_S[1]) < 1e-9
    assert frames[2].odometry[0].t_s > FRAME_TIMES_S[1]
    # messages before the first image go to the first frame
    assert frames[0].gps[0].t_s == 0.0 and len(frames[0].odometry) == 3


def test_gps_fixes_round_trip(png_traverse: tuple[Path, Written]) -> None:
    out, w = png_traverse
    trav = open_traverse(out)
    fixes = trav.gps_fixes()
    assert len(fixes) == len(w.gps)
    for got, want in zip(fixes, w.gps, strict=True):
        assert abs(got.t_s - want.t_s) < 1e-9
        assert got.status == want.status
        if want.status < 0:
            assert not got.valid
            assert np.isnan([got.lat_deg, got.lon_deg, got.alt_m]).all()
            assert np.isnan(got.position_enu_m).all()
            continue
        assert got.valid
        assert abs(got.lat_deg - want.lat_deg) < 1e-9 and abs(got.lon_deg - want.lon_deg) < 1e-9
        assert abs(got.alt_m - want.alt_m) < 1e-6
        np.testing.assert_allclose(got.position_enu_m, want.position_enu_m, atol=1e-4)
        np.testing.assert_allclose(
            got.position_enu_m, geodetic_to_enu(got.lat_deg, got.lon_deg, got.alt_m, ORIGIN), atol=1e-9
        )
        np.testing.assert_allclose(got.covariance_enu_m2, want.covariance_enu_m2, rtol=1e-12)
        assert abs(got.hdop - want.hdop) < 1e-9 and abs(got.vdop - want.vdop) < 1e-9


def test_odometry_imu_commands_round_trip(png_traverse: tuple[Path, Written]) -> None:
    out, w = png_traverse
    trav = open_traverse(out)
    odom, imu, cmds = trav.odometry(), trav.imu(), trav.commands()
    assert len(odom) == len(w.odom) and len(imu) == len(w.imu) and len(cmds) == len(w.cmds)
    for got, want in zip(odom, w.odom, strict=True):
        assert abs(got.t_s - want.t_s) < 1e-9
        np.testing.assert_array_equal(got.position_m, want.position_m)
        np.testing.assert_allclose(got.orientation_wxyz, want.orientation_wxyz, atol=1e-15)
        assert got.linear_velocity_mps == want.linear_velocity_mps
        assert got.angular_velocity_radps == want.angular_velocity_radps
    for got, want in zip(imu, w.imu, strict=True):
        assert abs(got.t_s - want.t_s) < 1e-9
        np.testing.assert_array_equal(got.linear_acceleration_mps2, want.linear_acceleration_mps2)
    for got, want in zip(cmds, w.cmds, strict=True):
        assert abs(got.t_s - want.t_s) < 1e-9
        assert (got.linear_mps, got.angular_radps) == (want.linear_mps, want.angular_radps)


def test_ground_truth_round_trip(png_traverse: tuple[Path, Written]) -> None:
    out, w = png_traverse
    truths = list(ground_truth(out))
    assert len(truths) == N_FRAMES
    for got, want in zip(truths, w.truth, strict=True):
        assert abs(got.t_s - want.t_s) < 1e-9
        np.testing.assert_array_equal(got.base_pose.position_m, want.base_pose.position_m)
        np.testing.assert_allclose(
            got.base_pose.orientation_wxyz, want.base_pose.orientation_wxyz, atol=1e-15
        )
        assert got.ground_mask.dtype == np.bool_ and got.slope_deg.dtype == np.float32
        np.testing.assert_array_equal(got.ground_mask, want.ground_mask)
        np.testing.assert_array_equal(got.sky_mask, want.sky_mask)
        np.testing.assert_array_equal(got.slope_deg, want.slope_deg)  # NaN positions equal too
        np.testing.assert_array_equal(got.depth_m, want.depth_m)
        assert np.isnan(got.depth_m).any()
        np.testing.assert_array_equal(got.horizon_rows, want.horizon_rows)


def test_bag_is_valid_rosbag2_mcap(png_traverse: tuple[Path, Written]) -> None:
    out, w = png_traverse
    meta = yaml.safe_load((out / "bag" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap"
    assert (out / "bag" / meta["relative_file_paths"][0]).read_bytes()[:8] == b"\x89MCAP0\r\n"
    with AnyReader([out / "bag"]) as reader:  # embedded definitions only, no default typestore
        topics = {name: info.msgtype for name, info in reader.topics.items()}
        counts = {name: info.msgcount for name, info in reader.topics.items()}
        assert topics == dict(bagmod.TOPIC_TYPES)
        conns = [c for c in reader.connections if c.topic == "/camera/image/compressed"]
        _, _, raw = next(reader.messages(connections=conns))
        assert reader.deserialize(raw, conns[0].msgtype).format == "png"
        conns = [c for c in reader.connections if c.topic == "/camera/camera_info"]
        _, _, raw = next(reader.messages(connections=conns))
        info = reader.deserialize(raw, conns[0].msgtype)
        assert info.distortion_model == "plumb_bob" and not np.any(info.d)
        np.testing.assert_array_equal(info.k.reshape(3, 3), CAMERA.matrix)
        conns = [c for c in reader.connections if c.topic == "/imu"]
        _, _, raw = next(reader.messages(connections=conns))
        imu = reader.deserialize(raw, conns[0].msgtype)
        assert imu.orientation_covariance[0] == -1 and imu.angular_velocity_covariance[0] == -1
        np.testing.assert_allclose(np.diag(imu.linear_acceleration_covariance.reshape(3, 3)), 0.05**2)
        conns = [c for c in reader.connections if c.topic == "/gps/fix"]
        fixes = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]
        assert [f.status.status for f in fixes] == [0, -1, 0, 0]
        assert fixes[0].position_covariance_type == 2  # DIAGONAL_KNOWN
        assert math.isnan(fixes[1].latitude)
    assert counts["/camera/image/compressed"] == N_FRAMES == counts["/camera/camera_info"]
    assert counts["/tf_static"] == 1 and counts["/truth/depth"] == N_FRAMES
    doc = yaml.safe_load((out / "traverse.yaml").read_text())
    assert doc["message_counts"] == counts
    assert doc["simulator"] is True and doc["complete"] is True
    assert doc["origin"] == {"lat_deg": 58.55, "lon_deg": -134.45, "alt_m": 1100.0}
    assert doc["start_ns"] == START_NS and doc["gps_sigma_rated_m"] == SIGMA_M
    assert {k: doc[k] for k in METADATA} == METADATA
    assert open_traverse(out).metadata == doc


def test_jpeg_close_and_no_truth(tmp_path: Path) -> None:
    w = write_synthetic(tmp_path / "jpg", jpeg_quality=95, truth=False)
    trav = open_traverse(tmp_path / "jpg")
    frames = list(trav)
    assert len(frames) == N_FRAMES
    errs = [np.abs(f.image.astype(int) - img.astype(int)) for f, img in zip(frames, w.images, strict=True)]
    assert max(e.mean() for e in errs) < 3.0
    # the red-to-blue ramp of the synthetic image survives: channels are not swapped
    assert all(f.image[..., 2].mean() > f.image[..., 0].mean() + 30 for f in frames)
    assert not trav.has_truth
    assert yaml.safe_load((tmp_path / "jpg" / "traverse.yaml").read_text())["simulator"] is False
    with pytest.raises(ValueError, match="not a simulated traverse"):
        ground_truth(tmp_path / "jpg")


def _writer(out: Path, **kwargs) -> TraverseWriter:
    return TraverseWriter(
        out, origin=ORIGIN, camera=CAMERA, camera_in_base=MOUNT, gps_sigma_m=SIGMA_M, start_ns=START_NS,
        metadata={}, **kwargs,
    )


def test_unwritable_out_dir_and_existing_bag(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(ValueError, match=re.escape(str(blocker / "trav"))):
        _writer(blocker / "trav")
    with _writer(tmp_path / "t") as writer:
        writer.write_image(0.0, np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(ValueError, match=r"bag exists"):
        _writer(tmp_path / "t")
    with _writer(tmp_path / "t", overwrite=True) as writer:
        for t_s in (0.0, 0.2):
            writer.write_image(t_s, np.full((48, 64, 3), 7, np.uint8))
    assert len(open_traverse(tmp_path / "t")) == 2


def test_bad_inputs_rejected(tmp_path: Path) -> None:
    with _writer(tmp_path / "t") as writer:
        with pytest.raises(ValueError, match=r"\(48, 64, 3\) uint8"):
            writer.write_image(0.0, np.zeros((48, 64), np.uint8))
        with pytest.raises(ValueError, match=r"\(48, 64, 3\) uint8"):
            writer.write_image(0.0, np.zeros((48, 64, 3), np.float32))
        with pytest.raises(ValueError, match="finite"):
            writer.write_image(math.nan, np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="jpeg_quality"):
        _writer(tmp_path / "u", jpeg_quality=0)
    with pytest.raises(ValueError, match="'format'"):
        TraverseWriter(
            tmp_path / "u", origin=ORIGIN, camera=CAMERA, camera_in_base=MOUNT, gps_sigma_m=1.0,
            start_ns=0, metadata={"format": "mine"},
        )
    assert not (tmp_path / "u").exists()  # rejected before anything was written


def test_writer_closes_on_exception(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError):
        with _writer(tmp_path / "t") as writer:
            writer.write_image(0.0, np.zeros((48, 64, 3), np.uint8))
            writer.write_image(0.2, np.zeros((48, 64, 3), np.uint8))
            raise RuntimeError("simulator crashed")
    assert len(list(open_traverse(tmp_path / "t"))) == 2


def _copy_bag_corrupting(src: Path, dst: Path, corrupt: dict[int, bytes]) -> None:
    """Copy a bag message by message, replacing the raw data of the image messages numbered in ``corrupt``."""
    typestore = get_typestore(Stores.ROS2_JAZZY)
    writer = Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    with AnyReader([src]) as reader:
        conns = {
            c.id: writer.add_connection(c.topic, c.msgtype, typestore=typestore) for c in reader.connections
        }
        n_image = 0
        for conn, ns, raw in reader.messages():
            if conn.topic == "/camera/image/compressed":
                if n_image in corrupt:
                    raw = corrupt[n_image]
                n_image += 1
            writer.write(conns[conn.id], ns, raw)
    writer.close()


def test_corrupt_images_skipped_and_counted(png_traverse: tuple[Path, Written], tmp_path: Path) -> None:
    out, w = png_traverse
    typestore = get_typestore(Stores.ROS2_JAZZY)
    t = typestore.types
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](*divmod(_ns(FRAME_TIMES_S[3]), 1_000_000_000)), frame_id="x"
    )
    bad_png = t["sensor_msgs/msg/CompressedImage"](
        header=header, format="png", data=np.frombuffer(b"\x89PNG\r\n\x1a\n garbage", np.uint8)
    )
    corrupt = {
        3: typestore.serialize_cdr(bad_png, "sensor_msgs/msg/CompressedImage"),  # undecodable PNG
        7: b"\x00\x01\x00\x00\xff",  # not even a CDR CompressedImage
    }
    dst = tmp_path / "corrupt"
    dst.mkdir()
    (dst / "traverse.yaml").write_text((out / "traverse.yaml").read_text())
    _copy_bag_corrupting(out / "bag", dst / "bag", corrupt)
    trav = open_traverse(dst)
    assert len(trav) == N_FRAMES
    frames = []
    for f in trav:  # the counter is updated while iterating
        frames.append(f)
        assert trav.skipped_frames == (f.index > 3) + (f.index > 7)
    assert trav.skipped_frames == 2
    assert [f.index for f in frames] == [0, 1, 2, 4, 5, 6, 8, 9, 10, 11]
    for f in frames:
        np.testing.assert_array_equal(f.image, w.images[f.index])
    # the skipped frames' messages go to the next delivered frame
    by_index = {f.index: f for f in frames}
    want = [round(m.t_s, 9) for m in w.odom if _expected_frame(m.t_s) in (3, 4)]
    assert [round(m.t_s, 9) for m in by_index[4].odometry] == want
    assert len(want) == 8


def test_not_a_traverse(tmp_path: Path, png_traverse: tuple[Path, Written]) -> None:
    with pytest.raises(ValueError, match=f"{re.escape(str(tmp_path))}.*not a traverse"):
        open_traverse(tmp_path)
    with pytest.raises(ValueError, match="not a traverse"):
        open_traverse(tmp_path / "missing")
    # a rosbag2 directory without a camera topic: the topic is named
    typestore = get_typestore(Stores.ROS2_JAZZY)
    t = typestore.types
    writer = Writer(tmp_path / "nocam" / "bag", version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conn = writer.add_connection("/cmd_vel", "geometry_msgs/msg/TwistStamped", typestore=typestore)
    vec = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    msg = t["geometry_msgs/msg/TwistStamped"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id=""
        ),
        twist=t["geometry_msgs/msg/Twist"](linear=vec, angular=vec),
    )
    writer.write(conn, 1_000_000_000, typestore.serialize_cdr(msg, "geometry_msgs/msg/TwistStamped"))
    writer.close()
    with pytest.raises(ValueError, match="/camera/image/compressed"):
        open_traverse(tmp_path / "nocam")


_KILLED_RECORDER = """
import os, sys
import numpy as np
from arcticnav.io import TraverseWriter
from arcticnav.types import CameraModel, GeodeticOrigin, Pose
rng = np.random.default_rng(1)
w = TraverseWriter(sys.argv[1], origin=GeodeticOrigin(58.55, -134.45, 1100.0),
                   camera=CameraModel(320, 240, 300.0, 300.0, 159.5, 119.5),
                   camera_in_base=Pose(np.zeros(3), np.array([1.0, 0, 0, 0])), gps_sigma_m=5.0,
                   start_ns=10**18, metadata={})  # zstd chunks, as the recorder writes them
for j in range(12):  # ~230 kB of noise per PNG: rosbags closes a 1 MiB chunk every ~5 frames
    w.write_image(0.2 * j, rng.integers(0, 256, (240, 320, 3), dtype=np.uint8))
os._exit(9)  # killed: no close, no flush of Python's buffers
"""


def test_killed_recording_is_recovered(tmp_path: Path) -> None:
    out = tmp_path / "killed"
    src_dir = Path(bagmod.__file__).resolve().parents[2]
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(_KILLED_RECORDER), str(out)],
        env={"PYTHONPATH": str(src_dir), "PATH": "/usr/bin:/bin"}, capture_output=True, timeout=60,
    )
    assert proc.returncode == 9, proc.stderr.decode()
    assert not (out / "bag" / "metadata.yaml").exists()
    with pytest.raises(ValueError, match="recover_traverse"):
        open_traverse(out)
    n = bagmod.recover_traverse(out)
    assert n > 0
    trav = open_traverse(out)
    frames = list(trav)
    assert 4 <= len(frames) < 12 and trav.skipped_frames == 0
    rng = np.random.default_rng(1)
    for f in frames:  # the recovered frames are the first ones written, intact
        np.testing.assert_array_equal(f.image, rng.integers(0, 256, (240, 320, 3), dtype=np.uint8))
    assert [f.index for f in frames] == list(range(len(frames)))
    doc = yaml.safe_load((out / "traverse.yaml").read_text())
    assert doc["recovered"] is True and doc["message_counts"]["/camera/image/compressed"] == len(frames)
    assert (out / "bag.interrupted").is_dir()
    assert bagmod.recover_traverse(out) == 0  # already readable: nothing to do
