"""L0 geometry: cameras and poses, rays, alignment."""

from codesign.geometry.align import align_cameras, apply_similarity, pose_errors, rotation_error_deg, umeyama
from codesign.geometry.camera import (
    OPENGL_TO_OPENCV,
    Intrinsics,
    invert_pose,
    opencv_to_opengl,
    opengl_to_opencv,
    pixel_grid,
    pixel_rays,
    project_points,
)
from codesign.geometry.rays import ndc_rays, ray_aabb

__all__ = [
    "Intrinsics",
    "OPENGL_TO_OPENCV",
    "opengl_to_opencv",
    "opencv_to_opengl",
    "pixel_rays",
    "pixel_grid",
    "project_points",
    "invert_pose",
    "ray_aabb",
    "ndc_rays",
    "umeyama",
    "apply_similarity",
    "rotation_error_deg",
    "pose_errors",
    "align_cameras",
]
