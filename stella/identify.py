"""Crater identification (CID), descriptor-less, after PECAN (Chng et al. 2024; DOMAIN.md section 6).

With the attitude known from the prior, one detected ellipse matched to one catalogued rim fixes
the camera position in closed form. Every plausible (detection, crater) pair is such a
hypothesis; each hypothesis is scored by how many detections the catalogue, projected from it,
explains (ellipse distance <= epsilon, one-to-one, nearest first). The search stops early once a
hypothesis explains more than ``match_ratio`` of the detections (paper section 4.1.2: 60 %).

What keeps it fast (the paper's STELLA-core spends 72-125 s per image):

* pairs are pruned before any solve: the catalogue is projected once from the prior, and a
  crater is a candidate for a detection only if its predicted image lies within the image
  displacement that the position box can cause, and its predicted size matches;
* all closed-form solves of a batch run as one vectorised computation;
* hypotheses outside the position box are dropped before scoring;
* scoring uses a k-d tree over the predicted centres (the ellipse distance is never smaller
  than the centre distance), so it is linear in the number of detections.

Two additions to the paper's procedure keep crowded or low-resolution images from being
identified wrongly:

* ``epsilon`` is the paper's 20 px for its 886.81 px focal length and scales with the focal
  length (pose errors move images in proportion to f);
* chance matches are discounted: a hypothesis is accepted when the matches it gains over the
  count obtained with the detections mirrored (x, y and both: the same sizes and density with
  the geometry destroyed) exceed ``match_ratio`` of the detections that chance leaves
  unmatched. With no chance matches this is exactly the paper's criterion; in a crowded field
  of small craters, where any position matches most detections within 20 px, it refuses the
  wrong position instead of accepting it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from stella.geometry import Camera, ellipse_distance, ellipse_to_conic, ellipses_in_image, project_craters
from stella.types import CraterSet, PosePrior


@dataclasses.dataclass(frozen=True)
class IdentifyConfig:
    """Parameters of the crater identification."""

    epsilon: float = 20.0            # match threshold on the ellipse distance (PECAN, paper eq. 11) ...
    epsilon_focal_px: float = 886.81  # ... for this focal length (the paper's camera); scaled by f / this (0: off)
    match_ratio: float = 0.6         # early termination: > this fraction of detections matched
    size_ratio_tolerance: float = 0.45  # candidate if |a_pred / a_det - 1| <= this (box-induced scale change + noise)
    centre_margin_px: float = 15.0   # added to the box-induced image displacement when pairing
    hypothesis_slack_m: float = 1500.0  # a hypothesis may fall this far outside the box (detection noise)
    batch_size: int = 8              # detections per vectorised batch of hypotheses, largest first
    max_hypotheses: int = 4000       # give up after scoring this many hypotheses
    refine_iterations: int = 2       # re-solve from the matched pairs (PECAN's refinement)

    def validate(self) -> None:
        from stella.errors import ConfigError

        if not 0 < self.match_ratio <= 1:
            raise ConfigError(f"field 'identify.match_ratio', value {self.match_ratio!r} must lie in (0, 1]")
        if self.epsilon <= 0:
            raise ConfigError(f"field 'identify.epsilon', value {self.epsilon!r} must be positive")


@dataclasses.dataclass(frozen=True)
class Identification:
    """Output of :func:`identify_craters`.

    ``status``: ``ok``, ``no-detections``, ``no-candidates`` or ``cid-failed``.
    ``matches``: (K, 2) int array of (detection index, crater index into the sub-catalogue).
    ``position_moon``: the camera position of the best hypothesis (NaN if none).
    ``distances``: (K,) ellipse distance of each match at that position.
    """

    status: str
    matches: np.ndarray
    position_moon: np.ndarray
    distances: np.ndarray
    n_hypotheses: int

    chance_matches: float = 0.0

    @property
    def n_matches(self) -> int:
        return int(self.matches.shape[0])


def effective_epsilon(config: IdentifyConfig, camera: Camera) -> float:
    """The match threshold for this camera: ``epsilon * f / epsilon_focal_px`` (or ``epsilon``)."""
    if config.epsilon_focal_px <= 0:
        return config.epsilon
    return config.epsilon * max(camera.fx_px, camera.fy_px) / config.epsilon_focal_px


def mirrored_detections(detections: np.ndarray, camera: Camera) -> list[np.ndarray]:
    """The detections mirrored about the image's vertical and horizontal centre lines, and both."""
    out = []
    for flip_x, flip_y in ((True, False), (False, True), (True, True)):
        d = detections.copy()
        if flip_x:
            d[:, 0] = camera.width_px - 1.0 - d[:, 0]
        if flip_y:
            d[:, 1] = camera.height_px - 1.0 - d[:, 1]
        if flip_x != flip_y:  # one reflection reverses the angle sense
            d[:, 4] = np.mod(np.pi - d[:, 4], np.pi)
        out.append(d)
    return out


def chance_match_count(detections: np.ndarray, craters: CraterSet, position_moon: np.ndarray,
                       R_moon_from_cam: np.ndarray, camera: Camera, epsilon: float) -> float:
    """Mean number of matches of the mirrored detections: what a wrong position scores by chance."""
    counts = [match_at_position(d, craters, position_moon, R_moon_from_cam, camera, epsilon)[0].shape[0]
              for d in mirrored_detections(detections, camera)]
    return float(np.mean(counts))


def positions_from_single_crater(detections: np.ndarray, centres_moon: np.ndarray, up_moon: np.ndarray,
                                 a_m: np.ndarray, b_m: np.ndarray, R_moon_from_cam: np.ndarray,
                                 camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Camera positions from single ellipse-disc correspondences with known attitude (vectorised).

    The back-projected cone of the detected ellipse, ``Q = K^T A K`` in camera coordinates, is
    cut by the crater's plane (normal ``nu = -R^T Up``, at depth ``h`` along ``nu``); the cut is
    an ellipse whose area grows as ``h^2``, and equating it with the rim's area ``pi a b`` gives
    ``h = sqrt(a b sqrt(det M') / kappa)`` and the rim centre ``X_c = h (nu - [e1 e2] M'^-1 m)``
    in camera coordinates, hence ``r = p - R X_c`` (DOMAIN.md section 6, closed form for a disc).

    Parameters
    ----------
    detections : (P, 5) image ellipses.
    centres_moon, up_moon : (P, 3) rim centres and unit normals of the paired craters.
    a_m, b_m : (P,) rim semi-axes, m.
    R_moon_from_cam : (3, 3) attitude.

    Returns
    -------
    positions : (P, 3) camera centres, Moon frame (NaN where the pair admits no solution).
    valid : (P,) bool.
    """
    R = np.asarray(R_moon_from_cam, dtype=float)
    K = camera.K
    A = ellipse_to_conic(detections)
    Q = K.T @ A @ K
    nu = -(up_moon @ R)  # R^T up for every row
    helper = np.where(np.abs(nu[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = np.cross(nu, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(nu, e1)
    B = np.stack([e1, e2, nu], axis=-1)
    Qp = np.swapaxes(B, -1, -2) @ Q @ B
    sign = np.where(Qp[:, 0, 0] + Qp[:, 1, 1] < 0, -1.0, 1.0)
    Qp = Qp * sign[:, None, None]
    M = Qp[:, :2, :2]
    m = Qp[:, :2, 2]
    q = Qp[:, 2, 2]
    det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
    valid = det > 0
    safe_det = np.where(valid, det, 1.0)
    M_inv = np.empty_like(M)
    M_inv[:, 0, 0] = M[:, 1, 1] / safe_det
    M_inv[:, 1, 1] = M[:, 0, 0] / safe_det
    M_inv[:, 0, 1] = M_inv[:, 1, 0] = -M[:, 0, 1] / safe_det
    Minv_m = np.einsum("pij,pj->pi", M_inv, m)
    kappa = np.sum(m * Minv_m, axis=1) - q
    valid &= kappa > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        h = np.sqrt(a_m * b_m * np.sqrt(safe_det) / np.where(valid, kappa, 1.0))
    X_c = h[:, None] * (nu - Minv_m[:, :1] * e1 - Minv_m[:, 1:] * e2)
    positions = centres_moon - X_c @ R.T
    valid &= np.all(np.isfinite(positions), axis=1)
    positions[~valid] = np.nan
    return positions, valid


def greedy_one_to_one(det_index: np.ndarray, cat_index: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """Nearest-first one-to-one assignment of candidate pairs; returns the kept pair indices."""
    order = np.argsort(distance, kind="stable")
    used_det: set[int] = set()
    used_cat: set[int] = set()
    kept = []
    for k in order:
        i, j = int(det_index[k]), int(cat_index[k])
        if i in used_det or j in used_cat:
            continue
        used_det.add(i)
        used_cat.add(j)
        kept.append(k)
    return np.asarray(kept, dtype=np.int64)


def match_at_position(detections: np.ndarray, craters: CraterSet, position_moon: np.ndarray,
                      R_moon_from_cam: np.ndarray, camera: Camera, epsilon: float) -> tuple[np.ndarray, np.ndarray]:
    """Match detections to the catalogue projected from one pose (PECAN's objective, paper eq. 10).

    Returns ``(matches (K, 2), distances (K,))``: detection index, crater index, one-to-one,
    nearest first, every distance <= ``epsilon``.
    """
    proj = project_craters(craters.centres_moon, craters.a_m, craters.b_m, craters.theta_rad,
                           position_moon, R_moon_from_cam, camera)
    ok = proj.visible & ellipses_in_image(proj.ellipses, camera, margin_px=-epsilon)
    cat_idx = np.flatnonzero(ok)
    if cat_idx.size == 0 or detections.shape[0] == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    predicted = proj.ellipses[cat_idx]
    tree = cKDTree(predicted[:, :2])
    neighbours = tree.query_ball_point(detections[:, :2], r=epsilon)
    counts = np.fromiter((len(n) for n in neighbours), dtype=np.int64, count=len(neighbours))
    if counts.sum() == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    det_index = np.repeat(np.arange(detections.shape[0]), counts)
    pred_index = np.fromiter((j for n in neighbours for j in n), dtype=np.int64, count=int(counts.sum()))
    dist = ellipse_distance(detections[det_index], predicted[pred_index])
    close = dist <= epsilon
    det_index, pred_index, dist = det_index[close], pred_index[close], dist[close]
    kept = greedy_one_to_one(det_index, pred_index, dist)
    matches = np.column_stack([det_index[kept], cat_idx[pred_index[kept]]]).astype(np.int64)
    return matches, dist[kept]


def candidate_pairs(detections: np.ndarray, craters: CraterSet, prior: PosePrior, camera: Camera,
                    config: IdentifyConfig) -> tuple[np.ndarray, np.ndarray]:
    """(detection, crater) pairs worth a closed-form solve, pruned with the prior.

    The catalogue is projected once from the prior pose. Moving the camera anywhere in the
    box shifts a crater's image by at most ``f |box diagonal| / depth`` pixels (plus the attitude
    uncertainty), and scales it by about ``depth / (depth -+ |box diagonal|)``.
    """
    proj = project_craters(craters.centres_moon, craters.a_m, craters.b_m, craters.theta_rad,
                           prior.position_moon, prior.R_moon_from_cam, camera)
    depth = (craters.centres_moon - prior.position_moon) @ prior.R_moon_from_cam[:, 2]
    box_diag = np.sqrt(3.0) * prior.sigma_pos_m
    f = max(camera.fx_px, camera.fy_px)
    shift_px = f * box_diag / np.maximum(depth - box_diag, 1.0) + f * np.sqrt(3.0) * np.radians(prior.sigma_att_deg)
    radius = shift_px + config.centre_margin_px
    usable = proj.visible & ellipses_in_image(proj.ellipses, camera, margin_px=-radius.clip(max=1e6))
    cat_idx = np.flatnonzero(usable)
    if cat_idx.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    tree = cKDTree(detections[:, :2])
    neighbours = tree.query_ball_point(proj.ellipses[cat_idx, :2], r=radius[cat_idx])
    counts = np.fromiter((len(n) for n in neighbours), dtype=np.int64, count=len(neighbours))
    pair_cat = np.repeat(cat_idx, counts)
    pair_det = np.fromiter((i for n in neighbours for i in n), dtype=np.int64, count=int(counts.sum()))
    # Size: the box changes the scale by at most depth / (depth - diag); noise adds the tolerance.
    scale = depth[pair_cat] / np.maximum(depth[pair_cat] - box_diag, 1.0)
    ratio = proj.ellipses[pair_cat, 2] / detections[pair_det, 2]
    keep = (ratio <= scale * (1.0 + config.size_ratio_tolerance)) & (ratio >= (1.0 - config.size_ratio_tolerance) / scale)
    return pair_det[keep], pair_cat[keep]


def identify_craters(detections: np.ndarray, craters: CraterSet, prior: PosePrior, camera: Camera,
                     config: IdentifyConfig = IdentifyConfig()) -> Identification:
    """Identify detected craters in the (sub-)catalogue; PECAN's search with the prior attitude.

    Parameters
    ----------
    detections : (I, 5) detected ellipses of one image.
    craters : the visibility sub-catalogue for the prior.
    prior : coarse pose and its box.
    camera : intrinsics.
    """
    nothing = np.zeros((0, 2), dtype=np.int64)
    n_det = detections.shape[0]
    if n_det == 0:
        return Identification("no-detections", nothing, np.full(3, np.nan), np.zeros(0), 0)
    if len(craters) == 0:
        return Identification("no-candidates", nothing, np.full(3, np.nan), np.zeros(0), 0)
    pair_det, pair_cat = candidate_pairs(detections, craters, prior, camera, config)
    if pair_det.size == 0:
        return Identification("no-candidates", nothing, np.full(3, np.nan), np.zeros(0), 0)
    up = craters.up
    R = prior.R_moon_from_cam
    limit = prior.sigma_pos_m + config.hypothesis_slack_m
    needed = config.match_ratio * n_det
    epsilon = effective_epsilon(config, camera)

    # Largest detections first: their single-crater solves are the most accurate.
    size_order = np.argsort(-detections[:, 2], kind="stable")
    rank = np.empty(n_det, dtype=np.int64)
    rank[size_order] = np.arange(n_det)
    pair_order = np.argsort(rank[pair_det], kind="stable")
    pair_det, pair_cat = pair_det[pair_order], pair_cat[pair_order]
    pair_rank = rank[pair_det]

    best = (nothing, np.zeros(0), np.full(3, np.nan), 0.0)  # matches, distances, position, chance
    accepted = False
    n_scored = 0
    any_in_box = False
    for start in range(0, n_det, config.batch_size):
        sel = (pair_rank >= start) & (pair_rank < start + config.batch_size)
        if not np.any(sel):
            continue
        d_idx, c_idx = pair_det[sel], pair_cat[sel]
        positions, valid = positions_from_single_crater(
            detections[d_idx], craters.centres_moon[c_idx], up[c_idx], craters.a_m[c_idx], craters.b_m[c_idx], R, camera)
        inside = valid & np.all(np.abs(positions - prior.position_moon) <= limit, axis=1)
        if not np.any(inside):
            continue
        any_in_box = True
        for position in positions[inside]:
            n_scored += 1
            matches, dist = match_at_position(detections, craters, position, R, camera, epsilon)
            if matches.shape[0] > 1 and matches.shape[0] >= 0.5 * needed:
                matches, dist, position = _refine(detections, craters, matches, dist, position, prior, camera,
                                                  config, up, epsilon)
            if matches.shape[0] > needed:
                chance = chance_match_count(detections, craters, position, R, camera, epsilon)
                if matches.shape[0] - chance > config.match_ratio * (n_det - chance):
                    best, accepted = (matches, dist, position, chance), True
                    break
            if not accepted and matches.shape[0] > best[0].shape[0]:
                best = (matches, dist, position, 0.0)
            if n_scored >= config.max_hypotheses:
                break
        if accepted or n_scored >= config.max_hypotheses:
            break
    matches, dist, position, chance = best
    if not any_in_box:
        return Identification("no-candidates", nothing, np.full(3, np.nan), np.zeros(0), n_scored)
    return Identification("ok" if accepted else "cid-failed", matches, position, dist, n_scored, chance)


def _refine(detections: np.ndarray, craters: CraterSet, matches: np.ndarray, dist: np.ndarray, position: np.ndarray,
            prior: PosePrior, camera: Camera, config: IdentifyConfig, up: np.ndarray, epsilon: float):
    """Re-solve the position from every matched pair and re-score (PECAN's refinement step).

    The new position is the median of the single-pair solutions (robust to a wrong match).
    """
    R = prior.R_moon_from_cam
    for _ in range(config.refine_iterations):
        d_idx, c_idx = matches[:, 0], matches[:, 1]
        positions, valid = positions_from_single_crater(
            detections[d_idx], craters.centres_moon[c_idx], up[c_idx], craters.a_m[c_idx], craters.b_m[c_idx], R, camera)
        if not np.any(valid):
            break
        candidate = np.median(positions[valid], axis=0)
        new_matches, new_dist = match_at_position(detections, craters, candidate, R, camera, epsilon)
        if new_matches.shape[0] < matches.shape[0]:
            break
        improved = new_matches.shape[0] > matches.shape[0] or new_dist.sum() < dist.sum()
        matches, dist, position = new_matches, new_dist, candidate
        if not improved:
            break
    return matches, dist, position
