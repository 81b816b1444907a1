"""Registration: aligning the scans of an object (coarse and fine, pairwise and multi-view).

Lengths are in the scans' own unit; every default size is a multiple of the measured point
spacing.
"""

from .coarse import CoarseResult, coarse_features, four_pcs, pca_align, ransac
from .icp import ICPOptions, evaluate, icp, prepare_target
from .multiview import MultiviewOptions, MultiviewResult, register_all
from .pairwise import register_pair
from .pointcloud import PointCloud, RegistrationError, voxel_downsample
from .poses import load_poses, read_stanford_conf, save_meshlab_project, save_poses
from .result import RegistrationResult

__all__ = [
    "CoarseResult",
    "ICPOptions",
    "MultiviewOptions",
    "MultiviewResult",
    "PointCloud",
    "RegistrationError",
    "RegistrationResult",
    "coarse_features",
    "evaluate",
    "four_pcs",
    "icp",
    "load_poses",
    "pca_align",
    "prepare_target",
    "ransac",
    "read_stanford_conf",
    "register_all",
    "register_pair",
    "save_meshlab_project",
    "save_poses",
    "voxel_downsample",
]
