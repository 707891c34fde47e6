"""Rover physics on known terrain: the drive follows commands, roll and pitch come from contact."""

from __future__ import annotations

import numpy as np
import pytest

from arcticnav.config import CameraConfig, RoverConfig, TextureConfig, weather_preset
from arcticnav.geometry import quat_to_euler, quat_to_matrix
from arcticnav.sim.terrain import Site, Terrain
from arcticnav.sim.world import World
from arcticnav.types import MENDENHALL


def _world(dzdx: float = 0.0, dzdy: float = 0.0, *, yaw: float = 0.0) -> World:
    drivable = Terrain.plane(dzdx=dzdx, dzdy=dzdy, size_m=120.0, cell_m=1.0, origin=MENDENHALL)
    xs = np.arange(-2000.0, 2000.1, 100.0)
    background = Terrain(np.full((xs.size, xs.size), -100.0), xs[0], xs[0], 100.0, MENDENHALL, "low")
    world = World(
        Site(drivable, background, "plane"), weather=weather_preset("overcast"), camera=CameraConfig(),
        rover=RoverConfig(), textures_cfg=TextureConfig(size_px=256), start_yaw_rad=yaw,
    )
    world.settle(1.0)
    return world


def _drive(world: World, v: float, omega: float, seconds: float) -> tuple[float, float]:
    """Mean forward speed and yaw rate over the second half of a run at a constant command."""
    world.command(v, omega)
    world.step(int(seconds / 2 / 0.002))
    p0, y0 = world.base_pose().position_m, quat_to_euler(world.base_pose().orientation_wxyz)[2]
    world.step(int(seconds / 2 / 0.002))
    p1, y1 = world.base_pose().position_m, quat_to_euler(world.base_pose().orientation_wxyz)[2]
    dyaw = (y1 - y0 + np.pi) % (2 * np.pi) - np.pi
    return float(np.linalg.norm(p1[:2] - p0[:2]) / (seconds / 2)), float(dyaw / (seconds / 2))


def test_straight_drive_follows_speed_and_heading():
    world = _world(yaw=0.5)
    speed, yaw_rate = _drive(world, 0.6, 0.0, 6.0)
    assert speed == pytest.approx(0.6, rel=0.03)
    assert abs(yaw_rate) < 0.01
    heading = quat_to_euler(world.base_pose().orientation_wxyz)[2]
    assert heading == pytest.approx(0.5, abs=0.02)


@pytest.mark.parametrize("omega", [0.3, -0.3])
def test_turning_reaches_most_of_the_command(omega):
    speed, yaw_rate = _drive(_world(), 0.5, omega, 6.0)
    assert np.sign(yaw_rate) == np.sign(omega)
    assert 0.5 * abs(omega) < abs(yaw_rate) <= 1.05 * abs(omega)
    assert speed > 0.4


@pytest.mark.parametrize(("dzdx", "dzdy"), [(0.0, 0.15), (0.12, 0.0)])
def test_roll_and_pitch_come_from_the_terrain(dzdx, dzdy):
    # Facing east (+x): a slope in y rolls the body, a slope in x pitches it.
    world = _world(dzdx, dzdy)
    roll, pitch, _ = quat_to_euler(world.base_pose().orientation_wxyz)
    assert roll == pytest.approx(np.arctan(dzdy), abs=np.radians(0.5))
    assert pitch == pytest.approx(-np.arctan(dzdx), abs=np.radians(0.5))


def test_accelerometer_at_rest_reads_gravity_in_body_frame():
    world = _world(0.0, 0.15)
    world.command(0.0, 0.0)
    samples = []
    for _ in range(50):
        world.step(10)
        samples.append(world.specific_force_body())
    f = np.mean(samples, axis=0)
    r = quat_to_matrix(world.base_pose().orientation_wxyz)
    assert np.allclose(f, r.T @ np.array([0.0, 0.0, 9.81]), atol=0.05)


def test_start_outside_terrain_is_rejected():
    drivable = Terrain.plane(dzdx=0.0, dzdy=0.0, size_m=60.0, cell_m=1.0, origin=MENDENHALL)
    with pytest.raises(ValueError, match="outside"):
        World(
            Site(drivable, drivable, "small"), weather=weather_preset("overcast"), camera=CameraConfig(),
            rover=RoverConfig(), textures_cfg=TextureConfig(size_px=256), start_xy_m=(100.0, 0.0),
        )


@pytest.mark.parametrize("omega", [0.05, 0.15])
def test_gentle_turns_reach_the_command(omega):
    # Path following needs small yaw rates: the servo's integral term leaves no steady error there.
    speed, yaw_rate = _drive(_world(), 0.6, omega, 6.0)
    assert yaw_rate == pytest.approx(omega, rel=0.1)
    assert speed == pytest.approx(0.6, rel=0.05)
