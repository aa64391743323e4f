"""Pose metrics of the paper (section 5.2) and the boresight-sphere intersection."""

from __future__ import annotations

import numpy as np

from stella.geometry.constants import MOON_RADIUS_M


def boresight_sphere_intersection(position_moon: np.ndarray, R_moon_from_cam: np.ndarray,
                                  radius_m: float = MOON_RADIUS_M) -> tuple[np.ndarray, np.ndarray]:
    """Where each camera's boresight first meets the sphere ``|X| = radius_m``.

    Parameters
    ----------
    position_moon : (..., 3) camera centres, Moon frame, m.
    R_moon_from_cam : (..., 3, 3) attitudes; the boresight is the third column.

    Returns
    -------
    points : (..., 3) nearer intersection (NaN where the boresight misses or points away).
    hit : (...) bool.
    """
    C = np.asarray(position_moon, dtype=float)
    U = np.asarray(R_moon_from_cam, dtype=float)[..., :, 2]
    b = np.sum(C * U, axis=-1)
    c = np.sum(C * C, axis=-1) - radius_m * radius_m
    disc = b * b - c
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    hit = (disc >= 0) & (t > 0)
    points = np.where(hit[..., None], C + np.where(hit, t, 0.0)[..., None] * U, np.nan)
    return points, hit


def position_error_m(position_est: np.ndarray, position_true: np.ndarray) -> np.ndarray:
    """``|r_est - r_true|`` in metres, (...)."""
    return np.linalg.norm(np.asarray(position_est, dtype=float) - np.asarray(position_true, dtype=float), axis=-1)


def angular_error_rad(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Rotation angle between two attitudes, ``arccos((tr(R_est R_true^T) - 1) / 2)``, radians.

    Evaluated as ``2 arcsin(|R_est - R_true|_F / sqrt(8))``, the same quantity
    (``|R1 - R2|_F^2 = 4 (1 - cos angle)``) without arccos' loss of precision near zero.
    """
    diff = np.asarray(R_est, dtype=float) - np.asarray(R_true, dtype=float)
    frob = np.sqrt(np.sum(diff * diff, axis=(-2, -1)))
    return 2.0 * np.arcsin(np.clip(frob / np.sqrt(8.0), 0.0, 1.0))


def surface_error_m(position_est: np.ndarray, R_est: np.ndarray, position_true: np.ndarray, R_true: np.ndarray,
                    radius_m: float = MOON_RADIUS_M) -> np.ndarray:
    """Observed surface error: distance between the estimated and true boresight ground points.

    NaN where either boresight misses the sphere.
    """
    est, _ = boresight_sphere_intersection(position_est, R_est, radius_m)
    true, _ = boresight_sphere_intersection(position_true, R_true, radius_m)
    return np.linalg.norm(est - true, axis=-1)
