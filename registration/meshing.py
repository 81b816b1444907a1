"""Surface reconstruction and clean-up through pymeshlab (MeshLab's filters): screened
Poisson from oriented points, VCG volumetric merging of range-map meshes, removal of small
pieces, hole and watertightness report, decimation, and point/mesh distances."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from .mesh import Mesh, keep_faces, topology, vertex_normals
from .pointcloud import RegistrationError
from .transforms import apply, rotate


@dataclass
class MeshReport:
    """What clean-up found: ``components`` before and ``removed`` small pieces, boundary
    ``holes`` (loops of boundary edges) and ``boundary_edges``, whether the result is
    ``watertight`` (two-manifold, no boundary) and its face count."""

    components: int
    removed: int
    holes: int
    boundary_edges: int
    watertight: bool
    faces: int

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Send what C++ code writes to the process's stdout to /dev/null meanwhile."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _meshset(*meshes: Mesh):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    for m in meshes:
        ms.add_mesh(m.to_meshlab())
    return ms


POISSON_SCALE = 1.1
"""Poisson's box over the points' bounding box (MeshLab's default). Where the surface that
Poisson extrapolates past open scan borders (an unseen base) reaches the box it leaves a
hole, which is closed afterwards."""


def poisson_depth(points: np.ndarray, spacing: float, cells: float = 2.5) -> int:
    """The octree depth whose cells are about ``cells`` point spacings across the points'
    extent (padded by :data:`POISSON_SCALE`), between 5 and 10."""
    extent = POISSON_SCALE * float(np.max(points.max(axis=0) - points.min(axis=0)))
    return int(np.clip(np.round(np.log2(extent / (cells * spacing))), 5, 10))


def screened_poisson(
    points: np.ndarray,
    normals: np.ndarray,
    colors: np.ndarray | None = None,
    spacing: float | None = None,
    depth: int | None = None,
    point_weight: float = 20.0,
    refine: int | None = None,
    trim: float = 0.0,
    threads: int = 0,
    project_onto: np.ndarray | None = None,
    max_faces: int = 2_000_000,
) -> Mesh:
    """Screened Poisson reconstruction (Kazhdan & Hoppe 2013, MeshLab's filter) of oriented
    points, then refined to the data: the mesh is subdivided ``refine`` times (midpoints) and
    its vertices projected onto the points (:func:`project_to_points`).

    A coarse octree is what makes Poisson fast (its time grows with the number of cells on
    the surface), and the screening term (``point_weight``) keeps it near the points; the
    projection then restores the detail that coarse cells smooth away. On the ten Stanford
    bunny scans registered by slscan (362 k points, 2 cores), through :func:`merge_scans`:
    depth 7 + 2 refinements, 4.1 s with the fusion, input points to the mesh median 0.042 mm,
    90th pct 0.137 mm; Poisson alone at depth 9, 19 s, 0.049 and 0.148 mm; at depth 8,
    4.6 s, 0.060 and 0.179 mm.

    Args:
        spacing: the points' spacing (measured if None): sets the default ``depth`` (cells of
            about 2.5 spacings, :func:`poisson_depth`) and the projection's scale.
        trim: remove the vertices whose Poisson sample density is in the lowest ``trim``
            fraction — surface invented far from any sample to close the model — with their
            faces; 0 keeps the closed, watertight surface (holes where the surface met
            Poisson's box are closed).
        refine: subdivisions before the projection (None: until edges are ~0.7 spacings,
            or the next would pass ``max_faces``).
        project_onto: the points the refined mesh is projected onto (default ``points``;
            merging passes every input point, while Poisson solves on the fused ones).
    """
    from .pointcloud import measure_spacing

    if len(points) < 10:
        raise RegistrationError(f"Poisson needs oriented points; got {len(points)}")
    spacing = spacing or measure_spacing(points)
    depth = depth or poisson_depth(points, spacing)
    ms = _meshset(Mesh(points, np.zeros((0, 3)), normals, colors))
    ms.generate_surface_reconstruction_screened_poisson(
        depth=depth,
        pointweight=point_weight,
        scale=POISSON_SCALE,
        threads=threads or os.cpu_count() or 1,
    )
    m = ms.current_mesh()
    if m.face_number() == 0:
        raise RegistrationError("Poisson reconstruction produced no surface")
    if trim > 0 and m.has_vertex_scalar():
        q = m.vertex_scalar_array()
        limit = float(np.quantile(q, trim))
        ms.compute_selection_by_condition_per_vertex(condselect=f"(q < {limit!r})")
        ms.meshing_remove_selected_vertices()
    elif topology(Mesh.from_meshlab(m, colors=False)).boundary_edges:
        ms.meshing_close_holes(maxholesize=m.face_number(), selfintersection=False)
    ms.compute_normal_per_vertex()
    mesh = Mesh.from_meshlab(ms.current_mesh(), colors=colors is not None)
    if refine is None:  # subdivide until the edges are about 0.7 spacings
        extent = POISSON_SCALE * float(np.max(points.max(axis=0) - points.min(axis=0)))
        cell = extent / 2**depth
        refine = int(np.clip(np.round(np.log2(cell / (0.7 * spacing))), 0, 3))
        # Each subdivision quadruples the faces: stop near max_faces.
        room = max(max_faces / max(len(mesh.faces), 1), 1.0)
        refine = min(refine, int(np.floor(np.log(room) / np.log(4))))
    for _ in range(refine):
        mesh = subdivide(mesh)
    if refine:
        target = points if project_onto is None else project_onto
        mesh = project_to_points(mesh, target, 0.5 * spacing)
    return mesh


def subdivide(mesh: Mesh) -> Mesh:
    """One midpoint subdivision: every triangle into four; normals and colours of the new
    vertices are their edges' means."""
    V, F = mesh.vertices, mesh.faces
    n = len(V)
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    edges.sort(axis=1)
    codes, inverse = np.unique(edges[:, 0] * n + edges[:, 1], return_inverse=True)
    ends = np.stack([codes // n, codes % n], axis=1)
    mid = n + inverse.reshape(3, -1).T  # the new vertex on edges ab, bc, ca of each face

    def extend(values: np.ndarray | None, unit: bool = False) -> np.ndarray | None:
        if values is None:
            return None
        new = 0.5 * (values[ends[:, 0]].astype(float) + values[ends[:, 1]])
        if unit:
            new /= np.maximum(np.linalg.norm(new, axis=1), 1e-12)[:, None]
        return np.concatenate([values.astype(float), new])

    a, b, c = F.T
    ab, bc, ca = mid.T
    faces = np.concatenate(
        [
            np.stack([a, ab, ca], 1),
            np.stack([ab, b, bc], 1),
            np.stack([ca, bc, c], 1),
            np.stack([ab, bc, ca], 1),
        ]
    )
    colors = extend(mesh.colors)
    return Mesh(
        extend(V),
        faces,
        extend(mesh.normals, unit=True),
        None if colors is None else np.round(colors).astype(np.uint8),
    )


def project_to_points(
    mesh: Mesh, points: np.ndarray, sigma: float, k: int = 4, iterations: int = 2
) -> Mesh:
    """Each vertex moved along its normal by the Gaussian-weighted (scale ``sigma``) mean
    signed distance of its ``k`` nearest points to its tangent plane — one step of
    moving-least-squares projection per iteration. Vertices with no point within 3σ (holes
    that the reconstruction closed) stay where they are."""
    from scipy.spatial import cKDTree

    if mesh.normals is None:
        raise RegistrationError("projection needs vertex normals")
    tree = cKDTree(points)
    V = mesh.vertices.copy()
    N = mesh.normals
    px, py, pz = (np.ascontiguousarray(points[:, j]) for j in range(3))
    for _ in range(iterations):
        d, idx = tree.query(V, k=k, workers=-1)
        w = np.exp(-((d / sigma) ** 2))
        # (p − v)·n per neighbour, one coordinate at a time (no N×k×3 temporaries).
        offset = px[idx] * N[:, :1] + py[idx] * N[:, 1:2] + pz[idx] * N[:, 2:]
        offset -= np.einsum("ij,ij->i", V, N)[:, None]
        total = w.sum(axis=1)
        step = np.where(total > 1e-4, (w * offset).sum(axis=1) / np.maximum(total, 1e-12), 0)
        V += step[:, None] * N
    return Mesh(V, mesh.faces, vertex_normals(V, mesh.faces), mesh.colors, mesh.quality)


def vcg_merge(meshes: list[Mesh], poses: list[np.ndarray], voxel: float) -> Mesh:
    """MeshLab's VCG volumetric merge (Curless & Levoy's method as VCGlib implements it) of
    range-map meshes carried into the common frame, with a voxel of ``voxel``."""
    import pymeshlab

    if len(meshes) != len(poses):
        raise RegistrationError(f"{len(meshes)} meshes but {len(poses)} poses")
    # One layer holding every range map: pymeshlab hands each layer to VCG through the same
    # temporary file name, so with several layers only the last one is merged.
    base = 0
    verts, faces, normals, colors = [], [], [], []
    for m, P in zip(meshes, poses, strict=True):
        verts.append(apply(P, m.vertices))
        faces.append(m.faces + base)
        normals.append(rotate(P, m.normals) if m.normals is not None else np.zeros_like(m.vertices))
        colors.append(m.colors if m.colors is not None else np.full((len(m.vertices), 3), 200))
        base += len(m.vertices)
    merged = Mesh(
        np.concatenate(verts),
        np.concatenate(faces),
        np.concatenate(normals),
        np.concatenate(colors).astype(np.uint8),
    )
    ms = pymeshlab.MeshSet()
    ms.add_mesh(merged.to_meshlab())
    with _quiet_stdout():  # VCGlib prints its progress from C++
        ms.generate_surface_reconstruction_vcg(
            voxsize=pymeshlab.PureValue(voxel), mergecolor=True, openresult=True
        )
    return Mesh.from_meshlab(ms.current_mesh())


def clean_mesh(
    mesh: Mesh, min_component: float = 0.1, target_faces: int | None = None
) -> tuple[Mesh, MeshReport]:
    """Remove connected pieces with fewer than ``min_component`` × the largest piece's faces
    (flecks of noise, sheets invented behind thin parts) and degenerate faces; decimate to
    ``target_faces`` by quadric edge collapse (MeshLab) if given; report the holes and
    whether the result is watertight."""
    F = mesh.faces
    good = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
    changed = not good.all()
    if changed:
        mesh = keep_faces(mesh, good)
    topo = topology(mesh)
    before = topo.components
    if before > 1:
        sizes = np.bincount(topo.labels)
        keep = sizes[topo.labels] >= min_component * sizes.max()
        mesh = keep_faces(mesh, keep)
        changed = True
    if target_faces and len(mesh.faces) > target_faces:
        ms = _meshset(mesh)
        ms.meshing_decimation_quadric_edge_collapse(
            targetfacenum=int(target_faces), preservenormal=True, preservetopology=True
        )
        mesh = Mesh.from_meshlab(ms.current_mesh(), colors=mesh.colors is not None)
        changed = True
    if changed:
        mesh.normals = vertex_normals(mesh.vertices, mesh.faces)
        topo = topology(mesh)
    elif mesh.normals is None:
        mesh.normals = vertex_normals(mesh.vertices, mesh.faces)
    report = MeshReport(
        components=before,
        removed=before - topo.components,
        holes=topo.holes,
        boundary_edges=topo.boundary_edges,
        watertight=topo.watertight,
        faces=len(mesh.faces),
    )
    return mesh, report


def distances_to_mesh(points: np.ndarray, mesh: Mesh, candidates: int = 8) -> np.ndarray:
    """Unsigned distance of each point (N×3) to the surface of ``mesh``: the exact distance
    to each of the ``candidates`` faces whose centroids are nearest (projection inside the
    triangle, else the nearest edge), the smallest kept. Exact where faces are small next to
    the distance (scan models; the ground-truth bunny's faces are ~1.5 mm); chunked."""
    from scipy.spatial import cKDTree

    if not len(mesh.faces):
        raise RegistrationError("distances need a mesh with faces")
    V, F = mesh.vertices, mesh.faces
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    tree = cKDTree((a + b + c) / 3.0)
    k = min(candidates, len(F))
    out = np.empty(len(points))
    for start in range(0, len(points), 100_000):
        p = np.asarray(points[start : start + 100_000], float)
        _, idx = tree.query(p, k=k)
        idx = idx.reshape(len(p), k)
        d2 = _point_triangle_sq(p[:, None, :], a[idx], b[idx], c[idx])
        out[start : start + len(p)] = np.sqrt(d2.min(axis=1))
    return out


def _point_triangle_sq(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Squared distance from points to triangles (broadcast …×3)."""
    ab, ac = b - a, c - a
    n = np.cross(ab, ac)
    nn = np.einsum("...j,...j->...", n, n)
    ap = p - a
    # Barycentric coordinates of the projection onto the plane.
    d00 = np.einsum("...j,...j->...", ab, ab)
    d01 = np.einsum("...j,...j->...", ab, ac)
    d11 = np.einsum("...j,...j->...", ac, ac)
    d20 = np.einsum("...j,...j->...", ap, ab)
    d21 = np.einsum("...j,...j->...", ap, ac)
    den = np.where(nn > 0, d00 * d11 - d01 * d01, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    inside = (v >= 0) & (w >= 0) & (v + w <= 1) & (nn > 0)
    plane = np.einsum("...j,...j->...", ap, n) ** 2 / np.where(nn > 0, nn, 1.0)

    def segment(q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        e = q1 - q0
        ee = np.einsum("...j,...j->...", e, e)
        t = np.clip(np.einsum("...j,...j->...", p - q0, e) / np.where(ee > 0, ee, 1.0), 0, 1)
        r = p - (q0 + t[..., None] * e)
        return np.einsum("...j,...j->...", r, r)

    edges = np.minimum(np.minimum(segment(a, b), segment(b, c)), segment(c, a))
    return np.where(inside, plane, edges)


def surface_samples(mesh: Mesh, count: int, seed: int = 0) -> np.ndarray:
    """``count`` points drawn uniformly by area on the mesh's faces (count×3)."""
    rng = np.random.default_rng(seed)
    a, b, c = (mesh.vertices[mesh.faces[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if not area.sum() > 0:
        raise RegistrationError("the mesh has no area to sample")
    face = rng.choice(len(area), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return w[:, :1] * a[face] + w[:, 1:2] * b[face] + w[:, 2:] * c[face]
