"""Camera poses as data: reading ``poses.parquet`` / ``camera.json``, and the CRESENT+-like sampler.

CRESENT+ (McLeod et al. 2025; STELLA paper, section "CRESENT+") was rendered at 100 km
altitude, off-nadir angles 20-65 deg in 5 deg steps, over random locations, under well-lit
Sun angles. :func:`sample_random_poses` draws poses of that kind: a uniform random
sub-spacecraft point (optionally inside a latitude/longitude box), a random heading, the
nominal forward-looking attitude of :func:`stella.geometry.nominal_attitude`, and a Sun
direction whose solar angle at the boresight ground point (paper eq. "solar angle") lies in a
configured range, at a random azimuth. Random poses have no orbit, so their epochs are nominal
(``epoch_utc`` = a base epoch + ``image_id`` seconds); the Sun is drawn, not computed.

The pose table has the columns of ``datagen orbit`` (docs/conventions.md):
``image_id, epoch_utc, et_s, x_m, y_m, z_m, qw, qx, qy, qz, sun_x, sun_y, sun_z,
solar_angle_deg, off_nadir_deg, altitude_m``.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from stella.errors import ConfigError
from stella.geometry import (
    MOON_RADIUS_M,
    boresight_sphere_intersection,
    latlon_to_unit,
    local_enu_frame,
    matrix_to_quaternion,
    nominal_attitude,
    unit_vectors,
)
from stella.io.readers import PoseSet, poses_from_table, read_camera, read_poses  # noqa: F401 (the readers live in the contract layer)
from stella.io.spice import kernel_pool

POSE_COLUMNS = ("image_id", "epoch_utc", "et_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz",
                "sun_x", "sun_y", "sun_z", "solar_angle_deg", "off_nadir_deg", "altitude_m")

#: Nominal epoch of random poses (pose k is stamped k seconds later).
RANDOM_BASE_EPOCH_UTC = "2025-01-01T00:00:00"


# ----------------------------------------------------------------------------------------------
# CRESENT+-like sampler
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RandomPoseConfig:
    """CRESENT+-like pose sampler (module docstring). Angles in degrees, as people type them."""

    altitude_km: float = 100.0
    #: Multi-scale datasets: [lo, hi] km, each pose's altitude drawn log-uniformly in it (so every
    #: ground sample distance octave is equally represented); null: every pose at ``altitude_km``.
    altitude_range_km: tuple[float, float] | None = None
    off_nadir_deg: tuple[float, ...] = (20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0, 55.0, 60.0, 65.0)
    solar_angle_range_deg: tuple[float, float] = (20.0, 60.0)
    #: (lat_min, lat_max, lon_min, lon_max) of the sub-spacecraft point, or None: the whole Moon.
    region_deg: tuple[float, float, float, float] | None = None
    #: Keep the sub-spacecraft point within this |latitude| (the nominal attitude needs a heading).
    max_abs_lat_deg: float = 85.0

    def validate(self) -> None:
        if not (math.isfinite(self.altitude_km) and self.altitude_km > 0):
            raise ConfigError(f"field 'poses.random.altitude_km', value {self.altitude_km!r}: must be positive")
        if self.altitude_range_km is not None:
            rng_ok = len(self.altitude_range_km) == 2 and all(math.isfinite(a) for a in self.altitude_range_km)
            if not rng_ok or not 0.0 < self.altitude_range_km[0] <= self.altitude_range_km[1]:
                raise ConfigError(f"field 'poses.random.altitude_range_km', value {list(self.altitude_range_km)!r}: "
                                  "needs [lo, hi] km with 0 < lo <= hi")
        if not self.off_nadir_deg or any(not 0.0 <= a < 90.0 for a in self.off_nadir_deg):
            raise ConfigError(f"field 'poses.random.off_nadir_deg', value {list(self.off_nadir_deg)!r}: "
                              "needs one or more angles in [0, 90)")
        lo, hi = self.solar_angle_range_deg if len(self.solar_angle_range_deg) == 2 else (None, None)
        if lo is None or not 0.0 <= lo <= hi < 90.0:
            raise ConfigError(f"field 'poses.random.solar_angle_range_deg', value {list(self.solar_angle_range_deg)!r}: "
                              "needs [min, max] with 0 <= min <= max < 90")
        if self.region_deg is not None:
            if len(self.region_deg) != 4 or not -90 <= self.region_deg[0] < self.region_deg[1] <= 90:
                raise ConfigError(f"field 'poses.random.region_deg', value {self.region_deg!r}: "
                                  "needs [lat_min, lat_max, lon_min, lon_max] with lat_min < lat_max")


def _utc_plus_seconds(base_utc: str, seconds: np.ndarray) -> tuple[list[str], np.ndarray]:
    """UTC stamps ``base + seconds`` and their ephemeris times (SPICE leap seconds of the default pool).

    Over the span of a dataset's stamps (hours) no leap second falls and TDB - UTC changes by
    microseconds, so ``et = et(base) + seconds``.
    """
    base = _dt.datetime.fromisoformat(base_utc)
    stamps = [(base + _dt.timedelta(seconds=float(s))).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] for s in seconds]
    with kernel_pool() as pool:
        et0 = pool.utc_to_et(base_utc)
    return stamps, et0 + np.asarray(seconds, dtype=float)


def sample_random_poses(config: RandomPoseConfig, n_poses: int, rng: np.random.Generator,
                        first_image_id: int = 0) -> pa.Table:
    """Draw ``n_poses`` CRESENT+-like poses; returns a ``poses.parquet`` table (columns :data:`POSE_COLUMNS`).

    The off-nadir angles cycle through ``config.off_nadir_deg`` (so every angle is equally
    represented, as in CRESENT+); location, heading and Sun are drawn from ``rng``.

    Parameters
    ----------
    config : RandomPoseConfig
        Altitude (km), off-nadir angles (deg), solar-angle range (deg) and region (deg).
    n_poses : int
        Number of poses (>= 0).
    rng : numpy.random.Generator
        Draws the sub-spacecraft points (uniform in area), headings and Sun azimuths.
    first_image_id : int
        ``image_id`` of the first pose (the others follow consecutively).

    Returns
    -------
    table : pyarrow.Table
        One row per pose: camera centre ``x_m, y_m, z_m`` and the quaternion
        ``qw, qx, qy, qz`` of ``R_moon_from_cam`` in ``MOON_FIXED``, unit Sun direction
        ``sun_x, sun_y, sun_z`` (``MOON_FIXED``), ``epoch_utc`` and ``et_s`` (nominal, one second
        apart), ``solar_angle_deg``, ``off_nadir_deg``, ``altitude_m``.
    """
    if n_poses < 0:
        raise ValueError(f"n_poses must be >= 0, got {n_poses!r}")
    n = int(n_poses)
    if config.region_deg is None:
        lat_lo, lat_hi, lon_lo, lon_hi = -config.max_abs_lat_deg, config.max_abs_lat_deg, -180.0, 180.0
    else:
        lat_lo, lat_hi, lon_lo, lon_hi = config.region_deg
        lat_lo, lat_hi = max(lat_lo, -config.max_abs_lat_deg), min(lat_hi, config.max_abs_lat_deg)
        if lon_hi < lon_lo:
            lon_hi += 360.0
    # Uniform in area: uniform in sin(lat) and lon.
    s_lo, s_hi = np.sin(np.radians(lat_lo)), np.sin(np.radians(lat_hi))
    lat = np.degrees(np.arcsin(rng.uniform(s_lo, s_hi, n)))
    lon = rng.uniform(lon_lo, lon_hi, n)
    heading = rng.uniform(0.0, 2.0 * np.pi, n)
    sun_azimuth = rng.uniform(0.0, 2.0 * np.pi, n)
    solar = rng.uniform(*config.solar_angle_range_deg, n)
    off_nadir = np.resize(np.asarray(config.off_nadir_deg, dtype=float), n)
    if config.altitude_range_km is None:
        altitude_m = np.full(n, 1000.0 * config.altitude_km)
    else:  # drawn last, so that a config without a range draws as before
        lo, hi = np.log(config.altitude_range_km[0]), np.log(config.altitude_range_km[1])
        altitude_m = 1000.0 * np.exp(rng.uniform(lo, hi, n))

    up = latlon_to_unit(lat, lon)
    frames = local_enu_frame(up) if n else np.zeros((0, 3, 3))
    along = np.cos(heading)[:, None] * frames[:, :, 1] + np.sin(heading)[:, None] * frames[:, :, 0]
    position = (MOON_RADIUS_M + altitude_m)[:, None] * up
    R = nominal_attitude(position, along, np.radians(off_nadir)) if n else np.zeros((0, 3, 3))
    ground, hit = boresight_sphere_intersection(position, R) if n else (np.zeros((0, 3)), np.zeros(0, bool))
    if n and not hit.all():
        k = int(np.flatnonzero(~hit)[0])
        raise ValueError(f"a sampled boresight misses the Moon ({off_nadir[k]:g} deg off nadir from "
                         f"{altitude_m[k] / 1000.0:.0f} km); lower the off-nadir angles or the altitude")
    g_up = unit_vectors(ground) if n else ground
    g_frames = local_enu_frame(g_up) if n else np.zeros((0, 3, 3))
    s_r = np.radians(solar)
    horizontal = np.cos(sun_azimuth)[:, None] * g_frames[:, :, 0] + np.sin(sun_azimuth)[:, None] * g_frames[:, :, 1]
    sun = np.cos(s_r)[:, None] * g_up + np.sin(s_r)[:, None] * horizontal
    q = matrix_to_quaternion(R).reshape(-1, 4)
    image_id = np.arange(first_image_id, first_image_id + n, dtype=np.int64)
    stamps, et = _utc_plus_seconds(RANDOM_BASE_EPOCH_UTC, image_id.astype(float))
    columns = {
        "image_id": pa.array(image_id, pa.int64()), "epoch_utc": pa.array(stamps, pa.string()), "et_s": et,
        "x_m": position[:, 0], "y_m": position[:, 1], "z_m": position[:, 2],
        "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
        "sun_x": sun[:, 0], "sun_y": sun[:, 1], "sun_z": sun[:, 2],
        "solar_angle_deg": solar, "off_nadir_deg": off_nadir,
        "altitude_m": altitude_m,
    }
    return pa.table({name: columns[name] if isinstance(columns[name], pa.Array)
                     else pa.array(np.ascontiguousarray(columns[name], dtype=np.float64), pa.float64())
                     for name in POSE_COLUMNS})


def pose_table_from_arrays(image_id: np.ndarray, position_moon: np.ndarray, R_moon_from_cam: np.ndarray,
                           sun_moon: np.ndarray | None = None) -> pa.Table:
    """A minimal ``poses.parquet`` table from arrays (tests, external tools). Informative columns are NaN.

    Parameters
    ----------
    image_id : numpy.ndarray of int, shape (N,)
        Image identifiers (also the nominal epochs: seconds after :data:`RANDOM_BASE_EPOCH_UTC`).
    position_moon : numpy.ndarray of shape (N, 3)
        Camera centres, m, ``MOON_FIXED``.
    R_moon_from_cam : numpy.ndarray of shape (N, 3, 3)
        Attitudes: rotations from the camera frame to ``MOON_FIXED``.
    sun_moon : numpy.ndarray of shape (N, 3) or None
        Unit Sun directions, ``MOON_FIXED``; None: NaN.

    Returns
    -------
    table : pyarrow.Table
        The columns :data:`POSE_COLUMNS`; ``solar_angle_deg`` and ``off_nadir_deg`` NaN, ``altitude_m``
        above the reference sphere (m).
    """
    image_id = np.asarray(image_id, dtype=np.int64)
    n = image_id.size
    position = np.asarray(position_moon, dtype=float).reshape(n, 3)
    q = matrix_to_quaternion(np.asarray(R_moon_from_cam, dtype=float).reshape(n, 3, 3)).reshape(n, 4)
    sun = np.full((n, 3), np.nan) if sun_moon is None else np.asarray(sun_moon, dtype=float).reshape(n, 3)
    stamps, et = _utc_plus_seconds(RANDOM_BASE_EPOCH_UTC, image_id.astype(float))
    columns = {"image_id": pa.array(image_id, pa.int64()), "epoch_utc": pa.array(stamps, pa.string()), "et_s": et,
               "x_m": position[:, 0], "y_m": position[:, 1], "z_m": position[:, 2],
               "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
               "sun_x": sun[:, 0], "sun_y": sun[:, 1], "sun_z": sun[:, 2],
               "solar_angle_deg": np.full(n, np.nan), "off_nadir_deg": np.full(n, np.nan),
               "altitude_m": np.linalg.norm(position, axis=1) - MOON_RADIUS_M}
    return pa.table({name: columns[name] if isinstance(columns[name], pa.Array)
                     else pa.array(np.ascontiguousarray(columns[name], dtype=np.float64), pa.float64())
                     for name in POSE_COLUMNS})
