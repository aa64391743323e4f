"""``datagen masks``: ground-truth image ellipses and COCO instance masks from poses and a catalogue.

Only the poses, the camera and the catalogue are needed (and the terrain, for the line-of-sight
test), so the same ground truth serves images from ``datagen render`` or from an external
renderer (PANGU, Blender) for the same poses.

Per image (STELLA paper, section "Crater catalogue": craters are projected with the true pose;
the filters follow the idea of the paper's supplementary material, each a :class:`MaskConfig`
value):

1. candidates: craters whose centre direction lies inside the camera's view cone (plus a margin)
   on the visible side of the Moon;
2. :func:`stella.geometry.project_craters` (the same projection every stage uses): drops craters
   behind the camera, whose rim plane faces away, beyond the limb, or not imaged as an ellipse;
3. semi-minor axis >= ``min_b_px``; axis ratio a/b <= ``max_axis_ratio``;
4. fraction of the 3D rim (``rim_points`` samples) that projects inside the image
   >= ``min_rim_fraction_in_image``;
5. emission angle (crater normal to camera) <= ``max_emission_angle_deg``;
6. line of sight: at least ``min_unoccluded_fraction`` of ``occlusion_rim_points`` rim points
   are not hidden by terrain between them and the camera.

With ``world: moon`` the background craters of the moon world (docs/world.md) are labelled too,
through the same filters, with ``in_catalogue`` false; training uses every label, navigation
(simulated detections, identification, metrics) only ``in_catalogue`` ones.

7. when the images are there (``datagen dataset`` renders first): every label records how plainly
   its image shows the crater, ``contrast`` (:func:`stella.geometry.visibility.label_contrast`),
   and labels below ``min_label_contrast`` are dropped (``not-shown``; 0, the default, keeps all).

Outputs (docs/conventions.md): ``gt_ellipses.parquet`` (``image_id, crater_id, x_px, y_px, a_px, b_px,
theta_rad, in_catalogue, contrast``; ``contrast`` NaN without an image) and ``annotations.json``
(COCO instance segmentation, one category ``crater``, compressed RLE masks from pycocotools, ``bbox``
and ``area`` of the mask, and per annotation the
extra keys ``crater_id``, ``in_catalogue``, ``ellipse`` = ``{"x_px", "y_px", "a_px", "b_px", "theta_rad"}``
and, for a rendered image, ``contrast``).
A pixel (u, v) (centres at integers) is inside when ``[u v 1] A [u v 1]^T < 0`` for the
ellipse's conic ``A``; the image file names are ``images/{image_id:06d}.png``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np
import pyarrow as pa
from tqdm import tqdm

from catalogue_tools.morphology import rim_crest_m
from catalogue_tools.schema import crater_set, load_catalogue
from datagen.terrain_sampling import line_of_sight_clear, load_terrain
from stella.config import bounded, check_bounds, to_mapping
from stella.errors import ConfigError, InputError
from stella.geometry import (
    MOON_RADIUS_M,
    REASON_NAMES,
    Camera,
    CraterSet,
    project_craters,
    project_points,
    rasterize_ellipse,
    rim_points_moon,
)
from stella.geometry.visibility import contrast_test_applies, label_contrast
from stella.io import atomic_write_json, atomic_write_table, build_manifest
from stella.io.dataset import Dataset
from stella.io.png import png_size_problem
from stella.io.readers import PoseSet
from stella.io.runner import run_items

GT_COLUMNS = ("image_id", "crater_id", "x_px", "y_px", "a_px", "b_px", "theta_rad", "in_catalogue", "contrast")
COCO_CATEGORY = {"id": 1, "name": "crater", "supercategory": "landform"}

#: Rejection reasons counted in the manifest, after those of :data:`stella.geometry.REASON_NAMES`.
REJECT_OUTSIDE_VIEW = "outside-view-cone"
REJECT_SMALL = "semi-minor-axis-below-min"
REJECT_RATIO = "axis-ratio-above-max"
REJECT_RIM_OUTSIDE = "rim-fraction-in-image-below-min"
REJECT_EMISSION = "emission-angle-above-max"
REJECT_OCCLUDED = "hidden-by-terrain"
REJECT_EMPTY_MASK = "empty-mask"
REJECT_NOT_SHOWN = "not-shown"


@dataclass(frozen=True)
class MaskConfig:
    """Ground-truth filters (module docstring); pixels, degrees, metres."""

    min_b_px: float = bounded(3.0, ge=0)
    max_axis_ratio: float = bounded(4.0, ge=1)
    min_rim_fraction_in_image: float = bounded(0.5, ge=0, le=1)
    max_emission_angle_deg: float = bounded(85.0, gt=0, le=90)
    exclude_beyond_limb: bool = True
    check_terrain_occlusion: bool = True
    min_unoccluded_fraction: float = bounded(0.5, ge=0, le=1)
    occlusion_rim_points: int = bounded(8, ge=1)
    occlusion_samples: int = bounded(32, ge=1)
    occlusion_height_margin_m: float = bounded(3000.0, ge=0)
    rim_points: int = bounded(64, ge=8)
    #: Extra angle around the image's half-diagonal field of view for the candidate cone, degrees.
    view_cone_margin_deg: float = bounded(5.0, ge=0, lt=90)
    #: Also rasterise COCO RLE masks into ``annotations.json`` (false: ``gt_ellipses.parquet``
    #: only, for the geometry-only evaluation of many poses without images).
    coco_masks: bool = True
    #: World whose craters are labelled (docs/world.md): ``legacy`` the catalogue's only; ``moon``
    #: also the background craters below the catalogue's smallest diameter (``in_catalogue``
    #: false). Must match ``render.world`` so that labels are the craters drawn.
    world: Literal["legacy", "moon"] = "legacy"
    #: Labels of craters that their rendered image does not show are dropped (rejection
    #: ``not-shown``): a label is kept when the grey-level spread inside its mask is at least this
    #: multiple of the spread around it (:func:`stella.geometry.visibility.label_contrast`; a
    #: flat, degraded crater under a high Sun is about 1). Needs the images; 0 keeps every label.
    #: Either way, every label of a rendered image records its ratio (``contrast``).
    min_label_contrast: float = bounded(0.0, ge=0, le=100)
    #: ... applied to craters whose mask box is smaller than this many px on its longer side only
    #: (null: to every crater): a large crater's interior holds other craters and texture.
    label_contrast_below_px: float | None = bounded(None, gt=0)

    def validate(self) -> None:
        """The world by name (the loader checks the declared bounds; this also serves configs built in code)."""
        check_bounds(self)
        if self.world not in ("legacy", "moon"):
            raise ConfigError(f"field 'masks.world', value {self.world!r} is out of range")


@dataclass(frozen=True)
class ImageTruth:
    """Ground truth of one image: K craters, ellipses (K, 5) and rejection counts."""

    crater_id: np.ndarray
    ellipses: np.ndarray
    rejected: dict[str, int]
    #: (K,) bool: the crater is in the catalogue (False: a background crater of the moon world).
    in_catalogue: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.in_catalogue is None:
            object.__setattr__(self, "in_catalogue", np.ones(self.crater_id.shape[0], dtype=bool))


def _count(rejected: dict[str, int], name: str, n: int) -> None:
    if n:
        rejected[name] = rejected.get(name, 0) + int(n)


def view_cone_candidates(catalogue: CraterSet, position_moon: np.ndarray, R_moon_from_cam: np.ndarray,
                         camera: Camera, margin_deg: float) -> np.ndarray:
    """Indices of craters whose centre is on the visible side of the Moon and inside the widened view cone.

    Parameters
    ----------
    catalogue : stella.types.CraterSet
        The craters (rim centres m, ``MOON_FIXED``; semi-axes m).
    position_moon : numpy.ndarray of shape (3,)
        Camera centre, m, ``MOON_FIXED``.
    R_moon_from_cam : numpy.ndarray of shape (3, 3)
        Attitude: rotation from the camera frame to ``MOON_FIXED`` (third column: the boresight).
    camera : stella.geometry.Camera
        Intrinsics (its half-diagonal field of view).
    margin_deg : float
        Widening of the view cone's half-angle, degrees (the half-angle is capped at 89.9 degrees).

    Returns
    -------
    indices : numpy.ndarray of shape (K,), int
        Rows of ``catalogue``, increasing.
    """
    r = np.asarray(position_moon, dtype=float)
    boresight = np.asarray(R_moon_from_cam, dtype=float)[:, 2]
    half = min(camera.half_diagonal_fov_rad + math.radians(margin_deg), math.radians(89.9))
    # Facing side: the camera is above each centre's horizon plane on the sphere (with slack).
    facing = catalogue.up @ r > MOON_RADIUS_M * 0.98
    to_centre = catalogue.centres_moon - r
    dist = np.linalg.norm(to_centre, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_angle = (to_centre @ boresight) / dist
    # A crater of radius a subtends up to asin(a / dist) more than its centre direction.
    slack = np.arcsin(np.clip(catalogue.a_m / np.maximum(dist, 1.0), 0.0, 1.0))
    inside = np.arccos(np.clip(cos_angle, -1.0, 1.0)) <= half + slack
    return np.flatnonzero(facing & inside)


def background_crater_set(world: Any, position_moon: np.ndarray, R_moon_from_cam: np.ndarray, camera: Camera,
                          config: MaskConfig, samples: int = 65) -> CraterSet:
    """Background craters (moon world) that may be labelled in this view: centres on their rim planes.

    Craters come from ``world.background`` around a ``samples`` x ``samples`` grid of the image's
    footprints on the sphere, down to the diameter whose semi-minor axis could still reach
    ``min_b_px`` there (b_px <= b_m f / range). Each centre is put where the drawn surface puts
    its rim: base terrain (DEM + catalogue relief) plus the relief of larger background craters
    at the centre, plus the crater's own degraded rim crest (the catalogue's rim-height
    convention).

    Parameters
    ----------
    world : catalogue_tools.dem.Terrain
        A moon-world terrain (with ``background``, ``background_shapes`` and ``surface_at_unit``).
    position_moon : numpy.ndarray of shape (3,)
        Camera centre, m, ``MOON_FIXED``.
    R_moon_from_cam : numpy.ndarray of shape (3, 3)
        Attitude: rotation from the camera frame to ``MOON_FIXED``.
    camera : stella.geometry.Camera
        Intrinsics.
    config : MaskConfig
        Its ``min_b_px``.
    samples : int
        Grid points per image side (the grid extends 16 px beyond the image).

    Returns
    -------
    craters : stella.types.CraterSet
        The background craters (centres m, ``MOON_FIXED``; semi-axes m; angle rad), possibly empty.
    """
    r = np.asarray(position_moon, dtype=float).reshape(3)
    R = np.asarray(R_moon_from_cam, dtype=float).reshape(3, 3)
    pad = 16.0
    us = np.linspace(-pad, camera.width_px - 1 + pad, samples)
    vs = np.linspace(-pad, camera.height_px - 1 + pad, samples)
    uu, vv = np.meshgrid(us, vs)
    rays = np.stack([(uu.ravel() - camera.cx_px) / camera.fx_px, (vv.ravel() - camera.cy_px) / camera.fy_px,
                     np.ones(uu.size)], axis=1) @ R.T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    b = rays @ r
    disc = b * b - (r @ r - MOON_RADIUS_M ** 2)
    hit = disc >= 0
    t = -b[hit] - np.sqrt(disc[hit])
    ok = t > 0
    points = r + t[ok, None] * rays[hit][ok]
    if points.shape[0] == 0:
        return CraterSet.from_arrays(np.zeros(0, np.int64), np.zeros((0, 3)), [], [], [])
    min_d = 0.9 * 2.0 * config.min_b_px * t[ok] / camera.fx_px
    craters = world.background.craters_near(points / MOON_RADIUS_M, np.maximum(min_d, 1e-3))
    if len(craters) == 0:
        return CraterSet.from_arrays(np.zeros(0, np.int64), np.zeros((0, 3)), [], [], [])
    d = craters.a_m + craters.b_m
    craters = craters.subset(d >= np.min(min_d))
    shapes = world.background_shapes(craters)
    height = world.surface_at_unit(shapes.up)[0]
    for level in np.unique(craters.level):
        bigger = np.flatnonzero(craters.level < level)
        mine = np.flatnonzero(craters.level == level)
        if bigger.size:
            height[mine] += world.background_relief(craters.subset(bigger)).height_at_unit(shapes.up[mine])
    height += rim_crest_m(shapes.depth_m, shapes.rim_height_m, shapes.peak_m, shapes.morph, shapes.s_idx, shapes.fill_m,
                          rho=shapes.crest_rho)
    centres = shapes.up * (MOON_RADIUS_M + height)[:, None]
    return CraterSet.from_arrays(craters.crater_id, centres, craters.a_m, craters.b_m, craters.theta_rad)


def _concatenate_sets(first: CraterSet, second: CraterSet) -> CraterSet:
    return CraterSet.from_arrays(np.concatenate([first.crater_id, second.crater_id]),
                                 np.concatenate([first.centres_moon, second.centres_moon]),
                                 np.concatenate([first.a_m, second.a_m]), np.concatenate([first.b_m, second.b_m]),
                                 np.concatenate([first.theta_rad, second.theta_rad]))


def image_ground_truth(catalogue: CraterSet, position_moon: np.ndarray, R_moon_from_cam: np.ndarray,
                       camera: Camera, config: MaskConfig, terrain: Any = None, world: Any = None) -> ImageTruth:
    """Visible craters of one pose and their image ellipses (module docstring, steps 1-6).

    ``world``: a moon-world :class:`catalogue_tools.dem.Terrain` whose background craters are
    labelled too (:func:`background_crater_set`; ``in_catalogue`` False), through the same filters.
    Returns craters in increasing ``crater_id`` order (catalogue craters first: background ids
    have bit 62 set).

    Parameters
    ----------
    catalogue : stella.types.CraterSet
        The craters (rim centres m in ``MOON_FIXED``, semi-axes m, angle rad).
    position_moon : numpy.ndarray of shape (3,)
        Camera centre, m, ``MOON_FIXED``.
    R_moon_from_cam : numpy.ndarray of shape (3, 3)
        Attitude: rotation from the camera frame to ``MOON_FIXED``.
    camera : stella.geometry.Camera
        Intrinsics (pixels).
    config : MaskConfig
        The filters.
    terrain : HeightModel or None
        Height model for the line-of-sight test (None: the test is skipped).
    world : catalogue_tools.dem.Terrain or None
        See above (None: catalogue craters only).

    Returns
    -------
    truth : ImageTruth
        Crater ids, ellipses ``[x_px, y_px, a_px, b_px, theta_rad]``, rejection counts, ``in_catalogue``.
    """
    r = np.asarray(position_moon, dtype=float).reshape(3)
    R = np.asarray(R_moon_from_cam, dtype=float).reshape(3, 3)
    rejected: dict[str, int] = {}
    idx = view_cone_candidates(catalogue, r, R, camera, config.view_cone_margin_deg)
    _count(rejected, REJECT_OUTSIDE_VIEW, len(catalogue) - idx.size)
    n_catalogue = idx.size
    if world is not None and getattr(world, "background", None) is not None:
        background = background_crater_set(world, r, R, camera, config)
        inside = view_cone_candidates(background, r, R, camera, config.view_cone_margin_deg)
        catalogue = _concatenate_sets(catalogue.subset(idx), background.subset(inside))
        idx = np.arange(len(catalogue))
    is_catalogue = np.arange(idx.size) < n_catalogue
    empty = ImageTruth(np.zeros(0, np.int64), np.zeros((0, 5)), rejected, np.zeros(0, dtype=bool))
    if idx.size == 0:
        return empty
    limb_radius = MOON_RADIUS_M if config.exclude_beyond_limb else 0.0
    proj = project_craters(catalogue.centres_moon[idx], catalogue.a_m[idx], catalogue.b_m[idx],
                           catalogue.theta_rad[idx], r, R, camera, moon_radius_m=limb_radius)
    for code, name in REASON_NAMES.items():
        if name != "visible":
            _count(rejected, name, int(np.sum(proj.reason == code)))
    keep = proj.visible
    ell = proj.ellipses
    with np.errstate(invalid="ignore"):
        small = keep & (ell[:, 3] < config.min_b_px)
        _count(rejected, REJECT_SMALL, int(small.sum()))
        keep &= ~small
        ratio = keep & (ell[:, 2] > config.max_axis_ratio * ell[:, 3])
        _count(rejected, REJECT_RATIO, int(ratio.sum()))
        keep &= ~ratio
    sel = np.flatnonzero(keep)
    if sel.size:
        rim = rim_points_moon(catalogue.centres_moon[idx[sel]], catalogue.a_m[idx[sel]], catalogue.b_m[idx[sel]],
                              catalogue.theta_rad[idx[sel]], n_points=config.rim_points)
        px, depth = project_points(rim.reshape(-1, 3), r, R, camera)
        px = px.reshape(sel.size, config.rim_points, 2)
        depth = depth.reshape(sel.size, config.rim_points)
        with np.errstate(invalid="ignore"):
            inside = ((depth > 0) & (px[..., 0] >= -0.5) & (px[..., 0] <= camera.width_px - 0.5)
                      & (px[..., 1] >= -0.5) & (px[..., 1] <= camera.height_px - 0.5))
        low = inside.mean(axis=1) < config.min_rim_fraction_in_image
        _count(rejected, REJECT_RIM_OUTSIDE, int(low.sum()))
        keep[sel[low]] = False
    sel = np.flatnonzero(keep)
    if sel.size:
        up = catalogue.up[idx[sel]]
        to_cam = r - catalogue.centres_moon[idx[sel]]
        cos_emission = np.sum(up * to_cam, axis=1) / np.linalg.norm(to_cam, axis=1)
        steep = cos_emission < math.cos(math.radians(config.max_emission_angle_deg))
        _count(rejected, REJECT_EMISSION, int(steep.sum()))
        keep[sel[steep]] = False
    # Catalogue and background craters separately: the start offset follows the smallest crater,
    # and the catalogue's labels must not depend on the background's.
    for group in (is_catalogue, ~is_catalogue):
        sel = np.flatnonzero(keep & group)
        if not (sel.size and config.check_terrain_occlusion and terrain is not None):
            continue
        k = config.occlusion_rim_points
        rim = rim_points_moon(catalogue.centres_moon[idx[sel]], catalogue.a_m[idx[sel]], catalogue.b_m[idx[sel]],
                              catalogue.theta_rad[idx[sel]], n_points=k)
        clear = line_of_sight_clear(terrain, rim.reshape(-1, 3), r, n_samples=config.occlusion_samples,
                                    height_margin_m=config.occlusion_height_margin_m,
                                    start_offset_m=float(np.clip(0.1 * np.min(catalogue.b_m[idx[sel]]), 5.0, 100.0)))
        hidden = clear.reshape(sel.size, k).mean(axis=1) < config.min_unoccluded_fraction
        _count(rejected, REJECT_OCCLUDED, int(hidden.sum()))
        keep[sel[hidden]] = False
    sel = np.flatnonzero(keep)
    ids = catalogue.crater_id[idx[sel]]
    order = np.argsort(ids, kind="stable")
    return ImageTruth(ids[order], ell[sel[order]], rejected, is_catalogue[sel[order]])


# ----------------------------------------------------------------------------------------------
# masks and COCO
# ----------------------------------------------------------------------------------------------

# ellipse_bbox_px and rasterize_ellipse live in stella.geometry.conics (training rasterises pseudo-labels too).


def ellipse_record(ellipse: np.ndarray) -> dict[str, float]:
    """The ``ellipse`` key of a COCO annotation.

    Parameters
    ----------
    ellipse : numpy.ndarray of shape (5,)
        Image ellipse ``[x_px, y_px, a_px, b_px, theta_rad]``.

    Returns
    -------
    record : dict of str to float
        ``{"x_px", "y_px", "a_px", "b_px", "theta_rad"}``.
    """
    return {name: float(v) for name, v in zip(("x_px", "y_px", "a_px", "b_px", "theta_rad"), ellipse)}


def coco_annotations_for_image(image_id: int, crater_id: np.ndarray, ellipses: np.ndarray, camera: Camera,
                               first_annotation_id: int,
                               in_catalogue: np.ndarray | None = None, image: np.ndarray | None = None,
                               ) -> tuple[list[dict[str, Any]], np.ndarray]:
    """COCO annotations of one image; returns them and a (K,) bool of the craters kept (non-empty masks).

    Each annotation carries ``in_catalogue`` (default True for every crater).

    Parameters
    ----------
    image_id : int
        The image's id.
    crater_id : numpy.ndarray of shape (K,), int64
        Crater ids.
    ellipses : numpy.ndarray of shape (K, 5)
        Image ellipses ``[x_px, y_px, a_px, b_px, theta_rad]``.
    camera : stella.geometry.Camera
        Intrinsics (the image size).
    first_annotation_id : int
        Id of the first annotation; the next ones count up.
    in_catalogue : numpy.ndarray of shape (K,), bool, or None
        Whether each crater is in the catalogue (None: all).
    image : numpy.ndarray of shape (H, W) or None, optional
        The rendered image, grey levels: each annotation then records ``contrast``
        (:func:`stella.geometry.visibility.label_contrast` of its mask).

    Returns
    -------
    annotations : list of dict
        COCO annotations with RLE masks, one per kept crater.
    kept : numpy.ndarray of shape (K,), bool
        The craters whose mask is non-empty.
    """
    if in_catalogue is None:
        in_catalogue = np.ones(len(crater_id), dtype=bool)
    from pycocotools import mask as mask_utils  # heavy, optional

    annotations = []
    kept = np.zeros(len(crater_id), dtype=bool)
    next_id = first_annotation_id
    for k, (cid, ell) in enumerate(zip(crater_id, ellipses)):
        mask = rasterize_ellipse(ell, camera.width_px, camera.height_px)
        if not mask.any():  # (a full-frame scan, but a cheap one next to a copy)
            continue
        if not mask.flags.f_contiguous:  # rasterize_ellipse already builds it column-major
            mask = np.asfortranarray(mask)
        rle = mask_utils.encode(mask)
        area = float(mask_utils.area(rle))
        bbox = [float(v) for v in mask_utils.toBbox(rle)]
        counts = rle["counts"].decode("ascii") if isinstance(rle["counts"], bytes) else rle["counts"]
        annotation = {"id": next_id, "image_id": int(image_id), "category_id": COCO_CATEGORY["id"],
                      "segmentation": {"size": [camera.height_px, camera.width_px], "counts": counts},
                      "area": area, "bbox": bbox, "iscrowd": 0, "crater_id": int(cid),
                      "in_catalogue": bool(in_catalogue[k]), "ellipse": ellipse_record(ell)}
        if image is not None:
            x0, y0 = int(bbox[0]), int(bbox[1])
            patch = mask[y0:y0 + int(math.ceil(bbox[3])), x0:x0 + int(math.ceil(bbox[2]))]
            annotation["contrast"] = _json_ratio(label_contrast(image, y0, x0, patch))
        annotations.append(annotation)
        kept[k] = True
        next_id += 1
    return annotations, kept


def _json_ratio(value: float) -> float:
    """A contrast ratio that JSON can hold (an infinite one, flat surroundings, becomes 1e9)."""
    return float(min(value, 1e9))


def image_file_name(image_id: int) -> str:
    """``images/{image_id:06d}.png`` (docs/conventions.md), relative to the dataset folder.

    Parameters
    ----------
    image_id : int
        The image's id.

    Returns
    -------
    name : str
        The relative file name.
    """
    return f"images/{int(image_id):06d}.png"


def read_image_file(path: Path, camera: Camera) -> tuple[np.ndarray | None, str | None]:
    """The image at ``path`` as grey levels, or why it cannot be used (missing, damaged, the wrong size).

    Parameters
    ----------
    path : pathlib.Path
        The image file.
    camera : stella.geometry.Camera
        Intrinsics (``width_px``, ``height_px``).

    Returns
    -------
    image : numpy.ndarray of shape (H, W), float32, or None
        The pixel values (colour channels averaged); None when there is a problem.
    problem : str or None
        None, or the problem in one line.
    """
    import cv2  # heavy, optional

    if not path.is_file():
        return None, "missing"
    if path.suffix.lower() == ".png":
        # Structure first: a damaged PNG never reaches libpng, which would print its own error line.
        _, problem = png_size_problem(path, camera.width_px, camera.height_px)
        if problem is not None:
            return None, problem
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        return None, "not a readable image"
    if image.shape[:2] != (camera.height_px, camera.width_px):
        return None, f"size {image.shape[1]}x{image.shape[0]} px, camera.json says {camera.width_px}x{camera.height_px}"
    image = image.astype(np.float32)
    return (image.mean(axis=2) if image.ndim == 3 else image), None


@dataclass(frozen=True)
class MaskResult:
    """What :func:`write_ground_truth` wrote."""

    n_images: int
    n_annotations: int
    skipped_images: dict[int, str]
    rejected: dict[str, int]
    runtime_s: float


_WORKER: dict[str, Any] = {}


def _init_mask_objects(catalogue: CraterSet, camera: Camera, config: MaskConfig, terrain: Any,
                       images_dir: str | None, world: Any = None) -> None:
    """Worker state from objects already in memory (in this process, or pickled to a worker)."""
    _WORKER.update(catalogue=catalogue, camera=camera, config=config, terrain=terrain, images_dir=images_dir,
                   world=world)


def _mask_world(config: MaskConfig, catalogue_path: str | Path | None, dem: str | Path | None) -> Any:
    """The moon-world terrain whose background craters are labelled (None: catalogue craters only)."""
    if config.world != "moon":
        return None
    if catalogue_path is None:
        raise ValueError("masks.world 'moon' needs catalogue_path (the world is built from the catalogue)")
    return load_terrain(str(catalogue_path), dem=str(dem) if dem else None, world="moon")


def occlusion_terrain(config: MaskConfig, catalogue_path: str | Path, dem: str | Path | None = None) -> Any:
    """The heights the line-of-sight test runs on: the labelled world's own (None without the test).

    The moon world's terrain holds the highland relief its catalogue's rim heights were taken on
    (docs/world.md); testing those rims against the legacy heights would bury the ones in its valleys.

    Parameters
    ----------
    config : MaskConfig
        ``check_terrain_occlusion`` and ``world``.
    catalogue_path : str or pathlib.Path
        The catalogue (its ``catalogue.meta.json`` beside it).
    dem : str or pathlib.Path or None
        Base DEM (None: the catalogue's own).

    Returns
    -------
    terrain : catalogue_tools.dem.Terrain or None
        The height model, or None when ``check_terrain_occlusion`` is off.
    """
    if not config.check_terrain_occlusion:
        return None
    return _mask_world(config, catalogue_path, dem) or load_terrain(str(catalogue_path), dem=str(dem) if dem else None)


def _init_mask_files(catalogue_path: str, dem: str | None, camera: dict, config: MaskConfig,
                     images_dir: str | None) -> None:
    """Worker state loaded from files (each worker builds its own terrain and k-d trees)."""
    craters, _ = read_catalogue_craters(catalogue_path)
    world = _mask_world(config, catalogue_path, dem)
    terrain = (world or load_terrain(catalogue_path, dem=dem)) if config.check_terrain_occlusion else None  # one build
    _init_mask_objects(craters, Camera.from_dict(camera), config, terrain, images_dir, world)


def _mask_item(item: tuple[int, np.ndarray, np.ndarray]) -> tuple[int, str | None, Any]:
    """Ground truth of one pose: (image_id, problem with its image or None, (annotations, kept, truth))."""
    image_id, position, R = item
    camera, config = _WORKER["camera"], _WORKER["config"]
    image = None
    if _WORKER["images_dir"] is not None:
        image, problem = read_image_file(Path(_WORKER["images_dir"]) / f"{image_id:06d}.png", camera)
        if problem is not None:
            return image_id, problem, None
    truth = image_ground_truth(_WORKER["catalogue"], position, R, camera, config, _WORKER["terrain"],
                               world=_WORKER.get("world"))
    if not config.coco_masks:
        return image_id, None, ([], np.ones(truth.crater_id.shape[0], dtype=bool), truth, None)
    anns, kept = coco_annotations_for_image(image_id, truth.crater_id, truth.ellipses, camera, first_annotation_id=1,
                                            in_catalogue=truth.in_catalogue, image=image)
    _count(truth.rejected, REJECT_EMPTY_MASK, int((~kept).sum()))
    contrast = np.full(truth.crater_id.shape[0], np.nan)
    if image is not None:
        contrast[kept] = [ann["contrast"] for ann in anns]
        tested = contrast_test_applies([max(ann["bbox"][2], ann["bbox"][3]) for ann in anns],
                                       config.min_label_contrast, config.label_contrast_below_px)
        shown = ~tested | (contrast[kept] >= config.min_label_contrast)
        _count(truth.rejected, REJECT_NOT_SHOWN, int((~shown).sum()))
        kept[np.flatnonzero(kept)[~shown]] = False
        anns = [ann for ann, keep in zip(anns, shown) if keep]
    return image_id, None, (anns, kept, truth, contrast)


def write_ground_truth(out_dir: str | Path, poses: PoseSet, camera: Camera, catalogue: CraterSet,
                       config: MaskConfig, terrain: Any = None, images_dir: str | Path | None = None,
                       progress: bool = True, warn: Callable[[str], None] | None = None, workers: int = 1,
                       executor: str = "process", ray_address: str | None = None,
                       catalogue_path: str | Path | None = None, dem: str | Path | None = None) -> MaskResult:
    """Project the catalogue for every pose and write ``gt_ellipses.parquet`` and ``annotations.json``.

    Parameters
    ----------
    out_dir : str or pathlib.Path
        Dataset folder.
    poses : stella.io.readers.PoseSet
        The true poses (positions m and attitudes ``R_moon_from_cam``, ``MOON_FIXED``).
    camera : stella.geometry.Camera
        Intrinsics (pixels).
    catalogue : stella.types.CraterSet
        The craters (rim centres m in ``MOON_FIXED``, semi-axes m, angle rad).
    config : MaskConfig
        The filters.
    terrain : HeightModel or None
        Height model for the line-of-sight test (None: the test is skipped).
    images_dir : str or pathlib.Path or None
        When given and present, every pose's image must exist there, decode, and have
        the camera's size; poses whose image is missing or corrupt are reported by file name
        through ``warn`` and left out of both files. None: ground truth for every pose.
    progress : bool
        Show a progress bar.
    warn : callable or None
        Called with one line per skipped image (None: ``tqdm.write``).
    workers : int
        :func:`stella.io.runner.run_items`. With more than one
        worker or on Ray, each worker loads ``catalogue_path`` (and ``dem``) itself.
    executor : str
        ``"process"`` or ``"ray"`` (:func:`stella.io.runner.run_items`).
    ray_address : str or None
        Ray cluster to join (:func:`stella.io.runner.run_items`).
    catalogue_path : str or pathlib.Path or None
        ``catalogue.parquet`` of ``catalogue``, for the workers and the moon world.
    dem : str or pathlib.Path or None
        Base DEM for the workers' terrain (None: the catalogue's own).

    Returns
    -------
    result : MaskResult
        Counts, skipped images, rejections per filter.
    """
    started = time.perf_counter()
    out = Path(out_dir)
    warn = warn or (lambda message: tqdm.write(message))
    check = images_dir is not None and Path(images_dir).is_dir()
    images_arg = str(images_dir) if check else None
    if workers > 1 or executor != "process":
        if catalogue_path is None:
            raise ValueError("workers > 1 or executor 'ray' needs catalogue_path (each worker loads it)")
        init, init_args = _init_mask_files, (str(catalogue_path), str(dem) if dem else None, camera.to_dict(),
                                             config, images_arg)
    else:
        # The occlusion terrain of a moon-world run is that world already (occlusion_terrain): build it once.
        reuse = config.world == "moon" and getattr(terrain, "world", None) == "moon"
        world = terrain if reuse else _mask_world(config, catalogue_path, dem)
        init, init_args = _init_mask_objects, (catalogue, camera, config, terrain, images_arg, world)
    items = [(int(poses.image_id[row]), poses.position_moon[row], poses.R_moon_from_cam[row])
             for row in range(len(poses))]
    results = run_items(items, _mask_item, init=init, init_args=init_args, workers=workers, executor=executor,
                        ray_address=ray_address, chunk_size=4, progress="masks" if progress else None, unit="image")
    skipped: dict[int, str] = {}
    gt: dict[str, list] = {name: [] for name in GT_COLUMNS}
    images, annotations = [], []
    rejected: dict[str, int] = {}
    for image_id, problem, value in results:
        if problem is not None:
            skipped[image_id] = problem
            warn(f"warning: {Path(images_dir) / f'{image_id:06d}.png'}: {problem}; image skipped")
            continue
        anns, kept, truth, contrast = value
        for name, n in truth.rejected.items():
            rejected[name] = rejected.get(name, 0) + n
        for k, ann in enumerate(anns):  # annotation ids run over the whole file
            ann["id"] = len(annotations) + 1 + k
        annotations.extend(anns)
        images.append({"id": image_id, "file_name": image_file_name(image_id),
                       "width": camera.width_px, "height": camera.height_px})
        ell = truth.ellipses[kept]
        gt["image_id"].append(np.full(int(kept.sum()), image_id, dtype=np.int64))
        gt["crater_id"].append(truth.crater_id[kept])
        for j, name in enumerate(GT_COLUMNS[2:7]):
            gt[name].append(ell[:, j])
        gt["in_catalogue"].append(truth.in_catalogue[kept])
        gt["contrast"].append(np.full(int(kept.sum()), np.nan) if contrast is None else contrast[kept])
    types = {"image_id": pa.int64(), "crater_id": pa.int64(), "in_catalogue": pa.bool_()}
    table = pa.table({name: pa.array(np.concatenate(gt[name]) if gt[name] else np.zeros(0, dtype=bool if
                                     name == "in_catalogue" else float), types.get(name, pa.float64()))
                      for name in GT_COLUMNS})
    atomic_write_table(out / "gt_ellipses.parquet", table)
    coco = {"info": {"description": "STELLA crater ground truth (datagen masks)",
                     "ellipse_convention": "x_px, y_px: centre (pixel centres at integers); a_px >= b_px: "
                                           "semi-axes; theta_rad in [0, pi) from +x towards +y"},
            "licenses": [], "images": images, "annotations": annotations, "categories": [COCO_CATEGORY]}
    if config.coco_masks:
        atomic_write_json(out / "annotations.json", coco)
    return MaskResult(n_images=len(images), n_annotations=len(annotations), skipped_images=skipped,
                      rejected=rejected, runtime_s=time.perf_counter() - started)


def read_catalogue_craters(path: str | Path) -> tuple[CraterSet, pa.Table]:
    """Load a ``catalogue.parquet`` (validated by :func:`catalogue_tools.schema.load_catalogue`).

    Parameters
    ----------
    path : str or pathlib.Path
        The ``catalogue.parquet`` file.

    Returns
    -------
    craters : stella.types.CraterSet
        :func:`catalogue_tools.schema.crater_set` of the table (centres m, ``MOON_FIXED``).
    table : pyarrow.Table
        The validated table.
    """
    table = load_catalogue(path)
    if table.num_rows == 0:
        raise InputError(f"{path}: the catalogue has no craters")
    return crater_set(table), table



def write_masks(dataset_dir: str | Path, catalogue_path: str | Path, config: MaskConfig,
                images_dir: str | Path | None = None, dem: str | Path | None = None, progress: bool = True,
                warn: Callable[[str], None] | None = None, note: Callable[[str], None] | None = None) -> MaskResult:
    """``datagen masks``: ground truth of a dataset folder's poses and its ``masks_manifest.json``.

    Parameters
    ----------
    dataset_dir : str or pathlib.Path
        Folder with ``poses.parquet`` (camera centres m, attitudes ``R_moon_from_cam``,
        ``MOON_FIXED``) and ``camera.json`` (pixels); ``gt_ellipses.parquet``, ``annotations.json``
        and ``masks_manifest.json`` (config, input hashes, counts, rejections) are written there.
    catalogue_path : str or pathlib.Path
        ``catalogue.parquet`` to project (rim centres m in ``MOON_FIXED``).
    config : MaskConfig
        The filters.
    images_dir : str or pathlib.Path or None
        Images to check (default ``dataset_dir/images``; when that folder is absent,
        ground truth for every pose; see :func:`write_ground_truth`).
    dem : str or pathlib.Path or None
        Base DEM for the line-of-sight test (default: the catalogue's own).
    progress : bool
        :func:`write_ground_truth`.
    warn : callable or None
        :func:`write_ground_truth`.
    note : callable or None
        Called with one line when the images folder is absent, once the inputs have been read.

    Returns
    -------
    result : MaskResult
        Counts, skipped images, rejections per filter.
    """
    folder = Dataset(dataset_dir)
    dataset = folder.root
    poses, camera = folder.poses, folder.camera
    craters, _ = read_catalogue_craters(catalogue_path)
    terrain = occlusion_terrain(config, catalogue_path, dem)
    images = Path(images_dir) if images_dir is not None else dataset / "images"
    if note is not None and not images.is_dir():
        note(f"note: {images} not found; writing ground truth for every pose")
    result = write_ground_truth(dataset, poses, camera, craters, config, terrain=terrain, images_dir=images,
                                progress=progress, warn=warn, catalogue_path=catalogue_path, dem=dem)
    atomic_write_json(dataset / "masks_manifest.json", build_manifest(
        "datagen masks", config=to_mapping(config),
        inputs={"poses": dataset / "poses.parquet", "camera": dataset / "camera.json", "catalogue": catalogue_path},
        counts={"images": result.n_images, "annotations": result.n_annotations,
                "skipped_images": len(result.skipped_images)},
        rejected=result.rejected, skipped_images={str(k): v for k, v in result.skipped_images.items()},
        runtime_s=result.runtime_s))
    return result
