"""Geometry: the rig model and its file format, calibration, triangulation, range maps, PLY
export."""

from .._lazy import lazy_exports

_EXPORTS = {
    "Board": "board",
    "BoardError": "board",
    "CalibrationError": "calibration",
    "CalibrationResult": "calibration",
    "calibrate": "calibration",
    "evaluate": "calibration",
    "observe_view": "calibration",
    "PlyData": "ply",
    "read_ply": "ply",
    "write_ply": "ply",
    "RangeMap": "rangemap",
    "Device": "rig",
    "Rig": "rig",
    "RigFileError": "rig",
    "default_rig": "rig",
    "TriangulationError": "triangulation",
    "triangulate_optimal": "triangulation",
    "triangulate_ray_plane": "triangulation",
    "triangulate_ray_ray": "triangulation",
}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
