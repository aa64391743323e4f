"""Highland relief of the moon world: the km-scale massifs and rough ground between the craters.

The embedded LOLA grid (10.7 km) and the crater population leave the ground between craters
smooth, where the real highlands are rugged at every scale down to a few km. This field fills that
gap: ridged, smoothly interpolated value noise at a few fixed ground wavelengths, strong in the
highlands and weak in the maria (docs/world.md, "Highland relief").

It is a pure function of the world seed and the place on the Moon (world-fixed), and it is part of
the terrain's heights (:class:`catalogue_tools.dem.Terrain`), so the synthetic catalogue's rim
heights (``catalogue_tools.build.synthetic_catalogue_path`` with ``world="moon"``), the renderer
and the labels all see the same surface.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache
from typing import Any, Mapping

import numpy as np
from scipy.ndimage import map_coordinates

from stella.geometry import MOON_RADIUS_M

#: Lattice nodes along each axis of the periodic noise volume (each octave repeats every
#: ``LATTICE_NODES`` wavelengths along each Moon-fixed axis, and its lattice is rotated).
LATTICE_NODES = 96
#: Relative albedo of the maria (``catalogue_tools.dem.MARE_ALBEDO_RATIO``): the highland weight is
#: 0 there and 1 at albedo 1.
_MARE_ALBEDO = 0.6


@dataclasses.dataclass(frozen=True)
class HighlandRelief:
    """Ridged value-noise relief (module docstring).

    Octave k has wavelength ``wavelength_m * 2**k`` and the amplitude ``0.5 * slope * wavelength``
    (an rms slope of about ``slope`` each), shaped ``1 - 2 |n|`` of a smooth value noise ``n`` in
    [-1, 1]: sharp crests, broad valleys. The sum is weighted by the highland fraction of the
    albedo map (``mare`` of it in the maria).
    """

    seed: int = 0
    slope: float = 0.06
    wavelength_m: float = 2000.0
    octaves: int = 6
    mare: float = 0.2

    def __post_init__(self) -> None:
        for name, ok in (("slope", 0 <= self.slope <= 1), ("wavelength_m", self.wavelength_m > 0),
                         ("octaves", 0 <= self.octaves <= 8), ("mare", 0 <= self.mare <= 1)):
            if not ok:
                raise ValueError(f"highland relief: field '{name}', value {getattr(self, name)!r} is out of range")

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON values (what ``catalogue.meta.json`` records as ``highland_relief``).

        Returns
        -------
        fields : dict of str to Any
            ``seed``, ``slope``, ``wavelength_m``, ``octaves``, ``mare``.
        """
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "HighlandRelief":
        """The relief a :meth:`to_dict` mapping describes.

        Parameters
        ----------
        data : collections.abc.Mapping of str to Any
            Fields of :class:`HighlandRelief` (missing ones: the defaults).

        Returns
        -------
        relief : HighlandRelief
            The relief; ``ValueError`` naming the field for an unknown or out-of-range one.
        """
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise ValueError(f"highland relief: unknown field '{unknown[0]}'")
        return cls(**{k: (int(v) if k in ("seed", "octaves") else float(v)) for k, v in data.items()})

    @property
    def max_height_m(self) -> float:
        """Largest height the field reaches (m): the sum of the octave amplitudes."""
        return sum(0.5 * self.slope * self.wavelength_m * 2.0 ** k for k in range(self.octaves))

    def raw_at_unit(self, points_unit: np.ndarray) -> np.ndarray:
        """The unweighted relief (m) at unit vectors (..., 3): what the highlands get.

        Parameters
        ----------
        points_unit : numpy.ndarray of shape (..., 3)
            Unit vectors, ``MOON_FIXED``.

        Returns
        -------
        height_m : numpy.ndarray of shape (...)
            Relief, m, at most :attr:`max_height_m` in magnitude.
        """
        pts = np.asarray(points_unit, dtype=float)
        shape = pts.shape[:-1]
        flat = pts.reshape(-1, 3) * MOON_RADIUS_M
        total = np.zeros(flat.shape[0])
        for k in range(self.octaves):
            wavelength = self.wavelength_m * 2.0 ** k
            n = smooth_value_noise(flat @ _rotation(self.seed, k).T, wavelength, self.seed, k)
            total += 0.5 * self.slope * wavelength * (1.0 - 2.0 * np.abs(n))
        return total.reshape(shape)

    def height_at_unit(self, points_unit: np.ndarray, albedo: np.ndarray | float = 1.0) -> np.ndarray:
        """Relief (m) at unit vectors (..., 3), given the relative albedo there (1 = highlands).

        Parameters
        ----------
        points_unit : numpy.ndarray of shape (..., 3)
            Unit vectors, ``MOON_FIXED``.
        albedo : numpy.ndarray of shape (...) or float
            Relative albedo of the base map at the points (:meth:`Terrain.albedo_at_unit`).

        Returns
        -------
        height_m : numpy.ndarray of shape (...)
            Heights to add to the terrain, m.
        """
        return self.raw_at_unit(points_unit) * self.weight(albedo)

    def weight(self, albedo: np.ndarray | float) -> np.ndarray:
        """Weight of the relief at a relative albedo: 1 in the highlands, ``mare`` in the maria.

        Parameters
        ----------
        albedo : numpy.ndarray or float
            Relative albedo of the base map (1 = highlands, 0.6 = maria).

        Returns
        -------
        weight : numpy.ndarray
            ``mare + (1 - mare) h``, h the highland fraction (albedo - 0.6) / 0.4 clipped to [0, 1].
        """
        highland = np.clip((np.asarray(albedo, dtype=float) - _MARE_ALBEDO) / (1.0 - _MARE_ALBEDO), 0.0, 1.0)
        return self.mare + (1.0 - self.mare) * highland


@lru_cache(maxsize=32)
def _lattice(seed: int, octave: int) -> np.ndarray:
    """The periodic lattice of values in [-1, 1] of one octave (float64, ``LATTICE_NODES``^3)."""
    rng = np.random.Generator(np.random.PCG64([int(seed), 0x4E11EF, int(octave)]))
    return rng.uniform(-1.0, 1.0, size=(LATTICE_NODES,) * 3)


@lru_cache(maxsize=32)
def _rotation(seed: int, octave: int) -> np.ndarray:
    """A fixed pseudo-random rotation per octave, so that the lattices of the octaves are not aligned."""
    q = np.random.Generator(np.random.PCG64([int(seed), 0x20747, int(octave)])).normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def smooth_value_noise(points_m: np.ndarray, wavelength_m: float, seed: int, octave: int = 0) -> np.ndarray:
    """Value noise in [-1, 1] at points (N, 3), m: lattice values interpolated with quintic fades.

    Trilinear interpolation at coordinates warped by ``6t^5 - 15t^4 + 10t^3`` inside each lattice
    cell interpolates the same lattice values with continuous slopes (Perlin 2002), so a low Sun
    shows no creases along the lattice.

    Parameters
    ----------
    points_m : numpy.ndarray of shape (N, 3)
        Points, m.
    wavelength_m : float
        Lattice spacing, m.
    seed, octave : int
        Choose the lattice values.

    Returns
    -------
    noise : numpy.ndarray of shape (N,)
        Values in [-1, 1].
    """
    x = np.ascontiguousarray(np.asarray(points_m, dtype=float).T) / wavelength_m  # (3, N): what map_coordinates reads
    base = np.floor(x)
    t = x - base
    t = t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
    coords = np.mod(base, LATTICE_NODES)
    coords += t
    return map_coordinates(_lattice(seed, octave), coords, order=1, mode="grid-wrap", prefilter=False)
