"""Pure, jit-able geometry: cameras, poses, flow from depth, triangulation, frame selection."""

from jaxmvd.geometry.camera import (
    backproject,
    flow_from_depth,
    pixel_grid,
    pixel_to_ray,
    project,
    relative_pose,
    rigid_inverse,
    rotation_angle,
    scale_intrinsics,
    transform_points,
)
from jaxmvd.geometry.frames import pose_distance, select_frames
from jaxmvd.geometry.normals import normals_from_depth
from jaxmvd.geometry.triangulation import (
    Triangulation,
    collinearity_terms,
    keyframe_scale,
    residual_at_depth,
    triangulate,
    triangulate_relative,
)

__all__ = [
    "Triangulation",
    "backproject",
    "collinearity_terms",
    "flow_from_depth",
    "keyframe_scale",
    "normals_from_depth",
    "pixel_grid",
    "pixel_to_ray",
    "pose_distance",
    "project",
    "relative_pose",
    "residual_at_depth",
    "rigid_inverse",
    "rotation_angle",
    "scale_intrinsics",
    "select_frames",
    "transform_points",
    "triangulate",
    "triangulate_relative",
]
