"""Scene description files: what the virtual rig looks at.

A scene is JSON in the camera frame, in millimetres (camera at the origin looking along +z,
x right, y down)::

    {"ambient": 0.02,
     "objects": [
        {"shape": "plane", "point": [0, 0, 560], "normal": [0, 0, -1], "size": [400, 300],
         "albedo": 0.7},
        {"shape": "bunny", "pose": [[1,0,0,0],[0,1,0,60],[0,0,1,500],[0,0,0,1]],
         "height": 150, "albedo": [0.8, 0.75, 0.7]}]}

``ambient`` is the radiance of a uniform environment light, in units of the radiance that the
projector's full-white image gives a white Lambertian surface facing it at the reference
distance (the rig's working distance), so 0.02 is 2 % of full white.

Shapes: ``sphere`` (center, radius), ``plane`` (point, normal, size [w, h], optional ``up``),
``box`` (center, size [sx, sy, sz], optional ``pose``), ``mesh`` (path to .ply/.obj, optional
``pose`` 4×4 row-major and ``scale``), ``bunny`` (pymeshlab's sample Stanford bunny, ``pose``
and ``height``; its local frame has the base centre at the origin and up along -y, so the
identity pose stands it upright in front of the camera at the origin).

Materials on every object: ``albedo`` (grey level or RGB, default 0.8) or ``texture`` (an
sRGB image file used as the albedo, mapped by the shape's uv coordinates), optional
``roughness`` with ``specular`` for a glossy coating (GGX rough plastic).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SlscanError, read_json


class SceneError(SlscanError):
    """A scene file or description is malformed."""


SHAPES = ("sphere", "plane", "box", "mesh", "bunny")


@dataclass(frozen=True)
class Material:
    """Surface reflectance: linear RGB albedo in [0, 1], optional albedo texture and coating."""

    albedo: tuple[float, float, float] = (0.8, 0.8, 0.8)
    texture: Path | None = None
    roughness: float | None = None
    specular: float = 0.04

    @property
    def is_diffuse(self) -> bool:
        return self.roughness is None


@dataclass(frozen=True)
class SceneObject:
    """One shape with its parameters (as in the file, lengths in mm) and its material."""

    shape: str
    params: dict[str, Any]
    material: Material = field(default_factory=Material)


@dataclass(frozen=True)
class Scene:
    """A parsed scene: objects and ambient light level."""

    objects: tuple[SceneObject, ...]
    ambient: float = 0.0

    @classmethod
    def from_dict(cls, data: dict[str, Any], base_dir: Path | None = None) -> Scene:
        if not isinstance(data, dict):
            raise SceneError("a scene must be a JSON object with an 'objects' list")
        objects = data.get("objects")
        if not isinstance(objects, list) or not objects:
            raise SceneError("scene: 'objects' must be a non-empty list")
        ambient = _number(data.get("ambient", 0.0), "ambient")
        if ambient < 0:
            raise SceneError("scene: 'ambient' must be >= 0")
        parsed = tuple(
            _parse_object(obj, i, base_dir or Path.cwd()) for i, obj in enumerate(objects)
        )
        return cls(parsed, ambient)

    @classmethod
    def load(cls, path: str | Path) -> Scene:
        path = Path(path)
        return cls.from_dict(read_json(path, "scene file", SceneError), path.parent)

    @property
    def all_diffuse(self) -> bool:
        return all(o.material.is_diffuse for o in self.objects)

    def center(self) -> np.ndarray:
        """The mean of the objects' reference points (sphere and box centres, plane points,
        mesh and bunny origins), mm: where a turntable axis passes by default."""
        refs = []
        for o in self.objects:
            p = o.params
            if o.shape in ("sphere", "box"):
                refs.append(p["center"])
            elif o.shape == "plane":
                refs.append(p["point"])
            else:
                refs.append(np.asarray(p["pose"])[:3, 3])
        return np.mean(np.asarray(refs, float), axis=0)

    def moved(self, motion: np.ndarray) -> Scene:
        """Every object carried by the rigid 4×4 ``motion`` (camera frame, mm)."""
        M = np.asarray(motion, float)
        R, t = M[:3, :3], M[:3, 3]
        objects = []
        for o in self.objects:
            p = dict(o.params)
            if o.shape == "sphere":
                p["center"] = (R @ p["center"] + t).tolist()
            elif o.shape == "plane":
                p["point"] = (R @ p["point"] + t).tolist()
                p["normal"] = (R @ p["normal"]).tolist()
                p["up"] = (R @ p["up"]).tolist()
            else:
                p["pose"] = (M @ np.asarray(p["pose"], float)).tolist()
            objects.append(SceneObject(o.shape, p, o.material))
        return Scene(tuple(objects), self.ambient)


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SceneError(f"scene: '{name}' must be a number, got {value!r}")
    return float(value)


def _vector(value: Any, n: int, name: str) -> list[float]:
    arr = np.asarray(value, dtype=object)
    if arr.shape != (n,) or not all(
        isinstance(x, int | float) and not isinstance(x, bool) for x in arr
    ):
        raise SceneError(f"scene: '{name}' must be a list of {n} numbers, got {value!r}")
    return [float(x) for x in arr]


def _pose(value: Any, name: str) -> list[list[float]]:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"scene: '{name}' must be a 4×4 row-major matrix") from None
    if m.shape != (4, 4):
        raise SceneError(f"scene: '{name}' must be a 4×4 row-major matrix, got shape {m.shape}")
    rot = m[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or not np.allclose(m[3], [0, 0, 0, 1]):
        raise SceneError(f"scene: '{name}' must be rigid (rotation + translation; use 'scale')")
    return m.tolist()


def _material(obj: dict[str, Any], where: str, base_dir: Path) -> Material:
    albedo = obj.get("albedo", 0.8)
    if isinstance(albedo, int | float) and not isinstance(albedo, bool):
        rgb = (float(albedo),) * 3
    else:
        rgb = tuple(_vector(albedo, 3, f"{where}.albedo"))
    if not all(0.0 <= c <= 1.0 for c in rgb):
        raise SceneError(f"scene: '{where}.albedo' must lie in [0, 1], got {albedo!r}")
    texture = obj.get("texture")
    tex_path = None
    if texture is not None:
        if "albedo" in obj:
            raise SceneError(
                f"scene: {where} has both 'albedo' and 'texture'; the texture is "
                "the albedo image, give only one"
            )
        tex_path = Path(texture) if Path(texture).is_absolute() else base_dir / texture
        if not tex_path.is_file():
            raise SceneError(f"scene: '{where}.texture' file not found: {tex_path}")
        import cv2  # only scenes with textures need it

        if cv2.imread(str(tex_path), cv2.IMREAD_UNCHANGED) is None:
            raise SceneError(f"scene: '{where}.texture': {tex_path} is not an image OpenCV reads")
    roughness = obj.get("roughness")
    if roughness is not None:
        roughness = _number(roughness, f"{where}.roughness")
        if not 0.001 <= roughness <= 1.0:
            raise SceneError(f"scene: '{where}.roughness' must lie in [0.001, 1]")
    specular = _number(obj.get("specular", 0.04 if roughness is None else 1.0), f"{where}.specular")
    return Material(rgb, tex_path, roughness, specular)  # type: ignore[arg-type]


def _parse_object(obj: Any, index: int, base_dir: Path) -> SceneObject:
    where = f"objects[{index}]"
    if not isinstance(obj, dict):
        raise SceneError(f"scene: {where} must be an object")
    shape = obj.get("shape")
    if shape not in SHAPES:
        raise SceneError(f"scene: {where}.shape must be one of {', '.join(SHAPES)}, got {shape!r}")
    p: dict[str, Any] = {}
    if shape == "sphere":
        p["center"] = _vector(obj.get("center"), 3, f"{where}.center")
        p["radius"] = _number(obj.get("radius"), f"{where}.radius")
        if p["radius"] <= 0:
            raise SceneError(f"scene: {where}.radius must be > 0")
    elif shape == "plane":
        p["point"] = _vector(obj.get("point"), 3, f"{where}.point")
        p["normal"] = _vector(obj.get("normal"), 3, f"{where}.normal")
        p["size"] = _vector(obj.get("size", [1000.0, 1000.0]), 2, f"{where}.size")
        p["up"] = _vector(obj.get("up", [0.0, -1.0, 0.0]), 3, f"{where}.up")
        if np.linalg.norm(p["normal"]) == 0:
            raise SceneError(f"scene: {where}.normal must not be zero")
    elif shape == "box":
        p["center"] = _vector(obj.get("center"), 3, f"{where}.center")
        p["size"] = _vector(obj.get("size"), 3, f"{where}.size")
        p["pose"] = _pose(obj.get("pose", np.eye(4)), f"{where}.pose")
    elif shape == "mesh":
        path = obj.get("path")
        if not isinstance(path, str):
            raise SceneError(f"scene: {where}.path must name a .ply or .obj file")
        mesh_path = Path(path) if Path(path).is_absolute() else base_dir / path
        if mesh_path.suffix.lower() not in (".ply", ".obj"):
            raise SceneError(f"scene: {where}.path must be a .ply or .obj file, got {path}")
        if not mesh_path.is_file():
            raise SceneError(f"scene: {where}.path file not found: {mesh_path}")
        _check_mesh_header(mesh_path, f"{where}.path")
        p["path"] = str(mesh_path)
        p["pose"] = _pose(obj.get("pose", np.eye(4)), f"{where}.pose")
        p["scale"] = _number(obj.get("scale", 1.0), f"{where}.scale")
    elif shape == "bunny":
        p["pose"] = _pose(obj.get("pose", np.eye(4)), f"{where}.pose")
        p["height"] = _number(obj.get("height", 150.0), f"{where}.height")
    return SceneObject(shape, p, _material(obj, where, base_dir))


def _check_mesh_header(path: Path, where: str) -> None:
    """Refuse a file that is not what its extension says before the renderer chokes on it:
    a PLY starts with ``ply``; an OBJ is text whose first statement is a known keyword."""
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if path.suffix.lower() == ".ply":
        ok = head.startswith(b"ply")
    else:
        keywords = (b"#", b"v", b"vt", b"vn", b"f", b"o", b"g", b"s", b"mtllib", b"usemtl", b"l")
        first = next((ln.split()[0] for ln in head.splitlines() if ln.strip()), b"")
        ok = b"\0" not in head and first.split(b"#")[0] in (*keywords, b"")
    if not ok:
        raise SceneError(f"scene: {where}: {path} is not a {path.suffix[1:].upper()} mesh file")


def default_scene() -> Scene:
    """The demo scene: the Stanford bunny, 150 mm tall, standing at 500 mm in front of a
    matte board 80 mm behind it."""
    return Scene.from_dict(
        {
            "ambient": 0.02,
            "objects": [
                {
                    "shape": "plane",
                    "point": [0, 0, 580],
                    "normal": [0, 0, -1],
                    "size": [600, 500],
                    "albedo": 0.6,
                },
                {
                    "shape": "bunny",
                    "height": 150,
                    "albedo": [0.8, 0.78, 0.72],
                    "pose": [[1, 0, 0, 10], [0, 1, 0, 75], [0, 0, 1, 500], [0, 0, 0, 1]],
                },
            ],
        }
    )


def plane_scene(distance: float = 500.0, albedo: float = 0.8, ambient: float = 0.02) -> Scene:
    """A fronto-parallel plane filling the view at ``distance`` mm."""
    return Scene.from_dict(
        {
            "ambient": ambient,
            "objects": [
                {
                    "shape": "plane",
                    "point": [0, 0, distance],
                    "normal": [0, 0, -1],
                    "size": [2000, 2000],
                    "albedo": albedo,
                }
            ],
        }
    )


def sphere_scene(radius: float = 25.0, distance: float = 500.0, ambient: float = 0.02) -> Scene:
    """A matte sphere at ``distance`` mm in front of a board 100 mm behind it."""
    return Scene.from_dict(
        {
            "ambient": ambient,
            "objects": [
                {"shape": "sphere", "center": [0, 0, distance], "radius": radius, "albedo": 0.8},
                {
                    "shape": "plane",
                    "point": [0, 0, distance + 100],
                    "normal": [0, 0, -1],
                    "size": [2000, 2000],
                    "albedo": 0.5,
                },
            ],
        }
    )


def v_groove_scene(opening_deg: float = 60.0, albedo: float = 0.95, ambient: float = 0.02) -> Scene:
    """A concave groove of two white faces meeting 530 mm away (60° opening by default): each
    face lights the other strongly, the standard hard case for interreflections."""
    half = np.radians(opening_deg / 2)
    n_x, n_z = float(np.cos(half)), -float(np.sin(half))
    return Scene.from_dict(
        {
            "ambient": ambient,
            "objects": [
                {
                    "shape": "plane",
                    "point": [-30, 0, 530],
                    "normal": [n_x, 0, n_z],
                    "size": [120, 300],
                    "albedo": albedo,
                },
                {
                    "shape": "plane",
                    "point": [30, 0, 530],
                    "normal": [-n_x, 0, n_z],
                    "size": [120, 300],
                    "albedo": albedo,
                },
            ],
        }
    )
