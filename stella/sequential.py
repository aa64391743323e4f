"""Sequential navigation: each image's prior position predicted by STELLA-OD from the earlier fixes.

The images are taken in time order. For image k, the accepted fixes of the images before it (the
``ok`` rows of the OD's method, e.g. ``core-6``; never a later image) within the last
``history_days`` are fitted by :func:`stella.od.api.determine_orbit` and predicted at image k's
epoch. The prior is then

* position: the OD prediction, box half-width per axis
  ``max(k_sigma * sigma_od, floor_pos_m)``, ``sigma_od`` the OD's 1-sigma 3-D position
  uncertainty at that epoch (sqrt of the trace of its predicted covariance);
* attitude: the fixed prior's (the true attitude perturbed within ``sigma_att_deg``): the OD
  does not estimate attitude, the star tracker bound stays as it is.

The fixed prior (``priors.parquet`` of the fixed mode) is used instead while fewer than
``min_fixes`` fixes are known, when the OD fit fails, when each of the latest
``disagree_fixes`` fixes lies more than ``disagree_k`` sigma (the OD gate's Mahalanobis
distance) from the fitted orbit, when ``reset_after_misses`` images in a row gave no fix, or
when the OD box would be no smaller than the fixed one. Where STELLA-core gives no pose, the OD
prediction is the fallback: an ``od-predicted`` row of ``estimates.parquet``.

Refitting cost: one cold fit (Gibbs initial orbit and the continuation) per image took 0.03 to
0.09 s for 8 to 72 fixes of the 2-day orbit on the 2-core CPU, against about 0.5 s of STELLA-core per
image (mostly the PnC); so the OD is refitted at every image, cold (no warm start, no propagation
between refits), and ``history_days`` bounds both the cost and the two-body model's error over
long arcs.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pyarrow as pa
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from catalogue_tools.index import CatalogueIndex
from stella.config import bounded, check_bounds
from stella.geometry import Camera, matrix_to_quaternion
from stella.io import atomic_write_json, atomic_write_table, build_manifest, read_json, read_table, sha256_file
from stella.io.readers import read_camera, read_detections, read_priors
from stella.io.runner import PartFormatError, decode_part, encode_part
from stella.locate import LocateConfig, _matches_table, estimates_table, locate_image, noisy_fit_limit
from stella.od.api import ODConfig, determine_orbit
from stella.od.frames import spice_frames
from stella.types import PoseEstimate, PosePrior

#: The estimates method of the OD fallback where STELLA-core gives no pose.
OD_PREDICTED = "od-predicted"
#: Where a sequential prior came from (the ``source`` column of ``priors.sequential.parquet``).
SOURCES = ("od", "fixed-few-fixes", "fixed-od-failed", "fixed-disagree", "fixed-misses", "fixed-wider")
_DAY_S = 86400.0


@dataclasses.dataclass(frozen=True)
class SequentialSettings:
    """Settings of the sequential prior (``sequential`` section of ``configs/evaluate.yaml``)."""

    k_sigma: float = bounded(3.0, gt=0)  # box half-width in OD sigmas
    floor_pos_m: float = bounded(500.0, gt=0)  # the box is never narrower than this, m
    min_fixes: int = bounded(8, ge=6)  # fewer earlier fixes: the fixed prior
    disagree_k: float = bounded(5.0, gt=0)  # a fix farther than this (gate distance) disagrees
    disagree_fixes: int = bounded(2, ge=1)  # the latest this many fixes all disagree: the fixed prior
    reset_after_misses: int = bounded(3, ge=1)  # this many images in a row without a fix: the fixed prior
    history_days: float | None = bounded(2.0, gt=0)  # fit only the fixes of the last days (None: all)

    def validate(self) -> None:
        """The declared bounds, also for settings built in code."""
        check_bounds(self)


@dataclasses.dataclass(frozen=True)
class Prediction:
    """The OD prediction at one epoch: position (3,) m ``MOON_FIXED``, 1-sigma 3-D uncertainty m,
    the gate distances of the latest fixes and the fit's wall time (s); ``position`` None when the
    fit failed."""

    position_moon: np.ndarray | None
    sigma_pos_m: float
    latest_gate_distance: np.ndarray
    fit_s: float


def fix_threshold(method: str) -> int:
    """Least inliers of an accepted fix for an estimates method (``core``: 0, ``core-X``: X).

    Parameters
    ----------
    method : str
        ``core`` or ``core-X``.

    Returns
    -------
    threshold : int
        The inlier count a core pose needs to be a fix of ``method``.
    """
    return int(method[5:]) if method.startswith("core-") and method[5:].isdigit() else 0


def predict_position(fix_et_s: np.ndarray, fix_positions_moon: np.ndarray, fix_sigma_m: np.ndarray, et_s: float,
                     mu_m3_s2: float, inertial_from_moon, od_config: ODConfig, n_latest: int) -> Prediction:
    """Fit the orbit to the given (earlier) fixes and predict the position at ``et_s``.

    Parameters
    ----------
    fix_et_s : numpy.ndarray of shape (N,)
        Epochs of the fixes, TDB s past J2000, increasing.
    fix_positions_moon : numpy.ndarray of shape (N, 3)
        The fixes, m, ``MOON_FIXED``.
    fix_sigma_m : numpy.ndarray of shape (N,)
        Their 1-sigma position uncertainties, m (weights, :func:`stella.od.api.fix_scales`).
    et_s : float
        The epoch to predict, TDB s past J2000.
    mu_m3_s2 : float
        Lunar GM, m^3/s^2.
    inertial_from_moon : callable
        ``et_s (K,) -> R_inertial_from_moon (K, 3, 3)`` (:func:`stella.od.frames.spice_frames`).
    od_config : ODConfig
        The OD settings.
    n_latest : int
        How many of the latest fixes' gate distances to return.

    Returns
    -------
    prediction : Prediction
        Position m ``MOON_FIXED`` and 1-sigma m, or ``position_moon`` None where the fit failed.
    """
    started = time.perf_counter()
    try:
        od = determine_orbit(fix_et_s, fix_positions_moon, np.array([et_s]), mu_m3_s2, od_config,
                             inertial_from_moon=inertial_from_moon, fix_sigma_m=fix_sigma_m)
    except ValueError:  # too few fixes in a window, no elliptic initial orbit
        od = None
    fit_s = time.perf_counter() - started
    if not od or not np.all(np.isfinite(od.position_moon[0])) or not np.isfinite(od.sigma_pos_m[0]):
        return Prediction(None, math.nan, np.zeros(0), fit_s)
    return Prediction(od.position_moon[0], float(od.sigma_pos_m[0]), od.fix_gate_distance[-n_latest:], fit_s)


def sequential_prior(fixed: PosePrior, prediction: Prediction | None, misses: int,
                     settings: SequentialSettings) -> tuple[PosePrior, str]:
    """The prior of one image from the OD prediction, or the fixed prior (and why).

    Parameters
    ----------
    fixed : stella.types.PosePrior
        The image's fixed prior (its attitude and bounds are kept; m, deg, ``MOON_FIXED``).
    prediction : Prediction or None
        The OD prediction at the image's epoch; None: too few earlier fixes.
    misses : int
        Images in a row, just before this one, that gave no fix.
    settings : SequentialSettings
        The box, floor and fallback settings.

    Returns
    -------
    prior : stella.types.PosePrior
        The prior to locate the image with.
    source : str
        One of :data:`SOURCES`.
    """
    if prediction is None:
        return fixed, "fixed-few-fixes"
    if prediction.position_moon is None:
        return fixed, "fixed-od-failed"
    latest = prediction.latest_gate_distance
    if latest.size >= settings.disagree_fixes and np.all(latest[-settings.disagree_fixes:] > settings.disagree_k):
        return fixed, "fixed-disagree"
    if misses >= settings.reset_after_misses:
        return fixed, "fixed-misses"
    box = max(settings.k_sigma * prediction.sigma_pos_m, settings.floor_pos_m)
    if box >= fixed.sigma_pos_m:
        return fixed, "fixed-wider"
    return PosePrior(np.asarray(prediction.position_moon, float), fixed.R_moon_from_cam, float(box),
                     fixed.sigma_att_deg), "od"


@dataclasses.dataclass
class Track:
    """The causal state of a sequential run: the accepted fixes so far and the misses in a row."""

    et_s: list[float] = dataclasses.field(default_factory=list)
    positions: list[np.ndarray] = dataclasses.field(default_factory=list)
    sigmas: list[float] = dataclasses.field(default_factory=list)
    #: The fixes' estimated detection noise, px (the noisy-fit safeguard's reference).
    sigmas_px: list[float] = dataclasses.field(default_factory=list)
    misses: int = 0

    def screen(self, estimate: PoseEstimate, ratio: float) -> PoseEstimate:
        """``estimate``, or the same with status ``noisy-fit`` when its ``sigma_px`` is above ``ratio`` times
        the median of the earlier fixes' (:func:`stella.locate.noisy_fit_limit`; causal, where the run-level
        safeguard of ``stella locate`` judges against the whole run).

        Parameters
        ----------
        estimate : stella.types.PoseEstimate
            This image's STELLA-core result (``sigma_px`` in px).
        ratio : float
            ``LocateConfig.noisy_fit_ratio`` (0: keep every pose).

        Returns
        -------
        estimate : stella.types.PoseEstimate
            ``estimate`` itself, or a copy with status ``noisy-fit``.
        """
        if estimate.ok and estimate.sigma_px > noisy_fit_limit(self.sigmas_px, ratio):
            return dataclasses.replace(estimate, status="noisy-fit")
        return estimate

    def add(self, et_s: float, estimate: PoseEstimate, threshold: int) -> None:
        """Record one image's result: a fix when the core posed it with at least ``threshold`` inliers,
        else a miss (an image without detections is neither).

        Parameters
        ----------
        et_s : float
            The image's epoch, TDB s past J2000.
        estimate : stella.types.PoseEstimate
            Its STELLA-core result (m, ``MOON_FIXED``).
        threshold : int
            Least inliers of a fix (:func:`fix_threshold`).
        """
        if estimate.ok and estimate.n_inliers >= threshold:
            self.et_s.append(float(et_s))
            self.positions.append(np.asarray(estimate.position_moon, float))
            sigma = estimate.sigma_pos_m
            self.sigmas.append(sigma if np.isfinite(sigma) else math.nan)
            self.sigmas_px.append(float(estimate.sigma_px))
            self.misses = 0
        elif estimate.status != "no-detections":  # an image without detections says nothing of the prior
            self.misses += 1

    def recent(self, et_s: float, history_days: float | None) -> np.ndarray:
        """Indices of the fixes before ``et_s`` within the last ``history_days`` (all with None).

        Parameters
        ----------
        et_s : float
            The epoch about to be predicted, TDB s past J2000.
        history_days : float or None
            The history kept, days.

        Returns
        -------
        indices : numpy.ndarray of int
            Into the fixes, in time order.
        """
        t = np.asarray(self.et_s, float)
        keep = t < et_s
        if history_days is not None:
            keep &= t >= et_s - history_days * _DAY_S
        return np.flatnonzero(keep)


@dataclasses.dataclass(frozen=True)
class Step:
    """One image of a sequential run: its prior, where it came from, the OD prediction and the core result."""

    image_id: int
    prior: PosePrior
    source: str
    predicted_position_moon: np.ndarray  # (3,) m MOON_FIXED, NaN without a prediction
    predicted_sigma_m: float
    od_fit_s: float
    estimate: PoseEstimate


def _prediction(track: Track, et_s: float, frames, od_config: ODConfig, settings: SequentialSettings
                ) -> Prediction | None:
    """The OD prediction at ``et_s`` from the track's recent fixes; None with fewer than ``min_fixes``."""
    used = track.recent(et_s, settings.history_days)
    if used.size < settings.min_fixes:
        return None
    return predict_position(np.asarray(track.et_s)[used], np.asarray(track.positions)[used],
                            np.asarray(track.sigmas)[used], et_s, frames.moon_gm_m3_s2, frames.inertial_from_moon,
                            od_config, settings.disagree_fixes)


def sequential_step(image_id: int, et_s: float, detections: np.ndarray, fixed: PosePrior, track: Track, frames,
                    index, camera: Camera, config: LocateConfig, od_config: ODConfig,
                    settings: SequentialSettings, threshold: int) -> Step:
    """Locate one image with its sequential prior, and add its fix to the track.

    Parameters
    ----------
    image_id : int
        The image.
    et_s : float
        Its epoch, TDB s past J2000 (after every epoch already in ``track``).
    detections : numpy.ndarray of shape (I, 5)
        Its detected ellipses ``[x_px, y_px, a_px, b_px, theta_rad]``.
    fixed : stella.types.PosePrior
        Its fixed prior (m, deg, ``MOON_FIXED``).
    track : Track
        The fixes of the earlier images; updated with this image's.
    frames : stella.od.frames.SpiceFrames
        ``inertial_from_moon`` and ``moon_gm_m3_s2``.
    index : catalogue_tools.index.CatalogueIndex
        The catalogue index.
    camera : stella.geometry.Camera
        Intrinsics.
    config : LocateConfig
        STELLA-core settings.
    od_config : ODConfig
        STELLA-OD settings.
    settings : SequentialSettings
        The sequential prior's settings.
    threshold : int
        Least inliers of a fix (:func:`fix_threshold`).

    Returns
    -------
    step : Step
        The prior, its source, the prediction and the core result.
    """
    prediction = _prediction(track, et_s, frames, od_config, settings)
    prior, source = sequential_prior(fixed, prediction, track.misses, settings)
    estimate = track.screen(locate_image(detections, prior, index, camera, config), config.noisy_fit_ratio)
    track.add(et_s, estimate, threshold)
    has = prediction is not None and prediction.position_moon is not None
    return Step(int(image_id), prior, source,
                np.asarray(prediction.position_moon, float) if has else np.full(3, np.nan),
                prediction.sigma_pos_m if has else math.nan, prediction.fit_s if prediction else 0.0, estimate)


def _trusted(step: Step) -> bool:
    """Whether the step's OD prediction passed the tests (it set the prior, or only the box was too wide)."""
    return step.source in ("od", "fixed-wider", "fixed-misses")


def od_predicted_table(steps: Sequence[Step]) -> pa.Table:
    """The ``od-predicted`` rows: one per image without a core pose, at the OD prediction.

    Status ``ok`` where the image had a trusted prediction, else ``od-no-prediction``; no
    attitude (the OD has none); ``sigma_pos_m`` the OD's 1-sigma 3-D uncertainty;
    ``runtime_s`` the OD fit's wall time for that image.

    Parameters
    ----------
    steps : sequence of Step
        The images of a sequential run.

    Returns
    -------
    table : pyarrow.Table
        Rows with the ``estimates.parquet`` columns (positions m, ``MOON_FIXED``).
    """
    failed = [s for s in steps if not s.estimate.ok]
    ok = [_trusted(s) and bool(np.all(np.isfinite(s.predicted_position_moon))) for s in failed]
    pos = np.array([s.predicted_position_moon if good else np.full(3, np.nan)
                    for s, good in zip(failed, ok)]).reshape(-1, 3)
    nan = np.full(len(failed), np.nan)
    return pa.table({
        "image_id": pa.array([s.image_id for s in failed], pa.int64()),
        "method": pa.array([OD_PREDICTED] * len(failed), pa.string()),
        "status": pa.array(["ok" if good else "od-no-prediction" for good in ok], pa.string()),
        **{k: pa.array(pos[:, j], pa.float64()) for j, k in enumerate(("x_m", "y_m", "z_m"))},
        **{k: pa.array(nan, pa.float64()) for k in ("qw", "qx", "qy", "qz")},
        "n_matches": pa.array([s.estimate.n_matches for s in failed], pa.int64()),
        "n_inliers": pa.array([0] * len(failed), pa.int64()),
        "runtime_s": pa.array([s.od_fit_s for s in failed], pa.float64()),
        "sigma_pos_m": pa.array([s.predicted_sigma_m if good else math.nan for s, good in zip(failed, ok)],
                                pa.float64()),
        "sigma_att_deg": pa.array(nan, pa.float64()),
        "cid_runtime_s": pa.array(nan, pa.float64()),
    })


def priors_table(steps: Sequence[Step]) -> pa.Table:
    """``priors.sequential.parquet``: the prior each image was located with, where it came from, the OD prediction.

    Parameters
    ----------
    steps : sequence of Step
        The images of a sequential run.

    Returns
    -------
    table : pyarrow.Table
        The ``priors.parquet`` columns (m, deg, ``MOON_FIXED``) plus ``source``, ``od_x_m``,
        ``od_y_m``, ``od_z_m`` (the prediction, NaN without one), ``od_sigma_pos_m`` (its 1-sigma 3-D
        uncertainty, m) and ``od_fit_s`` (s).
    """
    pos = np.array([s.prior.position_moon for s in steps]).reshape(-1, 3)
    quat = matrix_to_quaternion(np.array([s.prior.R_moon_from_cam for s in steps]).reshape(-1, 3, 3)).reshape(-1, 4)
    pred = np.array([s.predicted_position_moon for s in steps]).reshape(-1, 3)
    columns = {"image_id": pa.array([s.image_id for s in steps], pa.int64()),
               **{k: pa.array(pos[:, j], pa.float64()) for j, k in enumerate(("x_m", "y_m", "z_m"))},
               **{k: pa.array(quat[:, j], pa.float64()) for j, k in enumerate(("qw", "qx", "qy", "qz"))},
               "sigma_pos_m": pa.array([s.prior.sigma_pos_m for s in steps], pa.float64()),
               "sigma_att_deg": pa.array([s.prior.sigma_att_deg for s in steps], pa.float64()),
               "source": pa.array([s.source for s in steps], pa.string()),
               **{f"od_{k}": pa.array(pred[:, j], pa.float64()) for j, k in enumerate(("x_m", "y_m", "z_m"))},
               "od_sigma_pos_m": pa.array([s.predicted_sigma_m for s in steps], pa.float64()),
               "od_fit_s": pa.array([s.od_fit_s for s in steps], pa.float64())}
    return pa.table(columns)


# ----------------------------------------------------------------------------- files

def _inputs_in_time_order(detections_path, priors_path, epochs_path) -> list[tuple[int, float, np.ndarray, PosePrior]]:
    """(image_id, et_s, detections, fixed prior) of every image with a prior, in time order."""
    det_ids, ellipses = read_detections(detections_path)
    priors = read_priors(priors_path)
    epochs = read_table(epochs_path, required=("image_id", "et_s"))
    et_of = dict(zip(epochs.column("image_id").to_pylist(), epochs.column("et_s").to_pylist()))
    order = np.argsort(det_ids, kind="stable")
    det_ids, ellipses = det_ids[order], ellipses[order]
    items = []
    for image_id in sorted(priors, key=lambda i: (et_of[i], i)):
        lo, hi = np.searchsorted(det_ids, [image_id, image_id + 1])
        items.append((int(image_id), float(et_of[image_id]), ellipses[lo:hi], priors[image_id]))
    return items


def _load_progress(path: Path, key: dict) -> list[Step]:
    """The steps a killed run with the same key had finished (none for another key or a bad file)."""
    if not path.is_file():
        return []
    try:
        data = read_json(path)
        if not isinstance(data, dict) or data.get("key") != key:
            return []
        return [Step(*fields) for fields in decode_part(data["steps"])]
    except (PartFormatError, KeyError, TypeError, ValueError, OSError):
        return []


def _save_progress(path: Path, key: dict, steps: Sequence[Step]) -> None:
    """The finished steps, written atomically (the unit of resumption)."""
    rows = [tuple(getattr(s, f.name) for f in dataclasses.fields(Step)) for s in steps]
    atomic_write_json(path, {"key": key, "steps": encode_part(rows)})


def run_sequential(items, catalogue_path: str | Path, camera: Camera, config: LocateConfig, od_config: ODConfig,
                   settings: SequentialSettings, method: str, progress_path: Path | None = None,
                   key: dict | None = None, save_every: int = 8,
                   on_step: Callable[[int, int], None] | None = None) -> list[Step]:
    """Locate the images one after another, each with the prior that the earlier fixes give.

    Parameters
    ----------
    items : sequence of tuple
        ``(image_id, et_s, detections (I, 5), fixed prior)`` in time order.
    catalogue_path : str or pathlib.Path
        ``catalogue.parquet``.
    camera : stella.geometry.Camera
        Intrinsics.
    config : LocateConfig
        STELLA-core settings.
    od_config : ODConfig
        STELLA-OD settings of the predictions.
    settings : SequentialSettings
        The sequential prior's settings.
    method : str
        The estimates method whose fixes feed the OD (``core-6``).
    progress_path : pathlib.Path or None
        Where finished steps are kept every ``save_every`` images (None: not kept).
    key : dict or None
        What the kept steps must have been made with (inputs and settings).
    save_every : int
        Images between two saves of the progress file.
    on_step : callable or None
        Gets (done, total) after each image.

    Returns
    -------
    steps : list of Step
        One per image, in time order.
    """
    settings.validate()
    if not items:
        return []
    threshold = fix_threshold(method)
    steps = _load_progress(progress_path, key) if progress_path is not None else []
    steps = steps if [s.image_id for s in steps] == [int(i[0]) for i in items[:len(steps)]] else []
    track = Track()
    for step, item in zip(steps, items):
        track.add(item[1], step.estimate, threshold)
    index = CatalogueIndex(catalogue_path)
    with threadpool_limits(1), spice_frames(float(items[0][1])) as frames:
        for image_id, et_s, detections, fixed in items[len(steps):]:
            steps.append(sequential_step(image_id, et_s, detections, fixed, track, frames, index, camera, config,
                                         od_config, settings, threshold))
            if progress_path is not None and len(steps) % save_every == 0:
                _save_progress(progress_path, key, steps)
            if on_step is not None:
                on_step(len(steps), len(items))
    return steps


def sequential_files(detections_path: str | Path, priors_path: str | Path, epochs_path: str | Path,
                     catalogue_path: str | Path, camera_path: str | Path, out_path: str | Path,
                     config: LocateConfig = LocateConfig(), od_config: ODConfig = ODConfig(),
                     settings: SequentialSettings = SequentialSettings(), min_inliers: Sequence[int] = (),
                     method: str = "core-6", progress: bool = False) -> dict:
    """Sequential navigation over the files: ``estimates.parquet`` with ``od-predicted`` rows, and the priors used.

    Writes ``out_path`` (the ``core``, ``core-X`` and ``od-predicted`` rows),
    ``<stem>.matches.parquet``, ``<stem>.manifest.json`` and ``priors.sequential.parquet`` beside
    it, each atomically; ``<stem>.sequential.partial.json`` keeps the finished images while it
    runs, so that a killed run resumes where it stopped (with the same inputs and settings).

    Parameters
    ----------
    detections_path : str or pathlib.Path
        ``detections.parquet`` (px, rad).
    priors_path : str or pathlib.Path
        ``priors.parquet`` of the fixed prior (m, deg, ``MOON_FIXED``): the attitude of every
        prior and the fallback.
    epochs_path : str or pathlib.Path
        A table with ``image_id`` and ``et_s`` (``poses.parquet``; nothing else is read from it).
    catalogue_path : str or pathlib.Path
        ``catalogue.parquet``.
    camera_path : str or pathlib.Path
        ``camera.json``.
    out_path : str or pathlib.Path
        The ``estimates.parquet`` to write.
    config : LocateConfig
        STELLA-core settings.
    od_config : ODConfig
        STELLA-OD settings of the predictions.
    settings : SequentialSettings
        The sequential prior's settings.
    min_inliers : sequence of int
        The ``core-X`` rows.
    method : str
        The estimates method whose fixes feed the OD.
    progress : bool
        Show a progress bar.

    Returns
    -------
    counts : dict
        Images per prior source and per core status.
    """
    out_path = Path(out_path)
    items = _inputs_in_time_order(detections_path, priors_path, epochs_path)
    camera = read_camera(camera_path)
    inputs = {"detections": detections_path, "priors": priors_path, "epochs": epochs_path,
              "catalogue": catalogue_path, "camera": camera_path}
    key = {"config": dataclasses.asdict(config), "od": dataclasses.asdict(od_config),
           "sequential": dataclasses.asdict(settings), "min_inliers": list(min_inliers), "method": method,
           "inputs": {name: sha256_file(p) for name, p in inputs.items()}}
    partial = out_path.with_name(out_path.stem + ".sequential.partial.json")
    with tqdm(total=len(items), desc="sequential", unit="img", disable=not progress) as bar:
        steps = run_sequential(items, catalogue_path, camera, config, od_config, settings, method, partial,
                               _json_safe(key), on_step=lambda done, _: bar.update(done - bar.n))
    return _write_outputs(out_path, steps, min_inliers, inputs, config, settings, partial)


def _json_safe(value):
    """``value`` as JSON gives it back (tuples as lists), so that a key read from a file compares equal."""
    return json.loads(json.dumps(value, default=str, sort_keys=True))


def _write_outputs(out_path: Path, steps: list[Step], min_inliers, inputs, config, settings, partial: Path) -> dict:
    """The estimates (with ``od-predicted`` rows), matches, priors used and manifest; the progress file removed."""
    table = estimates_table([s.image_id for s in steps], [s.estimate for s in steps], min_inliers)
    table = pa.concat_tables([table, od_predicted_table(steps)])
    table = table.sort_by([("image_id", "ascending"), ("method", "ascending")])
    atomic_write_table(out_path, table)
    atomic_write_table(out_path.with_name(out_path.stem + ".matches.parquet"),
                       _matches_table([(s.image_id, s.estimate) for s in steps]))
    atomic_write_table(out_path.with_name("priors.sequential.parquet"), priors_table(steps))
    sources = [s.source for s in steps]
    statuses = [s.estimate.status for s in steps]
    counts = {"images": len(steps), "sources": {k: sources.count(k) for k in SOURCES},
              "core": {k: statuses.count(k) for k in sorted(set(statuses))}}
    runtimes = np.array([s.estimate.runtime_s for s in steps])
    manifest = build_manifest("stella evaluate --prior sequential", config=dataclasses.asdict(config),
                              inputs=inputs, counts=counts, sequential=dataclasses.asdict(settings),
                              runtime_s={"median": float(np.median(runtimes)) if runtimes.size else None,
                                         "od_fit_total": float(sum(s.od_fit_s for s in steps))},
                              min_inliers=list(min_inliers))
    atomic_write_json(out_path.with_name(out_path.stem + ".manifest.json"), manifest)
    partial.unlink(missing_ok=True)
    return counts
