"""The ground-truth surface of a scene as a triangle mesh (camera frame, mm): what a merged
scan model is compared with."""

from __future__ import annotations

import numpy as np

from .mitsuba_scene import bunny_path, object_transform
from .scene import Scene, SceneError, SceneObject

MESH_SHAPES = ("bunny", "mesh")


def object_mesh(obj: SceneObject) -> tuple[np.ndarray, np.ndarray]:
    """Vertices V×3 and faces F×3 of a mesh object (the bunny or a mesh file) where the
    scene places it."""
    import pymeshlab

    if obj.shape not in MESH_SHAPES:
        raise SceneError(f"a {obj.shape} has no triangle mesh; ground-truth meshes: {MESH_SHAPES}")
    path = bunny_path() if obj.shape == "bunny" else obj.params["path"]
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(path))
    m = ms.current_mesh()
    T = object_transform(obj)
    V = m.vertex_matrix() @ T[:3, :3].T + T[:3, 3]
    F = m.face_matrix().astype(np.int64)
    if np.linalg.det(T[:3, :3]) < 0:  # a mirroring transform turns the faces inside out
        F = F[:, ::-1]
    return V, F


def scene_mesh(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Every mesh object of the scene in one mesh (planes, boxes and spheres left out: they
    are the background, not the object scanned).

    Raises:
        SceneError: the scene has no mesh object.
    """
    parts = [object_mesh(o) for o in scene.objects if o.shape in MESH_SHAPES]
    if not parts:
        raise SceneError("the scene has no mesh object to compare a model with")
    verts, faces, base = [], [], 0
    for V, F in parts:
        verts.append(V)
        faces.append(F + base)
        base += len(V)
    return np.concatenate(verts), np.concatenate(faces)
