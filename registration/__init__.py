"""Registration: aligning the scans of an object (coarse and fine, pairwise and multi-view).

Lengths are in the scans' own unit; every default size is a multiple of the measured point
spacing.
"""

from .coarse import CoarseResult, coarse_features, four_pcs, pca_align, ransac
from .coarse_frames import ransac_frames, ransac_surfels
from .egi import egi_align
from .global_alignment import COARSE_METHODS, coarse_align
from .icp import ICPOptions, evaluate, icp, prepare_target
from .multiview import MultiviewOptions, MultiviewResult, register_all
from .pairwise import register_pair
from .pointcloud import PointCloud, RegistrationError, voxel_downsample
from .poses import load_poses, read_stanford_conf, save_meshlab_project, save_poses
from .result import RegistrationResult

__all__ = [
    "COARSE_METHODS",
    "CoarseResult",
    "ICPOptions",
    "MultiviewOptions",
    "MultiviewResult",
    "PointCloud",
    "RegistrationError",
    "RegistrationResult",
    "coarse_align",
    "coarse_features",
    "egi_align",
    "evaluate",
    "four_pcs",
    "icp",
    "load_poses",
    "pca_align",
    "prepare_target",
    "ransac",
    "ransac_frames",
    "ransac_surfels",
    "read_stanford_conf",
    "register_all",
    "register_pair",
    "save_meshlab_project",
    "save_poses",
    "voxel_downsample",
]
