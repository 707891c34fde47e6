"""Data association of image features with predicted landmarks (thesis 4.3.6, eq 47).

A feature is a candidate for a landmark when it lies inside the ``gate_sigma`` ellipse of the
landmark's predicted measurement (``d^2 <= gate_sigma^2`` in the Mahalanobis metric of ``Z``); among the
candidates the one with the smallest descriptor distance is chosen. Each feature goes to at most one
landmark per particle (the lower descriptor distance, then the lower ``d^2``, wins).

For speed the descriptor distances are computed once per frame, for landmark *slots* shared by all
particles (a slot remembers the descriptor of the feature that created it), and each slot keeps its
``k`` nearest features in descriptor space; the gate is then evaluated per particle on those ``k``
only. With ``k`` of a few this equals the thesis's gate-then-descriptor rule unless more than ``k``
features resemble a landmark better than the right one does.

With a feature tracker (:mod:`arcticnav.vision.tracks`) the descriptor step is replaced by the track
id: a landmark's only candidate is the feature of the track that created it (:func:`track_candidates`),
and the same gate and eq 47 decide whether it is associated in each particle.
"""

from __future__ import annotations

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: Default "too different" descriptor distances: 0.6 of the typical scale of each norm.
DEFAULT_MAX_DISTANCE = {cv2.NORM_L2: 300.0, cv2.NORM_HAMMING: 80.0}


def descriptor_distances(a: NDArray, b: NDArray, norm: int) -> FloatArray:
    """(A, B) distances between two descriptor sets (rows), L2 or Hamming (``cv2.NORM_*``)."""
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"descriptor sets must be (A, D) and (B, D), got {a.shape} and {b.shape}")
    if norm == cv2.NORM_HAMMING:
        if a.dtype != np.uint8 or b.dtype != np.uint8:
            raise ValueError("Hamming descriptors must be uint8")
        bits_a = np.unpackbits(a, axis=1).astype(np.float32)
        bits_b = np.unpackbits(b, axis=1).astype(np.float32)
        return (bits_a @ (1.0 - bits_b).T + (1.0 - bits_a) @ bits_b.T).astype(np.float64)
    if norm == cv2.NORM_L2:
        fa = a.astype(np.float32)
        fb = b.astype(np.float32)
        d2 = np.sum(fa * fa, axis=1)[:, None] + np.sum(fb * fb, axis=1)[None, :] - 2.0 * (fa @ fb.T)
        return np.sqrt(np.maximum(d2, 0.0)).astype(np.float64)
    raise ValueError(f"unsupported descriptor norm {norm}; expected cv2.NORM_L2 or cv2.NORM_HAMMING")


def nearest_candidates(
    distances: FloatArray, k: int, *, max_distance: float
) -> tuple[IntArray, FloatArray]:
    """The ``k`` nearest columns per row of an (A, B) distance matrix, nearest first.

    Returns (A, k) column indices (-1 where fewer than ``k`` are within ``max_distance``) and their
    distances (inf there).
    """
    idx = np.full((distances.shape[0], k), -1, dtype=np.intp)
    dist = np.full((distances.shape[0], k), np.inf)
    _k_nearest(np.ascontiguousarray(distances, dtype=np.float64), float(max_distance), idx, dist)
    return idx, dist


@numba.njit(cache=True)
def _k_nearest(distances, max_distance, idx, dist):  # pragma: no cover - compiled
    """Insertion top-k of each row (ties keep the lower column), in place on -1/inf initialised rows."""
    k = idx.shape[1]
    for a in range(distances.shape[0]):
        for b in range(distances.shape[1]):
            d = distances[a, b]
            if d > max_distance or d >= dist[a, k - 1]:
                continue
            pos = k - 1
            while pos > 0 and dist[a, pos - 1] > d:
                dist[a, pos] = dist[a, pos - 1]
                idx[a, pos] = idx[a, pos - 1]
                pos -= 1
            dist[a, pos] = d
            idx[a, pos] = b


def _nearest_candidates_numpy(
    distances: FloatArray, k: int, *, max_distance: float
) -> tuple[IntArray, FloatArray]:
    """Reference implementation of :func:`nearest_candidates` (argpartition)."""
    a, b = distances.shape
    k_eff = min(k, b)
    if k_eff == 0:
        return np.full((a, k), -1, dtype=np.intp), np.full((a, k), np.inf)
    part = np.argpartition(distances, k_eff - 1, axis=1)[:, :k_eff] if k_eff < b else np.tile(np.arange(b), (a, 1))
    part_d = np.take_along_axis(distances, part, axis=1)
    order = np.argsort(part_d, axis=1)
    idx = np.take_along_axis(part, order, axis=1).astype(np.intp)
    dist = np.take_along_axis(part_d, order, axis=1)
    far = dist > max_distance
    idx[far] = -1
    dist = np.where(far, np.inf, dist)
    if k_eff < k:
        idx = np.pad(idx, ((0, 0), (0, k - k_eff)), constant_values=-1)
        dist = np.pad(dist, ((0, 0), (0, k - k_eff)), constant_values=np.inf)
    return idx, dist


def inverse_2x2(m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Inverse and determinant of (..., 2, 2) matrices."""
    a, b, c, d = m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1]
    det = a * d - b * c
    safe = np.where(np.abs(det) > 0, det, 1.0)
    inv = np.stack([np.stack([d, -b], axis=-1), np.stack([-c, a], axis=-1)], axis=-2) / safe[..., None, None]
    return inv, det


def associate(
    predicted_px: FloatArray,
    innovation_cov_px2: FloatArray,
    visible: NDArray[np.bool_],
    features_px: FloatArray,
    candidates: IntArray,
    candidate_distances: FloatArray,
    *,
    gate_sigma: float,
) -> tuple[IntArray, FloatArray]:
    """Gate-then-descriptor association for every particle at once.

    Parameters
    ----------
    predicted_px : (N, S, 2) predicted measurements (eq 40) per particle and slot [px]
    innovation_cov_px2 : (N, S, 2, 2) ``Z = H Sigma H^T + R`` [px^2]
    visible : (N, S) bool, slot active in the particle and predicted inside the image
    features_px : (J, 2) observed feature pixels
    candidates, candidate_distances : (S, k) from :func:`nearest_candidates`
    gate_sigma : gate radius in standard deviations (3 in the thesis)

    Returns
    -------
    feature_of_slot : (N, S) intp, the associated feature index or -1
    mahalanobis2 : (N, S) squared Mahalanobis distance of that association (nan where none)
    """
    n, s = visible.shape
    if candidates.shape[0] != s or predicted_px.shape[:2] != (n, s):
        raise ValueError("association inputs disagree in shape")
    if s == 0 or features_px.shape[0] == 0:
        return np.full((n, s), -1, dtype=np.intp), np.full((n, s), np.nan)
    cand = np.maximum(candidates, 0)
    innov = features_px[cand][None, :, :, :] - predicted_px[:, :, None, :]  # (N, S, k, 2)
    z_inv, _ = inverse_2x2(innovation_cov_px2)
    d2 = np.einsum("nski,nsij,nskj->nsk", innov, z_inv, innov)
    gated = (d2 <= gate_sigma**2) & (candidates >= 0)[None] & visible[:, :, None]
    has = gated.any(axis=2)
    first = np.argmax(gated, axis=2)  # candidates are sorted by descriptor distance
    feature = np.where(has, np.take_along_axis(np.broadcast_to(candidates, (n, s, candidates.shape[1])),
                                               first[..., None], axis=2)[..., 0], -1)
    chosen_d2 = np.where(has, np.take_along_axis(d2, first[..., None], axis=2)[..., 0], np.nan)
    chosen_desc = np.where(has, candidate_distances[np.arange(s)[None, :], first], np.inf)
    # one landmark per feature and particle: keep the best (descriptor, then d2)
    pn, ps = np.nonzero(has)
    if len(pn):
        pj = feature[pn, ps]
        order = np.lexsort((chosen_d2[pn, ps], chosen_desc[pn, ps], pj, pn))
        pn, ps, pj = pn[order], ps[order], pj[order]
        dup = np.zeros(len(pn), dtype=bool)
        dup[1:] = (pn[1:] == pn[:-1]) & (pj[1:] == pj[:-1])
        feature[pn[dup], ps[dup]] = -1
        chosen_d2[pn[dup], ps[dup]] = np.nan
    return feature.astype(np.intp), chosen_d2


def association_log_likelihood(mahalanobis2: FloatArray, innovation_cov_px2: FloatArray) -> FloatArray:
    """log p of eq 47: ``-0.5 d^2 - 0.5 log |2 pi Z|`` for (...) squared distances and (..., 2, 2) Z."""
    _, det = inverse_2x2(innovation_cov_px2)
    return -0.5 * mahalanobis2 - np.log(2.0 * np.pi) - 0.5 * np.log(np.maximum(det, 1e-300))


# --------------------------------------------------------------------------------------------------
# Fused per-frame kernels (numba): prediction (eqs 40-41), gate, EKF update, eq 47
# --------------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def predict_and_gate(
    lm, cov, origin, active, cam_pos, cam_rot, intrinsics, size_px, r_px2, features_px, candidates, gate2,
    feature_out, d2_out, visible_out, uv_out, jac_out, zinv_out, logdet_out,
):  # pragma: no cover - compiled
    """For every particle n and slot s: predict the pixel, Jacobian and ``Z`` of an active landmark,
    flag it visible when it projects in front of the camera inside the image, and pick the first of its
    descriptor-sorted ``candidates`` inside the gate (``d^2 <= gate2``). Writes the ``*_out`` arrays.

    Shapes: lm, origin (N, S, 3); cov (N, S, 3, 3); active (N, S); cam_pos (N, 3); cam_rot (N, 3, 3)
    camera -> world; intrinsics (fx, fy, cx, cy); size_px (width, height); features_px (J, 2);
    candidates (S, k) sorted, -1 padded. Same maths as :func:`arcticnav.localization.landmarks.project`.
    """
    n_particles, n_slots = active.shape
    fx, fy, cx, cy = intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3]
    width, height = size_px[0], size_px[1]
    k_max = candidates.shape[1]
    vec = np.empty((4, 3))
    cam = np.empty((4, 3))
    for n in range(n_particles):
        for s in range(n_slots):
            feature_out[n, s] = -1
            d2_out[n, s] = np.nan
            visible_out[n, s] = False
            if not active[n, s]:
                continue
            th, ph, rho = lm[n, s, 0], lm[n, s, 1], lm[n, s, 2]
            st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
            for i in range(3):
                vec[3, i] = origin[n, s, i] - cam_pos[n, i]
            vec[1, 0], vec[1, 1], vec[1, 2] = -st * cp, -st * sp, ct
            vec[2, 0], vec[2, 1], vec[2, 2] = -ct * sp, ct * cp, 0.0
            vec[0, 0] = rho * vec[3, 0] + ct * cp
            vec[0, 1] = rho * vec[3, 1] + ct * sp
            vec[0, 2] = rho * vec[3, 2] + st
            for r in range(4):
                for i in range(3):
                    cam[r, i] = cam_rot[n, 0, i] * vec[r, 0] + cam_rot[n, 1, i] * vec[r, 1] + cam_rot[n, 2, i] * vec[r, 2]
            hz = cam[0, 2]
            if hz <= 1e-6:
                continue
            u = fx * cam[0, 0] / hz + cx
            v = fy * cam[0, 1] / hz + cy
            if u < -0.5 or u > width - 0.5 or v < -0.5 or v > height - 0.5:
                continue
            visible_out[n, s] = True
            uv_out[n, s, 0] = u
            uv_out[n, s, 1] = v
            inv_z = 1.0 / hz
            for c in range(3):
                jac_out[n, s, 0, c] = fx * (cam[c + 1, 0] - cam[0, 0] * inv_z * cam[c + 1, 2]) * inv_z
                jac_out[n, s, 1, c] = fy * (cam[c + 1, 1] - cam[0, 1] * inv_z * cam[c + 1, 2]) * inv_z
            # Z = J P J^T + R
            z00 = r_px2
            z01 = 0.0
            z11 = r_px2
            for a in range(3):
                ja0 = jac_out[n, s, 0, a]
                ja1 = jac_out[n, s, 1, a]
                for b in range(3):
                    p = cov[n, s, a, b]
                    z00 += ja0 * p * jac_out[n, s, 0, b]
                    z01 += ja0 * p * jac_out[n, s, 1, b]
                    z11 += ja1 * p * jac_out[n, s, 1, b]
            det = z00 * z11 - z01 * z01
            if det <= 0:
                visible_out[n, s] = False
                continue
            i00, i01, i11 = z11 / det, -z01 / det, z00 / det
            zinv_out[n, s, 0, 0] = i00
            zinv_out[n, s, 0, 1] = i01
            zinv_out[n, s, 1, 0] = i01
            zinv_out[n, s, 1, 1] = i11
            logdet_out[n, s] = np.log(det)
            for k in range(k_max):
                j = candidates[s, k]
                if j < 0:
                    break
                du = features_px[j, 0] - u
                dv = features_px[j, 1] - v
                d2 = du * du * i00 + 2.0 * du * dv * i01 + dv * dv * i11
                if d2 <= gate2:
                    feature_out[n, s] = j
                    d2_out[n, s] = d2
                    break


@numba.njit(cache=True)
def ekf_update(lm, cov, pn, ps, pj, uv, jac, zinv, features_px, r_px2):  # pragma: no cover - compiled
    """Landmark EKF update (Algorithm 1) in place for associated pairs (particle, slot, feature).

    ``K = P H^T Z^-1``, ``mu += K (z - z_hat)``, Joseph-form ``P = (I - K H) P (I - K H)^T + K R K^T``;
    rho is kept >= 0, theta inside (-pi/2, pi/2) and phi wrapped.
    """
    gain = np.empty((3, 2))
    ikh = np.empty((3, 3))
    tmp = np.empty((3, 3))
    for q in range(len(pn)):
        n, s, j = pn[q], ps[q], pj[q]
        # P H^T (3x2)
        for a in range(3):
            ph0 = 0.0
            ph1 = 0.0
            for b in range(3):
                ph0 += cov[n, s, a, b] * jac[n, s, 0, b]
                ph1 += cov[n, s, a, b] * jac[n, s, 1, b]
            gain[a, 0] = ph0 * zinv[n, s, 0, 0] + ph1 * zinv[n, s, 1, 0]
            gain[a, 1] = ph0 * zinv[n, s, 0, 1] + ph1 * zinv[n, s, 1, 1]
        du = features_px[j, 0] - uv[n, s, 0]
        dv = features_px[j, 1] - uv[n, s, 1]
        for a in range(3):
            lm[n, s, a] += gain[a, 0] * du + gain[a, 1] * dv
        lm[n, s, 2] = max(lm[n, s, 2], 0.0)
        half = 0.5 * np.pi - 1e-6
        lm[n, s, 0] = min(max(lm[n, s, 0], -half), half)
        lm[n, s, 1] = (lm[n, s, 1] + np.pi) % (2.0 * np.pi) - np.pi
        for a in range(3):
            for b in range(3):
                ikh[a, b] = (1.0 if a == b else 0.0) - gain[a, 0] * jac[n, s, 0, b] - gain[a, 1] * jac[n, s, 1, b]
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for c in range(3):
                    acc += ikh[a, c] * cov[n, s, c, b]
                tmp[a, b] = acc
        for a in range(3):
            for b in range(a, 3):
                acc = r_px2 * (gain[a, 0] * gain[b, 0] + gain[a, 1] * gain[b, 1])
                for c in range(3):
                    acc += tmp[a, c] * ikh[b, c]
                cov[n, s, a, b] = acc
                cov[n, s, b, a] = acc


@numba.njit(cache=True)
def resolve_conflicts(feature, d2, distances, n_features):  # pragma: no cover - compiled
    """One landmark per feature and particle, in place on (N, S) ``feature``/``d2``: where several
    slots chose the same feature, the lower descriptor distance (``distances`` (S, J)), then the lower
    ``d2``, keeps it; the others become unassociated (-1, nan)."""
    n_particles, n_slots = feature.shape
    owner = np.empty(n_features, dtype=np.int64)
    for n in range(n_particles):
        owner[:] = -1
        for s in range(n_slots):
            j = feature[n, s]
            if j < 0:
                continue
            o = owner[j]
            if o < 0:
                owner[j] = s
                continue
            if distances[s, j] < distances[o, j] or (distances[s, j] == distances[o, j] and d2[n, s] < d2[n, o]):
                feature[n, o] = -1
                d2[n, o] = np.nan
                owner[j] = s
            else:
                feature[n, s] = -1
                d2[n, s] = np.nan


# --------------------------------------------------------------------------------------------------
# Association by track id (beyond the thesis: a feature tracker keeps a corner's identity)
# --------------------------------------------------------------------------------------------------


def track_candidates(
    slot_track_ids: NDArray[np.int64], slot_alive: NDArray[np.bool_], feature_track_ids: NDArray[np.int64]
) -> IntArray:
    """The one candidate feature of every landmark slot when features carry track ids.

    A slot created from the feature of track ``t`` has, in a later frame, the feature of track ``t`` as
    its only candidate (still subject to the per-particle gate and eq 47); a slot whose track has ended
    has none.

    Parameters
    ----------
    slot_track_ids : (S,) track id of the feature that created each slot (-1: none)
    slot_alive : (S,) bool
    feature_track_ids : (J,) the frame's feature track ids, distinct

    Returns
    -------
    (S, 1) intp feature indices, -1 where the slot is dead or its track is not in this frame, in the
    layout of :func:`nearest_candidates` (so :func:`predict_and_gate` takes it as is).

    Raises
    ------
    ValueError : shapes that disagree, or repeated feature track ids.
    """
    slot_ids = np.asarray(slot_track_ids, dtype=np.int64).reshape(-1)
    alive = np.asarray(slot_alive, dtype=bool).reshape(-1)
    feat_ids = np.asarray(feature_track_ids, dtype=np.int64).reshape(-1)
    if slot_ids.shape != alive.shape:
        raise ValueError(f"track_candidates: {slot_ids.shape[0]} slot ids but {alive.shape[0]} alive flags")
    out = np.full((slot_ids.shape[0], 1), -1, dtype=np.intp)
    if feat_ids.size == 0 or slot_ids.size == 0:
        return out
    order = np.argsort(feat_ids, kind="stable")
    sorted_ids = feat_ids[order]
    if np.any(sorted_ids[1:] == sorted_ids[:-1]):
        raise ValueError("track_candidates: feature track ids must be distinct")
    pos = np.clip(np.searchsorted(sorted_ids, slot_ids), 0, sorted_ids.size - 1)
    found = alive & (slot_ids >= 0) & (sorted_ids[pos] == slot_ids)
    out[found, 0] = order[pos[found]]
    return out
