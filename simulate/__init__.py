"""The virtual rig: scenes, Mitsuba rendering through a Rig, sensor and projector models,
exact ground truth."""

from .ground_truth import GroundTruth
from .radiometry import ProjectorResponse, SensorModel
from .renderer import RenderSettings, VirtualRig
from .scene import Scene, SceneError, default_scene, plane_scene, sphere_scene

__all__ = [
    "GroundTruth",
    "ProjectorResponse",
    "RenderSettings",
    "Scene",
    "SceneError",
    "SensorModel",
    "VirtualRig",
    "default_scene",
    "plane_scene",
    "sphere_scene",
]
