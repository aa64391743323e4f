"""Crater shapes of the "moon" world: degraded, simple and complex craters, and fresh-crater halos.

Every crater's relief is a sum of three radial components, each scaled by the crater's size and
then degraded by topographic diffusion (see ``docs/world.md`` for the sources):

* **bowl** (scaled by the fresh rim-to-floor depth d, Pike 1977 as in :mod:`catalogue_tools.dem`):
  simple craters a paraboloid ``-(1 - rho^2)``; complex craters (D above the simple-to-complex
  transition, 15-20 km) a flat floor of radius ``f`` (Pike 1977: floor diameter
  ``D_f = 0.187 D^1.249`` km) and a terraced wall (``TERRACES`` steps) up to the rim; between
  15 and 20 km the two shapes are blended.
* **rim and ejecta** (scaled by the rim height h, Pike 1977): 1 inside the rim and an ejecta
  blanket thinning as ``rho^-3`` (McGetchin et al. 1973) to 0 at two radii.
* **central peak** (complex craters; scaled by ``peak_height``): a cos^2 hill of radius
  ``PEAK_RADIUS`` (fraction of the crater radius).

**Degradation.** Each crater has a state of decay ``u`` in [0, 1]. Topographic diffusion
(dh/dt = kappa lap h; Soderblom 1970, Fassett & Thomson 2014) of a radial profile is a
convolution with a 2D Gaussian of width sigma = sqrt(2 kappa t); we tabulate it for
``s = sigma / R`` in [``S_MIN``, ``S_MAX``] (the radial kernel is the Rice density). Then the
floor is filled (infill by mass wasting and regolith/mare fill) to a fraction ``FILL_MAX u^2`` of
the remaining depth. Together these take depth/diameter from ~0.2 (fresh) to ~0.03 (u = 1).
``u = sqrt(U)``, U uniform: diffusion age uniform in time with sigma ~ sqrt(t), so most craters
are degraded (median u = 0.71), as on the real Moon.

**Halo.** Fresh craters (u < ``FRESH_U``) are brighter inside and out to ~2 radii (immature
ejecta): albedo change ``HALO_ALBEDO (1 - u / FRESH_U)`` inside the rim, decaying as
``exp(-(rho - 1) / HALO_DECAY_RADII)`` outside.

All functions are pure numpy; the tables are built once per process (~0.2 s).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
from scipy.special import i0e

from stella.geometry import MOON_RADIUS_M, latlon_to_unit, local_enu_frame

#: Relief of a moon-world crater reaches this many (elliptical) radii (tapered from TAPER_FROM).
EXTENT_RADII = 2.0
TAPER_FROM_RADII = 1.7
#: Normalised diffusion length s = sigma / R of the freshest and the most degraded crater.
S_MIN = 0.02
S_MAX = 0.45
N_S = 28
#: Profile table resolution in rho.
RHO_STEP = 0.0075
#: Infill of the most degraded crater: fraction of its remaining depth.
FILL_MAX = 0.7
#: Simple-to-complex transition (km): pure bowl below, pure complex above, blended between.
TRANSITION_START_KM = 15.0
TRANSITION_END_KM = 20.0
#: Complex-crater wall terraces: number of steps and their strength (0..1).
TERRACES = 3
TERRACE_STRENGTH = 0.6
#: Wall shape exponent of complex craters (steeper near the rim).
WALL_EXPONENT = 1.5
#: Central peak radius (fraction of the crater radius) and height (fraction of the depth, by D).
PEAK_RADIUS = 0.2
PEAK_FRACTION_AT_TRANSITION = 0.10
PEAK_FRACTION_PER_KM = 0.01
PEAK_FRACTION_MAX = 0.40
#: Fresh-crater albedo halo.
FRESH_U = 0.25
HALO_ALBEDO = 0.35
HALO_DECAY_RADII = 0.5
#: Diameters (km) at which complex-crater bowl tables are made (nearest one is used).
COMPLEX_TABLE_KM = (16.0, 17.0, 18.0, 19.0, 20.5, 23.0, 26.0, 30.0, 35.0, 41.0, 48.0, 60.0, 80.0)


def floor_fraction(diameter_km: np.ndarray) -> np.ndarray:
    """Floor diameter / rim diameter of complex craters (Pike 1977: D_f = 0.187 D^1.249 km), clipped to [0.3, 0.7].

    Parameters
    ----------
    diameter_km : numpy.ndarray
        Rim diameters, km.

    Returns
    -------
    fraction : numpy.ndarray
        Floor fraction, shape of ``diameter_km``.
    """
    d = np.maximum(np.asarray(diameter_km, dtype=float), 1e-3)
    return np.clip(0.187 * d ** 0.249, 0.3, 0.7)


def complex_weight(diameter_km: np.ndarray) -> np.ndarray:
    """0 for simple craters, 1 for complex ones, linear across the 15-20 km transition.

    Parameters
    ----------
    diameter_km : numpy.ndarray
        Rim diameters, km.

    Returns
    -------
    weight : numpy.ndarray
        Weights in [0, 1], shape of ``diameter_km``.
    """
    d = np.asarray(diameter_km, dtype=float)
    return np.clip((d - TRANSITION_START_KM) / (TRANSITION_END_KM - TRANSITION_START_KM), 0.0, 1.0)


def peak_fraction(diameter_km: np.ndarray) -> np.ndarray:
    """Central-peak height / fresh depth (0 below the transition).

    Parameters
    ----------
    diameter_km : numpy.ndarray
        Rim diameters, km.

    Returns
    -------
    fraction : numpy.ndarray
        Peak height over fresh depth, shape of ``diameter_km``.
    """
    d = np.asarray(diameter_km, dtype=float)
    frac = np.clip(PEAK_FRACTION_AT_TRANSITION + PEAK_FRACTION_PER_KM * (d - TRANSITION_END_KM),
                   PEAK_FRACTION_AT_TRANSITION, PEAK_FRACTION_MAX)
    return complex_weight(d) * frac


def _fresh_bowl(rho: np.ndarray, diameter_km: float | None) -> np.ndarray:
    """Fresh bowl component (-1 at the floor, 0 at the rim and outside); None: simple."""
    simple = np.where(rho <= 1.0, -(1.0 - rho * rho), 0.0)
    if diameter_km is None:
        return simple
    f = float(floor_fraction(diameter_km))
    x = np.clip((rho - f) / (1.0 - f), 0.0, 1.0)
    g = x + TERRACE_STRENGTH * np.sin(2.0 * np.pi * TERRACES * x) / (2.0 * np.pi * TERRACES)
    wall = -(1.0 - np.clip(g, 0.0, 1.0) ** WALL_EXPONENT)
    complex_bowl = np.where(rho <= 1.0, wall, 0.0)
    m = float(complex_weight(diameter_km))
    return (1.0 - m) * simple + m * complex_bowl


def _fresh_rim(rho: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        outside = (np.reciprocal(np.maximum(rho, 1.0) ** 3) - 0.125) / 0.875
    return np.where(rho <= 1.0, 1.0, np.where(rho <= 2.0, outside, 0.0))


def _fresh_peak(rho: np.ndarray) -> np.ndarray:
    return np.where(rho < PEAK_RADIUS, np.cos(0.5 * np.pi * rho / PEAK_RADIUS) ** 2, 0.0)


def s_values() -> np.ndarray:
    """The tabulated normalised diffusion lengths s = sigma / R.

    Returns
    -------
    s : numpy.ndarray of shape (N_S,)
        From :data:`S_MIN` to :data:`S_MAX`, evenly spaced.
    """
    return np.linspace(S_MIN, S_MAX, N_S)


def _rice_weights(rho_out: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature of the convolution of a radial profile with a 2D Gaussian of width ``s`` (radii).

    Returns the source radii and the (N_out, N_src) weights: the radial kernel is the Rice density.
    """
    step = s / 8.0
    src = np.arange(0.0, rho_out[-1] + 6.0 * s + 2.0 * step, step)
    inv = 1.0 / (s * s)
    weights = (src[None, :] * inv) * np.exp(-0.5 * inv * (rho_out[:, None] - src[None, :]) ** 2) \
        * i0e(rho_out[:, None] * src[None, :] * inv)
    weights /= weights.sum(axis=1, keepdims=True)
    return src, weights


@functools.lru_cache(maxsize=1)
def profile_tables() -> dict[str, np.ndarray]:
    """Degraded component profiles on (class, s, rho) grids; the taper to EXTENT_RADII applied.

    ``bowl`` (1 + len(COMPLEX_TABLE_KM), N_S, N_RHO): class 0 simple, then the complex classes;
    ``rim`` and ``peak`` (N_S, N_RHO); ``rho`` (N_RHO,); ``s`` (N_S,).

    Returns
    -------
    tables : dict of str to numpy.ndarray
        ``bowl``, ``rim``, ``peak`` (unit-amplitude profiles), ``rho`` (normalised radii) and ``s``.
    """
    rho = np.arange(0.0, EXTENT_RADII + 0.5 * RHO_STEP, RHO_STEP)
    taper_x = np.clip((rho - TAPER_FROM_RADII) / (EXTENT_RADII - TAPER_FROM_RADII), 0.0, 1.0)
    taper = 1.0 - taper_x * taper_x * (3.0 - 2.0 * taper_x)
    s_all = s_values()
    classes = [None, *COMPLEX_TABLE_KM]
    bowl = np.zeros((len(classes), N_S, rho.size))
    rim = np.zeros((N_S, rho.size))
    peak = np.zeros((N_S, rho.size))
    for k, s in enumerate(s_all):
        src, weights = _rice_weights(rho, s)
        fresh = np.stack([_fresh_bowl(src, d_km) for d_km in classes] + [_fresh_rim(src), _fresh_peak(src)], axis=1)
        smooth = (weights @ fresh) * taper[:, None]
        bowl[:, k] = smooth[:, :len(classes)].T
        rim[k] = smooth[:, -2]
        peak[k] = smooth[:, -1]
    return {"bowl": bowl, "rim": rim, "peak": peak, "rho": rho, "s": s_all}


@functools.lru_cache(maxsize=1)
def crest_radius_table() -> np.ndarray:
    """Where each degraded profile is highest (its rim crest), in fresh-rim radii, by (class, s).

    Diffusion lowers a crater's rim and moves its crest outwards: from 1.01 fresh radii (s = S_MIN)
    to ~1.6 (s = S_MAX). The crest is the highest point of ``d bowl + h rim`` with the fresh depth d
    and rim height h of Pike (1977) (a 1 km crater for the simple class, the table's diameter for
    each complex class); the central peak and the floor fill lie well inside it and are left out.

    Returns
    -------
    crest : numpy.ndarray of shape (1 + len(COMPLEX_TABLE_KM), N_S)
        Rim-crest radius over the fresh rim radius, >= 1.
    """
    from catalogue_tools.dem import crater_depth_m, crater_rim_height_m  # cycle: dem imports this module

    tables = profile_tables()
    rho = tables["rho"]
    diameters_m = 1000.0 * np.asarray([1.0, *COMPLEX_TABLE_KM])
    depth, rim = crater_depth_m(diameters_m), crater_rim_height_m(diameters_m)
    relief = depth[:, None, None] * tables["bowl"] + rim[:, None, None] * tables["rim"][None]
    outside = rho >= 1.0 - 1e-9  # the fresh crest is at 1; degradation only moves it out
    return rho[outside][np.argmax(relief[:, :, outside], axis=2)]


def crest_factor(morph: np.ndarray, s_idx: np.ndarray) -> np.ndarray:
    """Rim-crest radius over fresh-rim radius of craters of bowl class ``morph`` and diffusion index ``s_idx``.

    Parameters
    ----------
    morph, s_idx : numpy.ndarray of shape (N,), int
        Bowl class (:func:`morph_class`) and diffusion-length index (:func:`s_index`).

    Returns
    -------
    factor : numpy.ndarray of shape (N,)
        :func:`crest_radius_table` at each crater, >= 1.
    """
    return crest_radius_table()[np.asarray(morph, dtype=np.int64), np.asarray(s_idx, dtype=np.int64)]


def morph_class(diameter_km: np.ndarray) -> np.ndarray:
    """Bowl table class of each crater: 0 (simple) below the transition, else the nearest complex table.

    Parameters
    ----------
    diameter_km : numpy.ndarray of shape (N,)
        Rim diameters, km.

    Returns
    -------
    morph : numpy.ndarray of shape (N,), int64
        Class index into ``profile_tables()["bowl"]``.
    """
    d = np.asarray(diameter_km, dtype=float)
    table_km = np.asarray(COMPLEX_TABLE_KM)
    nearest = 1 + np.argmin(np.abs(np.log(d[:, None] / table_km[None, :])), axis=1) if d.size else np.zeros(0, int)
    return np.where(d > TRANSITION_START_KM + 0.5, nearest, 0).astype(np.int64)


def s_index(degradation: np.ndarray) -> np.ndarray:
    """Nearest table index of each crater's diffusion length (u = 0: S_MIN, u = 1: S_MAX).

    Parameters
    ----------
    degradation : numpy.ndarray
        State of decay u in [0, 1] (clipped).

    Returns
    -------
    s_idx : numpy.ndarray of int64
        Index into :func:`s_values`, shape of ``degradation``.
    """
    u = np.clip(np.asarray(degradation, dtype=float), 0.0, 1.0)
    return np.rint(u * (N_S - 1)).astype(np.int64)


def fill_fraction(degradation: np.ndarray) -> np.ndarray:
    """Floor infill as a fraction of the remaining depth: ``FILL_MAX u^2``.

    Parameters
    ----------
    degradation : numpy.ndarray
        State of decay u in [0, 1] (clipped).

    Returns
    -------
    fraction : numpy.ndarray
        Infill fraction in [0, :data:`FILL_MAX`], shape of ``degradation``.
    """
    return FILL_MAX * np.clip(np.asarray(degradation, dtype=float), 0.0, 1.0) ** 2


def halo_amplitude(degradation: np.ndarray) -> np.ndarray:
    """Albedo-halo amplitude: ``HALO_ALBEDO`` for a fresh crater, falling linearly to 0 at u = ``FRESH_U``.

    Parameters
    ----------
    degradation : numpy.ndarray
        State of decay u in [0, 1].

    Returns
    -------
    amplitude : numpy.ndarray
        Albedo change at the rim, shape of ``degradation``.
    """
    u = np.asarray(degradation, dtype=float)
    return HALO_ALBEDO * np.clip(1.0 - u / FRESH_U, 0.0, 1.0)


def degradation_from_uniform(uniform: np.ndarray) -> np.ndarray:
    """State of decay from a uniform variate: u = sqrt(U) (module docstring).

    Parameters
    ----------
    uniform : numpy.ndarray
        Uniform variates U in [0, 1] (clipped).

    Returns
    -------
    degradation : numpy.ndarray
        State of decay u in [0, 1], shape of ``uniform``.
    """
    return np.sqrt(np.clip(np.asarray(uniform, dtype=float), 0.0, 1.0))


def profile_m(rho: np.ndarray, depth_m: np.ndarray, rim_height_m: np.ndarray, peak_m: np.ndarray,
              morph: np.ndarray, s_idx: np.ndarray, fill_m: np.ndarray) -> np.ndarray:
    """Relief (m) at normalised radius ``rho`` of craters with the given parameters (all broadcast, 1-D).

    Parameters
    ----------
    rho : numpy.ndarray of shape (N,)
        Normalised elliptical radius (1 on the rim).
    depth_m, rim_height_m, peak_m : numpy.ndarray of shape (N,)
        Fresh depth, rim height and central-peak height, m.
    morph, s_idx : numpy.ndarray of shape (N,), int
        Bowl class (:func:`morph_class`) and diffusion-length index (:func:`s_index`).
    fill_m : numpy.ndarray of shape (N,)
        Floor fill level, m relative to the surroundings (-inf: none; :func:`fill_level_m`).

    Returns
    -------
    relief : numpy.ndarray of shape (N,)
        Height relative to the surroundings, m (0 beyond the tables' extent).
    """
    tables = profile_tables()
    n_rho = tables["rho"].size
    x = np.asarray(rho, dtype=float) / RHO_STEP
    inside = x < n_rho - 1
    i0 = np.minimum(x, n_rho - 2).astype(np.int64)
    w = np.clip(x - i0, 0.0, 1.0)
    row = s_idx * n_rho + i0
    rim_flat, peak_flat = tables["rim"].ravel(), tables["peak"].ravel()
    bowl_flat = tables["bowl"].ravel()
    brow = (morph * N_S) * n_rho + row
    bowl = bowl_flat[brow] * (1.0 - w) + bowl_flat[brow + 1] * w
    rimv = rim_flat[row] * (1.0 - w) + rim_flat[row + 1] * w
    h = depth_m * bowl + rim_height_m * rimv
    has_peak = peak_m > 0
    if np.any(has_peak):
        h = h + np.where(has_peak, peak_m * (peak_flat[row] * (1.0 - w) + peak_flat[row + 1] * w), 0.0)
    h = np.where(rho < 1.0, np.maximum(h, fill_m), h)
    return np.where(inside, h, 0.0)


def fill_level_m(depth_m: np.ndarray, rim_height_m: np.ndarray, morph: np.ndarray, s_idx: np.ndarray,
                 degradation: np.ndarray) -> np.ndarray:
    """Height of each crater's floor fill, m relative to the surroundings (-inf where none).

    Parameters
    ----------
    depth_m, rim_height_m : numpy.ndarray of shape (N,)
        Fresh depth and rim height, m.
    morph, s_idx : numpy.ndarray of shape (N,), int
        Bowl class and diffusion-length index.
    degradation : numpy.ndarray of shape (N,)
        State of decay u in [0, 1].

    Returns
    -------
    fill_m : numpy.ndarray of shape (N,)
        Fill level, m.
    """
    tables = profile_tables()
    n_rho = tables["rho"].size
    i_rim = int(round(1.0 / RHO_STEP))
    centre = depth_m * tables["bowl"][morph, s_idx, 0] + rim_height_m * tables["rim"][s_idx, 0]
    crest = depth_m * tables["bowl"][morph, s_idx, i_rim] + rim_height_m * tables["rim"][s_idx, i_rim]
    phi = fill_fraction(degradation)
    del n_rho
    return np.where(phi > 0, centre + phi * (crest - centre), -np.inf)


def rim_crest_m(depth_m: np.ndarray, rim_height_m: np.ndarray, peak_m: np.ndarray, morph: np.ndarray,
                s_idx: np.ndarray, fill_m: np.ndarray, rho: np.ndarray | None = None) -> np.ndarray:
    """Relief of each crater on its own rim (rho = 1, or ``rho`` fresh radii: a crest-rim crater's
    :attr:`CraterShapes.crest_rho`), m.

    Parameters
    ----------
    depth_m, rim_height_m, peak_m : numpy.ndarray of shape (N,)
        Fresh depth, rim height and central-peak height, m.
    morph, s_idx : numpy.ndarray of shape (N,), int
        Bowl class and diffusion-length index.
    fill_m : numpy.ndarray of shape (N,)
        Floor fill level, m (-inf: none).
    rho : numpy.ndarray of shape (N,) or None
        Where the rim is, in fresh-rim radii (None: 1).

    Returns
    -------
    crest_m : numpy.ndarray of shape (N,)
        Rim-crest height relative to the surroundings, m.
    """
    at = np.ones(np.shape(depth_m)) if rho is None else np.broadcast_to(np.asarray(rho, dtype=float), np.shape(depth_m))
    return profile_m(at, depth_m, rim_height_m, peak_m, morph, s_idx, fill_m)


def depth_to_diameter(diameter_m: np.ndarray, degradation: np.ndarray) -> np.ndarray:
    """Rim-crest-to-lowest-floor depth / diameter of craters after degradation (for docs and tests).

    Parameters
    ----------
    diameter_m : numpy.ndarray of shape (N,)
        Rim diameters, m.
    degradation : numpy.ndarray of shape (N,) or float
        State of decay u in [0, 1] (broadcast).

    Returns
    -------
    ratio : numpy.ndarray of shape (N,)
        Depth over diameter.
    """
    from catalogue_tools.dem import crater_depth_m, crater_rim_height_m  # cycle: dem imports this module

    D = np.asarray(diameter_m, dtype=float).reshape(-1)
    u = np.broadcast_to(np.asarray(degradation, dtype=float), D.shape)
    d0, hr = crater_depth_m(D), crater_rim_height_m(D)
    morph, si = morph_class(D / 1000.0), s_index(u)
    peak = peak_fraction(D / 1000.0) * d0
    fill = fill_level_m(d0, hr, morph, si, u)
    rho = np.linspace(0.0, 1.3, 261)
    out = np.zeros(D.size)
    for k in range(D.size):
        n = rho.size
        prof = profile_m(rho, np.full(n, d0[k]), np.full(n, hr[k]), np.zeros(n), np.full(n, morph[k]),
                         np.full(n, si[k]), np.full(n, fill[k]))
        out[k] = (prof.max() - prof[rho < 1.0].min()) / D[k]
    del peak
    return out


@dataclasses.dataclass(frozen=True)
class CraterShapes:
    """Per-crater shape parameters, and the relief they give at paired points.

    ``morph`` None: the legacy fresh bowl-and-rim (:func:`catalogue_tools.dem.crater_profile_m`).
    """

    up: np.ndarray
    east: np.ndarray
    north: np.ndarray
    cos_theta: np.ndarray
    sin_theta: np.ndarray
    inv_a: np.ndarray
    inv_b: np.ndarray
    depth_m: np.ndarray
    rim_height_m: np.ndarray
    peak_m: np.ndarray | None = None
    morph: np.ndarray | None = None
    s_idx: np.ndarray | None = None
    fill_m: np.ndarray | None = None
    halo: np.ndarray | None = None
    #: (n, 3) rows giving the normalised major / minor tangent-plane coordinates (moon only):
    #: u = R (p . u_row) / (p . up), v likewise (the legacy arithmetic folded into one dot product).
    u_row: np.ndarray | None = None
    v_row: np.ndarray | None = None
    #: (n,) rim-crest radius in fresh radii of crest-rim craters (``build(crest_rims=True)``); None: 1.
    crest_rho: np.ndarray | None = None
    extent_radii: float = 2.0

    def __len__(self) -> int:
        return int(self.up.shape[0])

    @classmethod
    def build(cls, lat_deg, lon_deg, a_m, b_m, theta_rad, depth_m=None, rim_height_m=None,
              degradation=None, up=None, crest_rims: bool = False) -> "CraterShapes":
        """Shapes of craters at (lat, lon) with rim semi-axes a >= b (m) and angle theta (from East towards North).

        ``degradation`` (N,) in [0, 1] selects the moon morphology; None the legacy one.

        ``crest_rims`` (moon morphology only): a and b are the rim crest a degraded crater shows today,
        as a catalogue measures it, not its fresh rim. Diffusion moves the crest outwards by
        :func:`crest_factor` (up to ~1.6), so each crater is drawn as the fresh crater of semi-axes
        a / c and b / c (depth and rim height of Pike 1977 at diameter (a + b) / c unless given) whose
        degraded crest lies on (a, b). False: a and b are the fresh rim (the crest lies outside it).

        Parameters
        ----------
        lat_deg, lon_deg : numpy.ndarray of shape (N,)
            Centres, degrees (unused when ``up`` is given).
        a_m, b_m : numpy.ndarray of shape (N,)
            Rim semi-axes, m.
        theta_rad : numpy.ndarray of shape (N,)
            Orientation of the semi-major axis from local East towards North, rad.
        depth_m, rim_height_m : numpy.ndarray of shape (N,) or None
            Fresh depth and rim height, m (None: :func:`catalogue_tools.dem.crater_depth_m` and
            :func:`catalogue_tools.dem.crater_rim_height_m` of D = a + b).
        degradation : numpy.ndarray of shape (N,) or None
            State of decay (see above).
        up : numpy.ndarray of shape (N, 3) or None
            Unit centre vectors, ``MOON_FIXED`` (None: from ``lat_deg``, ``lon_deg``).
        crest_rims : bool
            See above.

        Returns
        -------
        shapes : CraterShapes
            The shapes.
        """
        from catalogue_tools.dem import RELIEF_EXTENT_RADII, crater_depth_m, crater_rim_height_m  # cycle: dem

        a = np.asarray(a_m, dtype=float).reshape(-1)
        b = np.asarray(b_m, dtype=float).reshape(-1)
        theta = np.asarray(theta_rad, dtype=float).reshape(-1)
        d_km = (a + b) / 1000.0  # the class and the peak follow the diameter the crater shows
        crest_rho = None
        if degradation is not None and crest_rims:
            crest_rho = crest_factor(morph_class(d_km), s_index(np.asarray(degradation, dtype=float).reshape(-1)))
            a, b = a / crest_rho, b / crest_rho
        diameter = a + b
        depth = crater_depth_m(diameter) if depth_m is None else np.asarray(depth_m, dtype=float).reshape(-1)
        rim = crater_rim_height_m(diameter) if rim_height_m is None else np.asarray(rim_height_m, dtype=float).reshape(-1)
        if up is None:
            up = latlon_to_unit(lat_deg, lon_deg).reshape(-1, 3)
        frames = local_enu_frame(up) if up.shape[0] else np.zeros((0, 3, 3))
        common = dict(up=up, east=np.ascontiguousarray(frames[:, :, 0]), north=np.ascontiguousarray(frames[:, :, 1]),
                      cos_theta=np.cos(theta), sin_theta=np.sin(theta), inv_a=1.0 / np.maximum(a, 1e-9),
                      inv_b=1.0 / np.maximum(b, 1e-9), depth_m=depth, rim_height_m=rim)
        if degradation is None:
            return cls(**common, extent_radii=RELIEF_EXTENT_RADII)
        u = np.asarray(degradation, dtype=float).reshape(-1)
        morph = morph_class(d_km)
        si = s_index(u)
        c, s = common["cos_theta"][:, None], common["sin_theta"][:, None]
        east, north = common["east"], common["north"]
        u_row = (east * c + north * s) * (MOON_RADIUS_M / np.maximum(a, 1e-9))[:, None]
        v_row = (north * c - east * s) * (MOON_RADIUS_M / np.maximum(b, 1e-9))[:, None]
        return cls(**common, peak_m=peak_fraction(d_km) * depth, morph=morph, s_idx=si,
                   fill_m=fill_level_m(depth, rim, morph, si, u), halo=halo_amplitude(u), u_row=u_row, v_row=v_row,
                   crest_rho=crest_rho, extent_radii=EXTENT_RADII)

    def subset(self, index: np.ndarray) -> "CraterShapes":
        """The shapes of the craters selected by ``index``.

        Parameters
        ----------
        index : numpy.ndarray
            Integer indices or a (N,) bool mask.

        Returns
        -------
        shapes : CraterShapes
            The selected craters' shapes.
        """
        return dataclasses.replace(self, **{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(self)
                                            if f.name != "extent_radii" and getattr(self, f.name) is not None})

    @property
    def moon(self) -> bool:
        return self.morph is not None

    def rho_at(self, points_unit: np.ndarray, crater: np.ndarray) -> np.ndarray:
        """Normalised elliptical radius of ``points_unit`` (P, ..., 3) from craters ``crater`` (P,), in each
        crater's gnomonic East-North plane (catalogue_tools.rim draws rims in the same plane).

        Parameters
        ----------
        points_unit : numpy.ndarray of shape (P, ..., 3)
            Unit vectors, ``MOON_FIXED``.
        crater : numpy.ndarray of shape (P,), int
            Crater index paired with each row of points.

        Returns
        -------
        rho : numpy.ndarray of shape (P, ...)
            Normalised radius (1 on the rim; inf on the far hemisphere).
        """
        if self.u_row is not None and points_unit.ndim == 2:
            along_up = np.einsum("pk,pk->p", points_unit, self.up[crater])
            u = np.einsum("pk,pk->p", points_unit, self.u_row[crater])
            v = np.einsum("pk,pk->p", points_unit, self.v_row[crater])
            with np.errstate(divide="ignore", invalid="ignore"):
                rho = np.sqrt(u * u + v * v) / along_up
            return np.where(along_up > 0, rho, np.inf)
        up = self.up[crater]
        extra = (None,) * (points_unit.ndim - 2)
        sl = (slice(None),) + extra
        along_up = np.einsum("p...k,pk->p...", points_unit, up)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_up = MOON_RADIUS_M / along_up
        e = np.einsum("p...k,pk->p...", points_unit, self.east[crater]) * inv_up
        n = np.einsum("p...k,pk->p...", points_unit, self.north[crater]) * inv_up
        c, s = self.cos_theta[crater][sl], self.sin_theta[crater][sl]
        u = (e * c + n * s) * self.inv_a[crater][sl]
        v = (n * c - e * s) * self.inv_b[crater][sl]
        rho = np.sqrt(u * u + v * v)
        return np.where(along_up > 0, rho, np.inf)

    def pair_values(self, points_unit: np.ndarray, crater: np.ndarray,
                    want_albedo: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """Relief (m) and albedo change of craters ``crater`` at ``points_unit``, paired along axis 0.

        Parameters
        ----------
        points_unit : numpy.ndarray of shape (P, ..., 3)
            Unit vectors, ``MOON_FIXED``.
        crater : numpy.ndarray of shape (P,), int
            Crater index paired with each row of points.
        want_albedo : bool
            Also compute the albedo change (moon morphology only).

        Returns
        -------
        relief : numpy.ndarray of shape (P, ...)
            Height relative to the surroundings, m.
        albedo : numpy.ndarray of shape (P, ...) or None
            Albedo change (None unless ``want_albedo`` and moon).
        """
        return self.values_at_rho(self.rho_at(points_unit, crater), crater, want_albedo)

    def values_at_rho(self, rho: np.ndarray, crater: np.ndarray,
                      want_albedo: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """Relief (m) and albedo change (None unless ``want_albedo`` and moon) at normalised radii ``rho``
        (P, ...) of craters ``crater`` (P,).

        Parameters
        ----------
        rho : numpy.ndarray of shape (P, ...)
            Normalised elliptical radii.
        crater : numpy.ndarray of shape (P,), int
            Crater index paired with each row of ``rho``.
        want_albedo : bool
            Also compute the albedo change.

        Returns
        -------
        relief : numpy.ndarray of shape (P, ...)
            Height relative to the surroundings, m.
        albedo : numpy.ndarray of shape (P, ...) or None
            Albedo change, or None.
        """
        from catalogue_tools.dem import crater_profile_m  # cycle: catalogue_tools.dem imports this module

        extra = (None,) * (rho.ndim - 1)
        sl = (slice(None),) + extra
        if self.morph is None:
            return crater_profile_m(rho, self.depth_m[crater][sl], self.rim_height_m[crater][sl]), None
        shape = rho.shape
        flat = rho.reshape(-1)

        def per_point(values: np.ndarray) -> np.ndarray:
            return np.broadcast_to(values[crater][sl], shape).reshape(-1)

        rho_c = np.where(np.isfinite(flat), flat, EXTENT_RADII + 1.0)
        h = profile_m(rho_c, per_point(self.depth_m), per_point(self.rim_height_m), per_point(self.peak_m),
                      per_point(self.morph), per_point(self.s_idx), per_point(self.fill_m)).reshape(shape)
        albedo = None
        if want_albedo:
            halo = per_point(self.halo)
            decay = np.where(rho_c <= 1.0, 1.0, np.exp(-(rho_c - 1.0) / HALO_DECAY_RADII))
            albedo = np.where(rho_c < EXTENT_RADII, halo * decay, 0.0).reshape(shape)
        return h, albedo
