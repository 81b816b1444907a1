"""Rigid transforms as 4×4 matrices, and the closed-form fits of one point set to another.

A transform ``T`` carries points ``p`` (N×3, any length unit) to ``T[:3, :3] @ p + T[:3, 3]``.
"""

from __future__ import annotations

import numpy as np

from ..errors import SlscanError


# NumPy's reductions along the long axis of narrow N×3 arrays are up to 10× slower than a
# product or einsum on this kind of machine (0.8 ms against 0.08 ms for 40 000 points), and
# registration's inner loops are made of them: these helpers are the fast forms.
def row_norms(v: np.ndarray) -> np.ndarray:
    """Euclidean length of each row of an N×3 array."""
    return np.sqrt(np.einsum("ij,ij->i", v, v))


def mean_point(points: np.ndarray) -> np.ndarray:
    """The centroid of N×3 points."""
    return np.ones(len(points)) @ points / max(len(points), 1)


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 4×4 matrix of rotation ``R`` (3×3) and translation ``t`` (3)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points`` (…×3) carried by ``T``."""
    return _linear(T[:3, :3], points, T[:3, 3])


def rotate(T: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Directions (normals, …×3) carried by ``T``'s rotation."""
    return _linear(T[:3, :3], vectors, np.zeros(3))


def _linear(R: np.ndarray, p: np.ndarray, t: np.ndarray) -> np.ndarray:
    """R p + t row by row, one output column at a time: a (N×3) @ (3×3) product goes
    through BLAS at a fraction of memory speed on narrow arrays (6× slower here)."""
    p = np.asarray(p)
    out = np.empty(p.shape, np.result_type(p, R, np.float64))
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    for i in range(3):
        out[..., i] = x * R[i, 0] + y * R[i, 1] + z * R[i, 2] + t[i]
    return out


def invert(T: np.ndarray) -> np.ndarray:
    """The inverse of a rigid transform."""
    R = T[:3, :3]
    return make_transform(R.T, -R.T @ T[:3, 3])


def rotation_from_vector(omega: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation by ``|omega|`` radians about ``omega``'s direction."""
    theta = float(np.linalg.norm(omega))
    if theta < 1e-12:
        K = _skew(omega)
        return np.eye(3) + K
    k = omega / theta
    K = _skew(k)
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def twist_to_transform(xi: np.ndarray, center: np.ndarray | None = None) -> np.ndarray:
    """A 6-vector ``(omega, t)`` (radians, length) to a transform: rotation by Rodrigues, then
    translation — the update of the linearised solvers. With ``center``, the rotation is about
    that point (the twist was solved in coordinates centred there)."""
    T = make_transform(rotation_from_vector(xi[:3]), xi[3:])
    if center is not None:
        T[:3, 3] += center - T[:3, :3] @ center
    return T


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=float)


def rotation_angle(R: np.ndarray) -> float:
    """Angle of a rotation matrix, radians."""
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


def fit_rigid(
    source: np.ndarray,
    target: np.ndarray,
    weights: np.ndarray | None = None,
    with_scale: bool = False,
) -> tuple[np.ndarray, float]:
    """Least-squares rigid (or similarity) transform carrying ``source`` onto ``target``.

    Kabsch/Umeyama by SVD of the weighted cross-covariance, with the reflection case fixed.

    Args:
        source, target: N×3 matched points (N ≥ 3, not collinear).
        weights: N non-negative weights (default all 1).
        with_scale: also estimate a uniform scale ``s`` (Umeyama 1991); the transform then
            carries ``p`` to ``s R p + t`` and ``T[:3, :3]`` holds ``s R``.

    Returns:
        ``(T, s)``: the 4×4 transform and the scale (1 without ``with_scale``).
    """
    w = np.ones(len(source)) if weights is None else np.asarray(weights, float)
    wsum = w.sum()
    if wsum <= 0:
        raise SlscanError("fit_rigid: the weights sum to zero")
    mu_s = w @ source / wsum
    mu_t = w @ target / wsum
    S = source - mu_s
    D = target - mu_t
    H = (S * w[:, None]).T @ D / wsum
    U, sig, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    E = np.diag([1.0, 1.0, d])
    R = Vt.T @ E @ U.T
    s = 1.0
    if with_scale:
        var_s = float(w @ np.einsum("ij,ij->i", S, S) / wsum)
        s = float(np.sum(sig * np.diag(E)) / var_s)
    return make_transform(s * R, mu_t - s * R @ mu_s), s


def fit_rigid_horn(
    source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None
) -> np.ndarray:
    """Horn's closed-form absolute orientation by unit quaternions (1987): the rotation is the
    eigenvector of the largest eigenvalue of a 4×4 symmetric matrix. Same optimum as
    :func:`fit_rigid`; kept as an independent solver."""
    w = np.ones(len(source)) if weights is None else np.asarray(weights, float)
    wsum = w.sum()
    mu_s = w @ source / wsum
    mu_t = w @ target / wsum
    M = ((source - mu_s) * w[:, None]).T @ (target - mu_t)
    (Sxx, Sxy, Sxz), (Syx, Syy, Syz), (Szx, Szy, Szz) = M
    N = np.array(
        [
            [Sxx + Syy + Szz, Syz - Szy, Szx - Sxz, Sxy - Syx],
            [Syz - Szy, Sxx - Syy - Szz, Sxy + Syx, Szx + Sxz],
            [Szx - Sxz, Sxy + Syx, -Sxx + Syy - Szz, Syz + Szy],
            [Sxy - Syx, Szx + Sxz, Syz + Szy, -Sxx - Syy + Szz],
        ]
    )
    _, vecs = np.linalg.eigh(N)
    q0, qx, qy, qz = vecs[:, -1]
    R = np.array(
        [
            [
                q0 * q0 + qx * qx - qy * qy - qz * qz,
                2 * (qx * qy - q0 * qz),
                2 * (qx * qz + q0 * qy),
            ],
            [
                2 * (qy * qx + q0 * qz),
                q0 * q0 - qx * qx + qy * qy - qz * qz,
                2 * (qy * qz - q0 * qx),
            ],
            [
                2 * (qz * qx - q0 * qy),
                2 * (qz * qy + q0 * qx),
                q0 * q0 - qx * qx - qy * qy + qz * qz,
            ],
        ]
    )
    return make_transform(R, mu_t - R @ mu_s)


def fit_rigid_batch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Kabsch for many small problems at once: ``source``, ``target`` B×k×3 → B×4×4."""
    mu_s = source.mean(axis=1, keepdims=True)
    mu_t = target.mean(axis=1, keepdims=True)
    H = np.einsum("bki,bkj->bij", source - mu_s, target - mu_t)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("bji,bkj->bik", Vt, U)))
    d[d == 0] = 1.0
    Vt[:, 2, :] *= d[:, None]
    R = np.einsum("bji,bkj->bik", Vt, U)
    T = np.zeros((len(source), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = mu_t[:, 0] - np.einsum("bij,bj->bi", R, mu_s[:, 0])
    T[:, 3, 3] = 1
    return T


def random_rotation(rng: np.random.Generator, angle: float) -> np.ndarray:
    """A rotation by ``angle`` radians about a uniformly random axis."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return rotation_from_vector(axis * angle)


def random_pose(rng: np.random.Generator, translation_sigma: float) -> np.ndarray:
    """A uniformly random rotation with a normal random translation of ``translation_sigma``
    per axis (the "any starting pose" of the coarse-alignment tests and benchmarks)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    return make_transform(R, rng.normal(size=3) * translation_sigma)


def point_rmse(points: np.ndarray, T_a: np.ndarray, T_b: np.ndarray) -> float:
    """RMS distance between ``points`` carried by ``T_a`` and by ``T_b`` — the pose error
    measure of the benchmarks (independent of where the origin is)."""
    d = apply(T_a, points) - apply(T_b, points)
    return float(np.sqrt(np.mean(np.einsum("ij,ij->i", d, d))))
