"""What a registration returns, with every number defined."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class RegistrationResult:
    """The outcome of aligning a source cloud to a target cloud.

    Attributes:
        transformation: 4×4 rigid transform carrying source points into the target's frame.
        fitness: inlier fraction *of the source*: the share of the source points (after
            downsampling; all of them whatever the selection solved on, or a fixed random
            5000 of larger clouds) whose correspondence survives every rejection test at the
            final distance gate and pose. 1 means all of them lie on the target.
        inlier_rmse: RMS of the residual actually minimised, over the inliers, in the input's
            length unit: point-to-plane distance for point-to-plane (and its robust or sparse
            variants), point-to-point distance for point-to-point, the Mahalanobis length
            (scaled back to a length) for plane-to-plane.
        inliers: the number of inlier correspondences behind ``fitness`` and ``inlier_rmse``.
        iterations: iterations run, all distance-gate stages together.
        stop_reason: why it stopped: ``converged`` (the update fell below the tolerances at
            the last gate), ``max-iterations``, ``too-few-correspondences``.
        information: 6×6 Fisher information of the point-to-plane constraints at the
            solution, Σ JᵢᵀJᵢ with Jᵢ = [(pᵢ − c) × nᵢ, nᵢ] over the inliers, for a small
            rotation (rad) about ``center`` then a translation (length unit), in the
            target's frame; its inverse times ``point_to_plane_rmse``² is the covariance of
            the pose.
        center: the point c (target frame) about which ``information`` is taken: the
            centroid of the inliers.
        point_to_plane_rmse: RMS point-to-plane distance of the inliers, whatever the
            metric (comparable between edges of a multi-view registration).
        unconstrained: names of motion directions that the geometry does not fix (a plane
            leaves two translations and one rotation free; a cylinder one translation and
            one rotation), empty for a well-constrained pair. The pose along them is
            arbitrary: do not trust it.
        metric: the metric minimised.
        scale: uniform scale (1 unless point-to-point was asked to estimate it).
        history: inlier RMSE after each iteration.
    """

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    inliers: int
    iterations: int
    stop_reason: str
    information: np.ndarray
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    point_to_plane_rmse: float = float("nan")
    unconstrained: list[str] = field(default_factory=list)
    metric: str = "point-to-plane"
    scale: float = 1.0
    history: list[float] = field(default_factory=list)

    @property
    def converged(self) -> bool:
        return self.stop_reason == "converged"

    def summary(self) -> str:
        text = (
            f"fitness {self.fitness:.3f}, inlier RMSE {self.inlier_rmse:.4g} ({self.metric}), "
            f"{self.inliers} inliers, {self.iterations} iterations, {self.stop_reason}"
        )
        if self.unconstrained:
            text += f"; unconstrained: {', '.join(self.unconstrained)}"
        return text


def point_to_plane_jacobian(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """N×6 rows [p × n, n]: the derivative of the point-to-plane residual n·(Rp + t − q) with
    respect to a small rotation vector and translation at the identity."""
    return np.concatenate([np.cross(points, normals), normals], axis=1)


def unconstrained_directions(
    information: np.ndarray, lever: float, relative: float = 1e-3
) -> list[str]:
    """Motion directions whose information is below ``relative`` times the strongest one.

    Rotations are scaled by ``lever`` (the cloud's radius about its centroid) so that they
    compare with translations in length units; the matrix must be taken about the centroid.
    Each weak eigenvector is described as a rotation about, or a translation along, a unit
    axis in the frame of the matrix (whichever part dominates it).
    """
    S = np.diag([lever, lever, lever, 1.0, 1.0, 1.0])
    Sinv = np.linalg.inv(S)
    M = Sinv @ information @ Sinv
    vals, vecs = np.linalg.eigh(M)
    if vals[-1] <= 0:
        return ["all six (no constraints)"]
    weak = vals < relative * vals[-1]
    names: list[str] = []
    for k in np.flatnonzero(weak):
        v = vecs[:, k]
        rot, trans = v[:3], v[3:]
        kind, axis = (
            ("rotation about", rot) if rot @ rot > trans @ trans else ("translation along", trans)
        )
        axis = axis / np.linalg.norm(axis)
        axis = axis * np.sign(axis[np.argmax(np.abs(axis))]) + 0.0  # no "-0.00"
        axis[np.abs(axis) < 0.005] = 0.0
        names.append(f"{kind} ({axis[0]:.2f}, {axis[1]:.2f}, {axis[2]:.2f})")
    return names
