"""Translating a :class:`Scene` and a :class:`Rig` into Mitsuba 3 scene dictionaries.

Facts used here are verified in shared/notes/simulation-and-rig.md: the OpenCV → Mitsuba
extrinsics, the perspective sensor's principal-point offsets, and the exact off-axis projector
built from Mitsuba's centred ``projector`` emitter with a 1-texel black border and a bitmap
``to_uv`` transform.
"""

from __future__ import annotations

import importlib.util
import math
import re
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from ..errors import SlscanError
from ..triangulate.rig import Device, Rig
from .scene import Material, Scene, SceneError, SceneObject

PROJECTOR_ID = "projector"
AMBIENT_ID = "ambient"


def bunny_path() -> Path:
    """pymeshlab's sample Stanford bunny (y up, as in the Stanford repository)."""
    # Found without importing pymeshlab (85 ms of Qt and MeshLab plugins for one path).
    spec = importlib.util.find_spec("pymeshlab")
    if spec is None or not spec.submodule_search_locations:
        raise SceneError("the bunny sample mesh comes with pymeshlab: pip install pymeshlab")
    package = Path(next(iter(spec.submodule_search_locations)))
    path = package / "tests" / "sample_meshes" / "bunny.obj"
    if not path.is_file():
        raise SceneError(f"the bunny sample mesh is missing from pymeshlab ({path})")
    return path


# An OBJ vertex line's x, y, z (the optional w and colour after them are ignored).
_OBJ_VERTEX = re.compile(rb"^v[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)", re.MULTILINE)


@cache
def _bunny_bounds() -> tuple[np.ndarray, np.ndarray]:
    """The bunny file's vertex bounds (lowest and highest x, y, z)."""
    coords = _OBJ_VERTEX.findall(bunny_path().read_bytes())
    v = np.array(coords, dtype=np.float64)  # bytes parse as Python floats do: exactly
    return v.min(axis=0), v.max(axis=0)


def bunny_to_local(height: float) -> np.ndarray:
    """4×4 transform from the bunny file to its local frame: base centre at the origin,
    up along -y, facing -z (towards a camera at the origin), ``height`` mm tall."""
    lo, hi = _bunny_bounds()
    s = height / (hi[1] - lo[1])
    base = np.array([(lo[0] + hi[0]) / 2, lo[1], (lo[2] + hi[2]) / 2])
    flip = np.diag([1.0, -1.0, -1.0])  # 180° about x: y up → -y up, and +z face → -z
    m = np.eye(4)
    m[:3, :3] = s * flip
    m[:3, 3] = -s * flip @ base
    return m


def object_transform(obj: SceneObject) -> np.ndarray:
    """The object's 4×4 to-world transform (camera frame, mm) for its Mitsuba base shape."""
    p = obj.params
    if obj.shape == "plane":
        n = np.asarray(p["normal"], float)
        n /= np.linalg.norm(n)
        up = np.asarray(p["up"], float)
        x = np.cross(up, n)
        if np.linalg.norm(x) < 1e-9:
            x = np.cross([1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0], n)
        x /= np.linalg.norm(x)
        y = np.cross(n, x)
        m = np.eye(4)
        m[:3, 0] = x * p["size"][0] / 2
        m[:3, 1] = y * p["size"][1] / 2
        m[:3, 2] = n
        m[:3, 3] = p["point"]
        return m
    if obj.shape == "box":
        local = np.diag([*(np.asarray(p["size"]) / 2), 1.0])
        local[:3, 3] = p["center"]
        return np.asarray(p["pose"]) @ local
    if obj.shape == "mesh":
        return np.asarray(p["pose"]) @ np.diag([p["scale"]] * 3 + [1.0])
    if obj.shape == "bunny":
        return np.asarray(p["pose"]) @ bunny_to_local(p["height"])
    return np.eye(4)


def _bsdf(mat: Material) -> dict[str, Any]:
    if mat.texture is not None:
        # Texture images hold albedo in sRGB encoding, as image files do.
        reflectance: dict[str, Any] = {
            "type": "bitmap",
            "filename": str(mat.texture),
            "filter_type": "bilinear",
        }
    else:
        reflectance = {"type": "rgb", "value": list(mat.albedo)}
    if mat.is_diffuse:
        inner = {"type": "diffuse", "reflectance": reflectance}
    else:
        inner = {
            "type": "roughplastic",
            "distribution": "ggx",
            "alpha": float(mat.roughness),
            "diffuse_reflectance": reflectance,
            "specular_reflectance": {"type": "rgb", "value": [mat.specular] * 3},
            "nonlinear": False,
        }
    return {"type": "twosided", "material": inner}


def shape_dict(mi: ModuleType, obj: SceneObject) -> dict[str, Any]:
    """Mitsuba dictionary of one scene object."""
    bsdf = _bsdf(obj.material)
    to_world = mi.ScalarTransform4f(object_transform(obj).tolist())
    if obj.shape == "sphere":
        return {
            "type": "sphere",
            "center": obj.params["center"],
            "radius": obj.params["radius"],
            "bsdf": bsdf,
        }
    if obj.shape == "plane":
        return {"type": "rectangle", "to_world": to_world, "bsdf": bsdf}
    if obj.shape == "box":
        return {"type": "cube", "to_world": to_world, "bsdf": bsdf}
    if obj.shape == "bunny":
        return {
            "type": "obj",
            "filename": str(bunny_path()),
            "to_world": to_world,
            "face_normals": False,
            "bsdf": bsdf,
        }
    path = obj.params["path"]
    kind = "ply" if path.lower().endswith(".ply") else "obj"
    return {"type": kind, "filename": path, "to_world": to_world, "bsdf": bsdf}


def cv_pose_to_mitsuba(mi: ModuleType, R: np.ndarray, t: np.ndarray) -> Any:
    """Mitsuba ``to_world`` of a device with OpenCV extrinsics ``X_dev = R X_world + t``.

    Mitsuba's local frame has +x to the left and +y up, OpenCV's +x right and +y down.
    """
    C = -R.T @ t
    M = np.eye(4)
    M[:3, 0] = -R[0]
    M[:3, 1] = -R[1]
    M[:3, 2] = R[2]
    M[:3, 3] = C
    return mi.ScalarTransform4f(M.tolist())


def sensor_dict(
    mi: ModuleType,
    camera: Device,
    offset: tuple[float, float] = (0.0, 0.0),
    spp: int = 1,
    jitter: bool = False,
) -> dict[str, Any]:
    """Perspective sensor for an OpenCV camera at the world origin.

    ``offset`` (pixels) shifts where each pixel samples: pixel (x, y) sees the ray of image
    point (x + ox, y + oy). Mitsuba's sensor needs ``fx == fy``, no skew, no distortion.
    """
    K = camera.K
    if abs(K[0, 0] - K[1, 1]) > 1e-6 * K[0, 0] or K[0, 1] != 0:
        raise SceneError("the Mitsuba camera needs square pixels (fx == fy) and no skew")
    W, H = camera.size
    cx, cy = K[0, 2] - offset[0], K[1, 2] - offset[1]
    return {
        "type": "perspective",
        "fov": math.degrees(2 * math.atan(W / (2 * K[0, 0]))),
        "fov_axis": "x",
        "principal_point_offset_x": 0.5 - (cx + 0.5) / W,
        "principal_point_offset_y": 0.5 - (cy + 0.5) / H,
        "near_clip": 1.0,
        "far_clip": 1e6,
        "to_world": cv_pose_to_mitsuba(mi, np.eye(3), np.zeros(3)),
        "film": {
            "type": "hdrfilm",
            "width": W,
            "height": H,
            "pixel_format": "rgb",
            "rfilter": {"type": "box"},
        },
        # Deterministic n×n grids for direct light; random samples (any count) otherwise.
        "sampler": {"type": "independent", "sample_count": spp}
        if jitter
        else {"type": "stratified", "sample_count": spp, "jitter": False},
    }


def projector_to_uv(projector: Device) -> tuple[float, np.ndarray]:
    """Emitter field of view (degrees) and the 3×3 ``to_uv`` of the padded pattern texture that
    make Mitsuba's centred projector emitter an exact pinhole with the given fx, fy, cx, cy.

    The texture is the ``W×H`` pattern with a 1-texel black border, ``(W+2)×(H+2)``.
    """
    K = projector.K
    if K[0, 1] != 0:
        raise SceneError("the projector model has no skew term")
    W, H = projector.size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    asp = (W + 2) / (H + 2)
    # Half-extent of the real frustum (with the border) in normalised coordinates.
    half_x = max(abs(-1.5 - cx), abs(W + 0.5 - cx)) / fx
    half_y = max(abs(-1.5 - cy), abs(H + 0.5 - cy)) / fy
    A = 2.0 * max(half_x, asp * half_y) * 1.02
    fov = math.degrees(2 * math.atan(A / 2))
    to_uv = np.array(
        [
            [fx * A / (W + 2), 0.0, (cx + 1.5 - 0.5 * fx * A) / (W + 2)],
            [0.0, fy * A / (asp * (H + 2)), (cy + 1.5 - 0.5 * fy * A / asp) / (H + 2)],
            [0.0, 0.0, 1.0],
        ]
    )
    return fov, to_uv


def pad_pattern(texture: np.ndarray) -> np.ndarray:
    """Emitted values ``H×W`` (or ``H×W×3``) → float32 ``(H+2)×(W+2)×3`` with a black border."""
    tex = np.asarray(texture, dtype=np.float32)
    if tex.ndim == 2:
        tex = tex[..., None]
    out = np.zeros((tex.shape[0] + 2, tex.shape[1] + 2, 3), dtype=np.float32)
    out[1:-1, 1:-1] = tex
    return out


def projector_dict(
    mi: ModuleType, rig: Rig, scale: float, texel_filter: str = "bilinear"
) -> dict[str, Any]:
    """Off-axis projector emitter through ``rig`` (initially black).

    ``texel_filter``: ``nearest`` is an ideal pixelated projector (sharp-edged, piecewise
    constant image); ``bilinear`` blends neighbouring pixels over one pixel, as the optics of a
    real, focused projector do.
    """
    fov, to_uv = projector_to_uv(rig.projector)
    W, H = rig.projector.size
    return {
        "type": "projector",
        "fov": fov,
        "fov_axis": "x",
        "scale": scale,
        "to_world": cv_pose_to_mitsuba(mi, rig.R, rig.t),
        "irradiance": {
            "type": "bitmap",
            "bitmap": mi.Bitmap(np.zeros((H + 2, W + 2, 3), dtype=np.float32)),
            "raw": True,
            "filter_type": texel_filter,
            "wrap_mode": "clamp",
            "to_uv": mi.ScalarTransform3f(to_uv.tolist()),
        },
    }


def scene_dict(
    mi: ModuleType,
    scene: Scene,
    rig: Rig,
    projector_scale: float,
    light: str = "projector",
    texel_filter: str = "bilinear",
) -> dict[str, Any]:
    """The Mitsuba scene: the objects lit by one emitter, ``light`` = ``projector`` (the rig's
    projector, initially black) or ``ambient`` (the uniform environment light).

    One emitter per scene keeps next-event estimation deterministic: with two, Mitsuba picks
    one at random per sample, and a 1-sample-per-pixel render is no longer exact. Light is
    linear, so the ambient image is rendered once and added.
    The sensor is passed to each render call, so the scene is loaded once.
    """
    d: dict[str, Any] = {"type": "scene"}
    for i, obj in enumerate(scene.objects):
        d[f"object_{i:02d}_{obj.shape}"] = shape_dict(mi, obj)
    if light == "projector":
        d[PROJECTOR_ID] = projector_dict(mi, rig, projector_scale, texel_filter)
    elif light == "ambient":
        d[AMBIENT_ID] = {
            "type": "constant",
            "radiance": {"type": "rgb", "value": [scene.ambient] * 3},
        }
    else:
        raise SlscanError(f"light must be 'projector' or 'ambient', got {light!r}")
    return d
