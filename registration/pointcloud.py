"""The point cloud that registration works on, built from a range map or a PLY file.

Lengths are in the unit of the input (slscan writes millimetres; the Stanford scans are in
metres): every default size in registration is a multiple of the cloud's measured point
spacing, never an absolute length.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..errors import SlscanError
from ..triangulate.ply import PlyError, read_ply
from ..triangulate.rangemap import RangeMap
from ..triangulate.rig import Device
from .transforms import mean_point, row_norms


class RegistrationError(SlscanError):
    """Input that registration cannot work with (empty, too small, degenerate, …)."""


@dataclass
class OrganisedGrid:
    """The organised view a cloud came from, for projective association: the camera model
    and the full-resolution ``H×W×3`` points and normals in the cloud's own frame (NaN where
    empty)."""

    camera: Device
    points: np.ndarray
    normals: np.ndarray
    mask: np.ndarray


@dataclass
class PointCloud:
    """N points with optional normals, colours and weights.

    Attributes:
        points: N×3 float64.
        normals: N×3 unit normals (oriented towards the sensor for scans) or None.
        colors: N×3 uint8 or None.
        weights: N float in [0, 1] (the decoder's confidence for slscan scans) or None.
        spacing: typical distance between neighbouring points (median nearest-neighbour
            distance of the full-resolution scan), the unit of every default size.
        grid: the organised view, when the cloud came from a range map with a camera.
        boundary: N bool, points on the edge of the scanned region (range-map borders and
            holes); None where unknown.
        pixels: N×2 int (row, column) of each point in its organised grid, for pictures;
            None for unorganised clouds (and after downsampling).
        grid_shape: (rows, columns) of that grid.
        name: where the cloud came from (file name), for messages.
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    weights: np.ndarray | None = None
    spacing: float = 0.0
    grid: OrganisedGrid | None = None
    boundary: np.ndarray | None = None
    pixels: np.ndarray | None = None
    grid_shape: tuple[int, int] | None = None
    name: str = "cloud"

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        finite = np.all(np.isfinite(self.points), axis=1)
        if not finite.all():
            self._keep(finite)
        if self.spacing <= 0 and len(self.points) >= 2:
            self.spacing = measure_spacing(self.points)

    def _keep(self, keep: np.ndarray) -> None:
        self.points = self.points[keep]
        for attr in ("normals", "colors", "weights", "boundary", "pixels"):
            value = getattr(self, attr)
            if value is not None:
                setattr(self, attr, value[keep])

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, index: np.ndarray) -> PointCloud:
        """The points at ``index`` (indices or a boolean mask), with their attributes."""

        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[index]

        return replace(
            self,
            points=self.points[index],
            normals=pick(self.normals),
            colors=pick(self.colors),
            weights=pick(self.weights),
            boundary=pick(self.boundary),
            pixels=pick(self.pixels),
        )

    def transformed(self, T: np.ndarray) -> PointCloud:
        """The cloud carried by the 4×4 rigid transform ``T`` (the organised grid is dropped:
        it belongs to the original frame)."""
        R, t = T[:3, :3], T[:3, 3]
        normals = None if self.normals is None else self.normals @ R.T
        return replace(self, points=self.points @ R.T + t, normals=normals, grid=None)

    @property
    def centroid(self) -> np.ndarray:
        return mean_point(self.points)

    def require(self, minimum: int, what: str) -> None:
        if len(self) < minimum:
            raise RegistrationError(
                f"{self.name}: {len(self)} points, too few for {what} (need at least {minimum})"
            )

    def with_normals(self, k: int = 12) -> PointCloud:
        """This cloud with normals; estimated by PCA of ``k`` neighbours where missing and
        oriented towards the origin (the sensor of a scan in its own frame)."""
        if self.normals is not None:
            return self
        self.require(k, "normal estimation")
        return replace(self, normals=estimate_normals(self.points, k))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_rangemap(cls, rangemap: RangeMap, name: str = "range map") -> PointCloud:
        """The valid pixels of a range map, with its normals, colours, confidence as weights,
        boundary pixels and the organised grid (camera model) for projective association."""
        mask = rangemap.mask & np.all(np.isfinite(rangemap.normals), axis=-1)
        grid = OrganisedGrid(
            rangemap.camera,
            np.where(mask[..., None], rangemap.points, np.nan),
            np.where(mask[..., None], rangemap.normals, np.nan),
            mask,
        )
        return cls(
            rangemap.points[mask],
            rangemap.normals[mask],
            rangemap.colors[mask],
            np.clip(rangemap.confidence[mask], 0, 1).astype(np.float64),
            spacing=grid_spacing(grid.points, mask),
            grid=grid,
            boundary=_grid_boundary(mask)[mask],
            pixels=np.argwhere(mask),
            grid_shape=mask.shape,
            name=name,
        )

    @classmethod
    def from_ply(cls, path: str | Path) -> PointCloud:
        """A PLY point cloud or mesh. Normals and colours are kept; a ``confidence`` scalar
        becomes the weights; a range scan's ``range_grid`` (Stanford's format) gives normals,
        spacing and boundary from grid neighbours."""
        path = Path(path)
        ply = read_ply(path)
        if len(ply.points) == 0:
            raise RegistrationError(f"{path}: the PLY file has no points")
        weights = ply.scalars.get("confidence")
        normals = ply.normals
        if normals is not None:
            norm = np.linalg.norm(normals, axis=1)
            normals = normals / np.where(norm > 0, norm, 1)[:, None]
            if np.mean(norm > 0.5) < 0.9:
                normals = None  # zeros: written without normals
        cloud = cls(
            ply.points,
            normals,
            None if ply.colors is None else ply.colors.astype(np.uint8),
            None if weights is None else np.clip(np.nan_to_num(weights), 0, 1),
            name=path.name,
        )
        if ply.range_grid is not None:
            cols, rows = ply.obj_info("num_cols"), ply.obj_info("num_rows")
            if cols is None or rows is None or int(cols) * int(rows) != len(ply.range_grid):
                raise PlyError(f"{path}: range_grid does not match num_cols × num_rows")
            _attach_range_grid(cloud, ply.range_grid.reshape(int(rows), int(cols)))
        return cloud

    @classmethod
    def load(cls, path: str | Path) -> PointCloud:
        """A ``.ply`` file or a range-map ``.npz`` (``slscan reconstruct --out scan.npz``)."""
        path = Path(path)
        if path.is_dir():
            raise RegistrationError(f"{path} is a folder: give the scan files (e.g. {path}/*.ply)")
        if not path.is_file():
            raise RegistrationError(f"scan not found: {path}")
        if path.suffix.lower() == ".npz":
            return cls.from_rangemap(RangeMap.load_npz(path), name=path.name)
        if path.suffix.lower() == ".ply":
            return cls.from_ply(path)
        raise RegistrationError(f"{path}: scans are .ply files or range-map .npz files")


def spacing_outliers(clouds: list[PointCloud], names: list[str] | None = None) -> list[str]:
    """A warning for each scan whose point spacing differs from the scans' median by more
    than 20×: likely another length unit (metres against millimetres)."""
    names = names or [c.name for c in clouds]
    median = float(np.median([c.spacing for c in clouds]))
    return [
        f"{n}: point spacing {c.spacing:.3g} against the scans' median {median:.3g} — are the "
        "scans in different length units (mm and m)?"
        for c, n in zip(clouds, names, strict=True)
        if c.spacing > 20 * median or c.spacing < median / 20
    ]


# ---------------------------------------------------------------------- geometry helpers
def measure_spacing(points: np.ndarray, samples: int = 2000, seed: int = 0) -> float:
    """Median nearest-neighbour distance, from a random subset of the points."""
    if len(points) < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(points), min(samples, len(points)), replace=False)
    d, _ = cKDTree(points).query(points[pick], k=2)
    d = d[:, 1]
    d = d[d > 0]
    return float(np.median(d)) if len(d) else 0.0


def estimate_normals(
    points: np.ndarray, k: int = 12, viewpoint: np.ndarray | None = None
) -> np.ndarray:
    """Unit normals by PCA of each point's ``k`` nearest neighbours (smallest eigenvector of
    the covariance), oriented towards ``viewpoint`` (default the origin)."""
    k = min(k, len(points))
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx]
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    view = np.zeros(3) if viewpoint is None else viewpoint
    flip = np.sum(normals * (view - points), axis=1) < 0
    normals[flip] *= -1
    return normals


def voxel_downsample(cloud: PointCloud, voxel: float) -> PointCloud:
    """One point per occupied cube of side ``voxel``: the mean of its points, with mean
    (renormalised) normals and colours, the largest weight, and boundary if any point is."""
    if voxel <= 0 or len(cloud) == 0:
        return cloud
    P = cloud.points
    low = np.array([P[:, k].min() for k in range(3)])  # see transforms.row_norms
    keys = np.floor((P - low) * (1.0 / voxel)).astype(np.int64)
    dims = np.array([keys[:, k].max() for k in range(3)]) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    uniq, inverse = np.unique(flat, return_inverse=True)
    n = len(uniq)
    count = np.bincount(inverse, minlength=n).astype(np.float64)

    def mean(values: np.ndarray) -> np.ndarray:
        out = np.empty((n, values.shape[1]))
        for c in range(values.shape[1]):
            out[:, c] = np.bincount(inverse, values[:, c], minlength=n)
        return out / count[:, None]

    normals = None
    if cloud.normals is not None:
        normals = mean(cloud.normals)
        norm = row_norms(normals)
        normals /= np.where(norm > 0, norm, 1)[:, None]
    colors = None if cloud.colors is None else mean(cloud.colors.astype(float)).astype(np.uint8)
    weights = None
    if cloud.weights is not None:
        weights = np.zeros(n)
        np.maximum.at(weights, inverse, cloud.weights)
    boundary = None
    if cloud.boundary is not None:
        boundary = np.bincount(inverse, cloud.boundary.astype(float), minlength=n) > 0
    return replace(
        cloud,
        points=mean(cloud.points),
        normals=normals,
        colors=colors,
        weights=weights,
        boundary=boundary,
        pixels=None,
        grid_shape=None,
    )


def grid_spacing(grid_points: np.ndarray, mask: np.ndarray) -> float:
    """Median distance between horizontally adjacent valid grid points."""
    both = mask[:, 1:] & mask[:, :-1]
    if not both.any():
        return 0.0
    d = np.linalg.norm(grid_points[:, 1:][both] - grid_points[:, :-1][both], axis=1)
    return float(np.median(d))


def _grid_boundary(mask: np.ndarray) -> np.ndarray:
    """Valid pixels with an invalid (or out-of-image) 4-neighbour."""
    padded = np.pad(mask, 1, constant_values=False)
    inner = padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    return mask & ~inner


def _attach_range_grid(cloud: PointCloud, grid_index: np.ndarray) -> None:
    """Normals, spacing and boundary of a scan from its ``rows×cols`` vertex-index grid."""
    mask = grid_index >= 0
    P = np.full((*grid_index.shape, 3), np.nan)
    P[mask] = cloud.points[grid_index[mask]]
    spacing = min(grid_spacing(P, mask), grid_spacing(P.transpose(1, 0, 2), mask.T))
    normals = _grid_normals(P, mask, 4 * spacing)
    ok = np.all(np.isfinite(normals), axis=-1) & mask
    n = np.full((len(cloud), 3), np.nan)
    n[grid_index[ok]] = normals[ok]
    missing = ~np.all(np.isfinite(n), axis=1)
    if missing.any():  # isolated grid points: PCA of their neighbours instead
        n[missing] = estimate_normals(cloud.points, 12)[missing]
    # One orientation rule for every scan of a scanner: the grid's cross product, made to face
    # the sensor side on average.
    cloud.normals = n
    boundary = np.zeros(len(cloud), bool)
    boundary[grid_index[_grid_boundary(mask)]] = True
    cloud.boundary = boundary
    cloud.spacing = spacing
    pixels = np.zeros((len(cloud), 2), np.int64)
    pixels[grid_index[mask]] = np.argwhere(mask)
    cloud.pixels = pixels
    cloud.grid_shape = grid_index.shape


def _grid_normals(P: np.ndarray, mask: np.ndarray, max_step: float) -> np.ndarray:
    """Normals from central differences of an organised point grid (one-sided at holes and at
    steps longer than ``max_step``), NaN where undefined."""

    def tangent(axis: int) -> np.ndarray:
        fwd = np.roll(P, -1, axis=axis) - P
        bwd = P - np.roll(P, 1, axis=axis)
        ok_f = np.linalg.norm(fwd, axis=-1) < max_step
        ok_b = np.linalg.norm(bwd, axis=-1) < max_step
        edge = [slice(None)] * 2
        edge[axis] = -1
        ok_f[tuple(edge)] = False
        edge[axis] = 0
        ok_b[tuple(edge)] = False
        return np.where(ok_f[..., None], np.nan_to_num(fwd), 0) + np.where(
            ok_b[..., None], np.nan_to_num(bwd), 0
        )

    n = np.cross(tangent(0), tangent(1))
    norm = np.linalg.norm(n, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm[..., None]
    n[~(mask & (norm > 0))] = np.nan
    return n
