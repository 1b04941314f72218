"""VGGT (official VGGT-1B architecture and small configs), its weight loading, pose encoding and camera utilities."""
from .cameras import (camera_path, decode_pose, depth_to_world_points, encode_pose, interpolate_cameras,
                      offset_cameras, orbit_cameras, pixel_grid, plucker_rays, world_from_cam)
from .config import CONFIGS, VGGTConfig, get_config
from .nvs import VGGTNVS, target_rays
from .images import preprocess_image, preprocess_images, preprocess_intrinsics, resize_bicubic_uint8, to_rgb_uint8
from .vggt import VGGT
from .weights import WeightsError

configs = CONFIGS

__all__ = [
    "VGGT", "VGGTNVS", "interpolate_cameras", "orbit_cameras", "offset_cameras", "camera_path", "target_rays",
    "VGGTConfig", "CONFIGS", "configs", "get_config", "WeightsError",
    "encode_pose", "decode_pose", "world_from_cam", "depth_to_world_points", "plucker_rays", "pixel_grid",
    "preprocess_images", "preprocess_image", "preprocess_intrinsics", "to_rgb_uint8", "resize_bicubic_uint8",
]
