"""SnoMote Mk2-like rover for MuJoCo: body, treads, forward camera, accelerometer site.

The Mk2 (thesis 2.1.2) is a 1/10-scale snowmobile with a dual rear tread and steering skis; here it is
a skid-steered body whose two treads are each a row of free-rolling spherical road wheels (the contact
with the terrain heightfield: support, roll, pitch, lateral grip) plus a traction force along the body
x axis at each tread, applied by a speed servo and limited to what friction can transmit
(``friction * weight / 2`` per tread). When the limit is reached (steep climbs, hard turns) the rover
slips: the tracks keep their commanded speed, the body does not. (Driving the road wheels themselves
through MuJoCo's soft contact friction was tried first: skid-steer turning then reached only 10-25 %
of the commanded yaw rate, erratically.) The rover's geoms sit in geom group 3, which the camera
render hides.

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
    xs = np.linspace(0.5 * rover.wheelbase_m, -0.5 * rover.wheelbase_m, n)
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
    n = rover.wheels_per_side
    wheels = []
    for k, (x, y, z) in enumerate(wheel_offsets_m(rover)):
        name = f"wheel_{'l' if y > 0 else 'r'}{k % n}"
        wheels.append(
            f'<body name="{name}" pos="{x:.4f} {y:.4f} {z:.4f}">'
            f'<joint name="{name}" type="hinge" axis="0 1 0" damping="0.002"/>'
            f'<geom type="sphere" size="{rover.wheel_radius_m}" mass="{wheel_mass}" group="{g}" '
            f'friction="{rover.lateral_friction} 0.02 0.001" condim="3" priority="1" rgba="0.1 0.1 0.1 1"/></body>'
        )
    y_tread = wheel_offsets_m(rover)[0, 1]
    z_tread = -0.5 * rover.body_height_m
    sites = "".join(
        f'<site name="tread_{side}" pos="0 {sign * y_tread:.4f} {z_tread:.4f}"/>' for side, sign in (("l", 1), ("r", -1))
    )
    actuators = "".join(
        f'<general name="tread_{side}" site="tread_{side}" gear="1 0 0 0 0 0" ctrllimited="false"/>'
        for side in ("l", "r")
    )
    qw, qz = np.cos(yaw_rad / 2.0), np.sin(yaw_rad / 2.0)
    body = (
        f'<body name="rover" pos="{pos_m[0]:.4f} {pos_m[1]:.4f} {pos_m[2]:.4f}" quat="{qw:.6f} 0 0 {qz:.6f}">'
        '<freejoint name="rover_root"/>'
        f'<geom name="chassis" type="box" size="{half[0]} {half[1]} {half[2]}" mass="{body_mass:.3f}" '
        f'group="{g}" rgba="0.8 0.2 0.1 1" friction="0.3 0.01 0.001"/>'
        '<site name="imu" pos="0 0 0"/>' + sites +
        f'<camera name="front" pos="{cam[0]:.4f} 0 {cam[2]:.4f}" fovy="{camera.fovy_deg}" '
        f'xyaxes="0 -1 0 {np.sin(p):.6f} 0 {np.cos(p):.6f}"/>'
        + "".join(wheels)
        + "</body>"
    )
    sensors = '<accelerometer name="accel" site="imu"/>'
    return body, actuators, sensors


@dataclass(frozen=True)
class TrackDrive:
    """Skid-steer drive: (v, omega) commands to track speeds and traction forces.

    The two track motors hold their commanded speeds (what the encoders report). The traction each
    tread transmits comes from a servo on the body's forward speed and yaw rate, clipped to
    ``traction_limit_n`` per tread, which is where the rover starts to slip.
    """

    track_m: float
    mass_kg: float
    yaw_inertia_kgm2: float
    traction_limit_n: float
    response_s: float = 0.01
    integral_s: float = 0.05

    def track_speeds(self, v_mps: float, omega_radps: float) -> tuple[float, float]:
        """Left and right track surface speeds [m/s] for a body speed and yaw rate."""
        return v_mps - 0.5 * omega_radps * self.track_m, v_mps + 0.5 * omega_radps * self.track_m

    def traction(
        self,
        v_cmd_mps: float,
        omega_cmd_radps: float,
        v_mps: float,
        omega_radps: float,
        integral: tuple[float, float] = (0.0, 0.0),
    ) -> tuple[float, float, bool]:
        """Left and right tread forces [N] along body x driving the body towards the command.

        A PI servo: ``integral`` holds the time integrals of the speed [m] and yaw-rate [rad] errors,
        so rolling resistance and the wheels' lateral friction leave no steady error while traction
        lasts. The third value says whether a tread hit the traction limit (the caller then stops
        integrating: no wind-up).
        """
        e_v = v_cmd_mps - v_mps + integral[0] / self.integral_s
        e_w = omega_cmd_radps - omega_radps + integral[1] / self.integral_s
        force = self.mass_kg * e_v / self.response_s
        moment = self.yaw_inertia_kgm2 * e_w / self.response_s
        left = 0.5 * force - moment / self.track_m
        right = 0.5 * force + moment / self.track_m
        limit = self.traction_limit_n
        saturated = abs(left) > limit or abs(right) > limit
        return max(-limit, min(limit, left)), max(-limit, min(limit, right)), saturated


def track_drive(rover: RoverConfig, gravity_mps2: float = 9.81) -> TrackDrive:
    """The drive of a rover configuration (yaw inertia of a uniform box of the rover's footprint)."""
    inertia = rover.mass_kg * (rover.length_m**2 + rover.width_m**2) / 12.0
    return TrackDrive(
        track_m=2.0 * abs(wheel_offsets_m(rover)[0, 1]), mass_kg=rover.mass_kg, yaw_inertia_kgm2=inertia,
        traction_limit_n=0.5 * rover.friction * rover.mass_kg * gravity_mps2,
    )
