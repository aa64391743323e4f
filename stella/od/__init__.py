"""STELLA-OD: orbit determination from the per-image position fixes (paper section 4.2).

Entry point: :func:`determine_orbit` (arrays in, :class:`OrbitDetermination` out). The pieces:
``gibbs`` (initial orbit), ``fit`` (robust batch fit with continuation), ``propagators``
(two-body, J2), ``gating`` (OD-gated core), ``frames`` (MOON_FIXED <-> ORBIT_INERTIAL through
``stella.io.spice``), ``tables`` (the files of ``stella od``).
"""

from stella.od.api import ODConfig, OrbitDetermination, determine_orbit
from stella.od.fit import ArcFit, FitSettings
from stella.od.gibbs import gibbs_velocity, herrick_gibbs_velocity, initial_orbit
from stella.od.propagators import J2Propagator, TwoBodyPropagator

__all__ = ["ODConfig", "OrbitDetermination", "determine_orbit", "ArcFit", "FitSettings", "gibbs_velocity",
           "herrick_gibbs_velocity", "initial_orbit", "J2Propagator", "TwoBodyPropagator"]
