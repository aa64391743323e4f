"""The STELLA renderer: lunar images from a height field, a pose and the Sun (the only rendering module).

What it draws (``datagen render``; the paper's images come from PANGU over LOLA DEMs, and
STELLA ships this renderer so that ``pip`` alone builds a dataset):

* **Terrain.** The height function of :class:`catalogue_tools.dem.Terrain` (base DEM plus the
  catalogue's crater relief) is evaluated on demand on a *screen-space* grid: node (i, j) sits
  where the ray through pixel (u, v) = (i - margin, j - margin) meets the 1737.4 km sphere (rays
  that miss it use their point of closest approach, so the grid continues past the limb). The
  grid therefore has the image's ground sample distance everywhere, foreshortening included,
  and any 3D point maps to grid coordinates by projecting its radial footprint into the camera
  (one perspective division). The surface is the sphere plus these heights (the Moon's curvature
  is exact, not a flat tile). Heights are sampled every ``terrain_step_px`` pixels and
  interpolated; procedural roughness (world-fixed 3D value noise, octaves down to ~2 pixels) is
  added at every pixel so that images are not unnaturally clean.
* **Visibility.** Each pixel's ray is marched against the height field by Lipschitz-bounded
  sphere tracing (the step is the height gap over the largest slope the grid holds, so no step
  can cross the surface; a relaxation factor > 1 takes longer steps and an overshoot is
  bisected back). The march starts where the ray enters the shell of the highest terrain and
  ends where it leaves the shell of the lowest, and runs only on unfinished rays.
* **Shadows.** From each visible point a ray is marched towards the Sun the same way; it is lit
  once it climbs above the highest terrain or leaves the grid.
* **Reflectance.** Lunar-Lambert (McEwen 1991, 1996): ``I = A [2 L(alpha) mu0 / (mu0 + mu) +
  (1 - L(alpha)) mu0]`` with incidence cosine ``mu0``, emission cosine ``mu`` and the phase term
  ``L(alpha) = 1 - 0.019 alpha + 2.42e-4 alpha^2 - 1.46e-6 alpha^3`` (alpha in degrees), the
  limb-darkening polynomial McEwen fitted to lunar photometry. Black sky.
* **Sensor.** Optional Gaussian blur (PSF) and Gaussian read noise plus shot noise, seeded per
  image; per-image exposure and gain, vignetting, a JPEG round trip (:func:`apply_sensor`);
  8- or 16-bit greyscale PNG.
* **World** (``world``, ``docs/world.md``): ``legacy`` draws the terrain's height function alone;
  ``moon`` also stamps the terrain's background craters (world-fixed, below the catalogue's
  smallest diameter, down to ``background_min_px``) onto the height grid, and multiplies the
  albedo by the maria map, the fresh-crater halos and a fine world-fixed texture.

Everything runs on torch tensors (float32, positions kept relative to the camera so that
metre-level detail survives at lunar radii); the height function itself is numpy.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from catalogue_tools.dem import EMBEDDED_DEM_NAME, Terrain, resolve_dem
from datagen.terrain_sampling import FlatSphere, heights_at_unit, load_terrain
from stella.config import bounded, check_bounds, to_mapping
from stella.errors import ConfigError, InputError
from stella.geometry import MOON_RADIUS_M, Camera, latlon_to_unit
from stella.io import (
    atomic_write_bytes,
    atomic_write_json,
    build_manifest,
    physical_memory_bytes,
    read_table,
    sha256_file,
)
from stella.io.png import png_size_problem, with_text
from stella.io.readers import read_camera, read_poses, validate_catalogue
from stella.io.runner import run_items

#: Highest possible terrain for the "does the view see the Moon at all" test (Moon: +10.8 km).
MAX_TERRAIN_HEIGHT_M = 12000.0


@dataclass(frozen=True)
class RenderConfig:
    """Renderer settings (module docstring)."""

    bit_depth: Literal[8, 16] = 8
    #: Spacing of height-function samples, image pixels (interpolated in between).
    terrain_step_px: int = bounded(2, ge=1, le=16)
    #: Grid border beyond the image, pixels (shadow casters and parallax just outside the frame).
    grid_margin_px: int = bounded(32, ge=0, le=1024)
    #: Procedural roughness: rms slope of each octave, and the number of octaves (finest ~2 px).
    roughness_slope: float = bounded(0.06, ge=0, le=1)
    roughness_octaves: int = bounded(4, ge=0, le=8)
    #: Image brightness of a flat surface under a zenith Sun seen from above (0..1 of full scale).
    brightness: float = bounded(0.75, gt=0, le=10)
    #: Albedo variation: amplitude of a smooth world-fixed noise (fraction of the albedo).
    albedo_variation: float = bounded(0.08, ge=0, lt=1)
    shadows: bool = True
    #: Sphere-tracing step relaxation (1 = strictly safe; overshoots are bisected back).
    relaxation: float = bounded(1.6, ge=1, le=3)
    max_steps: int = bounded(160, ge=8, le=10000)
    #: Hit tolerance, pixels of ground sample distance.
    tolerance_px: float = bounded(0.2, gt=0, le=2)
    blur_sigma_px: float = bounded(0.0, ge=0, le=20)
    #: Gaussian read noise and shot-noise scale, fractions of full scale.
    read_noise: float = bounded(0.0, ge=0, le=1)
    shot_noise: float = bounded(0.0, ge=0, le=1)
    seed: int = 0
    #: World model (docs/world.md): ``legacy`` (catalogue craters as fresh bowls) or ``moon``
    #: (degraded and complex craters, a background population below the catalogue's smallest
    #: diameter down to ``background_min_px``, fresh-crater halos, maria albedo, fine texture).
    world: Literal["legacy", "moon"] = "legacy"
    #: Smallest background crater drawn, pixels of the local ground sample distance.
    background_min_px: float = bounded(1.0, ge=0.25, le=64)
    #: Fine albedo texture (moon world): amplitude of world-fixed noise per octave, finest 2 px.
    albedo_texture: float = bounded(0.0, ge=0, lt=0.5)
    albedo_texture_octaves: int = bounded(3, ge=0, le=6)
    #: Wavelength of the finest roughness octave, pixels (1: sub-pixel roughness, speckle-like shading).
    roughness_finest_px: float = bounded(2.0, ge=0.5, le=64)
    #: Per-image exposure and gain: log-normal sigma of the exposure (signal) and of the gain (noise).
    exposure_sigma: float = bounded(0.0, ge=0, le=2)
    gain_sigma: float = bounded(0.0, ge=0, le=2)
    #: ``fixed``: ``brightness`` scales radiance; ``auto``: each image is scaled so that its
    #: 99.5th-percentile lit pixel reaches ``brightness`` (as an auto-exposing camera), then jittered.
    exposure: Literal["fixed", "auto"] = "fixed"
    #: Vignetting: relative fall-off at the image corner (0: none); quadratic in the radius.
    vignetting: float = bounded(0.0, ge=0, lt=1)
    #: JPEG quality of an optional compression round trip (0: none).
    jpeg_quality: int = bounded(0, ge=0, le=100)

    def validate(self) -> None:
        """The choices by name (the loader checks the declared bounds; this also serves configs built in code)."""
        check_bounds(self)
        for name, ok in (("world", self.world in ("legacy", "moon")), ("exposure", self.exposure in ("fixed", "auto")),
                         ("bit_depth", self.bit_depth in (8, 16))):
            if not ok:
                raise ConfigError(f"field 'render.{name}', value {getattr(self, name)!r} is out of range")


#: Render fields added with the moon world (issue 20) and the values that draw as before them:
#: a config holding these values fingerprints as it did, so legacy images are kept on resume.
LEGACY_RENDER_FIELDS = {"world": "legacy", "background_min_px": 1.0, "albedo_texture": 0.0,
                        "albedo_texture_octaves": 3, "roughness_finest_px": 2.0, "exposure_sigma": 0.0,
                        "gain_sigma": 0.0, "exposure": "fixed", "vignetting": 0.0, "jpeg_quality": 0}
#: The moon world's render settings beyond the world switch (docs/world.md, "Camera" and "Texture").
MOON_RENDER_SETTINGS: dict[str, Any] = {"world": "moon", "albedo_texture": 0.08, "roughness_octaves": 5,
                                        "exposure": "auto", "brightness": 0.95,
                                        "exposure_sigma": 0.1, "gain_sigma": 0.2,
                                        "blur_sigma_px": 0.7,
                                        "read_noise": 0.003, "shot_noise": 0.008}


def legacy_render_config(**overrides: Any) -> RenderConfig:
    """The pre-issue-20 renderer: fresh catalogue craters only, smooth albedo, Gaussian noise.

    Parameters
    ----------
    **overrides : Any
        :class:`RenderConfig` fields set over :data:`LEGACY_RENDER_FIELDS`.

    Returns
    -------
    config : RenderConfig
        The settings.
    """
    return RenderConfig(**{**LEGACY_RENDER_FIELDS, **overrides})


def moon_render_config(**overrides: Any) -> RenderConfig:
    """The moon world (docs/world.md) with its camera: :data:`MOON_RENDER_SETTINGS` plus ``overrides``.

    Parameters
    ----------
    **overrides : Any
        :class:`RenderConfig` fields set over :data:`MOON_RENDER_SETTINGS`.

    Returns
    -------
    config : RenderConfig
        The settings.
    """
    return RenderConfig(**{**MOON_RENDER_SETTINGS, **overrides})


@dataclass(frozen=True)
class RenderResult:
    """One rendered image and what the renderer knows about it.

    Attributes
    ----------
    image : (H, W) float32 radiance scaled to [0, 1] of full scale (before quantisation).
    hit : (H, W) bool, the pixel sees the surface.
    shadow : (H, W) bool, the visible point is in cast or attached shadow.
    range_m : (H, W) float32 distance from the camera to the visible point (inf: sky).
    stats : timings (s) and march counters.
    """

    image: np.ndarray
    hit: np.ndarray
    shadow: np.ndarray
    range_m: np.ndarray
    stats: dict[str, float]


# ----------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------

def _pixel_rays(camera: Camera, us: torch.Tensor, vs: torch.Tensor) -> torch.Tensor:
    """Unit camera-frame rays (..., 3) through pixel coordinates (float64)."""
    x = (us - camera.cx_px) / camera.fx_px
    y = (vs - camera.cy_px) / camera.fy_px
    rays = torch.stack([x, y, torch.ones_like(x)], dim=-1)
    return rays / torch.linalg.norm(rays, dim=-1, keepdim=True)


def _sphere_roots(origin: torch.Tensor, rays: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Near and far roots of |origin + t ray| = radius (rays unit); and whether they exist."""
    b = rays @ origin
    c = float(origin @ origin) - radius * radius
    disc = b * b - c
    hit = disc >= 0
    root = torch.sqrt(torch.clamp(disc, min=0.0))
    return -b - root, -b + root, hit


#: Value noise lives on a periodic lattice of NOISE_PERIOD^3 nodes per octave (period 64 wavelengths).
NOISE_PERIOD = 64
_NOISE_VOLUMES: dict[tuple[int, str], torch.Tensor] = {}


def _noise_volume(seed: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """(1, 1, P+1, P+1, P+1) uniform values in [-1, 1], periodic (the last plane repeats the first)."""
    volume = _NOISE_VOLUMES.get((seed, str(device)))
    if volume is None:
        rng = np.random.default_rng([0x57E11A, int(seed)])
        core = rng.uniform(-1.0, 1.0, (NOISE_PERIOD,) * 3).astype(np.float32)
        wrapped = np.pad(core, ((0, 1), (0, 1), (0, 1)), mode="wrap")
        volume = torch.as_tensor(wrapped, device=device)[None, None].contiguous()
        _NOISE_VOLUMES[(seed, str(device))] = volume
    return volume


def value_noise(points_m: torch.Tensor, wavelength_m: float, seed: int) -> torch.Tensor:
    """World-fixed 3D value noise in [-1, 1] at points (N, 3) in metres (``MOON_FIXED``).

    Trilinear interpolation of pseudo-random values at the nodes of a cubic lattice of spacing
    ``wavelength_m`` (periodic every ``NOISE_PERIOD`` nodes; each seed has its own values), so
    the same point gives the same value in every image. One ``grid_sample`` call: fast.

    Parameters
    ----------
    points_m : torch.Tensor of shape (N, 3)
        Points, m, ``MOON_FIXED``.
    wavelength_m : float
        Lattice spacing, m.
    seed : int
        Chooses the lattice values.

    Returns
    -------
    noise : torch.Tensor of shape (N,), float32
        Values in [-1, 1], on the device of ``points_m``.
    """
    lattice = torch.remainder(points_m.to(torch.float64) / wavelength_m, float(NOISE_PERIOD))
    coords = (lattice * (2.0 / NOISE_PERIOD) - 1.0).to(torch.float32)
    # grid_sample's 3D grid is (x, y, z) = (W, H, D) indices of the volume.
    out = F.grid_sample(_noise_volume(seed, points_m.device), coords[None, None, None], mode="bilinear", padding_mode="border",
                        align_corners=True)
    return out.reshape(-1)


def lunar_lambert(mu0: torch.Tensor, mu: torch.Tensor, phase_rad: torch.Tensor) -> torch.Tensor:
    """Lunar-Lambert reflectance (McEwen 1991/1996), normalised to 1 at mu0 = mu = 1, alpha = 0.

    ``2 L mu0 / (mu0 + mu) + (1 - L) mu0`` with ``L(alpha) = 1 - 0.019 a + 2.42e-4 a^2 - 1.46e-6 a^3``
    (alpha in degrees, clipped to [0, 1]); zero where ``mu0 <= 0``.

    Parameters
    ----------
    mu0, mu : torch.Tensor
        Cosines of the incidence and emission angles (broadcast against each other).
    phase_rad : torch.Tensor
        Phase angle alpha, rad.

    Returns
    -------
    reflectance : torch.Tensor
        The reflectance, broadcast shape of the inputs.
    """
    a = torch.rad2deg(phase_rad)
    L = torch.clamp(1.0 - 0.019 * a + 2.42e-4 * a * a - 1.46e-6 * a * a * a, 0.0, 1.0)
    mu0c = torch.clamp(mu0, min=0.0)
    muc = torch.clamp(mu, min=1e-3)
    return 2.0 * L * mu0c / (mu0c + muc) + (1.0 - L) * mu0c


# ----------------------------------------------------------------------------------------------
# the screen-space height grid
# ----------------------------------------------------------------------------------------------

class _HeightGrid:
    """Heights (and normals) on the screen-space grid, and the point -> grid lookup.

    Every vector is in the camera frame, relative to the camera centre (``w = X - r``).
    """

    def __init__(self, camera: Camera, r_cam: np.ndarray, margin: int, heights: torch.Tensor,
                 normals: torch.Tensor, lipschitz: float, h_min: float, h_max: float, ground_step_m: float) -> None:
        self.camera = camera
        self.margin = margin
        self.ny, self.nx = heights.shape
        self.heights = heights[None, None].contiguous()
        self.normals = normals.permute(2, 0, 1)[None].contiguous()
        self.r_cam = torch.as_tensor(r_cam, dtype=torch.float32)
        self.r2 = float(r_cam @ r_cam)
        self.c0 = float(r_cam @ r_cam - MOON_RADIUS_M ** 2)  # exact in float64, then one rounding
        self.lipschitz = lipschitz
        self.h_min, self.h_max = h_min, h_max
        self.ground_step_m = ground_step_m
        self.albedo: torch.Tensor | None = None

    def locate(self, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """For points ``w`` (N, 3): height above the sphere, unit radial direction, grid coordinates
        in [-1, 1] (N, 2) and whether the footprint is inside the grid."""
        rw = w @ self.r_cam
        ww = (w * w).sum(dim=1)
        extra = 2.0 * rw + ww
        norm = torch.sqrt(torch.clamp(self.r2 + extra, min=1.0))
        rho = (self.c0 + extra) / (norm + MOON_RADIUS_M)
        radial = (self.r_cam + w) / norm[:, None]
        foot = (MOON_RADIUS_M / norm)[:, None] * w - (rho / norm)[:, None] * self.r_cam
        z = foot[:, 2]
        cam = self.camera
        zsafe = torch.where(z > 1.0, z, torch.ones_like(z))
        u = cam.fx_px * foot[:, 0] / zsafe + cam.cx_px
        v = cam.fy_px * foot[:, 1] / zsafe + cam.cy_px
        gx = (u + self.margin) * (2.0 / (self.nx - 1)) - 1.0
        gy = (v + self.margin) * (2.0 / (self.ny - 1)) - 1.0
        inside = (z > 1.0) & (gx >= -1.0) & (gx <= 1.0) & (gy >= -1.0) & (gy <= 1.0)
        return rho, radial, torch.stack([gx, gy], dim=1), inside

    def sample(self, field: torch.Tensor, grid_xy: torch.Tensor) -> torch.Tensor:
        """Bilinear samples (N, C) of a (1, C, ny, nx) field at grid coordinates (N, 2)."""
        out = F.grid_sample(field, grid_xy[None, None], mode="bilinear", padding_mode="border", align_corners=True)
        return out[0, :, 0, :].T

    def gap(self, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Height of points above the terrain (m), their radial direction, and footprint-in-grid."""
        rho, radial, grid_xy, inside = self.locate(w)
        h = self.sample(self.heights, grid_xy)[:, 0]
        return rho - h, radial, inside


def _build_grid(terrain: Any, camera: Camera, position_moon: np.ndarray, R_moon_from_cam: np.ndarray,
                config: RenderConfig, stats: dict[str, float]) -> _HeightGrid | None:
    """Sample the height function on the screen-space grid; None when the view misses the Moon."""
    t_start = time.perf_counter()
    R = np.asarray(R_moon_from_cam, dtype=float)
    r = np.asarray(position_moon, dtype=float)
    r_cam = R.T @ r
    m = int(config.grid_margin_px)
    step = int(config.terrain_step_px)
    # Fine grid: one node per pixel (plus the margin), sized so coarse nodes are every `step`.
    n_coarse_x = int(math.ceil((camera.width_px - 1 + 2 * m) / step)) + 1
    n_coarse_y = int(math.ceil((camera.height_px - 1 + 2 * m) / step)) + 1
    nx, ny = (n_coarse_x - 1) * step + 1, (n_coarse_y - 1) * step + 1
    r_cam_t = torch.as_tensor(r_cam, dtype=torch.float64)

    def footprints(us: torch.Tensor, vs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        rays = _pixel_rays(camera, us, vs)
        flat = rays.reshape(-1, 3)
        near, _, hit = _sphere_roots(r_cam_t, flat, MOON_RADIUS_M)
        closest = -(flat @ r_cam_t)
        t = torch.where(hit, near, torch.clamp(closest, min=0.0))
        pts = r_cam_t + t[:, None] * flat
        unit = pts / torch.linalg.norm(pts, dim=1, keepdim=True)
        return unit.reshape(rays.shape), hit.reshape(rays.shape[:-1])

    # Does any ray (with margin) meet the highest possible terrain?
    edge_u = torch.tensor([-m, camera.width_px - 1 + m], dtype=torch.float64)
    probe_u, probe_v = torch.meshgrid(torch.linspace(-m, camera.width_px - 1 + m, 33, dtype=torch.float64),
                                      torch.linspace(-m, camera.height_px - 1 + m, 33, dtype=torch.float64),
                                      indexing="xy")
    del edge_u
    _, _, probe_hit = _sphere_roots(r_cam_t, _pixel_rays(camera, probe_u, probe_v).reshape(-1, 3),
                                    MOON_RADIUS_M + MAX_TERRAIN_HEIGHT_M)
    if not bool(probe_hit.any()):
        return None

    cu = -m + step * torch.arange(n_coarse_x, dtype=torch.float64)
    cv = -m + step * torch.arange(n_coarse_y, dtype=torch.float64)
    cvv, cuu = torch.meshgrid(cv, cu, indexing="ij")
    coarse_unit, _ = footprints(cuu, cvv)
    coarse_moon = coarse_unit.reshape(-1, 3).cpu().numpy() @ R.T
    t_terrain = time.perf_counter()
    moon = config.world == "moon" and hasattr(terrain, "surface_at_unit")
    albedo_c = None
    fine_craters = None
    if moon:
        h, albedo_c = terrain.surface_at_unit(coarse_moon)
        stats["terrain_s"] = time.perf_counter() - t_terrain
        if getattr(terrain, "background", None) is not None:
            t_bg = time.perf_counter()
            stamp = _BackgroundStamp(terrain, camera, r, R, m, config, coarse_moon)
            h = h + stamp.coarse_height
            albedo_c = albedo_c * (1.0 + stamp.coarse_albedo)
            fine_craters = stamp
            stats["background_craters"] = stamp.n_craters
            stats["background_s"] = time.perf_counter() - t_bg
    else:
        h = heights_at_unit(terrain, coarse_moon)
        stats["terrain_s"] = time.perf_counter() - t_terrain
    h = np.where(np.isfinite(h), h, 0.0).reshape(n_coarse_y, n_coarse_x)
    heights = torch.as_tensor(h, dtype=torch.float32)
    if step > 1:
        heights = F.interpolate(heights[None, None], size=(ny, nx), mode="bilinear", align_corners=True)[0, 0]

    fu = -m + torch.arange(nx, dtype=torch.float64)
    fv = -m + torch.arange(ny, dtype=torch.float64)
    fvv, fuu = torch.meshgrid(fv, fu, indexing="ij")
    unit, hit = footprints(fuu, fvv)
    fine_albedo = None
    if fine_craters is not None and fine_craters.has_fine:
        t_bg = time.perf_counter()
        fine_moon = unit.reshape(-1, 3).cpu().numpy() @ R.T
        dh, da = fine_craters.fine(fine_moon, nx, ny)
        heights = heights + torch.as_tensor(dh.reshape(ny, nx), dtype=torch.float32)
        fine_albedo = da.reshape(ny, nx)
        stats["background_s"] = stats.get("background_s", 0.0) + time.perf_counter() - t_bg
    t_rough = time.perf_counter()
    if config.roughness_octaves > 0 and config.roughness_slope > 0:
        # Octave wavelengths: powers of two of metres from ~2 pixels of ground distance upwards,
        # so images of similar resolution share the same world-fixed roughness. Only the finest
        # octave is evaluated at every pixel; the longer ones (>= 4 px) on the coarse grid, then
        # interpolated.
        gsd = float(np.linalg.norm(r) - MOON_RADIUS_M) / camera.fx_px
        finest = 2.0 ** math.ceil(math.log2(max(config.roughness_finest_px * gsd, 0.25)))
        R_t = torch.as_tensor(R.T)
        fine_pts = (unit.reshape(-1, 3) @ R_t) * MOON_RADIUS_M
        coarse_pts = None
        rough_fine = torch.zeros(fine_pts.shape[0], dtype=torch.float32)
        rough_coarse = torch.zeros(n_coarse_y * n_coarse_x, dtype=torch.float32)
        for k in range(config.roughness_octaves):
            wavelength = finest * 2.0 ** k
            amplitude = 0.5 * config.roughness_slope * wavelength
            if step > 1 and k > 0:
                if coarse_pts is None:
                    coarse_pts = (coarse_unit.reshape(-1, 3) @ R_t) * MOON_RADIUS_M
                rough_coarse += amplitude * value_noise(coarse_pts, wavelength, config.seed * 131 + k)
            else:
                rough_fine += amplitude * value_noise(fine_pts, wavelength, config.seed * 131 + k)
        rough = rough_fine.reshape(ny, nx)
        if coarse_pts is not None:
            rough = rough + F.interpolate(rough_coarse.reshape(1, 1, n_coarse_y, n_coarse_x), size=(ny, nx),
                                          mode="bilinear", align_corners=True)[0, 0]
        heights = heights + rough
    stats["roughness_s"] = time.perf_counter() - t_rough

    # Node positions relative to the camera (float64, then float32: camera-relative values keep
    # centimetres), normals by central differences.
    pos = (unit * (MOON_RADIUS_M + heights.to(torch.float64))[..., None] - r_cam_t).to(torch.float32)
    unit32 = unit.to(torch.float32)
    du = torch.empty_like(pos)
    dv = torch.empty_like(pos)
    du[:, 1:-1] = pos[:, 2:] - pos[:, :-2]
    du[:, 0], du[:, -1] = pos[:, 1] - pos[:, 0], pos[:, -1] - pos[:, -2]
    dv[1:-1] = pos[2:] - pos[:-2]
    dv[0], dv[-1] = pos[1] - pos[0], pos[-1] - pos[-2]
    normals = torch.linalg.cross(du, dv)
    normals = normals / torch.clamp(torch.linalg.norm(normals, dim=-1, keepdim=True), min=1e-12)
    flip = (normals * unit32).sum(-1, keepdim=True) < 0
    normals = torch.where(flip, -normals, normals)
    del du, dv, pos

    # Largest slope between neighbouring nodes that see the sphere: the Lipschitz bound of the march.
    ground = MOON_RADIUS_M * torch.linalg.norm(unit32[:, 1:] - unit32[:, :-1], dim=-1)
    slope_u = (heights[:, 1:] - heights[:, :-1]).abs() / torch.clamp(ground, min=1e-3)
    ok_u = hit[:, 1:] & hit[:, :-1]
    ground_v = MOON_RADIUS_M * torch.linalg.norm(unit32[1:] - unit32[:-1], dim=-1)
    slope_v = (heights[1:] - heights[:-1]).abs() / torch.clamp(ground_v, min=1e-3)
    ok_v = hit[1:] & hit[:-1]
    slopes = torch.cat([slope_u[ok_u], slope_v[ok_v]])
    lipschitz = float(torch.quantile(slopes[:: max(1, slopes.numel() // 200000)], 0.999)) if slopes.numel() else 1.0
    lipschitz = min(max(1.15 * lipschitz, 0.05), 4.0)
    ground_step = float(torch.median(ground[ok_u])) if bool(ok_u.any()) else 100.0
    grid = _HeightGrid(camera, r_cam, m, heights, normals, lipschitz,
                       float(heights.min()) - 1.0, float(heights.max()) + 1.0, ground_step)
    if config.albedo_variation > 0:
        # Smooth world-fixed albedo variation (wavelength ~64 pixels), on the coarse grid.
        gsd = float(np.linalg.norm(r) - MOON_RADIUS_M) / camera.fx_px
        wavelength = 2.0 ** math.ceil(math.log2(max(64.0 * gsd, 1.0)))
        pts = (coarse_unit.reshape(-1, 3) @ torch.as_tensor(R.T)) * MOON_RADIUS_M
        albedo = 1.0 + config.albedo_variation * value_noise(pts, wavelength, config.seed * 7 + 99)
        grid.albedo = albedo.reshape(1, 1, n_coarse_y, n_coarse_x)
    if moon:
        grid.albedo = _moon_albedo(grid.albedo, albedo_c, fine_albedo, unit, coarse_moon, R, r, camera, config,
                                   (n_coarse_y, n_coarse_x), (ny, nx))
    stats["grid_s"] = time.perf_counter() - t_start
    stats["lipschitz"] = lipschitz
    return grid


#: Background craters smaller than this many coarse-grid steps are drawn on the fine (per-pixel) grid.
FINE_STAMP_STEPS = 4.0
#: Largest number of (node, crater) pairs evaluated at once when stamping craters.
_STAMP_CHUNK_PAIRS = 2_000_000
#: Half-widths (nodes) of the square stamps craters are grouped into (ratio ~sqrt 2).
_STAMP_HALF_WIDTHS = np.unique(np.rint(np.sqrt(2.0) ** np.arange(0, 40)).astype(np.int64))


def _project_to_grid(points_moon: np.ndarray, r: np.ndarray, R: np.ndarray, camera: Camera, margin: int,
                     step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grid coordinates (node units of a grid with ``step``-pixel spacing) of Moon-frame points; and z > 0."""
    cam = (points_moon - r) @ R
    z = cam[:, 2]
    zs = np.where(z > 1.0, z, 1.0)
    u = camera.fx_px * cam[:, 0] / zs + camera.cx_px
    v = camera.fy_px * cam[:, 1] / zs + camera.cy_px
    return (u + margin) / step, (v + margin) / step, z > 1.0


def stamp_craters(shapes: Any, node_unit_moon: np.ndarray, nx: int, ny: int, gx: np.ndarray, gy: np.ndarray,
                  half_x: np.ndarray, half_y: np.ndarray, want_albedo: bool) -> tuple[np.ndarray, np.ndarray]:
    """Sum the relief (m) and albedo change of craters on a screen-space grid, crater by crater.

    Each crater is evaluated on the rectangle of nodes around its grid position ``(gx, gy)`` with
    half-widths ``half_x``, ``half_y`` (nodes; craters are grouped into a few sizes so the work is
    vectorised), with the same world-fixed profile as :class:`catalogue_tools.dem.CraterRelief`:
    the relief at a node depends only on the node's Moon-frame unit vector (``node_unit_moon``,
    (ny * nx, 3)), never on the view.

    Parameters
    ----------
    shapes : catalogue_tools.morphology.CraterShapes
        The C craters' shapes (``up``, ``u_row``, ``v_row``, ``extent_radii``, ``values_at_rho``).
    node_unit_moon : numpy.ndarray of shape (ny * nx, 3)
        Unit vector of each grid node, ``MOON_FIXED``, row-major.
    nx, ny : int
        Grid size, nodes.
    gx, gy : numpy.ndarray of shape (C,)
        Grid position of each crater's centre, node units.
    half_x, half_y : numpy.ndarray of shape (C,)
        Half-widths of each crater's rectangle, nodes.
    want_albedo : bool
        Also sum the albedo change (moon morphology only).

    Returns
    -------
    height : numpy.ndarray of shape (ny * nx,)
        Summed relief, m.
    albedo : numpy.ndarray of shape (ny * nx,)
        Summed albedo change (zeros when none is computed).
    """
    n_nodes = nx * ny
    height = np.zeros(n_nodes)
    albedo = np.zeros(n_nodes)
    if len(shapes) == 0:
        return height, albedo
    last = _STAMP_HALF_WIDTHS.size - 1
    class_x = np.minimum(np.searchsorted(_STAMP_HALF_WIDTHS, np.maximum(half_x, 1)), last)
    class_y = np.minimum(np.searchsorted(_STAMP_HALF_WIDTHS, np.maximum(half_y, 1)), last)
    cx = np.rint(gx).astype(np.int64)
    cy = np.rint(gy).astype(np.int64)
    reach2 = shapes.extent_radii ** 2
    key = class_y * (last + 1) + class_x
    for k in np.unique(key):
        wy, wx = int(_STAMP_HALF_WIDTHS[k // (last + 1)]), int(_STAMP_HALF_WIDTHS[k % (last + 1)])
        members = np.flatnonzero(key == k)
        oy, ox = np.meshgrid(np.arange(-wy, wy + 1), np.arange(-wx, wx + 1), indexing="ij")
        ox, oy = ox.ravel(), oy.ravel()
        per_chunk = max(1, _STAMP_CHUNK_PAIRS // ox.size)
        for start in range(0, members.size, per_chunk):
            crater = members[start:start + per_chunk]
            x = cx[crater][:, None] + ox[None, :]
            y = cy[crater][:, None] + oy[None, :]
            inside = (x >= 0) & (x < nx) & (y >= 0) & (y < ny)
            node = np.where(inside, y * nx + x, 0)
            p = node_unit_moon[node]
            along = np.einsum("nkj,nj->nk", p, shapes.up[crater])
            u = np.einsum("nkj,nj->nk", p, shapes.u_row[crater])
            v = np.einsum("nkj,nj->nk", p, shapes.v_row[crater])
            with np.errstate(divide="ignore", invalid="ignore"):
                rho2 = (u * u + v * v) / (along * along)
            near = inside & (along > 0) & (rho2 < reach2)
            if not near.any():
                continue
            pair_crater = np.broadcast_to(crater[:, None], near.shape)[near]
            node = node[near]
            h, a = shapes.values_at_rho(np.sqrt(rho2[near]), pair_crater, want_albedo=want_albedo)
            height += np.bincount(node, weights=h, minlength=n_nodes)
            if a is not None:
                albedo += np.bincount(node, weights=a, minlength=n_nodes)
    return height, albedo


class _BackgroundStamp:
    """The background craters of one view (moon world), drawn on the coarse and the fine grid.

    Craters of D >= ``background_min_px`` local pixels (local ground sample distance: range / f)
    come from :meth:`catalogue_tools.synthetic.BackgroundPopulation.craters_near` around the
    coarse grid's footprints; those spanning at least :data:`FINE_STAMP_STEPS` coarse steps are
    stamped on the coarse grid (interpolated like the rest of the terrain), smaller ones on the
    fine grid, at every pixel.
    """

    def __init__(self, terrain: Any, camera: Camera, r: np.ndarray, R: np.ndarray, margin: int,
                 config: RenderConfig, coarse_moon: np.ndarray) -> None:
        self.camera, self.r, self.R, self.margin = camera, r, R, margin
        self.step = int(config.terrain_step_px)
        coarse_range = np.linalg.norm(coarse_moon * MOON_RADIUS_M - r, axis=1)
        min_d = config.background_min_px * coarse_range / camera.fx_px
        craters = terrain.background.craters_near(coarse_moon, min_d)
        # Cull on the centres first (cheap), so that shapes are built only for craters that may show.
        up = latlon_to_unit(craters.lat_deg, craters.lon_deg).reshape(-1, 3)
        to_cam = r - up * MOON_RADIUS_M
        dist = np.linalg.norm(to_cam, axis=1)
        scale = camera.fx_px / np.maximum(dist, 1.0)
        u0, v0, front = _project_to_grid(up * MOON_RADIUS_M, r, R, camera, margin, 1)
        slack = 3.0 * 2.0 * craters.a_m * scale + 2.0  # generous: a stamp's half-width is ~2 a in pixels
        maybe = (np.einsum("ij,ij->i", up, to_cam) > 0) & front \
            & ((craters.a_m + craters.b_m) * scale >= config.background_min_px) \
            & (u0 + slack >= 0) & (u0 - slack <= camera.width_px - 1 + 2 * margin) \
            & (v0 + slack >= 0) & (v0 - slack <= camera.height_px - 1 + 2 * margin)
        craters = craters.subset(np.flatnonzero(maybe))
        shapes = terrain.background_shapes(craters)
        centres = shapes.up * MOON_RADIUS_M
        to_cam = r - centres
        dist = np.linalg.norm(to_cam, axis=1)
        facing = np.einsum("ij,ij->i", shapes.up, to_cam) > 0
        d_px = (craters.a_m + craters.b_m) / np.maximum(dist / camera.fx_px, 1e-9)
        keep = facing & (d_px >= config.background_min_px)
        # Stamp half-width: the reach ellipse's projected extent (4 tangent-plane points), in pixels.
        reach = shapes.extent_radii * craters.a_m / MOON_RADIUS_M
        u0, v0, front = _project_to_grid(centres, r, R, camera, margin, 1)
        keep &= front
        half_x = np.zeros(len(craters))
        half_y = np.zeros(len(craters))
        for axis in (shapes.east, shapes.north):
            for sign in (-1.0, 1.0):
                p = shapes.up + sign * reach[:, None] * axis
                p = p / np.linalg.norm(p, axis=1, keepdims=True) * MOON_RADIUS_M
                u1, v1, ok = _project_to_grid(p, r, R, camera, margin, 1)
                half_x = np.maximum(half_x, np.abs(u1 - u0))
                half_y = np.maximum(half_y, np.abs(v1 - v0))
                keep &= ok
        # A stamp never needs to be larger than the grid (a reach point near the camera plane projects far out).
        half_x = np.minimum(half_x, camera.width_px + 2 * margin)
        half_y = np.minimum(half_y, camera.height_px + 2 * margin)
        # Only craters whose stamp meets the grid (its nodes span 0 .. W - 1 + 2 margin in u + margin).
        keep &= (u0 + half_x >= 0) & (u0 - half_x <= camera.width_px - 1 + 2 * margin)
        keep &= (v0 + half_y >= 0) & (v0 - half_y <= camera.height_px - 1 + 2 * margin)
        coarse = keep & ((d_px >= FINE_STAMP_STEPS * self.step) | (self.step == 1))
        self.fine_sel = np.flatnonzero(keep & ~coarse)
        self.shapes, self.u0, self.v0, self.half_x, self.half_y = shapes, u0, v0, half_x, half_y
        self.n_craters = int(keep.sum())
        sel = np.flatnonzero(coarse)
        n_cx = int(math.ceil((camera.width_px - 1 + 2 * margin) / self.step)) + 1
        n_cy = int(math.ceil((camera.height_px - 1 + 2 * margin) / self.step)) + 1
        self.coarse_height, self.coarse_albedo = stamp_craters(
            shapes.subset(sel), coarse_moon, n_cx, n_cy, u0[sel] / self.step, v0[sel] / self.step,
            np.ceil(half_x[sel] / self.step).astype(np.int64) + 1, np.ceil(half_y[sel] / self.step).astype(np.int64) + 1,
            want_albedo=True)

    @property
    def has_fine(self) -> bool:
        return self.fine_sel.size > 0

    def fine(self, fine_moon: np.ndarray, nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
        sel = self.fine_sel
        return stamp_craters(self.shapes.subset(sel), fine_moon, nx, ny, self.u0[sel], self.v0[sel],
                             np.ceil(self.half_x[sel]).astype(np.int64) + 1, np.ceil(self.half_y[sel]).astype(np.int64) + 1,
                             want_albedo=True)


def _moon_albedo(legacy_albedo: torch.Tensor | None, albedo_coarse: np.ndarray, fine_halo: np.ndarray | None,
                 unit: torch.Tensor, coarse_moon: np.ndarray, R: np.ndarray, r: np.ndarray, camera: Camera,
                 config: RenderConfig, coarse_shape: tuple[int, int], fine_shape: tuple[int, int]) -> torch.Tensor:
    """The moon world's albedo on the fine grid: maria map x crater halos x fine world-fixed texture."""
    ny, nx = fine_shape
    coarse = torch.as_tensor(np.asarray(albedo_coarse, dtype=np.float32).reshape(1, 1, *coarse_shape))
    if legacy_albedo is not None:
        coarse = coarse * legacy_albedo
    albedo = F.interpolate(coarse, size=(ny, nx), mode="bilinear", align_corners=True)[0, 0]
    if fine_halo is not None:
        albedo = albedo * (1.0 + torch.as_tensor(fine_halo, dtype=torch.float32))
    if config.albedo_texture > 0 and config.albedo_texture_octaves > 0:
        # World-fixed texture: the finest octave (~2 px) at every pixel, longer ones on the coarse grid.
        gsd = float(np.linalg.norm(r) - MOON_RADIUS_M) / camera.fx_px
        finest = 2.0 ** math.ceil(math.log2(max(2.0 * gsd, 0.25)))
        R_t = torch.as_tensor(R.T)
        pts = (unit.reshape(-1, 3) @ R_t) * MOON_RADIUS_M
        texture = config.albedo_texture * value_noise(pts, finest, config.seed * 17 + 1000)
        if config.albedo_texture_octaves > 1:
            coarse_pts = torch.as_tensor(coarse_moon.reshape(-1, 3) * MOON_RADIUS_M)
            coarse_texture = torch.zeros(coarse_pts.shape[0], dtype=torch.float32)
            for k in range(1, config.albedo_texture_octaves):
                coarse_texture += config.albedo_texture * value_noise(coarse_pts, finest * 2.0 ** k,
                                                                      config.seed * 17 + 1000 + k)
            texture = texture.reshape(ny, nx) + F.interpolate(coarse_texture.reshape(1, 1, *coarse_shape), size=(ny, nx),
                                                              mode="bilinear", align_corners=True)[0, 0]
        albedo = albedo * torch.clamp(1.0 + texture.reshape(ny, nx), min=0.2)
    return albedo[None, None].contiguous()


# ----------------------------------------------------------------------------------------------
# marching
# ----------------------------------------------------------------------------------------------

def _march(grid: _HeightGrid, origins: torch.Tensor, dirs: torch.Tensor, s_end: torch.Tensor,
           tolerance: torch.Tensor, config: RenderConfig, stop_outside: bool) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Sphere-trace rays ``origins + s dirs`` (camera-relative, N) against the terrain.

    Returns (s at the surface, hit bool, iterations). A ray stops without a hit when it passes
    ``s_end``, when it climbs above the highest terrain, or (``stop_outside``) when its footprint
    leaves the grid. The working set is compacted only when an eighth of it has finished
    (finished rays are frozen in between), which keeps the gather/scatter overhead low.
    """
    n = origins.shape[0]
    s_out = torch.zeros(n, dtype=torch.float32)
    hit_out = torch.zeros(n, dtype=torch.bool)
    over_idx, over_lo, over_hi = [], [], []
    L = grid.lipschitz
    relax = config.relaxation
    climb_limit = grid.h_max - grid.h_min
    # Compact working set.
    idx = torch.arange(n)
    o, d, tol, send = origins, dirs, tolerance, s_end
    s = torch.zeros(n, dtype=torch.float32)
    s_prev = torch.zeros(n, dtype=torch.float32)
    live = torch.ones(n, dtype=torch.bool)
    n_live = n
    it = 0
    while n_live and it < config.max_steps:
        it += 1
        w = torch.addcmul(o, s[:, None], d)
        gap, radial, inside = grid.gap(w)
        v = (d * radial).sum(dim=1)  # > 0: climbing away from the Moon
        denom = L * torch.sqrt(torch.clamp(1.0 - v * v, min=0.0)) - v
        surface = gap < tol
        under = gap < 0
        escaped = (s > send) | ((v > 0) & ((denom <= 1e-4) | (gap > climb_limit)))
        if stop_outside:
            escaped |= ~inside
        done = live & (surface | escaped)
        if bool(done.any()):
            got = done & surface & ~escaped
            gi = idx[got]
            s_out[gi] = s[got]
            hit_out[gi] = True
            ov = got & under
            if bool(ov.any()):
                over_idx.append(idx[ov])
                over_lo.append(s_prev[ov])
                over_hi.append(s[ov])
            live &= ~done
            n_live = int(live.sum())
            if n_live and n_live < 0.875 * live.numel():
                idx, o, d, tol, send = idx[live], o[live], d[live], tol[live], send[live]
                s, s_prev, gap, denom = s[live], s_prev[live], gap[live], denom[live]
                live = torch.ones(n_live, dtype=torch.bool)
        step = relax * gap / torch.clamp(denom, min=1e-4)
        step = torch.where(live, torch.maximum(step, 0.5 * tol), torch.zeros_like(step))
        s_prev = s
        s = s + step
    if n_live:  # out of steps: accept the last position
        s_out[idx[live]] = s[live]
        hit_out[idx[live]] = True
    # Bisection of overshoots between the last point above and the first point below the surface.
    if over_idx:
        oi = torch.cat(over_idx)
        a, b = torch.cat(over_lo), torch.cat(over_hi)
        oo, dd = origins[oi], dirs[oi]
        for _ in range(10):
            mid = 0.5 * (a + b)
            gap, _, _ = grid.gap(torch.addcmul(oo, mid[:, None], dd))
            below = gap < 0
            b = torch.where(below, mid, b)
            a = torch.where(below, a, mid)
        s_out[oi] = 0.5 * (a + b)
    return s_out, hit_out, it


def render_view(terrain: Any, position_moon: np.ndarray, R_moon_from_cam: np.ndarray, sun_moon: np.ndarray,
                camera: Camera, config: RenderConfig = RenderConfig(), image_seed: int = 0,
                device: str | torch.device = "cpu") -> RenderResult:
    """Render one image (module docstring), its tensors on ``device`` (``cpu``, ``cuda``, ``cuda:1``).

    Parameters
    ----------
    terrain : HeightModel or object with ``height_m(lat_deg, lon_deg)``
        Height model (``height_at_unit`` or ``height_m``; e.g. :class:`catalogue_tools.dem.Terrain`).
    position_moon : numpy.ndarray of shape (3,)
        Camera centre, m, ``MOON_FIXED``.
    R_moon_from_cam : numpy.ndarray of shape (3, 3)
        Attitude: rotation from the camera frame to ``MOON_FIXED``.
    sun_moon : numpy.ndarray of shape (3,)
        Unit direction to the Sun, ``MOON_FIXED``.
    camera : stella.geometry.Camera
        Intrinsics.
    config : RenderConfig
        Renderer settings.
    image_seed : int
        Seeds the sensor noise (with ``config.seed``); the terrain does not depend on it.
    device : str or torch.device
        Where the ray marching runs; the terrain heights and the sensor model stay on the CPU
        (numpy). Every tensor is made under ``torch.device(device)``, so the GPU path is the CPU
        path's code.

    Returns
    -------
    result : RenderResult
        The image, hit, shadow and range maps (H, W) and timings.
    """
    resolved = resolve_device(device)
    # The CPU needs no device context (and skips its per-call dispatch): torch makes tensors there.
    with torch.device(resolved) if resolved.type != "cpu" else contextlib.nullcontext():
        return _render_view(terrain, position_moon, R_moon_from_cam, sun_moon, camera, config, image_seed)


def resolve_device(device: str | torch.device) -> torch.device:
    """A torch device from ``--device`` text; CUDA asked for where there is none is a one-line error.

    Parameters
    ----------
    device : str or torch.device
        ``cpu``, ``cuda`` or ``cuda:N``.

    Returns
    -------
    device : torch.device
        The checked device.
    """
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError):
        raise InputError(f"--device, value {str(device)!r}: expected cpu, cuda or cuda:N") from None
    if resolved.type not in ("cpu", "cuda"):
        raise InputError(f"--device, value {str(device)!r}: expected cpu, cuda or cuda:N")
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"--device, value {str(device)!r}: CUDA is not available on this machine")
        if resolved.index is not None and resolved.index >= torch.cuda.device_count():
            raise InputError(f"--device, value {str(device)!r}: this machine has {torch.cuda.device_count()} "
                             "CUDA devices")
    return resolved


def _render_view(terrain: Any, position_moon: np.ndarray, R_moon_from_cam: np.ndarray, sun_moon: np.ndarray,
                 camera: Camera, config: RenderConfig, image_seed: int) -> RenderResult:
    started = time.perf_counter()
    stats: dict[str, float] = {}
    sun = np.asarray(sun_moon, dtype=float).reshape(3)
    if not np.all(np.isfinite(sun)) or abs(np.linalg.norm(sun) - 1.0) > 1e-3:
        raise InputError(f"sun direction {sun.tolist()} is not a unit vector (poses need sun_x, sun_y, sun_z)")
    H, W = camera.height_px, camera.width_px
    image = np.zeros((H, W), dtype=np.float32)
    hit_map = np.zeros((H, W), dtype=bool)
    shadow_map = np.zeros((H, W), dtype=bool)
    range_map = np.full((H, W), np.inf, dtype=np.float32)
    grid = _build_grid(terrain, camera, position_moon, R_moon_from_cam, config, stats)
    if grid is None:
        stats["total_s"] = time.perf_counter() - started
        return RenderResult(image, hit_map, shadow_map, range_map, stats)

    R = np.asarray(R_moon_from_cam, dtype=float)
    r_cam64 = torch.as_tensor(R.T @ np.asarray(position_moon, dtype=float))
    vv, uu = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    rays64 = _pixel_rays(camera, uu, vv).reshape(-1, 3)
    t_top_near, t_top_far, top_hit = _sphere_roots(r_cam64, rays64, MOON_RADIUS_M + grid.h_max)
    t_bot_near, _, bot_hit = _sphere_roots(r_cam64, rays64, MOON_RADIUS_M + grid.h_min)
    valid = top_hit & (t_top_far > 0)
    t0_all = torch.clamp(t_top_near, min=0.0)
    t_end_all = torch.where(bot_hit, t_bot_near, t_top_far)
    t_march = time.perf_counter()
    rays_idx = torch.nonzero(valid).flatten()
    if rays_idx.numel():
        d = rays64[rays_idx]
        t0 = t0_all[rays_idx]
        t_end = t_end_all[rays_idx] - t0
        origins = (t0[:, None] * d).to(torch.float32)
        d32 = d.to(torch.float32)
        tol = (config.tolerance_px * (t0 + 0.5 * t_end) / camera.fx_px).to(torch.float32)
        s, hit, iters = _march(grid, origins, d32, t_end.to(torch.float32) + tol, tol, config, stop_outside=False)
        stats["primary_steps"] = iters
        idx = rays_idx[hit]
        w_hit = origins[hit] + s[hit][:, None] * d32[hit]
        _, radial, grid_xy, _ = grid.locate(w_hit)
        normal = grid.sample(grid.normals, grid_xy)
        normal = normal / torch.clamp(torch.linalg.norm(normal, dim=1, keepdim=True), min=1e-6)
        sun_cam = torch.as_tensor(R.T @ sun, dtype=torch.float32)
        view = -d32[hit]
        mu0 = normal @ sun_cam
        mu = (normal * view).sum(dim=1)
        phase = torch.arccos(torch.clamp(view @ sun_cam, -1.0, 1.0))
        reflect = lunar_lambert(mu0, mu, phase)
        dist = torch.linalg.norm(w_hit, dim=1)
        in_shadow = mu0 <= 0
        if config.shadows:
            lit_idx = torch.nonzero(~in_shadow).flatten()
            if lit_idx.numel():
                gsd = dist[lit_idx] / camera.fx_px
                offset = 0.5 * gsd
                start = w_hit[lit_idx] + offset[:, None] * normal[lit_idx]
                dirs = sun_cam.expand(lit_idx.numel(), 3).contiguous()
                s_end = torch.full((lit_idx.numel(),), float("inf"))
                _, blocked, s_iters = _march(grid, start, dirs, s_end, 0.2 * offset, config, stop_outside=True)
                stats["shadow_steps"] = s_iters
                in_shadow[lit_idx[blocked]] = True
        reflect = torch.where(in_shadow, torch.zeros_like(reflect), reflect)
        if grid.albedo is not None:
            reflect = reflect * grid.sample(grid.albedo, grid_xy)[:, 0]
        flat_idx = idx.cpu().numpy()
        image.reshape(-1)[flat_idx] = (config.brightness * reflect).cpu().numpy()
        hit_map.reshape(-1)[flat_idx] = True
        shadow_map.reshape(-1)[flat_idx] = in_shadow.cpu().numpy()
        range_map.reshape(-1)[flat_idx] = dist.cpu().numpy()
    stats["march_s"] = time.perf_counter() - t_march
    image = apply_sensor(image, config, image_seed)
    stats["total_s"] = time.perf_counter() - started
    return RenderResult(image, hit_map, shadow_map, range_map, stats)


def apply_sensor(image: np.ndarray, config: RenderConfig, image_seed: int) -> np.ndarray:
    """The camera (docs/world.md, "Camera"), seeded by ``(config.seed, image_seed)``.

    In order: exposure (``fixed`` or ``auto``, log-normal jitter ``exposure_sigma``) and
    vignetting; Gaussian PSF (``blur_sigma_px``); read noise and shot noise (its scale jittered by
    the per-image gain, ``gain_sigma``); clipping to full scale; an optional JPEG round trip
    (``jpeg_quality``, 8-bit). Quantisation to ``bit_depth`` happens in :func:`encode_png`.

    Parameters
    ----------
    image : numpy.ndarray of shape (H, W), float32
        Radiance scaled to [0, 1] of full scale (:attr:`RenderResult.image` before the sensor).
    config : RenderConfig
        The sensor settings and ``seed``.
    image_seed : int
        Seeds this image's noise and jitter (with ``config.seed``).

    Returns
    -------
    image : numpy.ndarray of shape (H, W), float32
        The sensor's image in [0, 1].
    """
    out = image
    camera_rng = np.random.default_rng([int(config.seed), int(image_seed), 0xCA3E4A])
    exposure_z, gain_z = camera_rng.standard_normal(2)
    scale = 1.0
    if config.exposure == "auto":
        lit = out[out > 0]
        if lit.size:
            top = float(np.percentile(lit, 99.5))
            scale = config.brightness / top if top > 0 else 1.0
    if config.exposure_sigma > 0:
        scale *= math.exp(config.exposure_sigma * float(exposure_z))
    if scale != 1.0:
        out = out * np.float32(scale)
    if config.vignetting > 0:
        h, w = out.shape
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        radius2 = ((xx - 0.5 * (w - 1)) ** 2 + (yy - 0.5 * (h - 1)) ** 2) / (0.25 * ((w - 1) ** 2 + (h - 1) ** 2))
        out = out * (1.0 - np.float32(config.vignetting) * radius2)
    if config.blur_sigma_px > 0:
        import cv2  # heavy, optional

        out = cv2.GaussianBlur(out, (0, 0), sigmaX=config.blur_sigma_px, borderType=cv2.BORDER_REFLECT)
    if config.read_noise > 0 or config.shot_noise > 0:
        rng = np.random.default_rng([int(config.seed), int(image_seed)])
        shot = config.shot_noise * (math.exp(0.5 * config.gain_sigma * float(gain_z)) if config.gain_sigma > 0 else 1.0)
        sigma = np.sqrt(config.read_noise ** 2 + shot ** 2 * np.clip(out, 0.0, None))
        out = out + sigma.astype(np.float32) * rng.standard_normal(out.shape, dtype=np.float32)
    out = np.clip(out, 0.0, 1.0).astype(np.float32)
    if config.jpeg_quality > 0:
        import cv2  # heavy, optional

        ok, buffer = cv2.imencode(".jpg", quantize(out, 8), [cv2.IMWRITE_JPEG_QUALITY, int(config.jpeg_quality)])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        out = cv2.imdecode(buffer, cv2.IMREAD_GRAYSCALE).astype(np.float32) / np.float32(255.0)
    return out


def quantize(image: np.ndarray, bit_depth: int) -> np.ndarray:
    """[0, 1] float image -> uint8 or uint16.

    Parameters
    ----------
    image : numpy.ndarray of shape (H, W)
        Float image in [0, 1] of full scale (clipped).
    bit_depth : int
        8 or 16 (anything but 8 gives 16).

    Returns
    -------
    image : numpy.ndarray of shape (H, W), uint8 or uint16
        The quantised image.
    """
    top = 255 if bit_depth == 8 else 65535
    dtype = np.uint8 if bit_depth == 8 else np.uint16
    return np.round(np.clip(image, 0.0, 1.0) * top).astype(dtype)


def encode_png(image: np.ndarray, bit_depth: int) -> bytes:
    """PNG bytes of a [0, 1] float image at 8 or 16 bits.

    Parameters
    ----------
    image : numpy.ndarray of shape (H, W)
        Float image in [0, 1] of full scale.
    bit_depth : int
        8 or 16.

    Returns
    -------
    png : bytes
        The encoded greyscale PNG.
    """
    import cv2  # heavy, optional

    ok, buffer = cv2.imencode(".png", quantize(image, bit_depth), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buffer.tobytes()


# ----------------------------------------------------------------------------------------------
# many poses: resumable, with worker processes (or Ray)
# ----------------------------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _base_terrain(catalogue_path: str | None, dem: str | None, world: str = "legacy") -> Any:
    """The height model: the catalogue's terrain of ``world`` (over ``dem`` if given), the DEM alone, or the bare sphere."""
    if catalogue_path:
        return load_terrain(catalogue_path, dem=dem, world=world)
    if dem:
        return Terrain(dem=resolve_dem(dem), relief=None)
    return FlatSphere()


def _init_worker(catalogue_path: str | None, dem: str | None, config: RenderConfig, camera: dict, threads: int,
                 device: str = "cpu") -> None:
    """Process initialiser: one terrain per process (its k-d trees are built once)."""
    torch.set_num_threads(max(1, int(threads)))
    _WORKER["device"] = device
    _WORKER["terrain"] = _base_terrain(catalogue_path, dem, config.world)
    _WORKER["config"] = config
    _WORKER["camera"] = Camera.from_dict(camera)


def _init_with_terrain(terrain: Any, config: RenderConfig, camera: dict, threads: int, device: str = "cpu") -> None:
    """In-process initialiser with a height model already in memory."""
    torch.set_num_threads(max(1, int(threads)))
    _WORKER["device"] = device
    _WORKER["terrain"] = terrain
    _WORKER["config"] = config
    _WORKER["camera"] = Camera.from_dict(camera)


def _render_task(task: tuple[int, list, list, list, str, str]) -> tuple[int, float, str | None]:
    """Render one pose and write its PNG atomically, its fingerprint inside; returns (image_id, seconds, error or None)."""
    image_id, position, R, sun, path, fingerprint = task
    try:
        result = render_view(_WORKER["terrain"], np.asarray(position), np.asarray(R), np.asarray(sun),
                             _WORKER["camera"], _WORKER["config"], image_seed=image_id,
                             device=_WORKER.get("device", "cpu"))
        png = with_text(encode_png(result.image, _WORKER["config"].bit_depth), FINGERPRINT_KEY, fingerprint)
        atomic_write_bytes(path, png)
        return image_id, float(result.stats["total_s"]), None
    except InputError as exc:
        return image_id, 0.0, str(exc)


# ----------------------------------------------------------------------------------------------
# what an image was made from: fingerprints, and whether an existing file can be kept
# ----------------------------------------------------------------------------------------------

#: The PNG ``tEXt`` key under which ``datagen render`` stores each image's fingerprint.
FINGERPRINT_KEY = "stella-render-fingerprint"
#: Bumped whenever the renderer draws the same inputs differently.
RENDERER_VERSION = 1
#: Peak memory of :func:`render_view` per grid pixel, bytes (measured: ~480 at 256-512 px, float32 torch).
RENDER_BYTES_PER_PIXEL = 600


def terrain_identity(catalogue_path: str | None, dem: str | None) -> dict[str, Any]:
    """What the height model is made of, by content: catalogue and DEM file hashes (None: not used).

    Parameters
    ----------
    catalogue_path : str or None
        ``catalogue.parquet`` (its ``.meta.json`` too, when present and ``dem`` is None).
    dem : str or None
        DEM file, or the embedded DEM's name.

    Returns
    -------
    identity : dict of str to Any
        ``catalogue_sha256``, ``dem_sha256`` (the name for the embedded DEM) and possibly
        ``catalogue_meta_sha256``.
    """
    identity: dict[str, Any] = {"catalogue_sha256": None, "dem_sha256": None}
    if catalogue_path:
        identity["catalogue_sha256"] = sha256_file(catalogue_path)
        meta = Path(catalogue_path).with_name(Path(catalogue_path).stem + ".meta.json")
        if dem is None and meta.is_file():  # the catalogue's own DEM (Terrain.from_catalogue)
            identity["catalogue_meta_sha256"] = sha256_file(meta)
    if dem:
        identity["dem_sha256"] = str(dem) if _is_embedded_dem(dem) else sha256_file(dem)
    return identity


def _is_embedded_dem(dem: Any) -> bool:
    return str(dem) == EMBEDDED_DEM_NAME


def image_fingerprint(image_id: int, position_moon: Any, R_moon_from_cam: Any, sun_moon: Any, camera: dict,
                      config: RenderConfig, terrain: Any) -> str:
    """SHA-256 of everything one image is drawn from: pose, Sun, camera, render settings, terrain, renderer version.

    Parameters
    ----------
    image_id : int
        The image's id.
    position_moon : array_like of shape (3,)
        Camera centre, m, ``MOON_FIXED``.
    R_moon_from_cam : array_like of shape (3, 3)
        Attitude: rotation from the camera frame to ``MOON_FIXED``.
    sun_moon : array_like of shape (3,)
        Unit direction to the Sun, ``MOON_FIXED``.
    camera : dict
        :meth:`stella.geometry.Camera.to_dict` of the camera.
    config : RenderConfig
        The render settings (fields at their legacy values are left out).
    terrain : Any
        JSON-able identity of the terrain (:func:`terrain_identity` or a ``terrain_key``).

    Returns
    -------
    fingerprint : str
        Hex digest.
    """
    render = dataclasses.asdict(config)
    for name, legacy_value in LEGACY_RENDER_FIELDS.items():  # images drawn before these fields keep their key
        if render.get(name) == legacy_value:
            del render[name]
    record = {"renderer": RENDERER_VERSION, "image_id": int(image_id),
              "position_m": [float(v) for v in np.ravel(position_moon)],
              "R_moon_from_cam": [float(v) for v in np.ravel(R_moon_from_cam)],
              "sun": [float(v) for v in np.ravel(sun_moon)], "camera": dict(camera),
              "render": render, "terrain": terrain}
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode("utf-8")).hexdigest()


def existing_image_problem(path: Any, fingerprint: str, camera: Camera, bit_depth: int) -> str | None:
    """None when ``path`` is a whole PNG drawn from exactly these inputs, else why it cannot be kept.

    Parameters
    ----------
    path : str or pathlib.Path
        The existing image file.
    fingerprint : str
        This run's :func:`image_fingerprint` of the image.
    camera : stella.geometry.Camera
        Intrinsics (the expected size).
    bit_depth : int
        The expected bit depth (8 or 16, greyscale).

    Returns
    -------
    problem : str or None
        None, or why the file must be redrawn.
    """
    info, problem = png_size_problem(path, camera.width_px, camera.height_px)
    if problem is not None:
        return problem
    if info.bit_depth != bit_depth or info.colour_type != 0:
        return f"{info.bit_depth}-bit colour type {info.colour_type}, the settings ask for {bit_depth}-bit greyscale"
    recorded = info.text.get(FINGERPRINT_KEY)
    if recorded is None:
        return "no record of what it was drawn from"
    if recorded != fingerprint:
        return "drawn from other inputs (pose, Sun, camera, render settings or terrain)"
    return None


def check_render_memory(camera: Camera, config: RenderConfig, source: Any = "camera.json") -> None:
    """One-line :class:`InputError` when one image of ``camera`` needs more memory than this machine has.

    Parameters
    ----------
    camera : stella.geometry.Camera
        Intrinsics (the image size).
    config : RenderConfig
        Its ``grid_margin_px``.
    source : Any
        What to name in the error (the camera file).
    """
    pixels = (camera.width_px + 2 * config.grid_margin_px) * (camera.height_px + 2 * config.grid_margin_px)
    need = pixels * RENDER_BYTES_PER_PIXEL
    have = physical_memory_bytes()
    if have is not None and need > have:
        raise InputError(f"{source}: field 'width_px/height_px', value {camera.width_px}x{camera.height_px}: "
                         f"rendering one image needs about {need / 2**30:.1f} GiB of memory, this machine has "
                         f"{have / 2**30:.1f} GiB")


@dataclass(frozen=True)
class RenderRunResult:
    """What :func:`render_poses` did."""

    rendered: int
    skipped_existing: int
    failed: dict[int, str]
    seconds_per_image: float
    wall_s: float
    #: Existing images redrawn because they could not be kept: image id -> why.
    redrawn: dict[int, str] = dataclasses.field(default_factory=dict)


def render_poses(poses: Any, camera: Camera, catalogue_path: str | None, out_dir: str, config: RenderConfig,
                 force: bool = False, workers: int = 1, use_ray: bool = False, threads: int | None = None,
                 dem: str | None = None, progress: bool = True, terrain: Any = None, executor: str = "process",
                 ray_address: str | None = None, terrain_key: Any = None, device: str = "cpu") -> RenderRunResult:
    """Render every pose of a :class:`datagen.random_poses.PoseSet` to ``out_dir/images/{image_id:06d}.png``.

    Resumable: an existing image is kept only when it is a whole PNG (every chunk's CRC, ``IEND``
    at the end) of the camera's size and the configured bit depth whose recorded fingerprint
    (:func:`image_fingerprint`: pose, Sun, camera, render settings, catalogue and DEM hashes)
    equals this run's; every other existing image is redrawn (``force`` redraws all).
    ``workers`` processes on this machine
    (each with ``threads`` torch threads; default: the cores shared out), or a Ray cluster with
    ``executor="ray"`` (or ``use_ray``; ``pip install .[cluster]``), joining ``ray_address``: the
    runner of :func:`stella.io.runner.run_items`. ``threads`` torch threads per process (default 1).
    ``catalogue_path`` None renders the DEM alone (``dem``) or the bare sphere; ``terrain`` (a height
    model already in memory) replaces the catalogue's terrain when rendering in this process
    (``workers=1``), and ``terrain_key`` then names it in the fingerprints (default: the catalogue
    and DEM hashes).

    Parameters
    ----------
    poses : stella.io.readers.PoseSet
        The poses (N): camera centres (N, 3) m and ``R_moon_from_cam`` (N, 3, 3) in
        ``MOON_FIXED``, unit Sun directions (N, 3) in ``MOON_FIXED``.
    camera : stella.geometry.Camera
        Intrinsics (pixels).
    catalogue_path : str or None
        ``catalogue.parquet`` whose terrain (base DEM + crater relief) is drawn.
    out_dir : str
        Output folder (images under ``images/``).
    config : RenderConfig
        The render settings.
    force : bool
        As above.
    workers : int
        As above.
    use_ray : bool
        As above.
    threads : int or None
        As above.
    dem : str or None
        As above (a DEM file or the embedded DEM's name).
    progress : bool
        As above (a progress bar).
    terrain : HeightModel or None
        As above.
    executor : str
        As above (``"process"`` or ``"ray"``).
    ray_address : str or None
        As above.
    terrain_key : Any
        As above (JSON-able).
    device : str
        Where each worker marches its rays (``cpu``, ``cuda``, ``cuda:N``; see
        :func:`render_view`). The fingerprint does not name it: a GPU image is the CPU image to
        within float32 rounding, so images of either are kept on resume.

    Returns
    -------
    result : RenderRunResult
        Images rendered, kept and redrawn (with why), failures, seconds per image.
    """
    started = time.perf_counter()
    if dem is not None and not _is_embedded_dem(dem) and not Path(dem).is_file():
        raise InputError(f"--dem, {str(dem)!r}: DEM file not found")
    check_render_memory(camera, config)
    device = str(resolve_device(device))
    identity = terrain_key if terrain_key is not None else terrain_identity(catalogue_path, dem)
    camera_dict = camera.to_dict()
    images = Path(out_dir) / "images"
    images.mkdir(parents=True, exist_ok=True)
    for leftover in images.glob(".*.png.*.tmp"):  # atomic writes of a killed run (never read, only litter)
        leftover.unlink()
    tasks = []
    skipped = 0
    redrawn: dict[int, str] = {}
    for row in range(len(poses)):
        image_id = int(poses.image_id[row])
        path = images / f"{image_id:06d}.png"
        sun = poses.sun_moon[row]
        if not np.all(np.isfinite(sun)):
            raise InputError(f"poses: image_id {image_id}: no Sun direction (columns sun_x, sun_y, sun_z)")
        fingerprint = image_fingerprint(image_id, poses.position_moon[row], poses.R_moon_from_cam[row], sun,
                                        camera_dict, config, identity)
        if path.exists() and not force:
            problem = existing_image_problem(path, fingerprint, camera, config.bit_depth)
            if problem is None:
                skipped += 1
                continue
            redrawn[image_id] = problem
        tasks.append((image_id, poses.position_moon[row].tolist(), poses.R_moon_from_cam[row].tolist(),
                      sun.tolist(), str(path), fingerprint))
    workers = max(1, int(workers))
    if threads is None:
        # One torch thread per process: intra-op threads spin badly on a shared or busy machine;
        # use --workers for parallelism.
        threads = 1
    init_args = (catalogue_path, dem, config, camera.to_dict(), threads, device)
    failed: dict[int, str] = {}
    seconds: list[float] = []

    def collect(_: int, items: list[tuple[int, float, str | None]]) -> None:
        for image_id, dt, error in items:
            if error is None:
                seconds.append(dt)
            else:
                failed[image_id] = error
                tqdm.write(f"warning: image {image_id:06d}: {error}; not rendered")

    if use_ray:
        executor = "ray"
    init, init_arguments = _init_worker, init_args
    if terrain is not None:
        if workers > 1 or executor != "process":
            raise ValueError("an in-memory terrain renders in this process only (workers=1, executor='process')")
        init, init_arguments = _init_with_terrain, (terrain, config, camera.to_dict(), threads, device)
    previous = torch.get_num_threads()
    try:
        run_items(tasks, _render_task, init=init, init_args=init_arguments, workers=workers, executor=executor,
                  ray_address=ray_address, chunk_size=1, progress="render" if progress else None, unit="image",
                  on_chunk=collect)
    finally:
        torch.set_num_threads(previous)  # the in-process worker set its own thread count
    return RenderRunResult(rendered=len(seconds), skipped_existing=skipped, failed=failed,
                           seconds_per_image=float(np.mean(seconds)) if seconds else float("nan"),
                           wall_s=time.perf_counter() - started, redrawn=redrawn)


def render_images(poses_path: str | Path, out_dir: str | Path, config: RenderConfig,
                  camera_path: str | Path | None = None, catalogue_path: str | Path | None = None,
                  dem: str | Path | None = None, limit: int | None = None, force: bool = False, workers: int = 1,
                  executor: str = "process", ray_address: str | None = None,
                  progress: bool = True, device: str = "cpu") -> RenderRunResult:
    """``datagen render``: render the poses of a ``poses.parquet`` and write ``render_manifest.json``.

    Parameters
    ----------
    poses_path : str or pathlib.Path
        ``poses.parquet`` (camera centres m and attitudes ``R_moon_from_cam`` in
        ``MOON_FIXED``, unit Sun directions).
    out_dir : str or pathlib.Path
        Output folder; images go to ``out_dir/images/{image_id:06d}.png`` and the manifest
        (config, seeds, input hashes, counts) to ``out_dir/render_manifest.json``.
    config : RenderConfig
        The render settings.
    camera_path : str or pathlib.Path or None
        ``camera.json`` (pixels; default: beside ``poses_path``).
    catalogue_path : str or pathlib.Path or None
        ``catalogue.parquet`` whose terrain is drawn (None: the bare sphere or ``dem``).
    dem : str or pathlib.Path or None
        Base DEM instead of the catalogue's own.
    limit : int or None
        Render only the first ``limit`` poses (None: all).
    force : bool
        :func:`render_poses`.
    workers : int
        :func:`render_poses`.
    executor : str
        :func:`render_poses`.
    ray_address : str or None
        :func:`render_poses`.
    progress : bool
        :func:`render_poses`.
    device : str
        :func:`render_poses`.

    Returns
    -------
    result : RenderRunResult
        Counts, failures, redrawn images and timings of :func:`render_poses`.
    """
    poses_path, out = Path(poses_path), Path(out_dir)
    pose_set = read_poses(poses_path)
    if limit is not None:
        pose_set = pose_set.take(list(range(min(limit, len(pose_set)))))
    camera_path = Path(camera_path) if camera_path is not None else poses_path.parent / "camera.json"
    if not camera_path.is_file():
        raise InputError(f"{camera_path}: camera.json not found (pass --camera)")
    camera = read_camera(camera_path)
    if catalogue_path is not None:
        if not Path(catalogue_path).is_file():
            raise InputError(f"{catalogue_path}: catalogue file not found")
        validate_catalogue(read_table(catalogue_path), source=catalogue_path)
    if dem is not None and not Path(dem).is_file():
        raise InputError(f"--dem, {str(dem)!r}: DEM file not found")
    result = render_poses(pose_set, camera, str(catalogue_path) if catalogue_path else None, str(out), config,
                          force=force, workers=workers, executor=executor, ray_address=ray_address,
                          dem=str(dem) if dem else None, progress=progress, device=device)
    out.mkdir(parents=True, exist_ok=True)
    inputs: dict[str, Any] = {"poses": poses_path, "camera": camera_path}
    if catalogue_path is not None:
        inputs["catalogue"] = catalogue_path
    if dem is not None:
        inputs["dem"] = dem
    atomic_write_json(out / "render_manifest.json", build_manifest(
        "datagen render", config=to_mapping(config), seeds={"render": config.seed}, inputs=inputs,
        counts={"rendered": result.rendered, "kept_existing": result.skipped_existing, "failed": len(result.failed),
                "redrawn_existing": len(result.redrawn)},
        redrawn={f"{k:06d}": v for k, v in result.redrawn.items()}, device=device,
        seconds_per_image=result.seconds_per_image, wall_s=result.wall_s, workers=workers))
    return result
