"""Range maps: organised ``H×W`` point maps of one view, with normals, colours and a mask."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..decode.correspondence import Correspondence
from ..errors import SlscanError
from ..npz_file import save_npz
from . import outliers
from .outliers import neighbours_close, reject_outliers_with_continuity
from .ply import vertex_dtype, write_ply, write_ply_vertex_blocks
from .rig import Device, Rig
from .triangulation import (
    ray_plane_sigma,
    triangulate_optimal,
    triangulate_ray_plane,
    triangulate_ray_ray,
)

METHODS = ("auto", "ray-ray", "midpoint", "ray-plane")
# A scan's PLY vertex scalars: ``quality`` repeats the confidence, the one vertex scalar
# MeshLab and pymeshlab read (they skip other float properties, such as ``sigma``).
PLY_SCALARS = ["confidence", "sigma", "quality"]
PLY_BLOCK_PIXELS = 1 << 20  # pixels whose PLY records are filled and written at once
_NPZ_FIELDS = ("points", "normals", "colors", "mask", "confidence", "camera_matrix")
_NPZ_FIELDS += ("camera_distortion", "camera_size")


class RangeMapError(SlscanError):
    """A range-map file that cannot be read."""


@dataclass
class RangeMap:
    """One view's surface, organised on the camera's pixel grid (camera frame, mm).

    Attributes:
        points: ``H×W×3`` float64, NaN where invalid.
        normals: ``H×W×3`` unit normals facing the camera, NaN where unknown.
        colors: ``H×W×3`` uint8 (grey texture from the white frame, or black).
        mask: ``H×W`` bool.
        confidence: ``H×W`` float32 decoder confidence (0 where invalid).
        camera: the camera model that made the map (K, distortion, size): meshing sizes the
            pixel footprint from its focal length, projective association and volumetric
            fusion project into it.
        sigma: ``H×W`` float32 standard deviation of each point along its camera ray, mm,
            propagated from the decoder's predicted σ of the projector coordinates (NaN where
            invalid or unknown).
        rejected: ``H×W`` bool, triangulated points removed as flying pixels or isolated.
    """

    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    mask: np.ndarray
    confidence: np.ndarray
    camera: Device
    sigma: np.ndarray | None = None
    rejected: np.ndarray | None = None

    def __post_init__(self) -> None:
        h, w = self.mask.shape
        if self.points.shape != (h, w, 3) or self.camera.size != (w, h):
            raise SlscanError(
                f"range map of {w}x{h} pixels does not match its arrays {self.points.shape} "
                f"or its camera of {self.camera.width}x{self.camera.height}"
            )

    @property
    def fx(self) -> float:
        """The camera focal length, px."""
        return self.camera.fx

    @property
    def depth(self) -> np.ndarray:
        return self.points[..., 2]

    @property
    def count(self) -> int:
        return int(self.mask.sum())

    @classmethod
    def from_correspondence(
        cls,
        rig: Rig,
        corr: Correspondence,
        method: str = "auto",
        max_edge_ratio: float = 8.0,
        reject: bool = True,
        min_component: int = 20,
    ) -> RangeMap:
        """Triangulate a correspondence through a rig.

        Args:
            method: ``ray-ray`` (reprojection-optimal, needs u and v), ``midpoint`` (ray–ray
                midpoint), ``ray-plane`` (u only) or ``auto`` (ray-ray when the codec decoded
                both axes, else ray-plane).
            max_edge_ratio: depth discontinuity threshold for normals, meshing and flying
                pixels, in pixel footprints (see :func:`grid_faces`).
            reject: remove flying pixels and components smaller than ``min_component``
                pixels (see :mod:`slscan.triangulate.outliers`).
        """
        if method not in METHODS:
            raise SlscanError(f"unknown triangulation method {method!r}; use one of {METHODS}")
        has_u, has_v = corr.has_u, corr.has_v  # (each a pass over the map)
        if method == "auto":
            method = "ray-ray" if has_u and has_v else "ray-plane"
        if method in ("ray-ray", "midpoint") and not (has_u and has_v):
            raise SlscanError(
                f"{method} triangulation needs projector columns and rows (u and v); this "
                "codec decoded only one axis: use --method ray-plane"
            )
        if method == "ray-ray":
            points, sigma = triangulate_optimal(
                rig, corr.u, corr.v, corr.mask, corr.sigma_u, corr.sigma_v
            )
        elif method == "midpoint":
            points = triangulate_ray_ray(rig, corr.u, corr.v, corr.mask)
            sigma = np.full(corr.mask.shape, np.nan)
        else:
            if not has_u:
                raise SlscanError("ray-plane triangulation needs projector columns (u)")
            points = triangulate_ray_plane(rig, corr.u, corr.mask)
            sigma = ray_plane_sigma(rig, corr.u, corr.mask, points, corr.sigma_u)
        if corr.sigma_u is None:
            sigma = None  # no decoder σ: no calibrated uncertainty
        if outliers.compiled():
            return cls._finish_compiled(
                rig, corr, points, sigma, max_edge_ratio, reject, min_component
            )
        finite = np.isfinite(points)  # (an all() over the last axis of 3 is 4× slower)
        mask = finite[..., 0] & finite[..., 1] & finite[..., 2]
        rejected = np.zeros_like(mask)
        edges = None
        if reject:
            keep, edges = reject_outliers_with_continuity(
                points, mask, rig.camera.fx, max_edge_ratio, min_component
            )
            rejected = mask & ~keep
            mask = keep
            points[rejected] = np.nan  # the triangulation's own array
        if sigma is None:
            sigma = np.full(mask.shape, np.nan)
        sigma = np.where(mask, sigma, np.nan).astype(np.float32)
        if corr.white is not None:
            grey = np.clip(np.nan_to_num(corr.white) * 255, 0, 255).astype(np.uint8)
            colors = np.repeat(grey[..., None], 3, axis=-1)
        else:
            colors = np.zeros(points.shape, np.uint8)
        confidence = np.where(mask, corr.confidence, 0).astype(np.float32)
        normals = grid_normals(points, mask, rig.camera.fx, max_edge_ratio, edges)
        return cls(points, normals, colors, mask, confidence, rig.camera, sigma, rejected)

    @classmethod
    def _finish_compiled(
        cls,
        rig: Rig,
        corr: Correspondence,
        points: np.ndarray,
        sigma: np.ndarray | None,
        max_edge_ratio: float,
        reject: bool,
        min_component: int,
    ) -> RangeMap:
        """:meth:`from_correspondence`'s products after the triangulation by the compiled
        grid kernels: the finite points, rejection, and σ, colours and confidence in one pass
        (the NumPy lines above are its reference)."""
        kernels = outliers._kernels
        triangulated = kernels.finite_points(points)
        keep, edges = triangulated, None
        if reject:
            keep, edges = reject_outliers_with_continuity(
                points, triangulated, rig.camera.fx, max_edge_ratio, min_component
            )
        if sigma is None:
            sigma = np.full(triangulated.shape, np.nan)
        white = corr.white if corr.white is not None else np.zeros((0, 0), np.float32)
        rejected, sigma32, colors, confidence = kernels.finish_map(
            points, triangulated, keep, sigma, white, corr.confidence
        )
        normals = grid_normals(points, keep, rig.camera.fx, max_edge_ratio, edges)
        return cls(points, normals, colors, keep, confidence, rig.camera, sigma32, rejected)

    def save_npz(self, path: str | Path) -> None:
        """The organised map as ``.npz`` (written to a temporary file, then renamed): ``points``
        (float32, mm), ``normals``, ``colors``, ``mask``, ``confidence``, ``sigma``,
        ``rejected``, and the camera's ``camera_matrix`` (3×3), ``camera_distortion`` (5),
        ``camera_size`` (width, height)."""
        path = Path(path)
        arrays = {
            "format": np.array("slscan-rangemap-1"),
            "points": self.points.astype(np.float32),
            "normals": self.normals.astype(np.float32),
            "colors": self.colors,
            "mask": self.mask,
            "confidence": self.confidence.astype(np.float32),
            "camera_matrix": self.camera.K,
            "camera_distortion": self.camera.dist,
            "camera_size": np.array(self.camera.size),
        }
        if self.sigma is not None:
            arrays["sigma"] = self.sigma.astype(np.float32)
        if self.rejected is not None:
            arrays["rejected"] = self.rejected
        save_npz(path, arrays, compress_level=6)  # (numpy.savez_compressed's level)

    @classmethod
    def load_npz(cls, path: str | Path) -> RangeMap:
        """Read a map written by :meth:`save_npz`.

        Raises:
            RangeMapError: the file is missing, not an npz, or lacks a field.
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise RangeMapError(f"range map not found: {path}") from None
        except (OSError, ValueError) as exc:
            raise RangeMapError(f"{path} is not a range-map .npz ({exc})") from None
        missing = [k for k in _NPZ_FIELDS if k not in data]
        if missing:
            raise RangeMapError(
                f"{path} is not a slscan range map: missing {', '.join(missing)} (write one "
                "with `slscan reconstruct CAPTURE --out scan.npz`)"
            )
        size = tuple(int(x) for x in data["camera_size"])
        camera = Device(data["camera_matrix"], data["camera_distortion"], size)
        mask = data["mask"].astype(bool)
        points = np.where(mask[..., None], data["points"].astype(np.float64), np.nan)
        try:
            return cls(
                points,
                data["normals"].astype(np.float64),
                data["colors"].astype(np.uint8),
                mask,
                data["confidence"].astype(np.float32),
                camera,
                data.get("sigma"),
                data["rejected"].astype(bool) if "rejected" in data else None,
            )
        except ValueError as exc:
            raise RangeMapError(f"{path}: {exc}") from None

    def _sigma_scalar(self) -> dict[str, np.ndarray]:
        if self.sigma is None:
            return {}
        return {"sigma": self.sigma[self.mask].astype(np.float32)}

    def faces(self, max_edge_ratio: float = 8.0) -> np.ndarray:
        """Triangles of the pixel grid that do not bridge depth discontinuities, ``F×3``
        flat pixel indices (row-major)."""
        return grid_faces(self.points, self.mask, self.fx, max_edge_ratio)

    def mesh_faces(self, max_edge_ratio: float = 8.0) -> np.ndarray:
        """:meth:`faces` as indices into the valid points, ``points[mask]`` (row-major)."""
        index = np.full(self.mask.shape, -1, dtype=np.int64)
        index[self.mask] = np.arange(self.count)
        return index.ravel()[self.faces(max_edge_ratio)]

    def save_ply(self, path: str | Path, mesh: bool = False, max_edge_ratio: float = 8.0) -> None:
        """Binary PLY: vertices with normals, colours, ``confidence`` and ``sigma`` (mm,
        NaN where unknown) scalar properties, and ``quality`` (the confidence again, which
        MeshLab and pymeshlab read as the vertex quality); ``mesh`` adds faces."""
        faces = self.mesh_faces(max_edge_ratio) if mesh else None
        if outliers.compiled() and self.sigma is not None:  # the records in one pass
            dtype = vertex_dtype(True, True, PLY_SCALARS)
            write_ply_vertex_blocks(path, dtype, self.count, self._records(dtype), faces)
            return
        write_ply(
            path,
            self.points[self.mask],
            normals=self.normals[self.mask],
            colors=self.colors[self.mask],
            scalars={  # PLY_SCALARS, σ where known
                "confidence": self.confidence[self.mask],
                **self._sigma_scalar(),
                "quality": self.confidence[self.mask],
            },
            faces=faces,
        )

    def _records(self, dtype: np.dtype) -> Iterator[np.ndarray]:
        """The PLY's vertex records of ``dtype`` (:func:`~slscan.triangulate.ply.vertex_dtype`
        with :data:`PLY_SCALARS`), filled by the compiled pass :data:`PLY_BLOCK_PIXELS` pixels'
        rows at a time: a 12-megapixel scan's 430 MB of records are never in memory whole."""
        mask = np.ascontiguousarray(self.mask)
        height, width = mask.shape
        rows_per_block = max(1, PLY_BLOCK_PIXELS // width)
        for start in range(0, height, rows_per_block):
            rows = slice(start, start + rows_per_block)
            vertex = np.empty(int(np.count_nonzero(mask[rows])), dtype)
            outliers._kernels.ply_vertices(
                self.points[rows],
                self.normals[rows],
                self.colors[rows],
                self.confidence[rows],
                self.sigma[rows],
                mask[rows],
                vertex,
            )
            yield vertex


def grid_faces(
    points: np.ndarray, mask: np.ndarray, fx: float, max_edge_ratio: float = 8.0
) -> np.ndarray:
    """Two triangles per 2×2 pixel cell whose edges are all shorter than ``max_edge_ratio``
    pixel footprints (``z / fx`` mm), so depth discontinuities are not bridged.

    Returns:
        ``F×3`` int64 flat pixel indices (row-major), counter-clockwise seen from the camera.
    """
    if outliers.compiled():
        pts = np.ascontiguousarray(points, dtype=np.float64)
        return outliers._kernels.grid_faces(
            pts, np.ascontiguousarray(mask), float(fx), float(max_edge_ratio)
        )
    H, W = mask.shape
    idx = np.arange(H * W).reshape(H, W)
    tl, tr = (slice(0, -1), slice(0, -1)), (slice(0, -1), slice(1, None))
    bl, br = (slice(1, None), slice(0, -1)), (slice(1, None), slice(1, None))
    r = max_edge_ratio
    e_top = neighbours_close(points, mask, tl, tr, fx, r)
    e_left = neighbours_close(points, mask, tl, bl, fx, r)
    e_diag = neighbours_close(points, mask, tr, bl, fx, r)
    e_bottom = neighbours_close(points, mask, bl, br, fx, r)
    e_right = neighbours_close(points, mask, tr, br, fx, r)
    # Image y points down, so (tl, bl, tr) is counter-clockwise as seen by the camera.
    first = e_top & e_left & e_diag
    second = e_diag & e_bottom & e_right
    f1 = np.stack([idx[tl][first], idx[bl][first], idx[tr][first]], axis=-1)
    f2 = np.stack([idx[tr][second], idx[bl][second], idx[br][second]], axis=-1)
    return np.concatenate([f1, f2]).astype(np.int64)


def grid_normals(
    points: np.ndarray,
    mask: np.ndarray,
    fx: float,
    max_edge_ratio: float = 8.0,
    edges: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Per-pixel normals from the cross product of central differences along x and y (one-sided
    at borders and discontinuities), oriented towards the camera; NaN where undefined.
    ``edges``: the :func:`~slscan.triangulate.outliers.continuity` of ``points`` and
    ``mask`` when already known (the compiled path uses it)."""
    if outliers.compiled():
        right, down = (
            edges if edges is not None else outliers.continuity(points, mask, fx, max_edge_ratio)
        )
        pts = np.ascontiguousarray(points, dtype=np.float64)
        return outliers._kernels.normals(pts, np.ascontiguousarray(mask), right, down)
    P = np.nan_to_num(points)

    def tangent(axis: int) -> tuple[np.ndarray, np.ndarray]:
        fwd = np.zeros_like(P)
        bwd = np.zeros_like(P)
        ok_f = np.zeros(mask.shape, bool)
        ok_b = np.zeros(mask.shape, bool)
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[axis], b[axis] = slice(0, -1), slice(1, None)
        a, b = tuple(a), tuple(b)
        edge = neighbours_close(points, mask, a, b, fx, max_edge_ratio)
        fwd[a] = P[b] - P[a]
        ok_f[a] = edge
        bwd[b] = P[b] - P[a]
        ok_b[b] = edge
        t = np.where(ok_f[..., None], fwd, 0) + np.where(ok_b[..., None], bwd, 0)
        return t, ok_f | ok_b

    tx, okx = tangent(1)
    ty, oky = tangent(0)
    n = np.cross(ty, tx)  # (down × right) points towards the camera for a facing surface
    norm = np.linalg.norm(n, axis=-1)
    ok = mask & okx & oky & (norm > 0)
    n = np.where(ok[..., None], n / np.where(norm > 0, norm, 1)[..., None], np.nan)
    flip = np.sum(np.nan_to_num(n) * P, axis=-1) > 0
    n[flip] *= -1
    return n
