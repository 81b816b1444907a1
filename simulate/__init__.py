"""The virtual rig: scenes, Mitsuba rendering through a Rig, sensor and projector models,
exact ground truth."""

from .._lazy import lazy_exports

_EXPORTS = {
    "GroundTruth": "ground_truth",
    "ProjectorResponse": "radiometry",
    "SensorModel": "radiometry",
    "RenderSettings": "renderer",
    "VirtualRig": "renderer",
    "Scene": "scene",
    "SceneError": "scene",
    "default_scene": "scene",
    "plane_scene": "scene",
    "sphere_scene": "scene",
}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
