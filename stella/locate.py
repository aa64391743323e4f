"""STELLA-core for one image and for a whole detections file: visibility query -> CID -> PnC.

:func:`locate_image` is the per-image pipeline; :func:`locate_files` runs it over the files of
CONVENTIONS.md (``detections.parquet``, ``priors.parquet``, ``catalogue.parquet``,
``camera.json``) and writes ``estimates.parquet``, with a progress bar, worker processes and
resumption: finished images are kept in ``<out>.parts/`` and skipped when the command is run
again, so an interrupted run loses at most one chunk.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from stella.errors import InputError
from stella.geometry import Camera, matrix_to_quaternion, quaternion_to_matrix
from datagen.random_poses import read_camera
from stella.identify import IdentifyConfig, effective_epsilon, identify_craters, match_at_position
from stella.io import atomic_write_json, atomic_write_table, build_manifest, read_json, read_table, sha256_file
from stella.pose import PoseConfig, estimate_pose
from stella.types import CraterSet, PoseEstimate, PosePrior, failed_estimate

DETECTION_COLUMNS = ("image_id", "x_px", "y_px", "a_px", "b_px", "theta_rad")
PRIOR_COLUMNS = ("image_id", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz", "sigma_pos_m", "sigma_att_deg")
STATUSES = ("ok", "no-detections", "no-candidates", "cid-failed", "pnc-failed")


@dataclasses.dataclass(frozen=True)
class LocateConfig:
    """Parameters of STELLA-core."""

    identify: IdentifyConfig = IdentifyConfig()
    pose: PoseConfig = PoseConfig()
    min_axis_px: float = 3.0   # visibility sub-catalogue: drop craters smaller than this from every pose
    rematch_iterations: int = 1  # re-identify at the PnC pose and solve again (0: the paper's single pass)
    rematch_scale: float = 2.5   # re-match within min(epsilon, rematch_scale * median residual)


def _sub_catalogue(index, prior: PosePrior, camera: Camera, config: LocateConfig) -> CraterSet:
    # The pose search bounds each rotation-vector component by sigma_att, i.e. angles up to
    # sqrt(3) sigma_att; the visibility query takes an angle, so it gets that.
    rows = index.visible_subcatalogue(prior.position_moon, prior.R_moon_from_cam, camera,
                                      sigma_pos_m=prior.sigma_pos_m,
                                      sigma_att_deg=math.sqrt(3.0) * prior.sigma_att_deg,
                                      min_axis_px=config.min_axis_px)
    arrays = index.arrays
    return CraterSet(arrays.crater_id[rows], arrays.centres_moon[rows], arrays.a_m[rows], arrays.b_m[rows],
                     arrays.theta_rad[rows])


def locate_image(detections: np.ndarray, prior: PosePrior, index, camera: Camera,
                 config: LocateConfig = LocateConfig()) -> PoseEstimate:
    """STELLA-core for one image: sub-catalogue, crater identification, robust PnC.

    Parameters
    ----------
    detections : (I, 5) detected ellipses.
    prior : the coarse pose and its bounds.
    index : a :class:`catalogue_tools.index.CatalogueIndex` (anything with ``arrays`` and
        ``visible_subcatalogue``).
    camera : intrinsics.

    Returns
    -------
    PoseEstimate; never raises for a failed image (its ``status`` says why).
    """
    start = time.perf_counter()
    detections = np.asarray(detections, dtype=float).reshape(-1, 5)
    if detections.shape[0] == 0:
        return failed_estimate("no-detections", time.perf_counter() - start)
    craters = _sub_catalogue(index, prior, camera, config)
    identification = identify_craters(detections, craters, prior, camera, config.identify)
    if identification.status != "ok":
        return failed_estimate(identification.status, time.perf_counter() - start, identification.n_matches)
    matches = identification.matches
    estimate = estimate_pose(detections[matches[:, 0]], craters.subset(matches[:, 1]), prior, camera,
                             initial_position_moon=identification.position_moon, config=config.pose)
    epsilon = effective_epsilon(config.identify, camera)
    for _ in range(config.rematch_iterations):
        # The PnC pose is far better than the CID hypothesis, so correspondences can be taken
        # again from it, within a threshold set by the residual scale rather than epsilon.
        if not estimate.ok:
            break
        tolerance = epsilon
        if config.rematch_scale > 0 and estimate.residuals.size:
            tolerance = min(epsilon, config.rematch_scale * float(np.median(estimate.residuals)))
        new_matches, _ = match_at_position(detections, craters, estimate.position_moon, estimate.R_moon_from_cam,
                                           camera, max(tolerance, config.pose.min_c))
        if new_matches.shape[0] < config.pose.min_matches:
            break
        refined = estimate_pose(detections[new_matches[:, 0]], craters.subset(new_matches[:, 1]), prior, camera,
                                initial_position_moon=estimate.position_moon, config=config.pose)
        if not refined.ok:
            break
        matches, estimate = new_matches, refined
    return dataclasses.replace(estimate, matches=matches, matched_crater_id=craters.crater_id[matches[:, 1]],
                               runtime_s=time.perf_counter() - start)


# ----------------------------------------------------------------------------- files
def _image_ids(table: pa.Table, path: Path) -> np.ndarray:
    column = table.column("image_id")
    if not pa.types.is_integer(column.type):
        raise InputError(f"{path}: column 'image_id' has type {column.type}, expected int64")
    if column.null_count:
        row = int(np.flatnonzero(np.asarray(column.is_null().to_numpy(zero_copy_only=False)))[0])
        raise InputError(f"{path}: column 'image_id', row {row}: value is missing")
    return np.asarray(column.to_numpy(zero_copy_only=False)).astype(np.int64)


def _finite_column(table: pa.Table, name: str, path: Path) -> np.ndarray:
    column = table.column(name)
    if not (pa.types.is_floating(column.type) or pa.types.is_integer(column.type)):
        raise InputError(f"{path}: column '{name}' has type {column.type}, expected float64")
    values = np.asarray(column.to_numpy(zero_copy_only=False), dtype=float)
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(f"{path}: column '{name}', row {row}: value {float(values[row])!r} is not finite")
    return values


def read_detections(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read and validate ``detections.parquet`` -> (image_id (N,), ellipses (N, 5)).

    A NaN, a non-positive axis or ``b > a`` is reported with its row.
    """
    path = Path(path)
    table = read_table(path, DETECTION_COLUMNS)
    image_id = _image_ids(table, path)
    ellipses = np.column_stack([_finite_column(table, name, path) for name in DETECTION_COLUMNS[1:]])
    for k, name in ((2, "a_px"), (3, "b_px")):
        bad = ellipses[:, k] <= 0
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise InputError(f"{path}: column '{name}', row {row}: value {float(ellipses[row, k])!r} must be positive")
    bad = ellipses[:, 3] > ellipses[:, 2] * (1 + 1e-9)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(f"{path}: column 'b_px', row {row}: value {float(ellipses[row, 3])!r} exceeds a_px "
                         f"{float(ellipses[row, 2])!r} (CONVENTIONS.md: a_px >= b_px)")
    bad = (ellipses[:, 4] < 0) | (ellipses[:, 4] >= np.pi)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(f"{path}: column 'theta_rad', row {row}: value {float(ellipses[row, 4])!r} is outside "
                         "[0, pi) (CONVENTIONS.md)")
    return image_id, ellipses


def read_priors(path: str | Path) -> dict[int, PosePrior]:
    """Read and validate ``priors.parquet`` -> {image_id: PosePrior}."""
    path = Path(path)
    table = read_table(path, PRIOR_COLUMNS)
    image_id = _image_ids(table, path)
    values = {name: _finite_column(table, name, path) for name in PRIOR_COLUMNS[1:]}
    for name in ("sigma_pos_m", "sigma_att_deg"):
        bad = values[name] < 0
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise InputError(f"{path}: column '{name}', row {row}: value {float(values[name][row])!r} must be >= 0")
    q = np.column_stack([values[k] for k in ("qw", "qx", "qy", "qz")])
    norm = np.linalg.norm(q, axis=1)
    bad = np.abs(norm - 1.0) > 1e-6
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(f"{path}: columns 'qw..qz', row {row}: quaternion norm {float(norm[row])!r} is not 1")
    _, first = np.unique(image_id, return_index=True)
    if first.size != image_id.size:
        dup = np.setdiff1d(np.arange(image_id.size), first)[0]
        raise InputError(f"{path}: column 'image_id', row {dup}: value {image_id[dup]} appears twice")
    R = quaternion_to_matrix(q)
    position = np.column_stack([values["x_m"], values["y_m"], values["z_m"]])
    return {int(i): PosePrior(position[k], R[k], float(values["sigma_pos_m"][k]), float(values["sigma_att_deg"][k]))
            for k, i in enumerate(image_id)}


def estimates_table(image_ids: Sequence[int], estimates: Sequence[PoseEstimate],
                    min_inliers: Iterable[int] = ()) -> pa.Table:
    """The ``estimates.parquet`` rows: method ``core`` for every image, plus ``core-X`` rows.

    Besides the CONVENTIONS.md columns, ``sigma_pos_m`` (1-sigma 3-D position uncertainty:
    sqrt(trace) of the pose covariance's position block, m) and ``sigma_att_deg`` (the same for
    the attitude's rotation vector, deg); NaN where a row has no pose.
    """
    rows: dict[str, list] = {k: [] for k in ("image_id", "method", "status", "x_m", "y_m", "z_m", "qw", "qx", "qy",
                                             "qz", "n_matches", "n_inliers", "runtime_s", "sigma_pos_m",
                                             "sigma_att_deg")}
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
    })


# Worker state: each process loads the catalogue and builds its index once.
_WORKER: dict = {}


def _init_worker(catalogue_path: str, camera: Camera, config: LocateConfig) -> None:
    from catalogue_tools.index import CatalogueIndex

    threadpool_limits(1)  # tiny linear algebra: BLAS threads only add contention
    _WORKER["index"] = CatalogueIndex(catalogue_path)
    _WORKER["camera"] = camera
    _WORKER["config"] = config


def _run_chunk(items: list[tuple[int, np.ndarray, PosePrior]]) -> list[tuple[int, PoseEstimate]]:
    out = []
    for image_id, detections, prior in items:
        estimate = locate_image(detections, prior, _WORKER["index"], _WORKER["camera"], _WORKER["config"])
        out.append((image_id, estimate))
    return out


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
                 progress: bool = True) -> dict:
    """Run STELLA-core over every image that has a prior; write ``estimates.parquet``.

    Images with a prior but no detection rows get ``no-detections``. Returns the status counts.
    """
    out_path = Path(out_path)
    det_ids, ellipses = read_detections(detections_path)
    priors = read_priors(priors_path)
    camera = read_camera(camera_path)  # datagen's camera.json reader
    unknown = np.setdiff1d(np.unique(det_ids), np.fromiter(priors.keys(), dtype=np.int64))
    if unknown.size:
        raise InputError(f"{detections_path}: column 'image_id' value {int(unknown[0])} has no row in {priors_path}")
    order = np.argsort(det_ids, kind="stable")
    det_ids, ellipses = det_ids[order], ellipses[order]
    ids = np.array(sorted(priors), dtype=np.int64)
    lows, highs = np.searchsorted(det_ids, ids, side="left"), np.searchsorted(det_ids, ids, side="right")
    per_image = {int(i): ellipses[lo:hi] for i, lo, hi in zip(ids, lows, highs)}

    parts = out_path.with_name(out_path.name + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    # Finished chunks are reused only by a run with the same inputs and settings.
    run_key = {"config": dataclasses.asdict(config), "min_inliers": list(min_inliers),
               "inputs": {name: sha256_file(p) for name, p in (("detections", detections_path), ("priors", priors_path),
                                                              ("catalogue", catalogue_path), ("camera", camera_path))}}
    key_file = parts / "run.json"
    if key_file.is_file() and read_json(key_file) != json.loads(json.dumps(run_key)):
        for stale in parts.glob("*.parquet"):
            stale.unlink()
        if progress:
            tqdm.write(f"note: {parts} came from other inputs or settings; starting again")
    atomic_write_json(key_file, run_key)
    done: set[int] = set()
    for part in sorted(parts.glob("part-*.parquet")):
        done.update(int(i) for i in pq.read_table(part, columns=["image_id"]).column("image_id").to_pylist())
    todo = [int(i) for i in ids if i not in done]
    chunks = [[(i, per_image[i], priors[i]) for i in todo[k:k + chunk_size]] for k in range(0, len(todo), chunk_size)]
    next_part = len(list(parts.glob("part-*.parquet")))

    def save(results: list[tuple[int, PoseEstimate]]) -> None:
        nonlocal next_part
        ids = [i for i, _ in results]
        ests = [e for _, e in results]
        atomic_write_table(parts / f"matches-{next_part:06d}.parquet", _matches_table(results))
        atomic_write_table(parts / f"part-{next_part:06d}.parquet", estimates_table(ids, ests, min_inliers))
        next_part += 1

    bar = tqdm(total=len(priors), initial=len(done), desc="locate", unit="img", disable=not progress)
    if workers <= 1:
        _init_worker(str(catalogue_path), camera, config)
        for chunk in chunks:
            results = _run_chunk(chunk)
            save(results)
            bar.update(len(results))
    else:
        with ProcessPoolExecutor(max_workers=workers, initializer=_init_worker,
                                 initargs=(str(catalogue_path), camera, config)) as pool:
            for results in pool.map(_run_chunk, chunks):
                save(results)
                bar.update(len(results))
    bar.close()

    tables = [pq.read_table(p) for p in sorted(parts.glob("part-*.parquet"))]
    table = pa.concat_tables(tables) if tables else estimates_table([], [], min_inliers)
    table = table.sort_by([("image_id", "ascending"), ("method", "ascending")])
    match_tables = [pq.read_table(p) for p in sorted(parts.glob("matches-*.parquet"))]
    atomic_write_table(out_path, table)
    if match_tables:
        atomic_write_table(out_path.with_name(out_path.stem + ".matches.parquet"), pa.concat_tables(match_tables))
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
                              min_inliers=list(min_inliers), workers=workers)
    atomic_write_json(out_path.with_name(out_path.stem + ".manifest.json"), manifest)
    for p in [*parts.glob("*.parquet"), key_file]:
        p.unlink()
    parts.rmdir()
    return counts
