"""Association by track id (LocalizationConfig.association = "track") in the particle filter."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from arcticnav.config import LocalizationConfig
from arcticnav.geometry import quat_from_euler, quat_to_matrix
from arcticnav.localization import localize
from arcticnav.localization.association import track_candidates
from arcticnav.localization.particle_filter import ParticleFilter
from arcticnav.types import CameraModel, Frame, Odometry, Pose
from arcticnav.vision.features import Features
from arcticnav.vision.tracks import Tracks

CAMERA = CameraModel.from_fovy(640, 480, 45.0)
CAMERA_IN_BASE = Pose(
    np.array([0.3, 0.0, 0.24]),
    np.array([0.4545194776720437, -0.541675220419702, 0.541675220419702, -0.4545194776720437]),
)
BASE_HEIGHT_M = 0.16
NOISELESS = {"initial_roll_pitch_sigma_deg": 0.0, "sigma_v_mps": 0.0, "sigma_v_frac": 0.0, "sigma_w_radps": 0.0,
             "sigma_position_m": 0.0, "sigma_attitude_rad": 0.0, "odometry_scale_sigma_frac": 0.0,
             "odometry_scale_walk_frac": 0.0, "sigma_w_frac": 0.0, "drift_sigma_m_per_sqrt_m": 0.0,
             "drift_sigma_min_m": 0.0, "drift_yaw_sigma_rad_per_sqrt_m": 0.0}


def _drive(rng, frames=12, speed_mps=1.0, camera_hz=2.0):
    """Straight drive over flat ground strewn with points: (frames, per-frame (pixels, point ids), points).

    Every frame sees all points in view, in a new random order (feature index != point index), so association
    must go by the ids; the id of a point is its index.
    """
    points = np.column_stack([rng.uniform(1.0, 40.0, 400), rng.uniform(-12.0, 12.0, 400), np.zeros(400)])
    r_wc = quat_to_matrix(CAMERA_IN_BASE.orientation_wxyz)  # level rover heading east
    out, seen = [], []
    dt = 0.05
    per_frame = round(1.0 / (camera_hz * dt))
    odo = []
    for k in range(frames * per_frame + 1):
        t = k * dt
        x = speed_mps * t
        odo.append(Odometry(t, np.array([x, 0.0, 0.0]), quat_from_euler(0, 0, 0), speed_mps, 0.0))
        if k % per_frame:
            continue
        cam = np.array([x, 0.0, BASE_HEIGHT_M]) + CAMERA_IN_BASE.position_m
        pc = (points - cam) @ r_wc
        z = np.where(pc[:, 2] > 0.3, pc[:, 2], np.inf)
        uv = np.column_stack([CAMERA.fx_px * pc[:, 0] / z + CAMERA.cx_px, CAMERA.fy_px * pc[:, 1] / z + CAMERA.cy_px])
        ok = np.flatnonzero(np.isfinite(z) & np.all((uv > 5) & (uv < [CAMERA.width_px - 6, CAMERA.height_px - 6]), axis=1))
        ok = rng.permutation(ok)  # a track lives while its point is in view
        out.append(Frame(len(out), t, np.zeros((8, 8, 3), np.uint8), CAMERA, CAMERA_IN_BASE, [], odo, []))
        seen.append((uv[ok], ok.astype(np.int64)))
        odo = []
    return out, seen, points


def _features(uv, rng=None):
    """Features without appearance (as the tracker gives), or with fresh random descriptors per frame
    (as snow grain re-detected in every frame looks to a descriptor matcher)."""
    if rng is None:
        return Features(uv, np.zeros((len(uv), 0), np.uint8), cv2.NORM_HAMMING)
    return Features(uv, rng.integers(0, 256, (len(uv), 32), dtype=np.uint8), cv2.NORM_HAMMING)


def _filter(config):
    return ParticleFilter(config, CAMERA, CAMERA_IN_BASE, rng=np.random.default_rng(0),
                          initial_position_m=np.array([0.0, 0.0, BASE_HEIGHT_M]), initial_position_cov_m2=np.eye(3) * 1e-8,
                          initial_orientation_wxyz=quat_from_euler(0, 0, 0), initial_attitude_sigma_rad=np.zeros(3))


CONFIG = LocalizationConfig(particles=8, accelerometer=False, gps_fusion="weight", compass={"enabled": False},
                            max_new_landmarks=300, **NOISELESS)


def test_track_candidates_are_the_features_of_the_slots_tracks():
    slots = np.array([5, 9, -1, 7, 3])
    alive = np.array([True, True, True, False, True])
    cand = track_candidates(slots, alive, np.array([7, 9, 3, 11]))
    np.testing.assert_array_equal(cand[:, 0], [-1, 1, -1, -1, 2])  # dead slot 7 and the -1 slot get none
    assert cand.shape == (5, 1)
    np.testing.assert_array_equal(track_candidates(slots, alive, np.array([], dtype=np.int64)), -np.ones((5, 1)))
    with pytest.raises(ValueError):
        track_candidates(slots, alive, np.array([7, 7]))
    with pytest.raises(ValueError):
        track_candidates(slots, alive[:3], np.array([7]))


def test_association_by_track_id_links_each_landmark_to_its_own_track():
    rng = np.random.default_rng(0)
    frames, seen, points = _drive(rng)
    pf = _filter(CONFIG)
    associated = []
    for frame, (uv, ids) in zip(frames, seen):
        est = pf.step(frame, _features(uv), None, ids)
        associated.append(est.associated)
        hit = pf._buffers["feature"] >= 0
        pn, ps = np.nonzero(hit)
        if pn.size:
            # every association joins a landmark to the feature of the track that created it
            np.testing.assert_array_equal(ids[pf._buffers["feature"][pn, ps]], pf.slot_track_ids[ps])
        # at most one live landmark per track
        live = pf.slot_track_ids[pf.slot_alive]
        assert len(np.unique(live)) == len(live)
    assert associated[0] == 0
    assert np.median(associated[2:]) > 60  # the tracks that stay in view are re-associated frame after frame
    # noiseless: the pose stays exact and the landmarks sit on their points
    np.testing.assert_allclose(est.position_m, [0.5 * (len(frames) - 1), 0.0, BASE_HEIGHT_M], atol=1e-3)
    lm = pf.landmark_map()
    near = lm.initial_range_m < 15
    assert near.sum() > 20
    track_of = dict(zip(pf.slot_ids.tolist(), pf.slot_track_ids.tolist()))
    alive_ids = [i for i in lm.ids[near] if i in track_of]
    est_pos = lm.position_m[near][np.isin(lm.ids[near], alive_ids)]
    true_pos = points[[track_of[i] for i in alive_ids]]
    assert len(alive_ids) > 20 and np.median(np.linalg.norm(est_pos - true_pos, axis=1)) < 0.05


def test_descriptors_of_re_detected_grain_do_not_associate_but_tracks_do():
    """The reason for the tracker: features re-detected with new descriptors in every frame (snow grain
    0.5 m apart) find their landmarks by track id, not by descriptor."""
    rng = np.random.default_rng(1)
    frames, seen, _ = _drive(rng, frames=8)
    by_track, by_descriptor = _filter(CONFIG), _filter(CONFIG.model_copy(update={"association": "descriptor"}))
    a_track, a_desc = [], []
    for frame, (uv, ids) in zip(frames, seen):
        a_track.append(by_track.step(frame, _features(uv), None, ids).associated)
        a_desc.append(by_descriptor.step(frame, _features(uv, rng)).associated)
    assert np.mean(a_track[2:]) > 50
    assert np.mean(a_desc[2:]) < 0.1 * np.mean(a_track[2:])


def test_the_gate_still_rejects_a_track_that_jumped_and_lost_tracks_end_their_landmarks():
    rng = np.random.default_rng(2)
    frames, seen, _ = _drive(rng, frames=4)
    pf = _filter(CONFIG)
    for frame, (uv, ids) in zip(frames[:3], seen[:3]):
        pf.step(frame, _features(uv), None, ids)
    uv, ids = seen[3]
    live = set(pf.slot_track_ids[pf.slot_alive].tolist())
    have = [j for j, t in enumerate(ids) if t in live]
    jumped, dropped = have[0], have[1]
    moved = uv.copy()
    moved[jumped] += [40.0, -30.0]  # a mistrack, 50 px from where its landmark is predicted
    keep = np.ones(len(ids), dtype=bool)
    keep[dropped] = False  # a track the tracker lost
    archived = pf.archived_count
    pf.step(frames[3], _features(moved[keep]), None, ids[keep])
    feature_of_slot = pf._buffers["feature"]
    slot_jumped = np.flatnonzero(pf.slot_alive & (pf.slot_track_ids == ids[jumped]))
    assert slot_jumped.size == 1 and np.all(feature_of_slot[:, slot_jumped[0]] == -1)  # gated out
    assert not np.any(pf.slot_alive & (pf.slot_track_ids == ids[dropped]))  # ended with its track
    assert pf.archived_count > archived
    assert (feature_of_slot >= 0).sum(axis=1).min() > 30  # the others still associate


def test_a_frame_without_tracks_ends_every_landmark_and_keeps_the_pose_finite():
    rng = np.random.default_rng(3)
    frames, seen, _ = _drive(rng, frames=4)
    pf = _filter(CONFIG)
    for frame, (uv, ids) in zip(frames[:3], seen[:3]):
        pf.step(frame, _features(uv), None, ids)
    assert pf.slot_alive.any()
    est = pf.step(frames[3], _features(np.zeros((0, 2))), None, np.zeros(0, dtype=np.int64))
    assert not pf.slot_alive.any() and np.all(np.isfinite(est.position_m))
    with pytest.raises(ValueError):
        pf.step(frames[3], _features(np.zeros((2, 2))), None, np.zeros(3, dtype=np.int64))


def test_localize_takes_tracks_from_the_front_end():
    rng = np.random.default_rng(4)
    frames, seen, _ = _drive(rng, frames=8)
    lut = {f.index: Tracks(_features(uv), ids, np.zeros(len(ids), np.int32)) for f, (uv, ids) in zip(frames, seen)}
    cfg = LocalizationConfig(particles=8, accelerometer=False, initial_yaw_deg=0.0, initial_yaw_sigma_deg=1e-3,
                             initial_position_enu_m=(0.0, 0.0, BASE_HEIGHT_M), initial_position_sigma_m=1e-4,
                             compass={"enabled": False}, **NOISELESS)
    result = localize(frames, cfg, rng=np.random.default_rng(0), features_of=lambda f: lut[f.index])
    assert np.median(result.diagnostics["associated"][2:]) > 30
    assert np.all(np.isfinite(result.trajectory.position_m))
