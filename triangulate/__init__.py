"""Geometry: the rig model and its file format, calibration, triangulation, range maps, PLY
export."""

from .board import Board, BoardError
from .calibration import CalibrationError, CalibrationResult, calibrate, evaluate, observe_view
from .ply import PlyData, read_ply, write_ply
from .rangemap import RangeMap
from .rig import Device, Rig, RigFileError, default_rig
from .triangulation import (
    TriangulationError,
    triangulate_optimal,
    triangulate_ray_plane,
    triangulate_ray_ray,
)

__all__ = [
    "Board",
    "BoardError",
    "CalibrationError",
    "CalibrationResult",
    "Device",
    "PlyData",
    "RangeMap",
    "Rig",
    "RigFileError",
    "TriangulationError",
    "calibrate",
    "default_rig",
    "evaluate",
    "observe_view",
    "read_ply",
    "triangulate_optimal",
    "triangulate_ray_plane",
    "triangulate_ray_ray",
    "write_ply",
]
