"""A triangle mesh, the output of merging, with PLY I/O and a bridge to pymeshlab."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..triangulate.ply import read_ply, write_ply

if TYPE_CHECKING:  # pymeshlab is imported only where a filter runs (it is slow to import)
    import pymeshlab


@dataclass
class Mesh:
    """Vertices V×3 (the scans' unit), faces F×3 vertex indices (counter-clockwise seen
    from outside), optional per-vertex normals V×3, colours V×3 uint8 and a ``quality``
    scalar V (e.g. Poisson's sample density)."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    quality: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, np.int64).reshape(-1, 3)

    @property
    def area(self) -> float:
        a, b, c = (self.vertices[self.faces[:, k]] for k in range(3))
        return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())

    def save(self, path: str | Path) -> None:
        """Binary PLY (temporary file, then renamed) with normals, colours and ``quality``
        as vertex properties: MeshLab and pymeshlab read them all."""
        scalars = {} if self.quality is None else {"quality": self.quality}
        write_ply(path, self.vertices, self.normals, self.colors, scalars, self.faces)

    @classmethod
    def load(cls, path: str | Path) -> Mesh:
        ply = read_ply(path)
        faces = ply.faces if ply.faces is not None else np.zeros((0, 3), np.int64)
        return cls(ply.points, faces, ply.normals, ply.colors, ply.scalars.get("quality"))

    # ------------------------------------------------------------------ pymeshlab
    def to_meshlab(self) -> pymeshlab.Mesh:
        import pymeshlab

        kwargs = {}
        if self.normals is not None:
            kwargs["v_normals_matrix"] = np.asarray(self.normals, np.float64)
        if self.colors is not None:
            rgba = np.concatenate(
                [self.colors.astype(np.float64) / 255, np.ones((len(self.colors), 1))], axis=1
            )
            kwargs["v_color_matrix"] = rgba
        if self.quality is not None:
            kwargs["v_scalar_array"] = np.asarray(self.quality, np.float64)
        return pymeshlab.Mesh(self.vertices, self.faces.astype(np.int32), **kwargs)

    @classmethod
    def from_meshlab(cls, m: pymeshlab.Mesh, colors: bool = True) -> Mesh:
        normals = m.vertex_normal_matrix() if m.vertex_number() else None
        col = None
        if colors and m.has_vertex_color():
            col = np.clip(np.round(m.vertex_color_matrix()[:, :3] * 255), 0, 255).astype(np.uint8)
        quality = m.vertex_scalar_array() if m.has_vertex_scalar() else None
        return cls(m.vertex_matrix(), m.face_matrix(), normals, col, quality)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V×3) of a counter-clockwise mesh."""
    # Column by column: np.cross and (N×3) temporaries are slow on narrow arrays.
    cols = [np.ascontiguousarray(vertices[:, j]) for j in range(3)]
    i0, i1, i2 = (np.ascontiguousarray(faces[:, k]) for k in range(3))
    u = [x[i1] - x[i0] for x in cols]
    v = [x[i2] - x[i0] for x in cols]
    fn = (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])
    vn = np.zeros((len(vertices), 3))
    flat = faces.ravel()
    for j in range(3):
        vn[:, j] = np.bincount(flat, np.repeat(fn[j], 3), minlength=len(vertices))
    norm = np.sqrt(np.einsum("ij,ij->i", vn, vn))
    return vn / np.maximum(norm, 1e-12)[:, None]


@dataclass
class Topology:
    """``labels``: the connected piece of each face; ``boundary_edges``: edges with one face;
    ``holes``: closed loops of boundary edges (connected groups of them);
    ``non_manifold_edges``: edges with more than two faces."""

    labels: np.ndarray
    boundary_edges: int
    holes: int
    non_manifold_edges: int

    @property
    def components(self) -> int:
        return int(self.labels.max()) + 1 if len(self.labels) else 0

    @property
    def watertight(self) -> bool:
        return self.boundary_edges == 0 and self.non_manifold_edges == 0 and self.components > 0


def topology(mesh: Mesh) -> Topology:
    """Connected pieces (faces sharing an edge), boundary and non-manifold edges, and holes,
    by counting each undirected edge's faces."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = mesh.faces
    n = len(mesh.vertices)
    if not len(F):
        return Topology(np.zeros(0, np.int64), 0, 0, 0)
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    edges.sort(axis=1)
    codes, inverse, counts = np.unique(
        edges[:, 0] * n + edges[:, 1], return_inverse=True, return_counts=True
    )
    face_of = np.tile(np.arange(len(F)), 3)
    # Faces sharing an edge: link each face to the first face listed on each of its edges.
    first = np.full(len(codes), -1, np.int64)
    first[inverse[::-1]] = face_of[::-1]
    adj = coo_matrix((np.ones(len(face_of)), (face_of, first[inverse])), shape=(len(F), len(F)))
    _, labels = connected_components(adj, directed=False)
    boundary = codes[counts == 1]
    holes = 0
    if len(boundary):
        a, b = boundary // n, boundary % n
        used, relabel = np.unique(np.concatenate([a, b]), return_inverse=True)
        m = len(used)
        g = coo_matrix((np.ones(len(a)), (relabel[: len(a)], relabel[len(a) :])), shape=(m, m))
        holes, _ = connected_components(g, directed=False)
    return Topology(labels, len(boundary), int(holes), int(np.sum(counts > 2)))


def keep_faces(mesh: Mesh, keep: np.ndarray) -> Mesh:
    """The faces ``keep`` (bool or indices) and the vertices they use, re-indexed."""
    F = mesh.faces[keep]
    used, inverse = np.unique(F.ravel(), return_inverse=True)

    def pick(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else a[used]

    return Mesh(
        mesh.vertices[used],
        inverse.reshape(-1, 3),
        pick(mesh.normals),
        pick(mesh.colors),
        pick(mesh.quality),
    )
