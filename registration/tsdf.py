"""Volumetric fusion: a truncated signed distance volume (Curless & Levoy 1996) in sparse
blocks, integrated from range maps, with the surface extracted by marching cubes.

Only blocks of 8³ voxels that a surface passes near are allocated, so memory grows with the
surface area, not with the bounding box. Each voxel keeps the weighted mean of the signed
distance to every view's surface, truncated to ±``truncation``: the distance to the
tangent plane of the range-map point its centre projects onto (first order, so the nearest
pixel suffices), positive in front of the surface. Weights are the decoder's confidence ×
the viewing cosine / σ² (the depth variance the decoder predicts, where known), tapering to
zero over the truncation band behind the surface, as Curless & Levoy's ramp does.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..triangulate.lens import project
from ..triangulate.rangemap import RangeMap
from .mesh import Mesh, vertex_normals
from .pointcloud import RegistrationError
from .transforms import apply, invert, rotate

BLOCK = 8
Progress = Callable[[str, int, int], None]


class VolumeTooLarge(RegistrationError):
    """The band of voxels around the surface would not fit the memory allowed."""


@dataclass
class TSDFVolume:
    """A sparse TSDF volume in the common frame.

    Attributes:
        voxel: voxel side (the scans' unit).
        truncation: the band half-width (default 4 voxels).
        max_bytes: the memory allowed for the blocks; allocation beyond it raises
            :class:`VolumeTooLarge` with the size needed and a voxel size that fits.
        colors: keep a colour per voxel (3 float32 more per voxel).
        carve: let every view update every allocated block, so free space seen in front of
            a surface votes against it (space carving; slower); by default a view updates
            only the blocks of its own band.
    """

    voxel: float
    truncation: float = 0.0
    max_bytes: int = 2 << 30
    colors: bool = True
    carve: bool = False

    def __post_init__(self) -> None:
        if not self.voxel > 0:
            raise RegistrationError(f"the voxel size must be positive, got {self.voxel}")
        self.truncation = self.truncation or 4.0 * self.voxel
        self.count = 0  # blocks allocated; the arrays below hold room for more
        self._codes = np.zeros(0, np.int64)  # block codes in allocation order
        self._sorted = np.zeros(0, np.int64)  # the codes sorted, for lookups
        self._slot = np.zeros(0, np.int64)  # the block index of each sorted code
        self._coords = np.zeros((0, 3), np.int64)
        self._tsdf = np.zeros((0, BLOCK**3), np.float32)
        self._weight = np.zeros((0, BLOCK**3), np.float32)
        self._color = np.zeros((0, BLOCK**3, 3), np.float32)

    @property
    def coords(self) -> np.ndarray:
        """Block coordinates (B×3 int): block b covers voxels coords·8 … coords·8 + 7."""
        return self._coords[: self.count]

    @property
    def tsdf(self) -> np.ndarray:
        """B×512 truncated signed distance over the truncation (−1 … 1), C order in-block."""
        return self._tsdf[: self.count]

    @property
    def weight(self) -> np.ndarray:
        return self._weight[: self.count]

    @property
    def color(self) -> np.ndarray:
        return self._color[: self.count]

    @property
    def bytes_per_block(self) -> int:
        return BLOCK**3 * 4 * (2 + (3 if self.colors else 0)) + 32

    @property
    def nbytes(self) -> int:
        return self.count * self.bytes_per_block

    # ------------------------------------------------------------------ allocation
    @staticmethod
    def _code(c: np.ndarray) -> np.ndarray:
        """Block coordinates (±2²⁰) to one sortable int64."""
        c = c + (1 << 20)
        return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]

    def _allocate(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Allocate the blocks holding the surface points and their offsets ± truncation
        along the normal (the band each point fills); returns those blocks' indices."""
        side = BLOCK * self.voxel
        probes = [points]
        for s in (-1.0, -0.5, 0.5, 1.0):
            probes.append(points + s * self.truncation * normals)
        c = np.floor(np.concatenate(probes) / side).astype(np.int64)
        band = np.unique(self._code(c))
        pos = np.searchsorted(self._sorted, band)
        known = pos < len(self._sorted)
        known[known] = self._sorted[pos[known]] == band[known]
        new = band[~known]
        if len(new):
            self._grow(new)
        pos = np.searchsorted(self._sorted, band)
        return self._slot[pos]

    def _grow(self, new: np.ndarray) -> None:
        """Append blocks (codes ``new``, zeroed), doubling the arrays' room when full."""
        total = (self.count + len(new)) * self.bytes_per_block
        if total > self.max_bytes:
            factor = (total / self.max_bytes) ** 0.5
            raise VolumeTooLarge(
                f"the TSDF band would need {total / 2**30:.2f} GiB at a voxel of "
                f"{self.voxel:.4g} (allowed {self.max_bytes / 2**30:.2f} GiB): use a voxel of "
                f"at least {self.voxel * factor * 1.1:.3g}, or allow more memory"
            )
        need = self.count + len(new)
        if need > len(self._codes):
            room = max(need, 2 * len(self._codes), 256)
            for name in ("_codes", "_coords", "_tsdf", "_weight") + (
                ("_color",) if self.colors else ()
            ):
                old = getattr(self, name)
                grown = np.zeros((room, *old.shape[1:]), old.dtype)
                grown[: self.count] = old[: self.count]
                setattr(self, name, grown)
        sl = slice(self.count, need)
        self._codes[sl] = new
        self._coords[sl] = np.stack(
            [(new >> 42) & 0x1FFFFF, (new >> 21) & 0x1FFFFF, new & 0x1FFFFF], axis=1
        ) - (1 << 20)
        self.count = need
        codes = self._codes[:need]
        self._slot = np.argsort(codes, kind="stable")
        self._sorted = codes[self._slot]

    # ------------------------------------------------------------------ integration
    def integrate(self, rangemap: RangeMap, pose: np.ndarray, chunk: int = 512) -> None:
        """Add one range map, whose camera-frame points ``pose`` carries into the common
        frame."""
        mask = rangemap.mask & np.all(np.isfinite(rangemap.normals), axis=-1)
        if not mask.any():
            return
        pts_cam = rangemap.points
        nrm_cam = rangemap.normals
        band = self._allocate(apply(pose, pts_cam[mask]), rotate(pose, nrm_cam[mask]))
        todo = np.arange(self.count) if self.carve else band
        cam = rangemap.camera
        H, W = mask.shape
        to_cam = invert(pose)
        conf = np.where(mask, np.clip(rangemap.confidence, 0, 1), 0).astype(np.float64)
        sigma = rangemap.sigma
        if sigma is not None and np.isfinite(sigma[mask]).any():
            s = np.where(mask & np.isfinite(sigma), sigma, np.nanmedian(sigma[mask]))
            s = np.maximum(s, 0.25 * np.nanmedian(sigma[mask]))
            conf = conf / (s / np.nanmedian(s[mask])) ** 2  # relative 1/σ²
        ray = pts_cam / np.maximum(np.linalg.norm(pts_cam, axis=-1, keepdims=True), 1e-12)
        cos = np.abs(np.einsum("hwj,hwj->hw", np.nan_to_num(ray), np.nan_to_num(nrm_cam)))
        pixel_weight = np.where(mask, conf * np.maximum(cos, 0.05), 0.0)
        grey = rangemap.colors.astype(np.float32)
        offsets = self._voxel_offsets()
        for start in range(0, len(todo), chunk):
            blocks = todo[start : start + chunk]
            centres = (self.coords[blocks, None, :] * BLOCK + offsets) * self.voxel
            centres = centres.reshape(-1, 3) + 0.5 * self.voxel
            local = apply(to_cam, centres)
            front = local[:, 2] > 1e-9
            uv = np.full((len(local), 2), -1.0)
            uv[front] = project(local[front], cam)
            col = np.round(uv[:, 0]).astype(np.int64)
            row = np.round(uv[:, 1]).astype(np.int64)
            ok = front & (col >= 0) & (col < W) & (row >= 0) & (row < H)
            flat = np.where(ok, row * W + col, 0)
            ok &= mask.ravel()[flat]
            if not ok.any():
                continue
            idx = np.flatnonzero(ok)
            p = pts_cam.reshape(-1, 3)[flat[idx]]
            n = nrm_cam.reshape(-1, 3)[flat[idx]]
            sdf = np.einsum("ij,ij->i", local[idx] - p, n)
            near = sdf > -self.truncation
            idx, sdf = idx[near], sdf[near]
            w = pixel_weight.ravel()[flat[idx]]
            w = np.where(sdf < 0, w * (1.0 + sdf / self.truncation), w)  # the ramp behind
            sdf = np.minimum(sdf, self.truncation) / self.truncation
            tsdf = self.tsdf[blocks].reshape(-1)
            weight = self.weight[blocks].reshape(-1)
            total = weight[idx] + w
            good = total > 0
            idx, sdf, w, total = idx[good], sdf[good], w[good], total[good]
            tsdf[idx] = (weight[idx] * tsdf[idx] + w * sdf) / total
            if self.colors:
                color = self.color[blocks].reshape(-1, 3)
                g = grey.reshape(-1, 3)[flat[idx]]
                color[idx] = (weight[idx, None] * color[idx] + w[:, None] * g) / total[:, None]
                self.color[blocks] = color.reshape(-1, BLOCK**3, 3)
            weight[idx] = total
            self.tsdf[blocks] = tsdf.reshape(-1, BLOCK**3)
            self.weight[blocks] = weight.reshape(-1, BLOCK**3)

    @staticmethod
    def _voxel_offsets() -> np.ndarray:
        r = np.arange(BLOCK)
        return np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)

    # ------------------------------------------------------------------ extraction
    def extract(self, min_weight: float | None = None, group: int = 12) -> Mesh:
        """The zero level set by marching cubes (Lewiner's, scikit-image), run over groups of
        ``group``³ blocks at a time (bounded memory), only where all eight corners of a cube
        have a weight above ``min_weight``; vertices shared by neighbouring groups merged.

        ``min_weight`` defaults to a tenth of the median voxel weight: voxels that only the
        tail of a ramp behind a surface, or a grazing view, has touched carry the TSDF's
        typical artefacts (sheets behind thin parts, frayed borders). On the simulated
        turntable bunny they put 5 % of the surface more than 1 mm off; above the threshold,
        0.03 %.
        """
        from skimage.measure import marching_cubes

        if not self.count:
            raise RegistrationError("the TSDF volume is empty: no range map had valid points")
        if min_weight is None:
            observed = self.weight[self.weight > 0]
            min_weight = 0.1 * float(np.median(observed)) if len(observed) else 0.0
        verts, faces, cols = [], [], []
        base = 0
        groups = np.unique(np.floor_divide(self.coords, group), axis=0)
        offsets = self._voxel_offsets()
        n = group * BLOCK + 1  # one more voxel: the cubes across the group's far faces
        for g in groups:
            lo_block = g * group
            hi = lo_block + group  # the next group's first blocks fill the extra voxel
            sel = np.flatnonzero(np.all((self.coords >= lo_block) & (self.coords <= hi), axis=1))
            vol = np.ones((n, n, n), np.float32)
            seen = np.zeros((n, n, n), bool)
            colr = np.zeros((n, n, n, 3), np.float32) if self.colors else None
            ijk = ((self.coords[sel] - lo_block) * BLOCK)[:, None, :] + offsets
            inside = np.all(ijk < n, axis=-1)
            i, j, k = ijk[inside].T
            vol[i, j, k] = self.tsdf[sel][inside]
            seen[i, j, k] = self.weight[sel][inside] > min_weight
            if colr is not None:
                colr[i, j, k] = self.color[sel][inside]
            # A cube is kept only if all eight corners were seen (marked at its lowest).
            cube = seen.copy()
            for axis in range(3):
                shifted = np.zeros_like(cube)
                sl = [slice(None)] * 3
                sl[axis] = slice(0, n - 1)
                src = [slice(None)] * 3
                src[axis] = slice(1, n)
                shifted[tuple(sl)] = cube[tuple(src)]
                cube &= shifted
            if not cube.any() or vol[seen].min() > 0 or vol[seen].max() < 0:
                continue
            try:
                # scikit-image marks a cube by its upper corner: cube [i-1, i] at index i.
                upper = np.zeros_like(cube)
                upper[1:, 1:, 1:] = cube[:-1, :-1, :-1]
                v, f, _, _ = marching_cubes(vol, 0.0, mask=upper)
            except (ValueError, RuntimeError):
                continue
            if not len(f):
                continue
            if colr is not None:
                vi = np.clip(np.round(v).astype(np.int64), 0, n - 1)
                cols.append(colr[vi[:, 0], vi[:, 1], vi[:, 2]])
            verts.append((v + lo_block * BLOCK + 0.5) * self.voxel)
            faces.append(f + base)
            base += len(v)
        if not faces:
            raise RegistrationError("the TSDF volume holds no surface (no zero crossing seen)")
        V = np.concatenate(verts)
        F = np.concatenate(faces)
        C = np.concatenate(cols) if cols else None
        V, F, C = _weld(V, F, C, 1e-6 * self.voxel)
        colors = None if C is None else np.clip(np.round(C), 0, 255).astype(np.uint8)
        return Mesh(V, F, vertex_normals(V, F), colors)


def _weld(
    V: np.ndarray, F: np.ndarray, C: np.ndarray | None, tol: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Merge vertices closer than ``tol`` (the copies at group seams), dropping faces that
    collapse."""
    keys = np.round(V / tol).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    F = inverse[F]
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    return V[first], F, None if C is None else C[first]


def integrate_all(
    rangemaps: list[RangeMap],
    poses: list[np.ndarray],
    voxel: float,
    truncation: float = 0.0,
    max_bytes: int = 2 << 30,
    progress: Progress | None = None,
) -> TSDFVolume:
    """A volume with every range map integrated at its pose."""
    if len(rangemaps) != len(poses):
        raise RegistrationError(f"{len(rangemaps)} range maps but {len(poses)} poses")
    volume = TSDFVolume(voxel, truncation, max_bytes)
    for k, (rm, pose) in enumerate(zip(rangemaps, poses, strict=True)):
        volume.integrate(rm, pose)
        if progress:
            progress("integrate TSDF", k + 1, len(rangemaps))
    return volume
