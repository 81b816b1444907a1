"""Exact per-pixel ground truth of a simulated view."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..npz_file import save_npz


@dataclass
class GroundTruth:
    """What the virtual camera's pixel centres see, exactly.

    All maps are ``H×W`` (points and normals ``H×W×3``), float maps NaN where undefined.

    Attributes:
        u, v: continuous projector column and row of the surface point (NaN where not lit).
        depth: z of the surface point in the camera frame, mm (NaN where nothing is hit).
        points: surface points in the camera frame, mm.
        normals: unit surface normals in the camera frame, facing the camera.
        hit_mask: the pixel-centre ray hits a surface.
        lit_mask: that surface point is inside the projector frustum, faces it, and is not in
            its shadow.
        pose: 4×4 camera-to-world transform of this view (identity for a single view).
        mixed_mask: the pixel's footprint straddles a depth discontinuity (its sub-samples
            lie on surfaces more than 3 mm apart, or partly miss): a mixed pixel, whose light
            comes from two surfaces.
    """

    u: np.ndarray
    v: np.ndarray
    depth: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    hit_mask: np.ndarray
    lit_mask: np.ndarray
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    mixed_mask: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.mixed_mask is None:
            self.mixed_mask = np.zeros_like(self.hit_mask)

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape  # type: ignore[return-value]

    @property
    def world_points(self) -> np.ndarray:
        """Surface points in the world frame, ``H×W×3``."""
        return self.points @ self.pose[:3, :3].T + self.pose[:3, 3]

    def save(self, path: str | Path) -> None:
        """Write ``ground_truth.npz``: u, v, depth (float64), points, world_points, normals
        (float32, ~3e-5 mm resolution at 500 mm), hit_mask, lit_mask, pose.

        Compressed at the fastest zlib level: NaN backgrounds shrink, and a full-resolution
        capture's ground truth writes in about a second.
        """
        arrays = {
            "u": self.u,
            "v": self.v,
            "depth": self.depth,
            "points": self.points.astype(np.float32),
            "world_points": self.world_points.astype(np.float32),
            "normals": self.normals.astype(np.float32),
            "hit_mask": self.hit_mask,
            "lit_mask": self.lit_mask,
            "mixed_mask": self.mixed_mask,
            "pose": self.pose,
        }
        save_npz(path, arrays, compress_level=1)

    @classmethod
    def load(cls, path: str | Path) -> GroundTruth:
        with np.load(path) as z:
            return cls(
                u=z["u"],
                v=z["v"],
                depth=z["depth"],
                points=z["points"].astype(np.float64),
                normals=z["normals"].astype(np.float64),
                hit_mask=z["hit_mask"],
                mixed_mask=z["mixed_mask"] if "mixed_mask" in z else None,
                lit_mask=z["lit_mask"],
                pose=z["pose"],
            )
