"""STELLA-core for one image and for a whole detections file: visibility query -> CID -> PnC.

:func:`locate_image` is the per-image pipeline; :func:`locate_files` runs it over the files of
docs/conventions.md (``detections.parquet``, ``priors.parquet``, ``catalogue.parquet``,
``camera.json``) and writes ``estimates.parquet``, with a progress bar, worker processes and
resumption (:func:`stella.io.runner.run_items`): finished chunks are kept in ``<out>.parts/`` and
skipped when the command is run again, so an interrupted run loses at most one chunk.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from threadpoolctl import threadpool_limits

from catalogue_tools.index import CatalogueIndex
from stella.config import bounded, check_bounds
from stella.geometry import MOON_RADIUS_M, Camera, matrix_to_quaternion
from stella.identify import IdentifyConfig, effective_epsilon, identify_craters, match_at_position
from stella.io import atomic_write_json, atomic_write_table, build_manifest, sha256_file
from stella.io.readers import read_camera, read_detections, read_priors  # noqa: F401 (re-exported)
from stella.io.runner import remove_chunks, run_items
from stella.io.schema import check_known_ids
from stella.pose import PoseConfig, estimate_pose
from stella.types import CraterSet, PoseEstimate, PosePrior, failed_estimate

STATUSES = ("ok", "no-detections", "no-candidates", "cid-failed", "pnc-failed", "noisy-fit")

#: Least posed images of a run before the noisy-fit safeguard (:func:`reject_noisy_fits`) judges any.
NOISY_FIT_MIN_IMAGES = 10


@dataclasses.dataclass(frozen=True)
class LocateConfig:
    """Parameters of STELLA-core."""

    identify: IdentifyConfig = IdentifyConfig()
    pose: PoseConfig = PoseConfig()
    min_axis_px: float = bounded(3.0, ge=0, lt=1e6)  # visibility sub-catalogue: drop craters smaller than this from every pose
    rematch_iterations: int = bounded(1, ge=0, le=100)  # re-identify at the PnC pose and solve again (0: the paper's single pass)
    rematch_scale: float = bounded(2.5, gt=0, lt=1e6)  # re-match within min(epsilon, rematch_scale * median residual)
    gate_probability: float = bounded(0.5, ge=0, lt=1)  # re-matched pairs kept only if true with at least this posterior probability
    #                                (issue 21: Gaussian noise of the image's estimated sigma against chance
    #                                matches spread over the re-match tolerance; 0: no gate)
    #: Identification by projection: when the prior's box moves a crater by at most this many px in the
    #: image (:func:`prior_spread_px`; a sequential prior of a few hundred metres), the catalogue is matched
    #: at the prior pose directly and CID's search is skipped (it runs when that gives no pose); 0: never.
    projection_max_spread_px: float = bounded(8.0, ge=0, lt=1e6)
    #: Projection matches lie within the prior's spread plus this margin (detection noise), ellipse distance.
    projection_margin_px: float = bounded(6.0, gt=0, lt=1e6)
    #: A pose from projection matches is kept with at least this many inliers (else CID runs).
    projection_min_inliers: int = bounded(8, ge=3)
    #: Run-level safeguard: a pose whose estimated detection noise ``sigma_px`` exceeds this many times
    #: the median over the run's posed images is dropped as ``noisy-fit`` (:func:`reject_noisy_fits`); 0: off.
    noisy_fit_ratio: float = bounded(3.0, ge=0, lt=1e6)

    def validate(self) -> None:
        """The declared bounds, also for configs built in code (the loader checks them on loading)."""
        check_bounds(self)


def _sub_catalogue(index, prior: PosePrior, camera: Camera, config: LocateConfig) -> CraterSet:
    # The pose search bounds each rotation-vector component by sigma_att, i.e. angles up to
    # sqrt(3) sigma_att; the visibility query takes an angle, so it gets that.
    rows = index.visible_subcatalogue(prior.position_moon, prior.R_moon_from_cam, camera,
                                      sigma_pos_m=prior.sigma_pos_m,
                                      sigma_att_deg=math.sqrt(3.0) * prior.sigma_att_deg,
                                      min_axis_px=config.min_axis_px)
    return index.craters.subset(rows)


def locate_image(detections: np.ndarray, prior: PosePrior, index, camera: Camera,
                 config: LocateConfig = LocateConfig()) -> PoseEstimate:
    """STELLA-core for one image: sub-catalogue, crater identification, robust PnC.

    Parameters
    ----------
    detections : numpy.ndarray of shape (I, 5)
        Detected ellipses ``[x_px, y_px, a_px, b_px, theta_rad]``.
    prior : stella.types.PosePrior
        The coarse pose (m, MOON_FIXED) and its bounds.
    index : catalogue_tools.index.CatalogueIndex
        A :class:`catalogue_tools.index.CatalogueIndex` (anything with ``arrays`` and
        ``visible_subcatalogue``).
    camera : stella.geometry.Camera
        Intrinsics.
    config : LocateConfig
        STELLA-core settings.

    Returns
    -------
    estimate : stella.types.PoseEstimate
        PoseEstimate; never raises for a failed image (its ``status`` says why).
    """
    start = time.perf_counter()
    detections = np.asarray(detections, dtype=float).reshape(-1, 5)
    if detections.shape[0] == 0:
        return failed_estimate("no-detections", time.perf_counter() - start)
    craters = _sub_catalogue(index, prior, camera, config)
    found = _identify_by_projection(detections, craters, prior, camera, config)
    if found is None:
        identification = identify_craters(detections, craters, prior, camera, config.identify)
        cid_s = time.perf_counter() - start
        if identification.status != "ok":
            return dataclasses.replace(failed_estimate(identification.status, cid_s, identification.n_matches),
                                       cid_runtime_s=cid_s)
        matches = identification.matches
        estimate = estimate_pose(detections[matches[:, 0]], craters.subset(matches[:, 1]), prior, camera,
                                 initial_position_moon=identification.position_moon, config=config.pose)
    else:
        matches, estimate, matched_at = found
        cid_s = matched_at - start
    for _ in range(config.rematch_iterations):
        # The PnC pose is far better than the CID hypothesis, so correspondences can be taken
        # again from it, within a threshold set by the residual scale rather than epsilon.
        if not estimate.ok:
            break
        new_matches = rematch(detections, craters, estimate, camera, config)
        if new_matches.shape[0] < config.pose.min_matches:
            break
        refined = estimate_pose(detections[new_matches[:, 0]], craters.subset(new_matches[:, 1]), prior, camera,
                                initial_position_moon=estimate.position_moon, config=config.pose)
        if not refined.ok:
            break
        matches, estimate = new_matches, refined
    return dataclasses.replace(estimate, matches=matches, matched_crater_id=craters.crater_id[matches[:, 1]],
                               runtime_s=time.perf_counter() - start, cid_runtime_s=cid_s)


def prior_spread_px(prior: PosePrior, camera: Camera) -> float:
    """How far the prior's box can move a crater in the image, px (an upper bound).

    A position offset of ``sigma_pos_m`` moves a point at range r by at most ``f sigma_pos / r``
    px, and r is at least the altitude; an attitude offset of up to sqrt(3) ``sigma_att_deg``
    (each rotation-vector component within its bound) moves every point by at most ``f`` times it.

    Parameters
    ----------
    prior : stella.types.PosePrior
        The prior pose and the half-widths of its box.
    camera : stella.geometry.Camera
        Intrinsics.

    Returns
    -------
    float
        The bound, px.
    """
    altitude = max(float(np.linalg.norm(prior.position_moon)) - MOON_RADIUS_M, 1.0)
    focal = max(camera.fx_px, camera.fy_px)
    return focal * (prior.sigma_pos_m / altitude + math.sqrt(3.0) * math.radians(prior.sigma_att_deg))


def _identify_by_projection(detections: np.ndarray, craters: CraterSet, prior: PosePrior, camera: Camera,
                            config: LocateConfig) -> tuple[np.ndarray, PoseEstimate, float] | None:
    """Matches, PnC pose and the time the matching ended (``perf_counter``) from the catalogue projected
    at a tight prior; None when the prior is too loose (:attr:`LocateConfig.projection_max_spread_px`)
    or the pose too weak."""
    spread = prior_spread_px(prior, camera)
    if config.projection_max_spread_px <= 0 or spread > config.projection_max_spread_px:
        return None
    tolerance = spread + config.projection_margin_px
    matches, _ = match_at_position(detections, craters, prior.position_moon, prior.R_moon_from_cam, camera,
                                   tolerance)
    matched_at = time.perf_counter()
    if matches.shape[0] < max(config.projection_min_inliers, config.pose.min_matches):
        return None
    estimate = estimate_pose(detections[matches[:, 0]], craters.subset(matches[:, 1]), prior, camera,
                             initial_position_moon=prior.position_moon, config=config.pose)
    if not estimate.ok or estimate.n_inliers < config.projection_min_inliers:
        return None
    return matches, estimate, matched_at


def rematch(detections: np.ndarray, craters: CraterSet, estimate: PoseEstimate, camera: Camera,
            config: LocateConfig = LocateConfig()) -> np.ndarray:
    """Correspondences taken again at a PnC pose: (K, 2) (detection, crater) index pairs.

    Within ``min(epsilon, rematch_scale x median residual)`` of the pose (one-to-one, nearest
    first); then, with ``gate_probability > 0``, only the pairs that :func:`true_match_probability`
    gives at least that probability of being true, against the noise the fit estimated
    (``estimate.sigma_px``, at least a tenth of the tolerance).

    Parameters
    ----------
    detections : numpy.ndarray of shape (I, 5)
        Detected ellipses ``[x_px, y_px, a_px, b_px, theta_rad]``.
    craters : stella.types.CraterSet
        The visibility sub-catalogue (centres in metres, MOON_FIXED).
    estimate : stella.types.PoseEstimate
        The PnC pose (``position_moon`` m, MOON_FIXED; ``R_moon_from_cam``), its ``residuals`` and ``sigma_px``.
    camera : stella.geometry.Camera
        Intrinsics.
    config : LocateConfig
        ``rematch_scale``, ``gate_probability``, ``identify`` (epsilon) and ``pose.min_c``.

    Returns
    -------
    matches : numpy.ndarray of shape (K, 2), int64
        (detection index, crater index into ``craters``) pairs.
    """
    epsilon = effective_epsilon(config.identify, camera)
    tolerance = epsilon
    if config.rematch_scale > 0 and estimate.residuals.size:
        tolerance = min(epsilon, config.rematch_scale * float(np.median(estimate.residuals)))
    tolerance = max(tolerance, config.pose.min_c)
    matches, dist = match_at_position(detections, craters, estimate.position_moon, estimate.R_moon_from_cam, camera,
                                      tolerance)
    sigma = estimate.sigma_px
    if config.gate_probability > 0 and sigma is not None and np.isfinite(sigma) and sigma > 0:
        sigma = max(sigma, 0.1 * tolerance)  # noise-free data: residuals at rounding level must not fail it
        matches = matches[true_match_probability(dist, sigma, tolerance) >= config.gate_probability]
    return matches


def true_match_probability(distances: np.ndarray, sigma_px: float, tolerance: float, iterations: int = 50
                           ) -> np.ndarray:
    """Posterior probability that each correspondence is true rather than a chance match (issue 21).

    A true match's ellipse distance is the norm of Gaussian noise of ``sigma_px`` on x, y, a and b
    (the image's own estimate from the PnC residuals; theta's share is negligible): ``d^2 / sigma^2``
    is chi-square with 4 degrees of freedom. A chance match (a spurious detection, or another
    crater's) falls anywhere within the match ``tolerance``: uniform over the 4-ball of that
    radius. The fraction of true matches is fitted by EM; the result is each match's posterior.
    A noisy true match at 3 sigma keeps a high probability where chance matches are rare, and a
    wrong one at the same distance loses it where they are common.

    Parameters
    ----------
    distances : numpy.ndarray of shape (n,)
        Ellipse distances at the pose, px, all <= ``tolerance``.
    sigma_px : float
        Noise per ellipse parameter, px.
    tolerance : float
        The match tolerance, px.
    iterations : int
        Most EM iterations.

    Returns
    -------
    probability : numpy.ndarray of shape (n,)
        Posterior probability that each match is true.
    """
    d = np.asarray(distances, dtype=float)
    if d.size == 0:
        return np.zeros(0)
    s2 = float(sigma_px) ** 2
    # Densities of the 4-vector residual: Gaussian N(0, s2 I) and uniform over the ball.
    gauss = np.exp(-0.5 * d * d / s2) / (4.0 * np.pi ** 2 * s2 * s2)
    uniform = 1.0 / (0.5 * np.pi ** 2 * tolerance ** 4)
    pi = 0.9
    post = np.ones(d.size)
    for _ in range(iterations):
        true = pi * gauss
        post = true / np.maximum(true + (1.0 - pi) * uniform, 1e-300)
        new_pi = float(np.clip(post.mean(), 1e-3, 1.0 - 1e-6))
        if abs(new_pi - pi) < 1e-6:
            break
        pi = new_pi
    return post


def noisy_fit_limit(sigmas_px: Sequence[float], ratio: float,
                    min_images: int = NOISY_FIT_MIN_IMAGES) -> float:
    """The largest ``sigma_px`` a pose may have: ``ratio`` times the median over ``sigmas_px``.

    Parameters
    ----------
    sigmas_px : sequence of float
        The estimated detection noise of the posed images so far, px (non-finite values ignored).
    ratio : float
        ``LocateConfig.noisy_fit_ratio`` (0: no limit).
    min_images : int
        Least finite values for a limit.

    Returns
    -------
    limit : float
        px; infinite when ``ratio`` is 0 or fewer than ``min_images`` values are finite.
    """
    sig = np.asarray(list(sigmas_px), dtype=float)
    sig = sig[np.isfinite(sig) & (sig > 0)]
    if ratio <= 0 or sig.size < min_images:
        return math.inf
    return float(ratio * np.median(sig))


def reject_noisy_fits(estimates: Sequence[PoseEstimate], ratio: float,
                      min_images: int = NOISY_FIT_MIN_IMAGES) -> list[PoseEstimate]:
    """Drop the poses whose residual noise is far above the run's (status ``noisy-fit``).

    One detector on one camera has about the same ellipse noise in every image, and each pose
    estimates it from its own residuals (``sigma_px``). PnC's Tukey threshold follows that
    estimate, so a self-consistent wrong identification (every match a neighbour of the right
    crater, the pose shifted to fit them) keeps all its matches as inliers and passes the inlier
    safeguard; its residuals, though, are several times the detector's. On the rendered moon-world
    week one such fix was 17.7 km off with sigma_px 5.7 against a run median of about 1.0.

    Parameters
    ----------
    estimates : sequence of stella.types.PoseEstimate
        One run's results.
    ratio : float
        ``LocateConfig.noisy_fit_ratio``: the limit is ``ratio`` x the median ``sigma_px`` of the
        ``ok`` poses (0: off).
    min_images : int
        Least ``ok`` poses for the test to run at all.

    Returns
    -------
    estimates : list of stella.types.PoseEstimate
        The same, the rejected ones with status ``noisy-fit`` (and so without a pose in the files).
    """
    limit = noisy_fit_limit([e.sigma_px for e in estimates if e.ok], ratio, min_images)
    return [dataclasses.replace(e, status="noisy-fit") if e.ok and e.sigma_px > limit else e for e in estimates]


# ----------------------------------------------------------------------------- files
def estimates_table(image_ids: Sequence[int], estimates: Sequence[PoseEstimate],
                    min_inliers: Iterable[int] = ()) -> pa.Table:
    """The ``estimates.parquet`` rows: method ``core`` for every image, plus ``core-X`` rows.

    Besides the docs/conventions.md columns, ``sigma_pos_m`` (1-sigma 3-D position uncertainty:
    sqrt(trace) of the pose covariance's position block, m) and ``sigma_att_deg`` (the same for
    the attitude's rotation vector, deg); NaN where a row has no pose.

    Parameters
    ----------
    image_ids : sequence of int
        Image identifier of each estimate.
    estimates : sequence of stella.types.PoseEstimate
        One estimate per image (positions m, attitudes MOON_FIXED from camera).
    min_inliers : iterable of int
        Each X adds a ``core-X`` row per image, kept only with at least X inliers.

    Returns
    -------
    table : pyarrow.Table
        One row per image and method.
    """
    rows: dict[str, list] = {k: [] for k in ("image_id", "method", "status", "x_m", "y_m", "z_m", "qw", "qx", "qy",
                                             "qz", "n_matches", "n_inliers", "runtime_s", "sigma_pos_m",
                                             "sigma_att_deg", "cid_runtime_s")}
    methods = [("core", 0)] + [(f"core-{x}", int(x)) for x in min_inliers]
    for image_id, est in zip(image_ids, estimates):
        q = matrix_to_quaternion(est.R_moon_from_cam) if est.ok else np.full(4, np.nan)
        for method, threshold in methods:
            keep = est.ok and est.n_inliers >= threshold
            status = est.status if not est.ok else ("ok" if keep else "few-inliers")
            position = est.position_moon if keep else np.full(3, np.nan)
            quat = q if keep else np.full(4, np.nan)
            rows["image_id"].append(int(image_id))
            rows["method"].append(method)
            rows["status"].append(status)
            for k, v in zip(("x_m", "y_m", "z_m"), position):
                rows[k].append(float(v))
            for k, v in zip(("qw", "qx", "qy", "qz"), quat):
                rows[k].append(float(v))
            rows["n_matches"].append(int(est.n_matches))
            rows["n_inliers"].append(int(est.n_inliers))
            rows["runtime_s"].append(float(est.runtime_s))
            rows["cid_runtime_s"].append(float(est.cid_runtime_s))
            rows["sigma_pos_m"].append(est.sigma_pos_m if keep else math.nan)
            rows["sigma_att_deg"].append(est.sigma_att_deg if keep else math.nan)
    return pa.table({
        "image_id": pa.array(rows["image_id"], pa.int64()), "method": pa.array(rows["method"], pa.string()),
        "status": pa.array(rows["status"], pa.string()),
        **{k: pa.array(rows[k], pa.float64()) for k in ("x_m", "y_m", "z_m", "qw", "qx", "qy", "qz")},
        "n_matches": pa.array(rows["n_matches"], pa.int64()), "n_inliers": pa.array(rows["n_inliers"], pa.int64()),
        "runtime_s": pa.array(rows["runtime_s"], pa.float64()),
        "sigma_pos_m": pa.array(rows["sigma_pos_m"], pa.float64()),
        "sigma_att_deg": pa.array(rows["sigma_att_deg"], pa.float64()),
        "cid_runtime_s": pa.array(rows["cid_runtime_s"], pa.float64()),
    })


# Worker state: each process loads the catalogue and builds its index once.
_WORKER: dict = {}


def _init_worker(catalogue_path: str, camera: Camera, config: LocateConfig) -> None:

    threadpool_limits(1)  # tiny linear algebra: BLAS threads only add contention
    _WORKER["index"] = CatalogueIndex(catalogue_path)
    _WORKER["camera"] = camera
    _WORKER["config"] = config


def _locate_item(item: tuple[int, np.ndarray, PosePrior]) -> tuple[int, PoseEstimate]:
    image_id, detections, prior = item
    return image_id, locate_image(detections, prior, _WORKER["index"], _WORKER["camera"], _WORKER["config"])


def _matches_table(results: Sequence[tuple[int, PoseEstimate]]) -> pa.Table:
    image_id, det_index, crater_id, residual = [], [], [], []
    for i, est in results:
        if not est.ok:
            continue
        k = est.matches.shape[0]
        image_id.extend([i] * k)
        det_index.extend(est.matches[:, 0].tolist())
        crater_id.extend(est.matched_crater_id.tolist())
        residual.extend(est.residuals.tolist() if est.residuals.size == k else [math.nan] * k)
    return pa.table({"image_id": pa.array(image_id, pa.int64()), "detection_index": pa.array(det_index, pa.int64()),
                     "crater_id": pa.array(crater_id, pa.int64()), "residual_px": pa.array(residual, pa.float64())})


def locate_files(detections_path: str | Path, priors_path: str | Path, catalogue_path: str | Path,
                 camera_path: str | Path, out_path: str | Path, config: LocateConfig = LocateConfig(),
                 min_inliers: Sequence[int] = (), workers: int = 1, chunk_size: int = 16,
                 progress: bool = True, executor: str = "process", ray_address: str | None = None) -> dict:
    """Run STELLA-core over every image that has a prior; write ``estimates.parquet``.

    Images with a prior but no detection rows get ``no-detections``.

    Parameters
    ----------
    detections_path : str or pathlib.Path
        ``detections.parquet`` (ellipses in pixels, theta in rad).
    priors_path : str or pathlib.Path
        ``priors.parquet`` (positions m and attitudes in ``MOON_FIXED``; bounds m, deg).
    catalogue_path : str or pathlib.Path
        ``catalogue.parquet``.
    camera_path : str or pathlib.Path
        ``camera.json``.
    out_path : str or pathlib.Path
        ``estimates.parquet`` to write; ``<stem>.matches.parquet`` and
        ``<stem>.manifest.json`` go beside it, finished chunks into ``<name>.parts/`` until done.
    config : LocateConfig
        STELLA-core settings.
    min_inliers : sequence of int
        Also write ``core-X`` rows for each X.
    workers : int
        Processes (or Ray actors), :func:`stella.io.runner.run_items`.
    chunk_size : int
        Images per chunk (the unit of resumption), :func:`stella.io.runner.run_items`.
    progress : bool
        Show a progress bar.
    executor : str
        :func:`stella.io.runner.run_items` (``"process"`` or ``"ray"``).
    ray_address : str or None
        Ray cluster to join, :func:`stella.io.runner.run_items`.

    Returns
    -------
    counts : dict
        Image counts per status of method ``core``.
    """
    out_path = Path(out_path)
    det_ids, ellipses = read_detections(detections_path)
    priors = read_priors(priors_path)
    camera = read_camera(camera_path)
    check_known_ids(detections_path, "image_id", det_ids, np.fromiter(priors.keys(), dtype=np.int64), priors_path,
                    what="prior")
    order = np.argsort(det_ids, kind="stable")
    det_ids, ellipses = det_ids[order], ellipses[order]
    ids = np.array(sorted(priors), dtype=np.int64)
    lows, highs = np.searchsorted(det_ids, ids, side="left"), np.searchsorted(det_ids, ids, side="right")
    items = [(int(i), ellipses[lo:hi], priors[int(i)]) for i, lo, hi in zip(ids, lows, highs)]

    parts = out_path.with_name(out_path.name + ".parts")
    # Finished chunks are reused only by a run with the same inputs and settings.
    run_key = {"config": dataclasses.asdict(config), "min_inliers": list(min_inliers),
               "inputs": {name: sha256_file(p) for name, p in (("detections", detections_path), ("priors", priors_path),
                                                              ("catalogue", catalogue_path), ("camera", camera_path))}}
    results = run_items(items, _locate_item, init=_init_worker, init_args=(str(catalogue_path), camera, config),
                        workers=workers, executor=executor, ray_address=ray_address, chunk_size=chunk_size,
                        chunk_dir=parts, key=run_key, progress="locate" if progress else None, unit="img")
    ids = [i for i, _ in results]
    estimates = reject_noisy_fits([e for _, e in results], config.noisy_fit_ratio)
    results = list(zip(ids, estimates))
    table = estimates_table(ids, estimates, min_inliers)
    table = table.sort_by([("image_id", "ascending"), ("method", "ascending")])
    atomic_write_table(out_path, table)
    matches = _matches_table(results)
    if matches.num_rows or results:
        atomic_write_table(out_path.with_name(out_path.stem + ".matches.parquet"), matches)
    core = table.filter(pc.equal(table.column("method"), "core"))
    statuses = core.column("status").to_pylist()
    counts = {s: statuses.count(s) for s in sorted(set(statuses) | set(STATUSES))}
    runtimes = np.asarray(core.column("runtime_s").to_numpy(zero_copy_only=False))
    manifest = build_manifest("stella locate", config=dataclasses.asdict(config),
                              inputs={"detections": detections_path, "priors": priors_path,
                                      "catalogue": catalogue_path, "camera": camera_path},
                              counts={"images": len(statuses), **counts},
                              runtime_s={"median": float(np.median(runtimes)) if runtimes.size else None,
                                         "p95": float(np.percentile(runtimes, 95)) if runtimes.size else None},
                              min_inliers=list(min_inliers), workers=workers, executor=executor)
    atomic_write_json(out_path.with_name(out_path.stem + ".manifest.json"), manifest)
    remove_chunks(parts)
    return counts
