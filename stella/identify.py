"""Crater identification (CID), descriptor-less, after PECAN (Chng et al. 2024; docs/methods.md section 6).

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

Issue 21, detections the catalogue does not hold (``score="expected"``, the default; the paper's
search above is ``score="detections"``). Real detections are mostly not in the catalogue, and a
criterion on the fraction of all detections matched can then never be met. Instead:

* detections smaller than the catalogue's completeness limit (:func:`catalogue_completeness_m`,
  from its size distribution) could show from anywhere in the box are dropped
  (:func:`below_catalogue_completeness`);
* each hypothesis is refined by a Tukey-weighted fit of the camera position to its matches
  (:func:`fit_position`, attitude held), the noise of its true matches is told from chance ones
  by a mixture fit to the matches' centre offsets (:func:`mixture_noise_scale`), and it is matched
  again within ``tolerance_sigmas`` times that noise;
* it is scored against the catalogue craters expected in view (imaged at least as large as the
  detections' ``expected_size_quantile``), not against the detections: accepted, and the search
  stopped, when its matches in excess of chance (the count of the detections mirrored across the
  image axis that keeps their density profile, :func:`density_preserving_mirrors`, at the same
  position and tolerance) reach ``expected_ratio`` of the expected craters net of chance and
  ``significance`` standard deviations of chance;
* where chance matches within epsilon outnumber the hypothesis's own (a field crowded with
  spurious detections), the hypothesis is also tried along its anchor crater's line of sight
  (``range_scan``), the direction one crater fixes worst, at a tight tolerance;
* the search stops after ``time_budget_s`` (or ``max_hypotheses``): an image that cannot be
  identified costs at most that.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from scipy.spatial import cKDTree

from stella.config import bounded, check_bounds
from stella.errors import ConfigError
from stella.geometry import Camera, ellipse_distance, ellipse_to_conic, ellipses_in_image, project_craters
from stella.types import CraterSet, PosePrior


@dataclasses.dataclass(frozen=True)
class IdentifyConfig:
    """Parameters of the crater identification."""

    epsilon: float = bounded(20.0, gt=0)            # match threshold on the ellipse distance (PECAN, paper eq. 11) ...
    epsilon_focal_px: float = bounded(886.81, ge=0)  # ... for this focal length (the paper's camera); scaled by f / this (0: off)
    match_ratio: float = bounded(0.6, gt=0, le=1)         # early termination: > this fraction of detections matched
    size_ratio_tolerance: float = bounded(0.45, ge=0)  # candidate if |a_pred / a_det - 1| <= this (box-induced scale change + noise)
    centre_margin_px: float = bounded(15.0, ge=0)   # added to the box-induced image displacement when pairing
    hypothesis_slack_m: float = bounded(1500.0, ge=0)  # a hypothesis may fall this far outside the box (detection noise)
    batch_size: int = bounded(8, ge=1)              # detections per vectorised batch of hypotheses, largest first
    max_hypotheses: int = bounded(4000, ge=1)       # give up after scoring this many hypotheses
    refine_iterations: int = bounded(2, ge=0)       # re-solve from the matched pairs (PECAN's refinement)
    # Issue 21: detections the catalogue does not hold.
    score: str = "expected"          # "expected": score against the catalogue craters expected in view (issue 21);
    #                                  "detections": the paper's fraction of all detections
    #: accept: chance-corrected matches >= this x (craters expected in view - chance)
    expected_ratio: float = bounded(0.3, gt=0, le=1)
    significance: float = bounded(5.0, ge=0)        # ... and >= this x sqrt(chance + 1) (clearly above chance)
    min_identified: int = bounded(6, ge=1)          # ... and at least this many matches
    tolerance_sigmas: float = bounded(4.5, ge=0)    # score within this x the noise estimated from the hypothesis's own matches
    min_tolerance_px: float = bounded(1.5, ge=0)    # floor of that tolerance (scaled with epsilon's focal length)
    #: craters count as expected in view if their image is no smaller than this quantile of the detections'
    #: semi-minor axes (the detector's completeness)
    expected_size_quantile: float = bounded(0.1, gt=0, le=1)
    completeness_margin: float = bounded(1.0, ge=0)  # drop detections smaller than this x the catalogue's completeness limit seen
    #                                   from the prior (0: keep all)
    time_budget_s: float = bounded(20.0, ge=0)      # stop the search after this long (0: no limit)
    range_scan: float = bounded(0.04, ge=0)         # where chance dominates within epsilon, also scan the range along the anchor's
    #                                  line of sight by +/- this fraction (0: no scan) ...
    scan_tolerance_px: float = bounded(5.0, ge=0)   # ... counting matches within this (scaled with epsilon's focal length)
    max_scans: int = bounded(8, ge=0)               # ... for at most this many hypotheses of an image

    def validate(self) -> None:
        """The score by name (the loader checks the declared bounds; this also serves configs built in code)."""
        check_bounds(self)
        if self.score not in ("expected", "detections"):
            raise ConfigError(f"field 'identify.score', value {self.score!r} is not one of 'expected', 'detections'")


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
    """The match threshold for this camera: ``epsilon * f / epsilon_focal_px`` (or ``epsilon``).

    Parameters
    ----------
    config : IdentifyConfig
        ``epsilon`` (ellipse distance, px and rad mixed) and ``epsilon_focal_px`` (0: no scaling).
    camera : stella.geometry.Camera
        Intrinsics; ``f`` is the larger of ``fx_px`` and ``fy_px``.

    Returns
    -------
    epsilon : float
        The threshold on the ellipse distance (:func:`stella.geometry.ellipse_distance`) for this camera.
    """
    if config.epsilon_focal_px <= 0:
        return config.epsilon
    return config.epsilon * max(camera.fx_px, camera.fy_px) / config.epsilon_focal_px


def mirrored_detections(detections: np.ndarray, camera: Camera) -> list[np.ndarray]:
    """The detections mirrored about the image's vertical and horizontal centre lines, and both.

    Parameters
    ----------
    detections : numpy.ndarray of shape (I, 5)
        Image ellipses ``[x_px, y_px, a_px, b_px, theta_rad]``.
    camera : stella.geometry.Camera
        Intrinsics; its ``width_px`` and ``height_px`` place the centre lines.

    Returns
    -------
    mirrored : list of numpy.ndarray of shape (I, 5)
        Three copies of ``detections``: mirrored in x, in y, and in both (angles follow the reflection).
    """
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


def density_preserving_mirrors(detections: np.ndarray, camera: Camera) -> list[np.ndarray]:
    """The detections mirrored across the image axis along which their density varies least.

    An oblique view crowds detections into its near field; mirroring that crowd into the sparse
    far field would make chance look rarer than it is. The mirror about the vertical centre line
    keeps a density profile that varies along y (and the horizontal one a profile along x): the
    one kept is chosen by where the detections' centroid lies off the image centre.

    Parameters
    ----------
    detections : numpy.ndarray of shape (I, 5)
        Image ellipses ``[x_px, y_px, a_px, b_px, theta_rad]``.
    camera : stella.geometry.Camera
        Intrinsics (image size and principal point ``cx_px``, ``cy_px``).

    Returns
    -------
    mirrored : list of numpy.ndarray of shape (I, 5)
        One mirrored copy of ``detections`` (the x-flip or the y-flip of :func:`mirrored_detections`).
    """
    mirrored = mirrored_detections(detections, camera)  # x-flip, y-flip, both
    off = np.abs(np.mean(detections[:, :2], axis=0) - [camera.cx_px, camera.cy_px])
    return [mirrored[0]] if off[1] >= off[0] else [mirrored[1]]


def chance_match_count(detections: np.ndarray, craters: CraterSet, position_moon: np.ndarray,
                       R_moon_from_cam: np.ndarray, camera: Camera, epsilon: float) -> float:
    """Mean number of matches of the mirrored detections: what a wrong position scores by chance.

    Parameters
    ----------
    detections : numpy.ndarray of shape (I, 5)
        Image ellipses ``[x_px, y_px, a_px, b_px, theta_rad]``.
    craters : stella.types.CraterSet
        The (sub-)catalogue, centres in metres, MOON_FIXED.
    position_moon : numpy.ndarray of shape (3,)
        Camera centre, m, MOON_FIXED.
    R_moon_from_cam : numpy.ndarray of shape (3, 3)
        Attitude: rotation from the camera frame to MOON_FIXED.
    camera : stella.geometry.Camera
        Intrinsics.
    epsilon : float
        Match threshold on the ellipse distance (px and rad mixed, :func:`match_at_position`).

    Returns
    -------
    count : float
        Mean number of matches over the three mirrored copies of :func:`mirrored_detections`.
    """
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
    in camera coordinates, hence ``r = p - R X_c`` (docs/methods.md section 6, closed form for a disc).

    Parameters
    ----------
    detections : numpy.ndarray of shape (P, 5)
        Image ellipses ``[x_px, y_px, a_px, b_px, theta_rad]``.
    centres_moon, up_moon : numpy.ndarray of shape (P, 3)
        Rim centres (m) and unit normals of the paired craters, MOON_FIXED.
    a_m, b_m : numpy.ndarray of shape (P,)
        Rim semi-axes, m.
    R_moon_from_cam : numpy.ndarray of shape (3, 3)
        Attitude: rotation from the camera frame to MOON_FIXED.
    camera : stella.geometry.Camera
        Intrinsics (its ``K``).

    Returns
    -------
    positions : numpy.ndarray of shape (P, 3)
        Camera centres, m, MOON_FIXED (NaN where the pair admits no solution).
    valid : numpy.ndarray of shape (P,), bool
        True where the pair gave a finite position.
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
    """Nearest-first one-to-one assignment of candidate pairs; returns the kept pair indices.

    Parameters
    ----------
    det_index, cat_index : numpy.ndarray of shape (M,), int
        Detection and crater index of each candidate pair.
    distance : numpy.ndarray of shape (M,)
        Ellipse distance of each pair (px and rad mixed); ties keep the input order.

    Returns
    -------
    kept : numpy.ndarray of shape (K,), int64
        Indices into the M pairs, in the order they were taken (nearest first).
    """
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

    Parameters
    ----------
    detections : numpy.ndarray of shape (I, 5)
        Image ellipses ``[x_px, y_px, a_px, b_px, theta_rad]``.
    craters : stella.types.CraterSet
        The (sub-)catalogue, centres in metres, MOON_FIXED.
    position_moon : numpy.ndarray of shape (3,)
        Camera centre, m, MOON_FIXED.
    R_moon_from_cam : numpy.ndarray of shape (3, 3)
        Attitude: rotation from the camera frame to MOON_FIXED.
    camera : stella.geometry.Camera
        Intrinsics.
    epsilon : float
        Match threshold on the ellipse distance (px and rad mixed); also the margin, px, by which a
        projected crater may lie outside the image.

    Returns
    -------
    matches : numpy.ndarray of shape (K, 2), int64
        Detection index, crater index, one-to-one, nearest first.
    distances : numpy.ndarray of shape (K,)
        Ellipse distance of each match, every one <= ``epsilon``.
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

    Parameters
    ----------
    detections : numpy.ndarray of shape (I, 5)
        Image ellipses ``[x_px, y_px, a_px, b_px, theta_rad]``.
    craters : stella.types.CraterSet
        The (sub-)catalogue, centres in metres, MOON_FIXED.
    prior : stella.types.PosePrior
        Coarse pose (MOON_FIXED, m) and its box (``sigma_pos_m``, ``sigma_att_deg``).
    camera : stella.geometry.Camera
        Intrinsics.
    config : IdentifyConfig
        ``centre_margin_px`` and ``size_ratio_tolerance``.

    Returns
    -------
    pair_det, pair_cat : numpy.ndarray of shape (M,), int64
        Detection index and crater index of each kept pair.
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
    detections : numpy.ndarray of shape (I, 5)
        Detected ellipses of one image, ``[x_px, y_px, a_px, b_px, theta_rad]``.
    craters : stella.types.CraterSet
        The visibility sub-catalogue for the prior (centres in metres, MOON_FIXED).
    prior : stella.types.PosePrior
        Coarse pose and its box.
    camera : stella.geometry.Camera
        Intrinsics.
    config : IdentifyConfig
        ``score="expected"`` (default, issue 21) or ``"detections"`` (the paper's criterion).

    Returns
    -------
    identification : Identification
        Status, matches (detection index, crater index into ``craters``), position and distances.
    """
    nothing = np.zeros((0, 2), dtype=np.int64)
    n_det = detections.shape[0]
    if n_det == 0:
        return Identification("no-detections", nothing, np.full(3, np.nan), np.zeros(0), 0)
    if len(craters) == 0:
        return Identification("no-candidates", nothing, np.full(3, np.nan), np.zeros(0), 0)
    usable = np.arange(n_det)
    if config.score == "expected" and config.completeness_margin > 0:
        usable = np.flatnonzero(~below_catalogue_completeness(detections, craters, prior, camera,
                                                               config.completeness_margin))
        if usable.size == 0:
            return Identification("no-candidates", nothing, np.full(3, np.nan), np.zeros(0), 0)
    kept = detections[usable]
    pair_det, pair_cat = candidate_pairs(kept, craters, prior, camera, config)
    if pair_det.size == 0:
        return Identification("no-candidates", nothing, np.full(3, np.nan), np.zeros(0), 0)
    if config.score == "detections":
        result = _identify_paper(kept, craters, prior, camera, config, pair_det, pair_cat)
    else:
        result = _identify_expected(kept, craters, prior, camera, config, pair_det, pair_cat)
    if usable.size < n_det and result.matches.shape[0]:  # back to the caller's detection indices
        result = dataclasses.replace(result, matches=np.column_stack([usable[result.matches[:, 0]],
                                                                      result.matches[:, 1]]))
    return result


def catalogue_completeness_m(craters: CraterSet, min_craters: int = 1000) -> float:
    """The catalogue's completeness limit (semi-major axis, m), from its size distribution.

    A catalogue's counts per logarithmic size bin rise (a power law) as the size falls, down to
    the size below which it misses craters: the limit is the lower edge of the most populated bin
    of ``log10 a`` (0.1 dex). With fewer than ``min_craters`` craters the histogram says little
    and the smallest crater is taken instead.

    Parameters
    ----------
    craters : stella.types.CraterSet
        The catalogue; only its ``a_m`` (semi-major axes, m) are used.
    min_craters : int
        Fewest craters for the histogram.

    Returns
    -------
    a_m : float
        The completeness limit, m (0 for an empty catalogue).
    """
    a = np.asarray(craters.a_m, dtype=float)
    a = a[np.isfinite(a) & (a > 0)]
    if a.size < max(min_craters, 1):
        return float(a.min()) if a.size else 0.0
    log_a = np.log10(a)
    edges = np.arange(log_a.min(), log_a.max() + 0.1, 0.1)
    if edges.size < 2:
        return float(a.min())
    counts, edges = np.histogram(log_a, bins=edges)
    return float(10 ** edges[int(np.argmax(counts))])


def below_catalogue_completeness(detections: np.ndarray, craters: CraterSet, prior: PosePrior, camera: Camera,
                                 margin: float) -> np.ndarray:
    """(I,) True for detections too small to be any catalogued crater from anywhere in the prior's box.

    The smallest catalogued crater (:func:`catalogue_completeness_m`) seen at the largest range
    the box allows along a detection's ray (the ray from the prior pose to the reference sphere,
    plus the box diagonal) has a semi-major axis of ``f a_c / range`` pixels; a detection whose
    semi-major axis is below ``margin`` times that cannot be in the catalogue (a real detector's
    spurious detections are mostly craters smaller than the catalogue holds).

    Parameters
    ----------
    detections : numpy.ndarray of shape (I, 5)
        Image ellipses ``[x_px, y_px, a_px, b_px, theta_rad]``.
    craters : stella.types.CraterSet
        The (sub-)catalogue, centres in metres, MOON_FIXED.
    prior : stella.types.PosePrior
        Coarse pose (MOON_FIXED, m) and its box half-width ``sigma_pos_m``.
    camera : stella.geometry.Camera
        Intrinsics.
    margin : float
        Fraction of the smallest catalogued size, in pixels, below which a detection is dropped (<= 0: none).

    Returns
    -------
    below : numpy.ndarray of shape (I,), bool
        True for the detections too small to be catalogued.
    """
    a_c = catalogue_completeness_m(craters)
    if a_c <= 0 or margin <= 0:
        return np.zeros(detections.shape[0], dtype=bool)
    rays = np.column_stack([(detections[:, 0] - camera.cx_px) / camera.fx_px,
                            (detections[:, 1] - camera.cy_px) / camera.fy_px, np.ones(detections.shape[0])])
    rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    dirs = rays @ np.asarray(prior.R_moon_from_cam).T
    r0 = np.asarray(prior.position_moon, dtype=float)
    radius = float(np.min(np.linalg.norm(craters.centres_moon, axis=1)))
    b = dirs @ r0
    disc = b * b - (r0 @ r0 - radius * radius)
    far = np.where(disc > 0, -b + np.sqrt(np.maximum(disc, 0.0)), np.inf)  # far side: the largest range
    near = np.where(disc > 0, -b - np.sqrt(np.maximum(disc, 0.0)), np.inf)
    rng_max = np.where(np.isfinite(near) & (near > 0), near, far) + np.sqrt(3.0) * prior.sigma_pos_m
    smallest_px = max(camera.fx_px, camera.fy_px) * a_c / rng_max
    return detections[:, 2] < margin * smallest_px


def greedy_one_to_one_fast(det_index: np.ndarray, cat_index: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """:func:`greedy_one_to_one` vectorised: the same kept pairs (ties broken the same way).

    Nearest-first greedy assignment keeps exactly the pairs that are, among the pairs still
    free, the nearest for both their detection and their crater; taking all such pairs at once
    and repeating gives the greedy result without a Python loop over pairs.

    Parameters
    ----------
    det_index, cat_index : numpy.ndarray of shape (M,), int
        Detection and crater index of each candidate pair (non-negative).
    distance : numpy.ndarray of shape (M,)
        Ellipse distance of each pair (px and rad mixed).

    Returns
    -------
    kept : numpy.ndarray of shape (K,), int64
        Indices into the M pairs, nearest first.
    """
    order = np.argsort(distance, kind="stable")
    d, c = det_index[order], cat_index[order]
    alive = np.ones(order.size, dtype=bool)
    kept = []
    while alive.any():
        idx = np.flatnonzero(alive)
        _, first_d = np.unique(d[idx], return_index=True)
        _, first_c = np.unique(c[idx], return_index=True)
        mark = np.zeros(idx.size, dtype=np.int8)
        mark[first_d] += 1
        mark[first_c] += 1
        both = mark == 2
        chosen = idx[both]
        kept.append(chosen)
        taken_d = np.zeros(int(d.max()) + 1, dtype=bool)
        taken_c = np.zeros(int(c.max()) + 1, dtype=bool)
        taken_d[d[chosen]] = True
        taken_c[c[chosen]] = True
        alive &= ~(taken_d[d] | taken_c[c])
    return order[np.sort(np.concatenate(kept))] if kept else np.zeros(0, dtype=np.int64)


class _View:
    """The catalogue projected from one hypothesis: the craters in the image and their ellipses."""

    def __init__(self, craters: CraterSet, position: np.ndarray, R: np.ndarray, camera: Camera, margin_px: float):
        proj = project_craters(craters.centres_moon, craters.a_m, craters.b_m, craters.theta_rad, position, R, camera)
        ok = proj.visible & ellipses_in_image(proj.ellipses, camera, margin_px=-margin_px)
        self.cat_idx = np.flatnonzero(ok)
        self.predicted = proj.ellipses[self.cat_idx]
        self.position = np.asarray(position, dtype=float)

    def match(self, detections: np.ndarray, tree: cKDTree, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
        """One-to-one nearest-first matches within ``tolerance`` -> (matches (K, 2), distances (K,))."""
        if self.cat_idx.size == 0 or detections.shape[0] == 0:
            return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
        neighbours = tree.query_ball_point(self.predicted[:, :2], r=tolerance)
        counts = np.fromiter((len(n) for n in neighbours), dtype=np.int64, count=len(neighbours))
        total = int(counts.sum())
        if total == 0:
            return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
        pred_index = np.repeat(np.arange(self.cat_idx.size), counts)
        det_index = np.fromiter((i for n in neighbours for i in n), dtype=np.int64, count=total)
        dist = ellipse_distance(detections[det_index], self.predicted[pred_index])
        close = dist <= tolerance
        det_index, pred_index, dist = det_index[close], pred_index[close], dist[close]
        if dist.size == 0:
            return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
        kept = greedy_one_to_one_fast(det_index, pred_index, dist)
        kept = kept[np.argsort(dist[kept], kind="stable")]
        return np.column_stack([det_index[kept], self.cat_idx[pred_index[kept]]]).astype(np.int64), dist[kept]


def fit_position(detections: np.ndarray, craters: CraterSet, position: np.ndarray, R: np.ndarray, camera: Camera,
                 c: float, iterations: int = 6, step_m: float = 5.0) -> np.ndarray:
    """Camera position (attitude held) from matched pairs: Tukey-weighted Gauss-Newton on x, y, a, b.

    ``detections`` (n, 5) row i is matched to ``craters`` row i; ``c`` is the Tukey threshold on
    the 4-parameter residual norm, px. Returns the refined position (the start if the fit fails).

    Parameters
    ----------
    detections : numpy.ndarray of shape (n, 5)
        Image ellipses ``[x_px, y_px, a_px, b_px, theta_rad]``, row i matched to crater i.
    craters : stella.types.CraterSet
        The n matched craters, centres in metres, MOON_FIXED.
    position : numpy.ndarray of shape (3,)
        Starting camera centre, m, MOON_FIXED.
    R : numpy.ndarray of shape (3, 3)
        Attitude (held): rotation from the camera frame to MOON_FIXED.
    camera : stella.geometry.Camera
        Intrinsics.
    c : float
        Tukey threshold on the residual norm of ``[x, y, a, b]``, px.
    iterations : int
        Most Gauss-Newton steps.
    step_m : float
        Finite-difference step of the Jacobian, m.

    Returns
    -------
    position : numpy.ndarray of shape (3,)
        The refined camera centre, m, MOON_FIXED.
    """
    x = np.asarray(position, dtype=float).copy()
    if detections.shape[0] < 3:
        return x
    args = (craters.centres_moon, craters.a_m, craters.b_m, craters.theta_rad)
    J = None
    for _ in range(iterations):
        base = project_craters(*args, x, R, camera).ellipses[:, :4]
        r = base - detections[:, :4]
        if J is None:  # the problem is close to linear over the box: one Jacobian serves every step
            pred = [project_craters(*args, x + step_m * e, R, camera).ellipses[:, :4] for e in np.eye(3)]
            J = np.stack([(p - base) / step_m for p in pred], axis=-1)  # (n, 4, 3)
        ok = np.all(np.isfinite(r), axis=1) & np.all(np.isfinite(J), axis=(1, 2))
        if ok.sum() < 3:
            break
        d = np.sqrt(np.sum(r[ok] ** 2, axis=1))
        u = np.clip(d / c, 0.0, 1.0)
        w = (1.0 - u * u) ** 2
        if np.count_nonzero(w) < 3:
            break
        Jo, ro = J[ok], r[ok]
        A = np.einsum("n,nki,nkj->ij", w, Jo, Jo)
        g = np.einsum("n,nki,nk->i", w, Jo, ro)
        try:
            dx = -np.linalg.solve(A, g)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(dx)):
            break
        x = x + dx
        if np.linalg.norm(dx) < 0.5:
            break
    return x


def mixture_noise_scale(centre_offsets: np.ndarray, tolerance: float, iterations: int = 30
                        ) -> tuple[float, float, np.ndarray]:
    """Noise scale of true matches among chance ones, from the matches' centre offsets (EM).

    True matches: centre offsets Rayleigh with scale ``s`` (Gaussian noise per coordinate);
    chance matches: uniform over the disc of radius ``tolerance``. Returns ``(s, fraction of true
    matches, (n,) posterior probability that each match is true)``.

    Parameters
    ----------
    centre_offsets : numpy.ndarray of shape (n,)
        Distance between each match's detected and predicted centre, px.
    tolerance : float
        Radius of the disc the matches were taken within, px.
    iterations : int
        EM iterations.

    Returns
    -------
    s : float
        Rayleigh scale of the true matches' offsets, px (NaN without matches).
    fraction : float
        Fraction of true matches.
    posterior : numpy.ndarray of shape (n,)
        Probability that each match is true.
    """
    d = np.asarray(centre_offsets, dtype=float)
    if d.size == 0:
        return float("nan"), 0.0, np.zeros(0)
    d2 = d * d
    s2 = max(float(np.median(d2)) / (2.0 * np.log(2.0)) / 4.0, 1e-6)  # start narrow: a quarter of the median
    pi = 0.5
    background = 1.0 / tolerance ** 2  # uniform over the disc: d^2 uniform on [0, tolerance^2]
    post = np.full(d.size, 0.5)
    for _ in range(iterations):
        true = pi * np.exp(-d2 / (2.0 * s2)) / (2.0 * s2)  # density of d^2 for a Rayleigh d
        chance = (1.0 - pi) * background
        post = true / np.maximum(true + chance, 1e-300)
        total = float(post.sum())
        if total <= 1e-9:
            return float("nan"), 0.0, post
        new_pi = total / d.size
        new_s2 = max(float(post @ d2) / (2.0 * total), 1e-12)
        converged = abs(new_s2 - s2) <= 1e-6 * s2 and abs(new_pi - pi) <= 1e-6
        pi, s2 = new_pi, new_s2
        if converged:
            break
    return float(np.sqrt(s2)), float(pi), post


def _identify_expected(detections: np.ndarray, craters: CraterSet, prior: PosePrior, camera: Camera,
                       config: IdentifyConfig, pair_det: np.ndarray, pair_cat: np.ndarray) -> Identification:
    """Issue 21's search: score each hypothesis against the catalogue craters expected in view.

    For each single-crater hypothesis (largest detections first): match within epsilon, refine
    the position by a Tukey-weighted fit to the matches (repeated while it moves), estimate the
    noise of the true matches among the chance ones (:func:`mixture_noise_scale`), refit and match
    again within ``tolerance_sigmas`` times that noise. The hypothesis is accepted, and the search
    stops, when the matches in excess of chance (the same count for the detections mirrored,
    :func:`density_preserving_mirrors`)
    reach ``expected_ratio`` of the catalogued craters expected in view (those imaged no smaller
    than the detections' ``expected_size_quantile``; at most the number of detections) and are
    ``significance`` standard deviations above chance. Spurious detections then cost only the
    chance matches they add, whatever their number. Where chance matches within epsilon
    outnumber the true ones (a crowded field of spurious detections), a hypothesis that fails is
    tried again along its anchor crater's line of sight (``range_scan``: the range is what a
    single crater fixes worst), at the tight tolerance ``scan_tolerance_px``.
    """
    start_time = time.perf_counter()
    nothing = np.zeros((0, 2), dtype=np.int64)
    n_det = detections.shape[0]
    up = craters.up
    R = prior.R_moon_from_cam
    limit = prior.sigma_pos_m + config.hypothesis_slack_m
    epsilon = effective_epsilon(config, camera)
    scale = epsilon / config.epsilon
    min_tol = config.min_tolerance_px * scale
    b_low = float(np.quantile(detections[:, 3], config.expected_size_quantile))
    tree = cKDTree(detections[:, :2])
    mirrors = [(d, cKDTree(d[:, :2])) for d in density_preserving_mirrors(detections, camera)]

    size_order = np.argsort(-detections[:, 2], kind="stable")
    rank = np.empty(n_det, dtype=np.int64)
    rank[size_order] = np.arange(n_det)
    pair_order = np.argsort(rank[pair_det], kind="stable")
    pair_det, pair_cat = pair_det[pair_order], pair_cat[pair_order]
    pair_rank = rank[pair_det]

    def expected(view: _View) -> int:
        return min(n_det, int(np.count_nonzero(view.predicted[:, 3] >= b_low)))

    def refine(position: np.ndarray, tolerance: float):
        """Match within ``tolerance`` and refit while the position moves -> (view, matches, dist, position)."""
        view = _View(craters, position, R, camera, epsilon)
        matches, dist = view.match(detections, tree, tolerance)
        for _ in range(config.refine_iterations + 2):
            if matches.shape[0] < config.min_identified:
                break
            previous = position
            position = fit_position(detections[matches[:, 0]], craters.subset(matches[:, 1]), position, R, camera,
                                    tolerance)
            view = _View(craters, position, R, camera, epsilon)
            matches, dist = view.match(detections, tree, tolerance)
            if np.linalg.norm(position - previous) < 30.0:
                break
        return view, matches, dist, position

    def evaluate(position: np.ndarray, first_tolerance: float):
        """-> (accepted, matches, dist, position, chance) of one hypothesis; when it fails, the matches and
        position of its first stage (within ``first_tolerance``)."""
        view, matches, dist, position = refine(position, first_tolerance)
        first = (False, matches, dist, position, 0.0)
        if matches.shape[0] < max(config.min_identified, config.expected_ratio * expected(view)):
            return first
        offsets = np.hypot(*(detections[matches[:, 0], :2] - craters_xy(view, matches)).T)
        s, fraction, _ = mixture_noise_scale(offsets, first_tolerance)
        if not np.isfinite(s) or fraction * matches.shape[0] < config.expected_ratio * expected(view):
            return first
        tolerance = float(np.clip(config.tolerance_sigmas * s, min_tol, epsilon))
        view, matches, dist, position = refine(position, tolerance)
        if matches.shape[0] < config.min_identified:
            return first
        chance = float(np.mean([view.match(d, t, tolerance)[0].shape[0] for d, t in mirrors]))
        excess = matches.shape[0] - chance
        if (excess >= config.expected_ratio * (expected(view) - chance)
                and excess >= config.significance * np.sqrt(chance + 1.0)):
            return True, matches, dist, position, chance
        return first

    def scan(position: np.ndarray, anchor: np.ndarray) -> np.ndarray | None:
        """The position along the anchor's line of sight that matches most within the scan tolerance."""
        tol = config.scan_tolerance_px * scale
        view = _View(craters, position, R, camera, epsilon)
        if view.cat_idx.size == 0:
            return None
        sub = craters.subset(view.cat_idx)
        los = position - anchor
        anchor_px = project_craters(anchor[None], 1.0, 1.0, 0.0, position, R, camera).ellipses[0, :2]
        if not np.all(np.isfinite(anchor_px)):
            return None
        reach = float(np.max(np.hypot(*(view.predicted[:, :2] - anchor_px).T)))
        step = 0.5 * tol / max(reach, 1.0)  # relative range step: at most tol / 2 of image motion
        n = int(np.ceil(config.range_scan / step))
        if n > 200:
            n, step = 200, config.range_scan / 200
        best_count, best_position = -1, None
        for k in range(-n, n + 1):
            p = anchor + los * (1.0 + k * step)
            v = _View(sub, p, R, camera, epsilon)
            v.cat_idx = view.cat_idx[v.cat_idx]
            count = v.match(detections, tree, tol)[0].shape[0]
            if count > best_count:
                best_count, best_position = count, p
        return best_position

    best = (nothing, np.zeros(0), np.full(3, np.nan), 0.0)
    n_scored = n_scans = 0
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
        for position, anchor in zip(positions[inside], craters.centres_moon[c_idx[inside]]):
            n_scored += 1
            out_of_time = config.time_budget_s > 0 and time.perf_counter() - start_time > config.time_budget_s
            if n_scored > config.max_hypotheses or out_of_time:
                break
            accepted, matches, dist, refined, chance = evaluate(position, epsilon)
            if not accepted and matches.shape[0] > best[0].shape[0]:
                best = (matches, dist, refined, 0.0)
            if not accepted and config.range_scan > 0:
                chance_eps = float(np.mean([_View(craters, refined, R, camera, epsilon).match(d, t, epsilon)[0].shape[0]
                                            for d, t in mirrors[:1]]))
                if chance_eps > 0.5 * matches.shape[0] and n_scans < config.max_scans:
                    n_scans += 1  # chance dominates within epsilon: scan the range
                    scanned = scan(position, anchor)
                    if scanned is not None:
                        accepted, matches, dist, refined, chance = evaluate(scanned, config.scan_tolerance_px * scale)
            if accepted:
                return Identification("ok", matches, refined, dist, n_scored, chance)
        else:
            continue
        break
    matches, dist, position, chance = best
    if not any_in_box:
        return Identification("no-candidates", nothing, np.full(3, np.nan), np.zeros(0), n_scored)
    return Identification("cid-failed", matches, position, dist, n_scored, chance)


def craters_xy(view: _View, matches: np.ndarray) -> np.ndarray:
    """Predicted image centres (K, 2) of the matched craters of ``view``.

    Parameters
    ----------
    view : _View
        The catalogue projected from one hypothesis.
    matches : numpy.ndarray of shape (K, 2), int
        (detection index, crater index) pairs; every crater must be in the view.

    Returns
    -------
    centres : numpy.ndarray of shape (K, 2)
        Predicted ``[x_px, y_px]`` of each matched crater.
    """
    lookup = np.full(int(view.cat_idx.max()) + 1 if view.cat_idx.size else 1, -1, dtype=np.int64)
    lookup[view.cat_idx] = np.arange(view.cat_idx.size)
    return view.predicted[lookup[matches[:, 1]], :2]


def _identify_paper(detections: np.ndarray, craters: CraterSet, prior: PosePrior, camera: Camera,
                    config: IdentifyConfig, pair_det: np.ndarray, pair_cat: np.ndarray) -> Identification:
    """The paper's search: accept when more than ``match_ratio`` of all detections match (chance-corrected)."""
    nothing = np.zeros((0, 2), dtype=np.int64)
    n_det = detections.shape[0]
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
