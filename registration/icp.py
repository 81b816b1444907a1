"""Fine alignment: ICP as a pipeline of choices (Rusinkiewicz & Levoy 2001).

selection → matching → weighting → rejection → minimisation, repeated over a shrinking
distance gate. Every choice is an option of :class:`ICPOptions`; the defaults are the
combination that did best on the real-scan benchmark (``benchmarks/bench_registration.py``).
All sizes are multiples of the clouds' point spacing, so any length unit works.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from ..errors import SlscanError
from .matching import MATCHINGS, Matcher, Matches
from .pointcloud import PointCloud, RegistrationError, voxel_downsample
from .result import RegistrationResult, point_to_plane_jacobian, unconstrained_directions
from .sampling import SELECTIONS, select
from .transforms import apply, fit_rigid, mean_point, rotate, row_norms, twist_to_transform

try:  # compiled GICP step; the NumPy twin is used without Numba
    from . import gicp_kernel as _gicp_kernel
except ImportError:  # pragma: no cover - Numba is a dependency
    _gicp_kernel = None

# Source points on which the final fitness and RMSE are measured (all, when fewer).
EVALUATION_POINTS = 5000
METRICS = ("point-to-plane", "point-to-point", "plane-to-plane", "colored", "sparse")
WEIGHTINGS = ("constant", "distance", "normals", "confidence")
KERNELS = ("none", "huber", "cauchy", "tukey", "welsch")


@dataclass(frozen=True)
class ICPOptions:
    """The choices of one ICP run.

    Attributes:
        metric: ``point-to-plane`` (linearised, Chen & Medioni), ``point-to-point`` (closed
            form, Besl & McKay; with ``with_scale`` Umeyama's similarity), ``plane-to-plane``
            (generalised ICP, Segal et al.), ``colored`` (point-to-plane plus the texture's
            gradient, Park, Zhou & Koltun 2017), ``sparse`` (ℓp of the point-to-plane
            distance with p = ``sparse_p`` < 1, Bouaziz et al. 2013, by reweighting).
        selection: ``all``, ``subset`` (random, drawn once), ``random`` (redrawn every
            iteration), ``normal-space``, ``stable`` (covariance sampling); ``samples``
            points.
        matching: ``kdtree`` (closest point), ``normal-shooting``, ``projective`` (organised
            target with a camera model).
        weighting: ``constant``, ``distance`` (1 − d/d_max), ``normals`` (n₁·n₂),
            ``confidence`` (the decoder's, product of both points').
        kernel: robust M-estimator on the residual: ``none``, ``huber``, ``cauchy``,
            ``tukey``, ``welsch``, with scale ``kernel_scale`` × spacing.
        gates: the shrinking distance gate, multiples of the spacing, one stage each.
        trim: keep the best ``trim`` fraction of correspondences (1: no trimming).
        fractional: FICP (Phillips, Liu & Tomasi 2007): keep the fraction f that minimises
            RMSD(f)/f^λ with λ = ``fractional_lambda``, estimating the overlap every iteration.
        max_normal_angle: reject pairs whose normals differ by more (degrees; 0: off).
        reject_boundary: reject pairs whose target point is on the scan's boundary. Off by
            default: on the real-scan benchmark it costs capture range (30–60° starts 94 % →
            88 % success) for 0.01 mm of accuracy; multi-view registration, whose edges start
            from RANSAC, turns it on (mean pose error 0.20 → 0.19 mm).
        neighbour_consistency: Dorai et al.: reject a pair when its distances to the pairs of
            its nearest source neighbours change by more than the current gate.
        voxel: downsampling of both clouds, multiples of the spacing (0: none; the
            projective target is always the full grid).
        coarse_samples: points matched in the stages before the last, which use the
            point-to-plane metric when ``metric`` refines it (plane-to-plane, coloured,
            sparse): the wide gates only need to bring the clouds near, and the final stage
            then minimises the chosen metric on ``samples`` points.
        max_iterations: iterations at most, all stages together.
        stage_iterations: iterations at most per gate stage but the last.
        tolerance: a stage has converged when the update is below ``tolerance`` radians and
            ``tolerance`` × spacing, or when the minimised RMS changed by less than
            ``tolerance`` relative to itself (or came back to its value of two iterations
            before: the correspondences flip between two sets).
        seed: for random selection.
        workers: threads for the closest-point queries (−1: all cores). The result does not
            depend on it.
    """

    metric: str = "plane-to-plane"
    selection: str = "subset"
    samples: int = 2000
    matching: str = "kdtree"
    weighting: str = "constant"
    kernel: str = "none"
    kernel_scale: float = 2.0
    gates: tuple[float, ...] = (20.0, 8.0, 4.0)
    trim: float = 1.0
    fractional: bool = False
    fractional_lambda: float = 3.0
    max_normal_angle: float = 60.0
    reject_boundary: bool = False
    neighbour_consistency: bool = False
    voxel: float = 3.0
    coarse_samples: int = 800
    max_iterations: int = 60
    stage_iterations: int = 15
    tolerance: float = 1e-4
    with_scale: bool = False
    sparse_p: float = 0.5
    color_weight: float = 0.1
    seed: int = 0
    workers: int = 1

    def __post_init__(self) -> None:
        for name, value, allowed in (
            ("metric", self.metric, METRICS),
            ("selection", self.selection, SELECTIONS),
            ("matching", self.matching, MATCHINGS),
            ("weighting", self.weighting, WEIGHTINGS),
            ("kernel", self.kernel, KERNELS),
        ):
            if value not in allowed:
                raise SlscanError(f"ICP {name} {value!r} is unknown; use one of {allowed}")
        if not self.gates or min(self.gates) <= 0:
            raise SlscanError("ICP gates must be positive multiples of the point spacing")
        if not 0 < self.trim <= 1:
            raise SlscanError(f"ICP trim must be in (0, 1], got {self.trim}")
        if self.samples < 6 or self.max_iterations < 1:
            raise SlscanError("ICP needs samples >= 6 and max_iterations >= 1")
        if self.with_scale and self.metric != "point-to-point":
            raise SlscanError("scale estimation (with_scale) needs the point-to-point metric")
        if not 0 < self.sparse_p <= 1:
            raise SlscanError(f"sparse ICP's p must be in (0, 1], got {self.sparse_p}")


@dataclass
class PreparedTarget:
    """A target cloud ready for many ICP runs: downsampled, with normals, matcher built."""

    cloud: PointCloud
    matcher: Matcher
    spacing: float
    color_gradient: np.ndarray | None = None
    grid_to_cloud: np.ndarray | None = None  # projective: flat pixel → cloud point (or −1)


def prepare_target(target: PointCloud, options: ICPOptions) -> PreparedTarget:
    """Downsample the target, make sure it has normals, build its matcher (and GICP
    colour gradients where the metric needs them)."""
    target.require(10, "a registration target")
    spacing = target.spacing
    if options.matching == "projective":
        cloud = target.with_normals()
    else:
        cloud = voxel_downsample(target, options.voxel * spacing).with_normals()
    cloud.require(10, "a registration target after downsampling")
    prepared = PreparedTarget(cloud, Matcher(cloud, options.matching, options.workers), spacing)
    if options.matching == "projective" and cloud.grid is not None:
        # The cloud holds the grid's valid pixels in row-major order (PointCloud.from_rangemap).
        lookup = np.full(cloud.grid.mask.size, -1)
        lookup[np.flatnonzero(cloud.grid.mask.ravel())] = np.arange(len(cloud))
        prepared.grid_to_cloud = lookup
    if options.metric == "colored":
        if cloud.colors is None:
            raise RegistrationError(f"{target.name}: coloured ICP needs colours on the target")
        prepared.color_gradient = _color_gradients(cloud)
    return prepared


def prepare_source(source: PointCloud, options: ICPOptions, spacing: float) -> PointCloud:
    """Downsample the source (same voxel as its target) and give it normals; projective
    matching samples the full-resolution source directly (its target is the full grid)."""
    source.require(10, "a registration source")
    voxel = 0.0 if options.matching == "projective" else options.voxel * spacing
    cloud = voxel_downsample(source, voxel)
    if options.metric != "point-to-point" or options.selection in ("normal-space", "stable"):
        cloud = cloud.with_normals()
    cloud.require(6, "a registration source after downsampling")
    return cloud


def icp(
    source: PointCloud | PreparedTarget,
    target: PointCloud | PreparedTarget,
    init: np.ndarray | None = None,
    options: ICPOptions | None = None,
) -> RegistrationResult:
    """Align ``source`` to ``target`` starting from ``init`` (4×4, default identity).

    Either may be given prepared (:func:`prepare_target` with the same options, as
    multi-view registration does once per scan); a prepared source's downsampled cloud is
    used as it is.

    Raises:
        RegistrationError: clouds too small, or no correspondences at the first gate (the
            start is too far off: run a coarse alignment first).
    """
    options = options or ICPOptions()
    prepared = target if isinstance(target, PreparedTarget) else prepare_target(target, options)
    spacing = prepared.spacing
    if isinstance(source, PreparedTarget):
        src = source.cloud
    else:
        src = prepare_source(source, options, spacing)
    return _run(src, prepared, np.eye(4) if init is None else np.asarray(init, float), options)


def evaluate(
    source: PointCloud | PreparedTarget,
    target: PointCloud | PreparedTarget,
    transformation: np.ndarray,
    options: ICPOptions | None = None,
) -> RegistrationResult:
    """Fitness, inlier RMSE, information and unconstrained directions of a given pose,
    measured exactly as :func:`icp` measures its own result (at the last gate), without
    iterating."""
    options = options or ICPOptions()
    prepared = target if isinstance(target, PreparedTarget) else prepare_target(target, options)
    if isinstance(source, PreparedTarget):
        src = source.cloud
    else:
        src = prepare_source(source, options, prepared.spacing)
    T = np.asarray(transformation, float)
    return _result(src, prepared, T, options, 0, "evaluated", [])


def _run(src: PointCloud, tgt: PreparedTarget, T: np.ndarray, o: ICPOptions) -> RegistrationResult:
    rng = np.random.default_rng(o.seed)
    spacing = tgt.spacing
    fixed = None if o.selection == "random" else select(src, o.selection, o.samples, rng)
    coarse_fixed = None
    if fixed is not None:
        coarse_fixed = fixed[rng.permutation(len(fixed))[: o.coarse_samples]]
    refined = o.metric in ("plane-to-plane", "colored", "sparse")
    coarse = replace(o, metric="point-to-plane") if refined else o
    history: list[float] = []
    iterations = 0
    stop = "max-iterations"
    for stage, gate_factor in enumerate(o.gates):
        gate = gate_factor * spacing
        final_stage = stage == len(o.gates) - 1
        stage_start = iterations
        so = o if final_stage else coarse
        count = o.samples if final_stage else o.coarse_samples
        while iterations < o.max_iterations:
            if not final_stage and iterations - stage_start >= o.stage_iterations:
                break
            iterations += 1
            sel = fixed if final_stage else coarse_fixed
            if sel is None:
                sel = select(src, "random", count, rng)
            p = apply(T, src.points[sel])
            n_s = None if src.normals is None else rotate(T, src.normals[sel])
            m = tgt.matcher.match(p, n_s, gate)
            keep = _reject(m, p, sel, n_s, src, tgt, gate, so, T)
            if keep.sum() < 6:
                if not history:
                    raise RegistrationError(
                        f"{src.name}: no overlap with {tgt.cloud.name} within "
                        f"{gate:.4g} (the distance gate) from the initial pose: align them "
                        "coarsely first (slscan register --coarse) or give --init"
                    )
                stop = "too-few-correspondences"
                break
            w = _weights(m, p, n_s, sel, src, tgt, keep, gate, so)
            dT, residual = _solve(p[keep], m, keep, w, n_s, sel, src, tgt, so)
            history.append(residual)
            T = dT @ T
            if _settled(dT, history[stage_start:], o.tolerance, spacing):
                if final_stage:
                    stop = "converged"
                break
        if stop == "too-few-correspondences" or iterations >= o.max_iterations:
            break
    return _result(src, tgt, T, o, iterations, stop, history)


def _settled(dT: np.ndarray, history: list[float], tol: float, spacing: float) -> bool:
    angle = np.arccos(np.clip((np.trace(dT[:3, :3]) - 1) / 2, -1, 1))
    if angle < tol and np.linalg.norm(dT[:3, 3]) < tol * spacing:
        return True
    if len(history) >= 2 and abs(history[-1] - history[-2]) <= tol * history[-1]:
        return True
    return len(history) >= 3 and abs(history[-1] - history[-3]) <= tol * history[-1]


def _reject(
    m: Matches,
    p: np.ndarray,
    sel: np.ndarray,
    n_s: np.ndarray | None,
    src: PointCloud,
    tgt: PreparedTarget,
    gate: float,
    o: ICPOptions,
    T: np.ndarray,
) -> np.ndarray:
    keep = m.found.copy()
    if o.max_normal_angle > 0 and n_s is not None:
        cos = np.einsum("ij,ij->i", np.nan_to_num(m.normals), n_s)
        # Scan normals face their own sensor, so a surface seen by both has normals within
        # the angle; unoriented clouds use |cos|.
        keep &= np.abs(cos) >= np.cos(np.radians(o.max_normal_angle))
    if o.reject_boundary and tgt.cloud.boundary is not None:
        index = np.maximum(m.index, 0)
        if tgt.grid_to_cloud is not None:
            index = np.maximum(tgt.grid_to_cloud[index], 0)
        keep &= ~tgt.cloud.boundary[index]
    if o.neighbour_consistency and keep.any():
        keep &= _consistent_with_neighbours(m, sel, src, T, gate)
    if o.trim < 1 or o.fractional:
        d = np.where(keep, m.distance, np.inf)
        order = np.argsort(d)
        n_ok = int(keep.sum())
        if o.fractional:
            count = _fractional_count(d[order[:n_ok]], o.fractional_lambda)
        else:
            count = max(6, round(o.trim * n_ok))
        trimmed = np.zeros_like(keep)
        trimmed[order[:count]] = True
        keep &= trimmed
    return keep


def _consistent_with_neighbours(
    m: Matches, sel: np.ndarray, src: PointCloud, T: np.ndarray, gate: float
) -> np.ndarray:
    """Dorai's test on the pairs of ``sel``: a pair (p, q) is consistent when, for the source
    neighbours of p that are also matched, |‖p − p'‖ − ‖q − q'‖| stays within the gate."""
    _, nb = cKDTree(src.points[sel]).query(src.points[sel], k=min(5, len(sel)))
    nb = nb[:, 1:]
    p = apply(T, src.points[sel])
    q = m.points
    dp = np.linalg.norm(p[:, None] - p[nb], axis=-1)
    dq = np.linalg.norm(q[:, None] - q[nb], axis=-1)
    bad = np.abs(dp - dq) > gate
    valid = m.found[nb]
    frac_bad = np.sum(bad & valid, axis=1) / np.maximum(np.sum(valid, axis=1), 1)
    return frac_bad <= 0.5


def _fractional_count(sorted_d: np.ndarray, lam: float, f_min: float = 0.2) -> int:
    """FICP: the number of best pairs minimising RMSD(f) / f^λ."""
    n = len(sorted_d)
    if n < 6:
        return n
    k = np.arange(1, n + 1)
    rmsd = np.sqrt(np.cumsum(sorted_d**2) / k)
    f = k / n
    score = np.where(f >= f_min, (rmsd + 1e-12) / f**lam, np.inf)
    return max(6, int(np.argmin(score)) + 1)


def _weights(
    m: Matches,
    p: np.ndarray,
    n_s: np.ndarray | None,
    sel: np.ndarray,
    src: PointCloud,
    tgt: PreparedTarget,
    keep: np.ndarray,
    gate: float,
    o: ICPOptions,
) -> np.ndarray:
    d = m.distance[keep]
    if o.weighting == "distance":
        w = 1 - d / gate
    elif o.weighting == "normals" and n_s is not None:
        w = np.abs(np.einsum("ij,ij->i", m.normals[keep], n_s[keep]))
    elif o.weighting == "confidence":
        ws = np.ones(len(d)) if src.weights is None else src.weights[sel][keep]
        wt = np.ones(len(d)) if tgt.cloud.weights is None else _target_weights(tgt, m)[keep]
        w = ws * wt
    else:
        w = np.ones(len(d))
    return np.maximum(w, 1e-6)


def _target_weights(tgt: PreparedTarget, m: Matches) -> np.ndarray:
    """The target cloud's weights at each match (projective matches index grid pixels)."""
    values = tgt.cloud.weights
    index = np.maximum(m.index, 0)
    if tgt.grid_to_cloud is not None:
        index = np.maximum(tgt.grid_to_cloud[index], 0)
    return values[index]


def _kernel_weights(r: np.ndarray, kernel: str, scale: float) -> np.ndarray:
    a = np.abs(r) / scale
    if kernel == "huber":
        return np.where(a <= 1, 1.0, 1.0 / np.maximum(a, 1e-12))
    if kernel == "cauchy":
        return 1.0 / (1.0 + a * a)
    if kernel == "tukey":
        return np.where(a < 1, (1 - a * a) ** 2, 0.0)
    if kernel == "welsch":
        return np.exp(-0.5 * a * a)
    return np.ones_like(r)


def _solve(
    p: np.ndarray,
    m: Matches,
    keep: np.ndarray,
    w: np.ndarray,
    n_s: np.ndarray | None,
    sel: np.ndarray,
    src: PointCloud,
    tgt: PreparedTarget,
    o: ICPOptions,
) -> tuple[np.ndarray, float]:
    """One minimisation step: the update ``dT`` (applied on the left) and the RMS of the
    minimised residual before the step."""
    q = m.points[keep]
    spacing = tgt.spacing
    if o.metric == "point-to-point":
        r = row_norms(q - p)
        w = w * _kernel_weights(r, o.kernel, o.kernel_scale * spacing)
        dT, _ = fit_rigid(p, q, w, with_scale=o.with_scale)
        return dT, _rms(r)
    if o.metric == "plane-to-plane":
        return _solve_gicp(p, q, n_s[keep], m.normals[keep], w, tgt, o)
    nq = m.normals[keep]
    centre = mean_point(p)
    pc = p - centre
    r = np.einsum("ij,ij->i", p - q, nq)
    J = point_to_plane_jacobian(pc, nq)
    if o.metric == "sparse":
        # ℓp by iteratively reweighted least squares: w = |r|^(p−2), floored near zero.
        floor = 0.05 * spacing
        w = w * np.maximum(np.abs(r), floor) ** (o.sparse_p - 2) * floor ** (2 - o.sparse_p)
    w = w * _kernel_weights(r, o.kernel, o.kernel_scale * spacing)
    A = J.T @ (J * w[:, None])
    b = -J.T @ (w * r)
    if o.metric == "colored":
        A_c, b_c = _colored_terms(p, pc, m, keep, src, sel, tgt, w)
        lam = o.color_weight
        A = (1 - lam) * A + lam * A_c
        b = (1 - lam) * b + lam * b_c
    # The twist was solved about the centroid.
    return twist_to_transform(_solve_6x6(A, b), centre), _rms(r)


def _solve_6x6(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.solve(A + 1e-12 * np.trace(A) * np.eye(6), b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, b, rcond=None)[0]


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r * r))) if len(r) else float("nan")


# GICP's plane-like covariances (Segal et al.): a neighbourhood's covariance with its
# eigenvalues replaced by (ε, 1, 1) times the squared spacing. Only the smallest eigenvector
# survives that, and it is the normal, so C = s² (I − (1 − ε) n nᵀ): built from the normals.
GICP_EPSILON = 1e-3


def gicp_normal_equations_numpy(
    pc: np.ndarray,
    d: np.ndarray,
    ns: np.ndarray,
    nq: np.ndarray,
    w: np.ndarray,
    s2: float,
    kernel: str,
    kscale: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The NumPy twin of :func:`slscan.registration.gicp_kernel.gicp_normal_equations`."""
    k = 1 - GICP_EPSILON
    C = s2 * (
        2 * np.eye(3) - k * (ns[:, :, None] * ns[:, None, :] + nq[:, :, None] * nq[:, None, :])
    )
    M = np.linalg.inv(C)
    # p moves by ω × p + t, so d = q − p changes by J x with J = [[p]×, −I] (N×3×6).
    J = np.zeros((len(pc), 3, 6))
    J[:, 0, 1], J[:, 0, 2] = -pc[:, 2], pc[:, 1]
    J[:, 1, 0], J[:, 1, 2] = pc[:, 2], -pc[:, 0]
    J[:, 2, 0], J[:, 2, 1] = -pc[:, 1], pc[:, 0]
    J[:, :, 3:] = -np.eye(3)
    maha = np.einsum("ni,nij,nj->n", d, M, d)
    w = w * _kernel_weights(np.sqrt(np.maximum(maha, 0) * s2), kernel, kscale)
    MJ = np.einsum("nij,njk->nik", M, J)
    A = np.einsum("n,nji,njk->ik", w, J, MJ)
    b = -np.einsum("n,nji,nj->i", w, MJ, d)
    return A, b, maha


def _solve_gicp(
    p: np.ndarray,
    q: np.ndarray,
    ns: np.ndarray,
    nq: np.ndarray,
    w: np.ndarray,
    tgt: PreparedTarget,
    o: ICPOptions,
) -> tuple[np.ndarray, float]:
    """Gauss–Newton step of plane-to-plane ICP: residual d = q − p with covariance
    C_q + R C_p Rᵀ (``ns``: the source normals already rotated by R)."""
    centre = mean_point(p)
    pc = p - centre
    d = q - p
    s2 = tgt.spacing**2
    kscale = o.kernel_scale * tgt.spacing
    if _gicp_kernel is not None:
        code = _gicp_kernel.KERNEL_CODES[o.kernel]
        A, b, maha = _gicp_kernel.gicp_normal_equations(
            pc, d, ns, nq, w.astype(np.float64), s2, GICP_EPSILON, code, kscale
        )
    else:
        A, b, maha = gicp_normal_equations_numpy(pc, d, ns, nq, w, s2, o.kernel, kscale)
    return twist_to_transform(_solve_6x6(A, b), centre), float(np.sqrt(np.mean(maha) * s2))


def _color_gradients(cloud: PointCloud, k: int = 12) -> np.ndarray:
    """Per target point, the gradient of its grey level in its tangent plane (Park et al.),
    N×3 in intensity (0..1) per length unit."""
    grey = cloud.colors.astype(float).mean(axis=1) / 255.0
    _, idx = cKDTree(cloud.points).query(cloud.points, k=min(k, len(cloud)))
    n = cloud.normals
    P = cloud.points
    offs = P[idx] - P[:, None, :]
    offs -= np.einsum("nkj,nj->nk", offs, n)[..., None] * n[:, None, :]
    dI = grey[idx] - grey[:, None]
    A = np.einsum("nki,nkj->nij", offs, offs) + 1e-9 * np.eye(3)
    # The gradient is in the tangent plane: add n nᵀ so that A is invertible and g·n = 0.
    A += np.einsum("ni,nj->nij", n, n) * np.trace(A, axis1=1, axis2=2)[:, None, None]
    b = np.einsum("nki,nk->ni", offs, dI)
    return np.linalg.solve(A, b[..., None])[..., 0]


def _colored_terms(
    p: np.ndarray,
    pc: np.ndarray,
    m: Matches,
    keep: np.ndarray,
    src: PointCloud,
    sel: np.ndarray,
    tgt: PreparedTarget,
    w: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The photometric term of coloured ICP: r = C_q(proj(p)) − C_p, linearised with the
    target's tangent-plane colour gradient."""
    if src.colors is None:
        raise RegistrationError(f"{src.name}: coloured ICP needs colours on the source")
    idx = np.maximum(m.index, 0)[keep]
    q = m.points[keep]
    nq = m.normals[keep]
    g = tgt.color_gradient[idx]
    grey_t = tgt.cloud.colors[idx].astype(float).mean(axis=1) / 255.0
    grey_s = src.colors[sel][keep].astype(float).mean(axis=1) / 255.0
    proj = p - np.einsum("ij,ij->i", p - q, nq)[:, None] * nq
    r = grey_t + np.einsum("ij,ij->i", g, proj - q) - grey_s
    # d(proj)/dx projects the motion of p onto the tangent plane; g is already tangent, so
    # d r / d x = gᵀ [−[p]x, I] = [p × g, g].
    J = np.concatenate([np.cross(pc, g), g], axis=1)
    scale = (tgt.spacing * 10) ** 2  # bring intensity² per length² to the geometric scale
    return scale * (J.T @ (J * w[:, None])), -scale * (J.T @ (w * r))


def _result(
    src: PointCloud,
    tgt: PreparedTarget,
    T: np.ndarray,
    o: ICPOptions,
    iterations: int,
    stop: str,
    history: list[float],
) -> RegistrationResult:
    """Fitness, residual and information at the final pose over the (downsampled) source
    points — all of them up to :data:`EVALUATION_POINTS`, else a fixed random subset of that
    many (a fitness known to ±1 %) — whatever subset the iterations solved on."""
    gate = o.gates[-1] * tgt.spacing
    sel = np.arange(len(src))
    if len(src) > EVALUATION_POINTS:
        sel = np.sort(np.random.default_rng(0).choice(len(src), EVALUATION_POINTS, replace=False))
    p = apply(T, src.points[sel])
    n_s = None if src.normals is None else rotate(T, src.normals[sel])
    m = tgt.matcher.match(p, n_s, gate)
    keep = _reject(m, p, sel, n_s, src, tgt, gate, o, T)
    q, nq = m.points[keep], m.normals[keep]
    if o.metric == "point-to-point":
        rmse = _rms(row_norms(q - p[keep]))
    elif o.metric == "plane-to-plane" and keep.sum() >= 6:
        ones = np.ones(int(keep.sum()))
        _, rmse = _solve_gicp(p[keep], q, n_s[keep], nq, ones, tgt, o)
    else:
        rmse = _rms(np.einsum("ij,ij->i", p[keep] - q, nq))
    info = np.zeros((6, 6))
    unconstrained: list[str] = []
    centre = mean_point(p[keep])
    plane_rmse = float("nan")
    if keep.sum() >= 6 and np.isfinite(nq).all():
        plane_rmse = _rms(np.einsum("ij,ij->i", p[keep] - q, nq))
        J = point_to_plane_jacobian(p[keep] - centre, nq)
        info = J.T @ J
        lever = float(np.sqrt(np.mean(row_norms(p[keep] - centre) ** 2)))
        unconstrained = unconstrained_directions(info, lever)
    scale = float(np.cbrt(np.linalg.det(T[:3, :3]))) if o.with_scale else 1.0
    return RegistrationResult(
        transformation=T,
        fitness=float(keep.sum() / max(len(sel), 1)),
        inlier_rmse=rmse,
        inliers=int(keep.sum()),
        iterations=iterations,
        stop_reason=stop,
        information=info,
        center=centre,
        point_to_plane_rmse=plane_rmse,
        unconstrained=unconstrained,
        metric=o.metric,
        scale=scale,
        history=history,
    )
