"""The pure geometry core of STELLA (numpy/scipy only: no files, torch, OpenCV or SPICE).

Every stage projects craters and measures poses with these functions, so the ground truth
that ``datagen`` writes and the ellipses that identification and pose estimation predict can
never disagree. Conventions: ``docs/conventions.md`` and the README's "Conventions".
"""

from stella.geometry.attitude import nominal_attitude, off_nadir_angle
from stella.geometry.camera import Camera, project_points, world_to_camera
from stella.geometry.conics import (
    BEHIND_CAMERA,
    BEYOND_LIMB,
    FACING_AWAY,
    NOT_AN_ELLIPSE,
    REASON_NAMES,
    VISIBLE,
    ProjectedCraters,
    canonical_ellipses,
    conic_to_ellipse,
    crater_rim_conic,
    disc_to_image_homography,
    dual_conic_to_ellipse,
    ellipse_bbox_px,
    ellipse_to_conic,
    ellipses_in_image,
    fit_conic,
    local_enu_frame,
    project_craters,
    rasterize_ellipse,
    rim_points_moon,
)
from stella.geometry.constants import MOON_RADIUS_M
from stella.geometry.craters import CraterSet
from stella.geometry.distances import ellipse_distance, gaussian_wasserstein_distance, wrap_angle_difference
from stella.geometry.frames import latlon_to_unit, unit_to_latlon, unit_vectors
from stella.geometry.kepler import (
    KeplerElements,
    elements_to_state,
    orbital_period_s,
    propagate_two_body,
    solve_kepler,
    state_to_elements,
)
from stella.geometry.metrics import (
    angular_error_rad,
    boresight_sphere_intersection,
    position_error_m,
    surface_error_m,
)
from stella.geometry.rotations import (
    axis_angle_to_matrix,
    matrix_to_quaternion,
    quaternion_to_matrix,
    rotation_matrix_x,
    rotation_matrix_y,
    rotation_matrix_z,
)
from stella.geometry.scenes import SyntheticScene, make_scene
from stella.geometry.visibility import contrast_test_applies, label_contrast, mask_patch

__all__ = [name for name in dir() if not name.startswith("_")]
