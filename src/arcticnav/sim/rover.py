"""SnoMote Mk2-like rover for MuJoCo: body, treads, forward camera, accelerometer site.

The Mk2 (thesis 2.1.2) is a 1/10-scale snowmobile with a dual rear tread and steering skis; here it is
a skid-steered body whose two treads are each approximated by a row of spherical road wheels on hinge
joints, driven by velocity servos. Contact physics between the wheels and the terrain heightfield gives
real roll, pitch and slip. The rover's geoms sit in geom group 3, which the camera render hides.

Frames: body (``base_link``) x forward, y left, z up, origin at the chassis centre. Camera: OpenCV
optical frame (x right, y down, z forward) mounted ``forward_m`` ahead of the centre, pitched down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from arcticnav.config import CameraConfig, RoverConfig
from arcticnav.geometry import matrix_to_quat
from arcticnav.types import Pose

ROVER_GEOM_GROUP = 3


def ride_height_m(rover: RoverConfig) -> float:
    """Height of the chassis centre above flat ground at rest [m] (wheel axles at the chassis floor)."""
    return rover.wheel_radius_m + rover.body_height_m / 2.0


def camera_in_base(camera: CameraConfig, rover: RoverConfig) -> Pose:
    """The ``base_link -> camera_optical`` mounting: optical axes as columns in body coordinates."""
    p = np.radians(camera.pitch_down_deg)
    right = np.array([0.0, -1.0, 0.0])
    forward = np.array([np.cos(p), 0.0, -np.sin(p)])
    down = np.cross(forward, right)
    rotation = np.column_stack([right, down, forward])
    position = np.array([camera.forward_m, 0.0, camera.height_m - ride_height_m(rover)])
    return Pose(position, matrix_to_quat(rotation))


def wheel_offsets_m(rover: RoverConfig) -> NDArray[np.float64]:
    """(2 * n, 3) wheel centres in the body frame, left side first, front to back."""
    n = rover.wheels_per_side
    xs = np.linspace(0.5 * rover.length_m - rover.wheel_radius_m, -0.5 * rover.length_m + rover.wheel_radius_m, n)
    y = 0.5 * rover.width_m - 0.03
    z = -0.5 * rover.body_height_m
    return np.array([[x, side * y, z] for side in (1.0, -1.0) for x in xs])


def rover_mjcf(rover: RoverConfig, camera: CameraConfig, *, pos_m: NDArray, yaw_rad: float) -> tuple[str, str, str]:
    """MJCF snippets ``(body, actuators, sensors)`` of the rover placed at ``pos_m`` facing ``yaw_rad``."""
    wheel_mass = 0.25
    body_mass = rover.mass_kg - wheel_mass * 2 * rover.wheels_per_side
    half = (0.5 * rover.length_m, 0.5 * rover.width_m - 0.05, 0.5 * rover.body_height_m)
    p = np.radians(camera.pitch_down_deg)
    cam = camera_in_base(camera, rover).position_m
    g = ROVER_GEOM_GROUP
    wheels = []
    actuators = []
    for k, (x, y, z) in enumerate(wheel_offsets_m(rover)):
        side = "l" if y > 0 else "r"
        name = f"wheel_{side}{k % rover.wheels_per_side}"
        wheels.append(
            f'<body name="{name}" pos="{x:.4f} {y:.4f} {z:.4f}">'
            f'<joint name="{name}" type="hinge" axis="0 1 0" damping="0.01"/>'
            f'<geom type="sphere" size="{rover.wheel_radius_m}" mass="{wheel_mass}" group="{g}" '
            f'friction="{rover.friction} 0.02 0.001" condim="3" rgba="0.1 0.1 0.1 1"/></body>'
        )
        actuators.append(
            f'<velocity name="{name}" joint="{name}" kv="3" ctrlrange="-40 40" forcerange="-4 4"/>'
        )
    qw, qz = np.cos(yaw_rad / 2.0), np.sin(yaw_rad / 2.0)
    body = (
        f'<body name="rover" pos="{pos_m[0]:.4f} {pos_m[1]:.4f} {pos_m[2]:.4f}" quat="{qw:.6f} 0 0 {qz:.6f}">'
        '<freejoint name="rover_root"/>'
        f'<geom name="chassis" type="box" size="{half[0]} {half[1]} {half[2]}" mass="{body_mass:.3f}" '
        f'group="{g}" rgba="0.8 0.2 0.1 1" friction="0.3 0.01 0.001"/>'
        '<site name="imu" pos="0 0 0"/>'
        f'<camera name="front" pos="{cam[0]:.4f} 0 {cam[2]:.4f}" fovy="{camera.fovy_deg}" '
        f'xyaxes="0 -1 0 {np.sin(p):.6f} 0 {np.cos(p):.6f}"/>'
        + "".join(wheels)
        + "</body>"
    )
    sensors = '<accelerometer name="accel" site="imu"/>'
    return body, "".join(actuators), sensors


@dataclass(frozen=True)
class TrackDrive:
    """Skid-steer kinematics: (v, omega) to left/right track speeds and wheel rates."""

    track_m: float
    wheel_radius_m: float

    def wheel_rates(self, v_mps: float, omega_radps: float) -> tuple[float, float]:
        """Left and right wheel angular rates [rad/s] for a body speed and yaw rate."""
        left = (v_mps - 0.5 * omega_radps * self.track_m) / self.wheel_radius_m
        right = (v_mps + 0.5 * omega_radps * self.track_m) / self.wheel_radius_m
        return left, right
