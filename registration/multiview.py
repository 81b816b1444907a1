"""Multi-view registration: every scan of an object into one frame.

1. Candidate pairs: every pair (or those overlapping under the initial poses).
2. Each edge registered (RANSAC on FPFH without a guess, then ICP) and *judged*: an edge
   is kept only if its overlap is large enough, its inlier RMSE is in line with the good
   edges', and it agrees with the poses implied by the other kept edges (a loop check).
   Open3D's pose graph keeps wrong edges; here they are rejected and reported.
3. Initial absolute poses from the maximum-overlap spanning tree of the kept edges.
4. All poses refined together: simultaneous multi-view point-to-plane over every kept edge
   (Benjemaa & Schmitt; Pulli's "align to all"), anchored to one scan.

Strategies for the comparison table: ``pose-graph`` (steps 1–3, then least squares over the
kept edges' relative poses weighted by their information matrices and by robust (Cauchy)
edge weights, which spreads the loop errors and discounts an edge that disagrees with the
rest), ``relaxation`` (steps 1–3, then Pulli's relaxation: each scan in turn fitted to the
virtual point pairs that the pairwise alignments left in its overlaps, repeated until no
scan moves), ``one-at-a-time`` (steps 1–3, then each scan in turn re-registered to the union
of all the others at their current poses, repeated: Bergevin et al., Pulli's "align to
all"), ``simultaneous`` (steps 1–4), ``spanning-tree`` (steps 1–3: chained pairwise
results) and ``anchor`` (every scan registered to the anchor alone, the classic "all to
one").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..errors import SlscanError
from .coarse import CoarseFeatures, coarse_features
from .global_alignment import COARSE_METHODS, coarse_align
from .icp import ICPOptions, PreparedTarget, icp, prepare_target
from .pointcloud import PointCloud, RegistrationError, voxel_downsample
from .result import RegistrationResult
from .transforms import apply, fit_rigid, invert, point_rmse, twist_to_transform

STRATEGIES = (
    "pose-graph",
    "relaxation",
    "one-at-a-time",
    "simultaneous",
    "spanning-tree",
    "anchor",
)
Progress = Callable[[str, int, int], None]


@dataclass
class Edge:
    """A registered pair: ``transformation`` carries scan ``source``'s points into scan
    ``target``'s frame. ``kept`` and ``reason`` say whether multi-view used it and why not;
    ``residual`` is the median point-to-plane distance between the two scans at the final
    poses (over their overlap), ``overlap`` the fraction of the source within the final gate."""

    source: int
    target: int
    result: RegistrationResult
    kept: bool = True
    reason: str = ""
    residual: float = float("nan")
    overlap: float = float("nan")

    @property
    def transformation(self) -> np.ndarray:
        return self.result.transformation


@dataclass
class MultiviewResult:
    """``poses[i]`` carries scan ``i`` into the anchor's frame; ``edges`` every pair tried."""

    poses: list[np.ndarray]
    edges: list[Edge]
    anchor: int
    iterations: int = 0
    unconnected: list[int] = field(default_factory=list)


@dataclass(frozen=True)
class MultiviewOptions:
    """Options of :func:`register_all`.

    Attributes:
        strategy: see :data:`STRATEGIES`.
        coarse: the coarse alignment of each pair when no initial poses are given, one
            of :data:`COARSE_METHODS` (default ``ransac``: three FPFH matches a sample).
        min_overlap: an edge whose ICP fitness is below this is not an overlap.
        rmse_factor: an edge whose inlier RMSE exceeds this many times the median of the
            edges with good overlap is wrong.
        loop_tolerance: an edge that disagrees with the spanning-tree poses by more than this
            many point spacings (RMS over its source points) is wrong.
        iterations: joint refinement iterations.
        gates: the joint refinement's distance gates, multiples of the spacing.
        samples: points per scan in the joint refinement.
        icp: the pairwise registration of every edge.
    """

    strategy: str = "pose-graph"
    coarse: str = "ransac"
    min_overlap: float = 0.25
    rmse_factor: float = 2.0
    loop_tolerance: float = 6.0
    iterations: int = 12
    gates: tuple[float, ...] = (4.0, 3.0)
    samples: int = 3000
    # Finer and more points per edge than pairwise ICP's default, with boundary rejection:
    # edge precision is what the graph spreads (Stanford bunny, mean pose error 0.21 → 0.19
    # mm; simulated turntable, worst rotation 0.007° → 0.005°).
    icp: ICPOptions = field(
        default_factory=lambda: ICPOptions(
            samples=5000, voxel=1.5, tolerance=1e-3, reject_boundary=True
        )
    )

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise SlscanError(f"unknown strategy {self.strategy!r}; use one of {STRATEGIES}")
        if self.coarse not in COARSE_METHODS:
            raise SlscanError(f"unknown coarse method {self.coarse!r}; use one of {COARSE_METHODS}")


def register_all(
    clouds: list[PointCloud],
    init: list[np.ndarray] | None = None,
    anchor: int = 0,
    options: MultiviewOptions | None = None,
    progress: Progress | None = None,
) -> MultiviewResult:
    """Register every scan into the frame of scan ``anchor``.

    Args:
        init: initial poses (one 4×4 per scan, into any common frame), e.g. turntable angles
            or a previous result; pairs then start ICP from them instead of RANSAC.

    Raises:
        RegistrationError: fewer than two scans, or a scan that overlaps no other (named).
    """
    o = options or MultiviewOptions()
    n = len(clouds)
    if n < 2:
        raise RegistrationError("multi-view registration needs at least two scans")
    if not 0 <= anchor < n:
        raise RegistrationError(f"anchor {anchor} is not one of the {n} scans")
    spacing = float(np.median([c.spacing for c in clouds]))
    prepared = [prepare_target(c, o.icp) for c in clouds]
    feats: list[CoarseFeatures] | None = None
    if init is None:
        feats = []
        for i, c in enumerate(clouds):
            feats.append(coarse_features(c))
            if progress:
                progress("describe", i + 1, n)
    if o.strategy == "anchor":
        pairs = [(i, anchor) for i in range(n) if i != anchor]
    else:
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    edges = []
    for k, (i, j) in enumerate(pairs):
        edges.append(_register_edge(prepared, feats, init, i, j, o))
        if progress:
            progress("register pairs", k + 1, len(pairs))
    _judge_edges(edges, o, spacing)
    poses, unconnected = _spanning_tree_poses(n, edges, anchor)
    _loop_check(clouds, edges, poses, spacing, o)
    poses, unconnected = _spanning_tree_poses(n, edges, anchor)
    if unconnected:
        names = ", ".join(clouds[i].name for i in unconnected)
        raise RegistrationError(
            f"no reliable overlap links {names} to {clouds[anchor].name}: the scans do not "
            "overlap enough (each needs a partner covering a quarter of it)"
        )
    iterations = 0
    if o.strategy == "pose-graph":
        poses, iterations = optimise_pose_graph(edges, poses, anchor)
    if o.strategy == "relaxation":
        poses, iterations = relax(clouds, edges, poses, anchor)
    if o.strategy == "simultaneous":
        poses, iterations = refine_jointly(clouds, prepared, edges, poses, anchor, o, progress)
    if o.strategy == "one-at-a-time":
        poses, iterations = one_at_a_time(prepared, edges, poses, anchor, o, progress)
    _edge_residuals(clouds, prepared, edges, poses, o)
    return MultiviewResult(poses, edges, anchor, iterations, unconnected)


def _register_edge(
    prepared: list[PreparedTarget],
    feats: list[CoarseFeatures] | None,
    init: list[np.ndarray] | None,
    i: int,
    j: int,
    o: MultiviewOptions,
) -> Edge:
    """Scan ``i`` registered to scan ``j``: ICP from the initial poses, or from RANSAC.

    A pair whose best coarse pose overlaps by less than half ``min_overlap`` is not refined:
    most pairs of a 360° set do not overlap, and ICP would only confirm it slowly.
    """
    try:
        if init is not None:
            start = invert(init[j]) @ init[i]
        else:
            assert feats is not None
            found = coarse_align(o.coarse, feats[i], feats[j], seed=i * 1000 + j)
            if found.fitness < o.min_overlap / 2:
                return _failed(i, j, f"no overlap (coarse overlap {found.fitness:.2f})")
            start = found.transformation
        result = icp(prepared[i], prepared[j], start, o.icp)
    except RegistrationError as exc:
        return _failed(i, j, str(exc))
    return Edge(i, j, result)


def _failed(i: int, j: int, reason: str) -> Edge:
    result = RegistrationResult(np.eye(4), 0.0, np.inf, 0, 0, "failed", np.zeros((6, 6)))
    return Edge(i, j, result, kept=False, reason=reason)


def _judge_edges(edges: list[Edge], o: MultiviewOptions, spacing: float) -> None:
    """Reject edges with too little overlap, or with an inlier RMSE far above the good ones'."""
    for e in edges:
        if e.kept and e.result.fitness < o.min_overlap:
            e.kept, e.reason = False, f"overlap {e.result.fitness:.2f} < {o.min_overlap}"
    good = [e.result.point_to_plane_rmse for e in edges if e.kept and e.result.fitness >= 0.5]
    if not good:
        good = [e.result.point_to_plane_rmse for e in edges if e.kept]
    if not good:
        return
    # A floor of half a point spacing: on clean (simulated) scans the good edges' residuals are
    # tiny and a plain multiple of their median would reject good loop closures.
    limit = max(o.rmse_factor * float(np.median(good)), 0.5 * spacing)
    for e in edges:
        rmse = e.result.point_to_plane_rmse
        if e.kept and not rmse <= limit:
            e.kept = False
            e.reason = f"point-to-plane RMSE {rmse:.3g} > {limit:.3g} ({o.rmse_factor}× median)"


def chain_poses(
    n: int, links: list[tuple[int, int, np.ndarray]], anchor: int
) -> tuple[list[np.ndarray], list[int]]:
    """Absolute poses grown from the anchor along ``links`` (source, target, transform carrying
    the source into the target's frame), taking at each step the first link in the list that
    reaches a new scan — with links sorted by quality, Prim's spanning tree. Scans no link
    reaches keep the identity and are listed."""
    poses: list[np.ndarray | None] = [None] * n
    poses[anchor] = np.eye(4)
    grown = True
    while grown:
        grown = False
        for a, b, T in links:
            if poses[b] is not None and poses[a] is None:
                poses[a] = poses[b] @ T
            elif poses[a] is not None and poses[b] is None:
                poses[b] = poses[a] @ invert(T)
            else:
                continue
            grown = True
            break
    unconnected = [i for i in range(n) if poses[i] is None]
    return [np.eye(4) if p is None else p for p in poses], unconnected


def _spanning_tree_poses(
    n: int, edges: list[Edge], anchor: int
) -> tuple[list[np.ndarray], list[int]]:
    """Poses by chaining kept edges along the maximum-overlap spanning tree."""
    kept = sorted((e for e in edges if e.kept), key=lambda e: -e.result.fitness)
    return chain_poses(n, [(e.source, e.target, e.transformation) for e in kept], anchor)


def _loop_check(
    clouds: list[PointCloud],
    edges: list[Edge],
    poses: list[np.ndarray],
    spacing: float,
    o: MultiviewOptions,
) -> None:
    """Reject kept edges that disagree with the spanning-tree poses."""
    coarse: dict[int, np.ndarray] = {}  # each scan's 5-spacing points, computed once
    for e in edges:
        if not e.kept:
            continue
        implied = invert(poses[e.target]) @ poses[e.source]
        if e.source not in coarse:
            c = clouds[e.source]
            coarse[e.source] = voxel_downsample(c, 5 * c.spacing).points
        pts = coarse[e.source]
        err = point_rmse(pts, implied, e.transformation)
        if err > o.loop_tolerance * spacing:
            e.kept = False
            e.reason = f"disagrees with the other edges by {err:.3g} (RMS over its points)"


def _edge_error(T_i: np.ndarray, T_j: np.ndarray, e: Edge) -> np.ndarray:
    """The 6-vector (rotation vector, translation) of the disagreement between the poses and
    the edge's measured transform, as a motion of the target frame about the edge's centre."""
    M = (invert(T_j) @ T_i) @ invert(e.transformation)
    c = e.result.center
    R = M[:3, :3]
    t = M[:3, 3] + R @ c - c
    return np.concatenate([Rotation.from_matrix(R).as_rotvec(), t])


def optimise_pose_graph(
    edges: list[Edge],
    poses: list[np.ndarray],
    anchor: int,
    iterations: int = 10,
    robust: float | None = 3.0,
) -> tuple[list[np.ndarray], int]:
    """Least squares over the kept edges: Σ wₑ eᵀ Λ e, with e the disagreement of each edge
    (:func:`_edge_error`) and Λ its point-to-plane information over its residual variance;
    Gauss–Newton on left perturbations of every pose but the anchor's.

    ``robust``: iteratively reweighted with Cauchy weights wₑ = 1 / (1 + (χₑ / c)²) on each
    edge's whitened error χₑ = ‖Lᵀe‖, c = ``robust`` × the median χ (a scale the good edges
    set, whatever the unit); ``None`` for plain least squares. An edge that survived the
    judging but disagrees with the loop then pulls with a fraction of its weight."""
    n = len(poses)
    kept = [e for e in edges if e.kept]
    free = [i for i in range(n) if i != anchor]
    slot = {i: k for k, i in enumerate(free)}
    sqrt_info = []
    for e in kept:
        var = max(e.result.point_to_plane_rmse, 1e-9) ** 2
        L = np.linalg.cholesky(e.result.information / var + 1e-9 * np.eye(6))
        sqrt_info.append(L.T)
    poses = [T.copy() for T in poses]
    h = 1e-6
    done = 0
    for done in range(1, iterations + 1):  # noqa: B007 (the count is returned)
        weights = edge_weights(kept, sqrt_info, poses, robust)
        A = np.zeros((6 * len(free), 6 * len(free)))
        b = np.zeros(6 * len(free))
        for e, W0, we in zip(kept, sqrt_info, weights, strict=True):
            W = np.sqrt(we) * W0
            r0 = W @ _edge_error(poses[e.source], poses[e.target], e)
            blocks = {}
            for node in (e.source, e.target):
                if node == anchor:
                    continue
                J = np.zeros((6, 6))
                for k in range(6):
                    xi = np.zeros(6)
                    xi[k] = h
                    moved = [poses[e.source], poses[e.target]]
                    which = 0 if node == e.source else 1
                    moved[which] = twist_to_transform(xi) @ moved[which]
                    J[:, k] = (W @ _edge_error(moved[0], moved[1], e) - r0) / h
                blocks[slot[node]] = J
            for a, Ja in blocks.items():
                b[6 * a : 6 * a + 6] -= Ja.T @ r0
                for c, Jc in blocks.items():
                    A[6 * a : 6 * a + 6, 6 * c : 6 * c + 6] += Ja.T @ Jc
        try:
            x = np.linalg.solve(A + 1e-12 * np.trace(A) * np.eye(len(A)), b)
        except np.linalg.LinAlgError:
            x = np.linalg.lstsq(A, b, rcond=None)[0]
        for i in free:
            k = slot[i]
            poses[i] = twist_to_transform(x[6 * k : 6 * k + 6]) @ poses[i]
        if np.abs(x).max() < 1e-10:
            break
    return poses, done


def edge_weights(
    kept: list[Edge],
    sqrt_info: list[np.ndarray],
    poses: list[np.ndarray],
    robust: float | None,
) -> np.ndarray:
    """Cauchy weights of the edges from their whitened errors at ``poses`` (all 1 when
    ``robust`` is None, or while every edge agrees exactly)."""
    if robust is None or not kept:
        return np.ones(len(kept))
    chi = np.array(
        [
            np.linalg.norm(W @ _edge_error(poses[e.source], poses[e.target], e))
            for e, W in zip(kept, sqrt_info, strict=True)
        ]
    )
    scale = robust * float(np.median(chi))
    if scale <= 0:
        return np.ones(len(kept))
    return 1.0 / (1.0 + (chi / scale) ** 2)


def relax(
    clouds: list[PointCloud],
    edges: list[Edge],
    poses: list[np.ndarray],
    anchor: int,
    pairs_per_edge: int = 300,
    sweeps: int = 50,
    tolerance: float = 1e-4,
) -> tuple[list[np.ndarray], int]:
    """Pulli's relaxation (Multiview registration for large data sets, 1999).

    Each kept edge leaves ``pairs_per_edge`` virtual point pairs: source points spread over
    its overlap and where the pairwise alignment put them in the target's frame. Then, sweep
    after sweep, each scan but the anchor is fitted (closed-form SVD) to all its pairs with
    its neighbours at their current poses, until no scan moves by more than ``tolerance``
    point spacings (RMS over its pairs). No scan data is touched after the pairs are made,
    so a sweep costs microseconds per scan; the pairs stand for the overlap's geometry.

    Returns:
        The poses, and the number of sweeps run.
    """
    rng = np.random.default_rng(0)
    links = []  # (source, target, points in source frame, their places in target frame)
    for e in edges:
        if not e.kept:
            continue
        src, tgt = clouds[e.source], clouds[e.target]
        pts = voxel_downsample(src, 3 * src.spacing).points
        d, _ = cKDTree(tgt.points).query(
            apply(e.transformation, pts), distance_upper_bound=3 * tgt.spacing
        )
        pts = pts[np.isfinite(d)]
        if len(pts) < 3:
            continue
        pts = pts[rng.choice(len(pts), min(pairs_per_edge, len(pts)), replace=False)]
        links.append((e.source, e.target, pts, apply(e.transformation, pts)))
    spacing = float(np.median([c.spacing for c in clouds]))
    poses = [T.copy() for T in poses]
    sweep = 0
    for sweep in range(1, sweeps + 1):  # noqa: B007 (the count is returned)
        moved = 0.0
        for i in range(len(poses)):
            if i == anchor:
                continue
            local, world = [], []
            for a, b, p, q in links:
                if a == i:
                    local.append(p)
                    world.append(apply(poses[b], q))
                elif b == i:
                    local.append(q)
                    world.append(apply(poses[a], p))
            if not local:
                continue
            local_pts, world_pts = np.concatenate(local), np.concatenate(world)
            T, _ = fit_rigid(local_pts, world_pts)
            moved = max(moved, point_rmse(local_pts, T, poses[i]) / spacing)
            poses[i] = T
        if moved < tolerance:
            break
    return poses, sweep


def one_at_a_time(
    prepared: list[PreparedTarget],
    edges: list[Edge],
    poses: list[np.ndarray],
    anchor: int,
    o: MultiviewOptions,
    progress: Progress | None = None,
    sweeps: int = 3,
) -> tuple[list[np.ndarray], int]:
    """Each scan but the anchor, in turn, registered by ICP (the edges' options) to the union
    of its kept neighbours at their current poses; ``sweeps`` passes over all scans."""
    n = len(prepared)
    neighbours = {i: set() for i in range(n)}
    for e in edges:
        if e.kept:
            neighbours[e.source].add(e.target)
            neighbours[e.target].add(e.source)
    poses = [T.copy() for T in poses]
    done = 0
    for _ in range(sweeps):
        for i in range(n):
            if i == anchor or not neighbours[i]:
                continue
            others = [prepared[j].cloud.transformed(poses[j]) for j in sorted(neighbours[i])]
            union = PointCloud(
                np.concatenate([c.points for c in others]),
                np.concatenate([c.normals for c in others]),
                spacing=prepared[i].spacing,
                name=f"the neighbours of {prepared[i].cloud.name}",
            )
            options = replace(o.icp, voxel=0.0, gates=o.gates)
            result = icp(prepared[i], union, poses[i], options)
            poses[i] = result.transformation
            done += 1
            if progress:
                progress("one at a time", done, sweeps * (n - 1))
    return poses, done


def refine_jointly(
    clouds: list[PointCloud],
    prepared: list[PreparedTarget],
    edges: list[Edge],
    poses: list[np.ndarray],
    anchor: int,
    o: MultiviewOptions,
    progress: Progress | None = None,
) -> tuple[list[np.ndarray], int]:
    """Simultaneous point-to-plane refinement of all poses over the kept edges.

    Each iteration matches, for every kept edge in both directions, a sample of one scan's
    points (at its current pose) to the other scan's closest points, and solves one linear
    least-squares problem for a small motion of every scan but the anchor: the residual
    n·(pᵢ − qⱼ) is linear in both scans' motions.
    """
    n = len(clouds)
    rng = np.random.default_rng(0)
    samples = []
    for p in prepared:
        pts, nrm = p.cloud.points, p.cloud.normals
        pick = rng.choice(len(pts), min(o.samples, len(pts)), replace=False)
        samples.append((pts[pick], nrm[pick]))
    trees = [cKDTree(p.cloud.points) for p in prepared]
    spacing = float(np.median([p.spacing for p in prepared]))
    poses = [T.copy() for T in poses]
    links = [(e.source, e.target) for e in edges if e.kept]
    links += [(b, a) for a, b in links]
    it = 0
    total = o.iterations
    for stage, g in enumerate(o.gates):
        gate = g * spacing
        per_stage = total // len(o.gates) + (1 if stage < total % len(o.gates) else 0)
        for _ in range(per_stage):
            it += 1
            A = np.zeros((6 * n, 6 * n))
            b = np.zeros(6 * n)
            for a, c in links:
                pa, _ = samples[a]
                pw = apply(poses[a], pa)  # world
                local = apply(invert(poses[c]), pw)
                d, idx = trees[c].query(local, distance_upper_bound=gate)
                ok = np.isfinite(d)
                if ok.sum() < 6:
                    continue
                qn = prepared[c].cloud.normals[idx[ok]]
                q = prepared[c].cloud.points[idx[ok]]
                qw = apply(poses[c], q)
                nw = qn @ poses[c][:3, :3].T
                p = pw[ok]
                r = np.einsum("ij,ij->i", p - qw, nw)
                # Huber weights at one spacing.
                w = np.minimum(1.0, spacing / np.maximum(np.abs(r), 1e-12))
                Ja = np.concatenate([np.cross(p, nw), nw], axis=1)
                Jc = -np.concatenate([np.cross(qw, nw), nw], axis=1)
                for (x, Jx), (y, Jy) in (
                    ((a, Ja), (a, Ja)),
                    ((a, Ja), (c, Jc)),
                    ((c, Jc), (a, Ja)),
                    ((c, Jc), (c, Jc)),
                ):
                    A[6 * x : 6 * x + 6, 6 * y : 6 * y + 6] += Jx.T @ (Jy * w[:, None])
                b[6 * a : 6 * a + 6] -= Ja.T @ (w * r)
                b[6 * c : 6 * c + 6] -= Jc.T @ (w * r)
            free = [i for i in range(n) if i != anchor]
            idx6 = np.concatenate([np.arange(6 * i, 6 * i + 6) for i in free])
            As = A[np.ix_(idx6, idx6)]
            try:
                x = np.linalg.solve(As + 1e-9 * np.trace(As) / len(As) * np.eye(len(As)), b[idx6])
            except np.linalg.LinAlgError:
                x = np.linalg.lstsq(As, b[idx6], rcond=None)[0]
            for k, i in enumerate(free):
                poses[i] = twist_to_transform(x[6 * k : 6 * k + 6]) @ poses[i]
            if progress:
                progress("refine all poses", it, total)
    return poses, it


def _edge_residuals(
    clouds: list[PointCloud],
    prepared: list[PreparedTarget],
    edges: list[Edge],
    poses: list[np.ndarray],
    o: MultiviewOptions,
) -> None:
    """Median point-to-plane distance and overlap of every edge at the final poses."""
    for e in edges:
        src = prepared[e.source].cloud
        tgt = prepared[e.target].cloud
        rel = invert(poses[e.target]) @ poses[e.source]
        gate = o.gates[-1] * prepared[e.target].spacing
        tree = prepared[e.target].matcher.tree or cKDTree(tgt.points)
        d, idx = tree.query(apply(rel, src.points), distance_upper_bound=gate)
        ok = np.isfinite(d)
        e.overlap = float(ok.mean())
        if ok.sum():
            r = np.einsum(
                "ij,ij->i", apply(rel, src.points[ok]) - tgt.points[idx[ok]], tgt.normals[idx[ok]]
            )
            e.residual = float(np.median(np.abs(r)))


def median_pair_residual(
    clouds: list[PointCloud],
    poses: list[np.ndarray],
    gate: float | None = None,
    min_overlap: float = 0.3,
    stride: int = 4,
) -> float:
    """The quality of a set of poses without a reference: the median over every ordered pair
    overlapping by ≥ ``min_overlap`` of the median |point-to-plane distance| of every
    ``stride``-th source point to the target (full resolution, target normals) within
    ``gate`` (default 3 point spacings). NaN when no pair overlaps."""
    gate = gate or 3.0 * float(np.median([c.spacing for c in clouds]))
    world = [apply(T, c.points) for T, c in zip(poses, clouds, strict=True)]
    normals = [c.with_normals().normals @ T[:3, :3].T for c, T in zip(clouds, poses, strict=True)]
    trees = [cKDTree(w) for w in world]
    medians = []
    for i in range(len(world)):
        probe = world[i][::stride]
        for j in range(len(world)):
            if i == j:
                continue
            d, idx = trees[j].query(probe, distance_upper_bound=gate)
            ok = np.isfinite(d)
            if ok.mean() < min_overlap:
                continue
            r = np.einsum("ij,ij->i", probe[ok] - world[j][idx[ok]], normals[j][idx[ok]])
            medians.append(np.median(np.abs(r)))
    return float(np.median(medians)) if medians else float("nan")
