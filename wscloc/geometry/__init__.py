"""Pose geometry: rotations, Lie groups SO(3)/SE(3)/Sim(3), alignment and pose errors, cameras,
two-view geometry.

All functions accept numpy arrays or torch tensors, batched over leading dimensions, except the
two-view geometry (`twoview`), which is numpy only.
Poses are camera-to-world 4x4 float64 matrices; Sim(3) elements are [[s R, t], [0, 1]].
"""

from .camera import Intrinsics, look_at, pixel_grid, pixel_to_ray, pixels_to_normalised, project, rotation_looking
from .rotations import (
    axis_angle_to_matrix,
    axis_angle_to_quat_wxyz,
    canonical_quat_wxyz,
    check_rotation,
    hat,
    matrix_to_axis_angle,
    matrix_to_quat_wxyz,
    matrix_to_quat_xyzw,
    orthonormality_error,
    project_to_so3,
    quat_wxyz_to_axis_angle,
    quat_wxyz_to_matrix,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_matrix,
    quat_xyzw_to_wxyz,
    rotation_angle,
    rotation_distance,
    so3_coefficients,
    vee,
)
from .lie import (
    pose_compose,
    pose_from_rt,
    pose_inverse,
    se3_exp,
    se3_hat,
    se3_log,
    se3_v_matrix,
    sim3_exp,
    sim3_from_srt,
    sim3_hat,
    sim3_inverse,
    sim3_log,
    sim3_to_srt,
    sim3_v_coefficients,
    sim3_v_matrix,
    so3_exp,
    so3_log,
    transform_points,
)
from .align import align_poses_sim3, pose_errors, umeyama
from .twoview import (
    closest_point_to_rays,
    closest_point_uncertainty,
    direction_rotation_sensitivity,
    epipolar_distances,
    essential_from_motion,
    fundamental_from_poses,
    homogeneous,
    parallax_deg,
    sampson_distances,
    sampson_terms,
    translation_given_rotation,
)
