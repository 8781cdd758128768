"""SE(3) helpers, projection and alignment. Poses are 4x4 ``T_world_cam`` (camera-to-world)."""
from profusion_live.geometry.se3 import (
    backproject,
    inv_se3,
    make_se3,
    orthonormalize,
    pose_to_tum,
    quat_to_rot,
    rot_to_quat,
    rotation_angle,
    tum_to_pose,
    umeyama,
)

__all__ = [
    "inv_se3", "make_se3", "orthonormalize", "quat_to_rot", "rot_to_quat", "pose_to_tum", "tum_to_pose",
    "rotation_angle", "umeyama", "backproject",
]
