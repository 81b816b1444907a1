"""Registration: aligning the scans of an object (coarse and fine, pairwise and multi-view)."""

from .icp import ICPOptions, icp, prepare_target
from .pointcloud import PointCloud, RegistrationError, voxel_downsample
from .result import RegistrationResult

__all__ = [
    "ICPOptions",
    "PointCloud",
    "RegistrationError",
    "RegistrationResult",
    "icp",
    "prepare_target",
    "voxel_downsample",
]
