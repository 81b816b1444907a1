"""Geometry: the rig model and its file format, triangulation, range maps, PLY export."""

from .ply import PlyData, read_ply, write_ply
from .rangemap import RangeMap
from .rig import Device, Rig, RigFileError, default_rig
from .triangulation import TriangulationError, triangulate_ray_plane, triangulate_ray_ray

__all__ = [
    "Device",
    "PlyData",
    "RangeMap",
    "Rig",
    "RigFileError",
    "TriangulationError",
    "default_rig",
    "read_ply",
    "triangulate_ray_plane",
    "triangulate_ray_ray",
    "write_ply",
]
