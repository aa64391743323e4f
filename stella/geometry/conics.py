"""Crater rims as conics, their projection into an image, and conic <-> ellipse conversion.

Conventions (docs/conventions.md "Ellipses and craters"):

* An image ellipse is ``[x_px, y_px, a_px, b_px, theta_rad]`` with ``a >= b > 0`` and
  ``theta`` in [0, pi), the angle of the semi-major axis from image +x towards +y.
* A crater rim is an ellipse of semi-axes ``a_m >= b_m`` in the local East-North plane at its
  centre ``p`` (Moon frame), ``theta_rad`` from East towards North.
* A conic ``A`` (3x3 symmetric) holds the points with ``[u v 1] A [u v 1]^T = 0``; interior
  points give a negative value once ``A`` is sign-normalised (upper-left block positive definite).

Projection follows Christian, Derksen & Watkins (2021) and the paper's eq. (homography):
``H = K T [E N (p - r)]`` with ``T = R_moon_from_cam^T``, and the image conic in dual form
``A* ~ H C* H^T`` (paper: ``E^-1 ~ H C^-1 H^T``). Working with the dual conic needs no matrix
inverse and reads the ellipse off directly: the dual of an ellipse with centre ``c`` and shape
``Sigma = R diag(a^2, b^2) R^T`` is ``[[Sigma - c c^T, -c], [-c^T, -1]]`` up to scale.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from stella.geometry.camera import Camera
from stella.geometry.constants import MOON_RADIUS_M
from stella.geometry.frames import unit_vectors

VISIBLE = 0
BEHIND_CAMERA = 1
FACING_AWAY = 2
BEYOND_LIMB = 3
NOT_AN_ELLIPSE = 4
REASON_NAMES = {VISIBLE: "visible", BEHIND_CAMERA: "behind-camera", FACING_AWAY: "facing-away",
                BEYOND_LIMB: "beyond-limb", NOT_AN_ELLIPSE: "not-an-ellipse"}

#: Below this |z x Up| the local East is built from the x axis instead (within ~2 m of a pole).
POLE_THRESHOLD = 1e-6


def local_enu_frame(centres_moon: np.ndarray) -> np.ndarray:
    """Local East-North-Up frames at crater centres.

    Parameters
    ----------
    centres_moon : numpy.ndarray of shape (N, 3)
        Crater centres, m, ``MOON_FIXED`` (only the direction is used); a single (3,) centre is accepted.

    Returns
    -------
    frames : numpy.ndarray of shape (N, 3, 3)
        Matrices whose columns are East, North, Up (so each maps ENU -> Moon):
        Up = p / |p|, East = unit(z x Up), North = Up x East. Within ``POLE_THRESHOLD`` of a pole
        the x axis replaces z as the reference axis (East = unit(x x Up)).
    """
    p = np.atleast_2d(np.asarray(centres_moon, dtype=float))
    up = unit_vectors(p)
    east = np.cross(np.array([0.0, 0.0, 1.0]), up)
    norm = np.linalg.norm(east, axis=-1, keepdims=True)
    polar = norm[..., 0] < POLE_THRESHOLD
    if np.any(polar):
        east_x = np.cross(np.array([1.0, 0.0, 0.0]), up[polar])
        east[polar] = east_x
        norm[polar] = np.linalg.norm(east_x, axis=-1, keepdims=True)
    east = east / norm
    north = np.cross(up, east)
    return np.stack([east, north, up], axis=-1)


def _shape_matrix(a: np.ndarray, b: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``R(theta) diag(a^2, b^2) R(theta)^T`` as (..., 2, 2)."""
    c, s = np.cos(theta), np.sin(theta)
    a2, b2 = a * a, b * b
    out = np.empty(np.shape(a) + (2, 2))
    out[..., 0, 0] = a2 * c * c + b2 * s * s
    out[..., 1, 1] = a2 * s * s + b2 * c * c
    out[..., 0, 1] = out[..., 1, 0] = (a2 - b2) * s * c
    return out


def canonical_ellipses(ellipses: np.ndarray, min_axis_px: float = 1e-3) -> np.ndarray:
    """Ellipses in the canonical form: ``a >= b >= min_axis_px`` and theta in [0, pi).

    Parameters
    ----------
    ellipses : numpy.ndarray of shape (N, 5)
        ``[x_px, y_px, a_px, b_px, theta_rad]``, image pixels; not modified.
    min_axis_px : float
        Semi-axes are raised to at least this (px).

    Returns
    -------
    ellipses : numpy.ndarray of shape (N, 5)
        A copy with the axes swapped where ``b > a`` (which turns theta by pi/2) and theta wrapped
        into [0, pi).
    """
    e = np.array(ellipses, dtype=float, copy=True)
    e[:, 2:4] = np.maximum(e[:, 2:4], min_axis_px)
    swap = e[:, 3] > e[:, 2]
    e[swap, 2], e[swap, 3] = e[swap, 3], e[swap, 2].copy()
    e[swap, 4] += np.pi / 2
    e[:, 4] = np.mod(e[:, 4], np.pi)
    e[e[:, 4] >= np.pi, 4] = 0.0  # mod can round a tiny negative angle up to pi itself
    return e


def crater_rim_conic(a_m, b_m, theta_rad) -> np.ndarray:
    """Centred rim conic in local East-North coordinates, (N, 3, 3), scaled so ``C[2, 2] = -1``.

    ``C = [[M, 0], [0, -1]]`` with ``M = R diag(1/a^2, 1/b^2) R^T``; this equals docs/methods.md
    section 5's ``[[A, B/2, 0], [B/2, C, 0], [0, 0, -a^2 b^2]]`` divided by ``a^2 b^2``.

    Parameters
    ----------
    a_m, b_m : float or numpy.ndarray of shape (N,)
        Rim semi-axes, m (broadcast against each other).
    theta_rad : float or numpy.ndarray of shape (N,)
        Orientation of the semi-major axis, rad from local East towards North.

    Returns
    -------
    conics : numpy.ndarray of shape (N, 3, 3)
        The rim conics in (East m, North m, 1) coordinates of each crater's local plane.
    """
    a, b, t = np.broadcast_arrays(*(np.atleast_1d(np.asarray(x, dtype=float)) for x in (a_m, b_m, theta_rad)))
    C = np.zeros(a.shape + (3, 3))
    C[..., :2, :2] = _shape_matrix(1.0 / a, 1.0 / b, t)
    C[..., 2, 2] = -1.0
    return C


def ellipse_to_conic(ellipses: np.ndarray) -> np.ndarray:
    """Ellipse parameters (..., 5) -> conic matrices (..., 3, 3), upper-left block positive definite.

    Parameters
    ----------
    ellipses : numpy.ndarray of shape (..., 5)
        ``[x, y, a, b, theta_rad]``: centre and semi-axes in any one unit (image ellipses: pixels),
        theta in rad from +x towards +y.

    Returns
    -------
    conics : numpy.ndarray of shape (..., 3, 3)
        Conics scaled so that interior points give a negative value.
    """
    e = np.asarray(ellipses, dtype=float)
    centre = e[..., 0:2]
    M = _shape_matrix(1.0 / e[..., 2], 1.0 / e[..., 3], e[..., 4])
    Mc = np.einsum("...ij,...j->...i", M, centre)
    A = np.empty(e.shape[:-1] + (3, 3))
    A[..., :2, :2] = M
    A[..., :2, 2] = -Mc
    A[..., 2, :2] = -Mc
    A[..., 2, 2] = np.sum(centre * Mc, axis=-1) - 1.0
    return A


def _ellipse_from_shape(centre: np.ndarray, sigma: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre (..., 2) and shape ``Sigma`` (..., 2, 2) -> ellipse parameters (..., 5)."""
    p, q, r = sigma[..., 0, 0], sigma[..., 0, 1], sigma[..., 1, 1]
    half_trace = 0.5 * (p + r)
    root = np.hypot(0.5 * (p - r), q)
    lam_major = half_trace + root
    lam_minor = half_trace - root
    valid = valid & np.isfinite(lam_minor) & (lam_minor > 0)
    theta = np.mod(0.5 * np.arctan2(2.0 * q, p - r), np.pi)
    with np.errstate(invalid="ignore"):
        out = np.stack([centre[..., 0], centre[..., 1], np.sqrt(lam_major), np.sqrt(lam_minor), theta], axis=-1)
    out = np.where(valid[..., None], out, np.nan)
    # theta is reduced into [0, pi); guard the float edge where mod returns pi itself.
    out[..., 4] = np.where(out[..., 4] >= np.pi, 0.0, out[..., 4])
    return out, valid


def dual_conic_to_ellipse(dual: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dual conic (..., 3, 3) (any scale or sign) -> (ellipses (..., 5), valid (...)).

    ``valid`` is False (and the row NaN) where the dual conic is not a real ellipse: a centre at
    infinity (parabola) or an indefinite shape (hyperbola, imaginary ellipse).

    Parameters
    ----------
    dual : numpy.ndarray of shape (..., 3, 3)
        Dual conic matrices, any scale or sign (image dual conics: pixel coordinates).

    Returns
    -------
    ellipses : numpy.ndarray of shape (..., 5)
        ``[x, y, a, b, theta_rad]`` in the units of the conic's coordinates; NaN where not valid.
    valid : numpy.ndarray of bool, shape (...)
        True where the dual conic is a real ellipse.
    """
    D = np.asarray(dual, dtype=float)
    d22 = D[..., 2, 2]
    ok = np.isfinite(d22) & (np.abs(d22) > 1e-300)
    with np.errstate(divide="ignore", invalid="ignore"):
        Dn = D / np.where(ok, -d22, 1.0)[..., None, None]
    centre = -Dn[..., :2, 2]
    sigma = Dn[..., :2, :2] + centre[..., :, None] * centre[..., None, :]
    return _ellipse_from_shape(centre, sigma, ok)


def conic_to_ellipse(conics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Conic (..., 3, 3) (any scale or sign) -> (ellipses (..., 5), valid (...)).

    docs/methods.md section 5: sign-normalise so that ``M = A[:2, :2]`` has positive trace, centre
    ``c = -M^-1 A[:2, 2]``, ``k = c^T M c - A[2, 2] > 0``; the semi-axes are ``1/sqrt`` of the
    eigenvalues of ``M / k``. A conic that is not a real ellipse gives ``valid = False``.

    Parameters
    ----------
    conics : numpy.ndarray of shape (..., 3, 3)
        Conic matrices, any scale or sign (image conics: pixel coordinates).

    Returns
    -------
    ellipses : numpy.ndarray of shape (..., 5)
        ``[x, y, a, b, theta_rad]`` in the units of the conic's coordinates; NaN where not valid.
    valid : numpy.ndarray of bool, shape (...)
        True where the conic is a real ellipse.
    """
    A = np.asarray(conics, dtype=float)
    sign = np.where(A[..., 0, 0] + A[..., 1, 1] < 0, -1.0, 1.0)
    A = A * sign[..., None, None]
    M = A[..., :2, :2]
    det = M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]
    ok = np.isfinite(det) & (det > 0)
    safe_det = np.where(ok, det, 1.0)
    M_inv = np.empty_like(M)
    M_inv[..., 0, 0] = M[..., 1, 1] / safe_det
    M_inv[..., 1, 1] = M[..., 0, 0] / safe_det
    M_inv[..., 0, 1] = M_inv[..., 1, 0] = -M[..., 0, 1] / safe_det
    centre = -np.einsum("...ij,...j->...i", M_inv, A[..., :2, 2])
    k = np.einsum("...i,...ij,...j->...", centre, M, centre) - A[..., 2, 2]
    ok = ok & (k > 0)
    sigma = M_inv * np.where(ok, k, 1.0)[..., None, None]
    return _ellipse_from_shape(centre, sigma, ok)


def disc_to_image_homography(centres_moon: np.ndarray, enu_frames: np.ndarray, position_moon: np.ndarray,
                             R_moon_from_cam: np.ndarray, camera: Camera) -> np.ndarray:
    """Homography from each crater's local (East, North, 1) plane to the image, (N, 3, 3).

    ``H = K T [E N (p - r)]`` (paper eq. homography; Christian et al. 2021).

    Parameters
    ----------
    centres_moon : numpy.ndarray of shape (N, 3)
        Rim centres ``p``, m, ``MOON_FIXED``.
    enu_frames : numpy.ndarray of shape (N, 3, 3)
        Local East-North-Up frames at the centres (columns E, N, U; :func:`local_enu_frame`).
    position_moon : numpy.ndarray of shape (3,)
        Camera centre ``r``, m, ``MOON_FIXED``.
    R_moon_from_cam : numpy.ndarray of shape (3, 3)
        Attitude: rotation from the camera frame to ``MOON_FIXED``.
    camera : Camera
        Intrinsics (``K``).

    Returns
    -------
    H : numpy.ndarray of shape (N, 3, 3)
        Maps (East m, North m, 1) in each crater's plane to homogeneous pixel coordinates.
    """
    p = np.atleast_2d(np.asarray(centres_moon, dtype=float))
    frames = np.asarray(enu_frames, dtype=float).reshape(-1, 3, 3)
    KT = camera.K @ np.asarray(R_moon_from_cam, dtype=float).T
    columns = np.concatenate([frames[..., :2], (p - np.asarray(position_moon, dtype=float))[..., None]], axis=-1)
    return KT @ columns


def rim_points_moon(centres_moon: np.ndarray, a_m, b_m, theta_rad, n_points: int = 64) -> np.ndarray:
    """Points on each crater's 3D rim, (N, n_points, 3), Moon frame (in the local tangent plane).

    Parameters
    ----------
    centres_moon : numpy.ndarray of shape (N, 3)
        Rim centres, m, ``MOON_FIXED``.
    a_m, b_m : numpy.ndarray of shape (N,)
        Rim semi-axes, m.
    theta_rad : numpy.ndarray of shape (N,)
        Orientation of the semi-major axis, rad from local East towards North.
    n_points : int
        Points per rim, evenly spaced in the ellipse's parametric angle.

    Returns
    -------
    points_moon : numpy.ndarray of shape (N, n_points, 3)
        Rim points, m, ``MOON_FIXED``.
    """
    p = np.atleast_2d(np.asarray(centres_moon, dtype=float))
    a, b, t = (np.atleast_1d(np.asarray(x, dtype=float)) for x in (a_m, b_m, theta_rad))
    phase = np.linspace(0.0, 2.0 * np.pi, n_points, endpoint=False)
    ca, sa = a[:, None] * np.cos(phase), b[:, None] * np.sin(phase)
    c, s = np.cos(t)[:, None], np.sin(t)[:, None]
    east_offset = c * ca - s * sa
    north_offset = s * ca + c * sa
    frames = local_enu_frame(p)
    return (p[:, None, :] + east_offset[..., None] * frames[:, None, :, 0]
            + north_offset[..., None] * frames[:, None, :, 1])


def fit_conic(points_px: np.ndarray) -> np.ndarray:
    """Algebraic least-squares conic through 2D points (n >= 5), with Hartley normalisation.

    Returns the 3x3 conic in the original pixel coordinates.

    Parameters
    ----------
    points_px : numpy.ndarray of shape (n, 2)
        Points (x, y), image pixels, n >= 5.

    Returns
    -------
    conic : numpy.ndarray of shape (3, 3)
        Conic matrix in pixel coordinates, arbitrary scale and sign.
    """
    pts = np.asarray(points_px, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 5:
        raise ValueError(f"fit_conic needs (n >= 5, 2) points, got shape {pts.shape}")
    mean = pts.mean(axis=0)
    scale = np.sqrt(2.0) / np.mean(np.linalg.norm(pts - mean, axis=1))
    N = np.array([[scale, 0.0, -scale * mean[0]], [0.0, scale, -scale * mean[1]], [0.0, 0.0, 1.0]])
    x, y = ((pts - mean) * scale).T
    design = np.column_stack([x * x, x * y, y * y, x, y, np.ones_like(x)])
    _, _, vt = np.linalg.svd(design)
    A_, B_, C_, D_, E_, F_ = vt[-1]
    An = np.array([[A_, B_ / 2, D_ / 2], [B_ / 2, C_, E_ / 2], [D_ / 2, E_ / 2, F_]])
    return N.T @ An @ N


def ellipses_in_image(ellipses: np.ndarray, camera: Camera, margin_px: float = 0.0) -> np.ndarray:
    """True where an ellipse centre lies inside the image (pixel centres at integers), shrunk by ``margin_px``.

    Parameters
    ----------
    ellipses : numpy.ndarray of shape (..., 5)
        ``[x_px, y_px, a_px, b_px, theta_rad]``, image pixels (only the centre is used).
    camera : Camera
        Intrinsics (image size).
    margin_px : float
        Margin inside the image border, pixels.

    Returns
    -------
    inside : numpy.ndarray of bool, shape (...)
        True where the centre lies inside (False for NaN centres).
    """
    e = np.asarray(ellipses, dtype=float)
    x, y = e[..., 0], e[..., 1]
    with np.errstate(invalid="ignore"):
        return ((x >= -0.5 + margin_px) & (x <= camera.width_px - 0.5 - margin_px)
                & (y >= -0.5 + margin_px) & (y <= camera.height_px - 0.5 - margin_px))


@dataclasses.dataclass(frozen=True)
class ProjectedCraters:
    """Result of :func:`project_craters`.

    Attributes
    ----------
    ellipses : (N, 5) image ellipses; NaN where not visible.
    visible : (N,) True where the crater is in front of the camera, its rim faces the camera,
        its centre is not beyond the limb and its image is a real ellipse.
    reason : (N,) int8, one of VISIBLE, BEHIND_CAMERA, FACING_AWAY, BEYOND_LIMB, NOT_AN_ELLIPSE
        (the first failing check, in that order).
    """

    ellipses: np.ndarray
    visible: np.ndarray
    reason: np.ndarray


def project_craters(centres_moon: np.ndarray, a_m, b_m, theta_rad, position_moon: np.ndarray,
                    R_moon_from_cam: np.ndarray, camera: Camera,
                    moon_radius_m: float = MOON_RADIUS_M) -> ProjectedCraters:
    """Project catalogue craters into one camera (vectorised over craters).

    Parameters
    ----------
    centres_moon : numpy.ndarray of shape (N, 3)
        Rim centres, m, ``MOON_FIXED``.
    a_m, b_m : float or numpy.ndarray of shape (N,)
        Rim semi-axes, m.
    theta_rad : float or numpy.ndarray of shape (N,)
        Rim orientation, rad from local East towards North.
    position_moon : numpy.ndarray of shape (3,)
        Camera centre, m, ``MOON_FIXED``.
    R_moon_from_cam : numpy.ndarray of shape (3, 3)
        Attitude: rotation from the camera frame to ``MOON_FIXED``.
    camera : Camera
        Intrinsics.
    moon_radius_m : float
        Radius of the occluding sphere for the limb test, m.

    Returns
    -------
    projected : ProjectedCraters
        Image ellipses (N, 5) in pixels (NaN where not visible), the visibility flags and reasons.

    Notes
    -----
    "Facing" means the camera lies above the rim's plane (``Up . (r - p) > 0``). "Beyond the
    limb" means the footprint of the centre on the sphere of radius ``moon_radius_m`` is not in
    view (``r . Up <= moon_radius_m``); the two differ for centres below the sphere.
    """
    p = np.atleast_2d(np.asarray(centres_moon, dtype=float))
    r = np.asarray(position_moon, dtype=float).reshape(3)
    R = np.asarray(R_moon_from_cam, dtype=float)
    a, b, t = (np.broadcast_to(np.atleast_1d(np.asarray(x, dtype=float)), p.shape[:1]) for x in (a_m, b_m, theta_rad))
    n = p.shape[0]
    frames = local_enu_frame(p)
    up = frames[..., 2]
    to_camera = r - p
    depth = (p - r) @ R[:, 2]
    facing = np.sum(up * to_camera, axis=-1) > 0
    # Limb: the point of the reference sphere under (or over) the centre must be in view,
    # r . p_hat > R. For a centre raised above the sphere this follows from facing; it bites for
    # centres below it (craters in basins), whose surroundings hide them near the horizon.
    hidden = (r @ up.T) <= moon_radius_m

    H = disc_to_image_homography(p, frames, r, R, camera)
    dual_local = np.zeros((n, 3, 3))
    dual_local[:, :2, :2] = _shape_matrix(a, b, t)
    dual_local[:, 2, 2] = -1.0
    dual_image = H @ dual_local @ np.swapaxes(H, -1, -2)
    ellipses, is_ellipse = dual_conic_to_ellipse(dual_image)

    reason = np.full(n, VISIBLE, dtype=np.int8)
    reason[~is_ellipse] = NOT_AN_ELLIPSE
    reason[hidden] = BEYOND_LIMB
    reason[~facing] = FACING_AWAY
    reason[depth <= 0] = BEHIND_CAMERA
    visible = reason == VISIBLE
    ellipses = np.where(visible[:, None], ellipses, np.nan)
    return ProjectedCraters(ellipses=ellipses, visible=visible, reason=reason)


def ellipse_bbox_px(ellipse: np.ndarray) -> tuple[float, float, float, float]:
    """Axis-aligned extent (x_min, x_max, y_min, y_max) of an ellipse, pixels.

    Parameters
    ----------
    ellipse : numpy.ndarray of shape (5,)
        Image ellipse ``[x_px, y_px, a_px, b_px, theta_rad]``.

    Returns
    -------
    x_min, x_max, y_min, y_max : float
        The extent, px.
    """
    x, y, a, b, t = (float(v) for v in ellipse)
    hx = math.sqrt((a * math.cos(t)) ** 2 + (b * math.sin(t)) ** 2)
    hy = math.sqrt((a * math.sin(t)) ** 2 + (b * math.cos(t)) ** 2)
    return x - hx, x + hx, y - hy, y + hy


def rasterize_ellipse(ellipse: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """Binary mask (H, W) uint8 of the pixels whose centres (integer coordinates) lie inside the ellipse.

    The array is column-major (Fortran order), the layout COCO's RLE encoder reads, so encoding
    needs no full-frame copy; only the ellipse's bounding box is evaluated.

    Parameters
    ----------
    ellipse : numpy.ndarray of shape (5,)
        Image ellipse ``[x_px, y_px, a_px, b_px, theta_rad]``.
    width_px, height_px : int
        Image size W and H, px.

    Returns
    -------
    mask : numpy.ndarray of shape (H, W), uint8
        1 inside the ellipse, 0 elsewhere; Fortran order.
    """
    mask = np.zeros((height_px, width_px), dtype=np.uint8, order="F")
    x0, x1, y0, y1 = ellipse_bbox_px(ellipse)
    c0, c1 = max(int(math.ceil(x0)), 0), min(int(math.floor(x1)), width_px - 1)
    r0, r1 = max(int(math.ceil(y0)), 0), min(int(math.floor(y1)), height_px - 1)
    if c1 < c0 or r1 < r0:
        return mask
    A = ellipse_to_conic(np.asarray(ellipse, dtype=float))
    u = np.arange(c0, c1 + 1, dtype=float)[None, :]
    v = np.arange(r0, r1 + 1, dtype=float)[:, None]
    q = (A[0, 0] * u * u + 2 * A[0, 1] * u * v + A[1, 1] * v * v + 2 * A[0, 2] * u + 2 * A[1, 2] * v + A[2, 2])
    mask[r0:r1 + 1, c0:c1 + 1] = q < 0
    return mask
