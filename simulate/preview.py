"""Pictures of a model rendered with Mitsuba: the merged scan seen from around, lit from the
camera, in its vertex colours (its texture, or a false-colour error map)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from ..triangulate.ply import write_ply
from ..triangulate.rig import Device
from .mitsuba_scene import sensor_dict
from .variant import mitsuba


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """4×4 world → camera transform (OpenCV axes: x right, y down, z forward) of a camera at
    ``eye`` looking at ``target``, with ``up`` pointing up in the image."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, float), z)  # image y runs down, against up
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def orbit_views(
    center: np.ndarray, distance: float, up: np.ndarray, count: int = 4, elevation: float = 20.0
) -> list[np.ndarray]:
    """``count`` world → camera transforms evenly around ``up`` through ``center``, raised by
    ``elevation`` degrees, each looking at the centre."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    a = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    el = np.radians(elevation)
    views = []
    for k in range(count):
        th = 2 * np.pi * k / count
        d = np.cos(el) * (np.cos(th) * a + np.sin(th) * b) + np.sin(el) * up
        views.append(look_at(center + distance * d, center, up))
    return views


def render_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray | None,
    camera: Device,
    world_to_camera: np.ndarray,
    spp: int = 4,
    background: float = 1.0,
) -> np.ndarray:
    """Render a triangle mesh (V×3 vertices in mm, F×3 faces, optional V×3 uint8 colours)
    through ``camera`` placed by ``world_to_camera``; a point light at the camera and a dim
    ambient light. Returns an ``H×W×3`` uint8 RGB image (``background`` grey where empty)."""
    mi = mitsuba()
    R, t = world_to_camera[:3, :3], world_to_camera[:3, 3]
    local = vertices @ R.T + t
    depth = float(np.median(local[:, 2]))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.ply"
        col = colors if colors is not None else np.full((len(vertices), 3), 190, np.uint8)
        rgb = np.asarray(col, np.float32) / 255  # float: Mitsuba takes colours in [0, 1]
        channels = {"red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]}
        write_ply(path, local, scalars=channels, faces=faces)
        reflectance = {"type": "mesh_attribute", "name": "vertex_color"}
        scene = mi.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "direct", "hide_emitters": True},
                "sensor": sensor_dict(mi, camera, spp=spp, jitter=True),
                "model": {
                    "type": "ply",
                    "filename": str(path),
                    "face_normals": False,
                    "bsdf": {
                        "type": "twosided",
                        "bsdf": {"type": "diffuse", "reflectance": reflectance},
                    },
                },
                "light": {  # beside the camera, up and left: shading shows the shape
                    "type": "point",
                    "position": [-0.1 * depth, -0.15 * depth, 0.0],
                    "intensity": {"type": "spectrum", "value": depth**2},
                },
                "ambient": {"type": "constant", "radiance": {"type": "rgb", "value": 0.12}},
            }
        )
        img = np.asarray(mi.render(scene, spp=spp))[..., :3]
    # Linear radiance; the emitters are hidden, so nothing but the model is lit.
    empty = np.all(img <= 1e-6, axis=-1)
    srgb = np.clip(np.nan_to_num(img), 0, 1) ** (1 / 2.2)
    out = np.round(srgb * 255).astype(np.uint8)
    out[empty] = np.uint8(round(background * 255))
    return out
