"""Typed objects passed between the pipeline stages (frozen dataclasses of numpy arrays)."""

from __future__ import annotations

import dataclasses

import numpy as np

from stella.geometry.craters import CraterSet  # the one crater-array type, here beside the other stage types

__all__ = ["CraterSet", "PosePrior", "PoseEstimate", "failed_estimate", "PRIOR_SIGMA_POS_M", "PRIOR_SIGMA_ATT_DEG"]

#: The paper's prior (section 5.1): the position known to within 11 km per axis (radio ranging), the
#: attitude to within 0.02 deg (star tracker). The one source of these defaults for every stage.
PRIOR_SIGMA_POS_M = 11_000.0
PRIOR_SIGMA_ATT_DEG = 0.02


@dataclasses.dataclass(frozen=True)
class PosePrior:
    """A coarse pose and its uncertainty (paper section 4.1.2: radio ranging and star tracker).

    ``sigma_pos_m`` is the half-width of a per-axis box around ``position_moon``;
    ``sigma_att_deg`` bounds each component of the attitude perturbation (rotation vector).
    """

    position_moon: np.ndarray
    R_moon_from_cam: np.ndarray
    sigma_pos_m: float = PRIOR_SIGMA_POS_M
    sigma_att_deg: float = PRIOR_SIGMA_ATT_DEG


@dataclasses.dataclass(frozen=True)
class PoseEstimate:
    """Result of one image: a pose, or a status saying why there is none.

    ``status`` is ``ok`` or one of ``no-detections``, ``no-candidates``, ``cid-failed``,
    ``pnc-failed``, ``noisy-fit`` (posed, but dropped by the run-level noise safeguard).
    ``matches`` holds (detection index, crater index into the sub-catalogue) pairs used by the
    pose; ``residuals`` the final ellipse distance of each match.
    ``covariance`` (6, 6): of the attitude error (rotation vector in the camera frame, rad, first
    three) and the camera centre (m, MOON_FIXED, last three); NaN without a pose.
    ``sigma_px``: the detection noise per ellipse parameter that the fit estimated (or was given).
    """

    status: str
    position_moon: np.ndarray
    R_moon_from_cam: np.ndarray
    n_matches: int = 0
    n_inliers: int = 0
    matches: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    residuals: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    matched_crater_id: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    runtime_s: float = 0.0
    covariance: np.ndarray = dataclasses.field(default_factory=lambda: np.full((6, 6), np.nan))
    sigma_px: float = float("nan")
    #: Of ``runtime_s``: the visibility query and crater identification (CID, or matching at a tight
    #: prior), s; NaN when unknown.
    cid_runtime_s: float = float("nan")

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def sigma_pos_m(self) -> float:
        """1-sigma 3-D position uncertainty, sqrt(trace) of the position covariance, m (the expected RMS error)."""
        return float(np.sqrt(np.trace(self.covariance[3:, 3:])))

    @property
    def sigma_att_deg(self) -> float:
        """1-sigma attitude uncertainty, sqrt(trace) of the rotation-vector covariance, deg (the RMS angle)."""
        return float(np.degrees(np.sqrt(np.trace(self.covariance[:3, :3]))))


def failed_estimate(status: str, runtime_s: float = 0.0, n_matches: int = 0) -> PoseEstimate:
    """A :class:`PoseEstimate` without a pose (NaN position and attitude).

    Parameters
    ----------
    status : str
        Why there is no pose (a status other than ``ok``).
    runtime_s : float
        Time spent on the image, s.
    n_matches : int
        Matches found before the failure.

    Returns
    -------
    estimate : PoseEstimate
        NaN position (``MOON_FIXED``) and NaN ``R_moon_from_cam``.
    """
    return PoseEstimate(status=status, position_moon=np.full(3, np.nan), R_moon_from_cam=np.full((3, 3), np.nan),
                        n_matches=n_matches, runtime_s=runtime_s)
