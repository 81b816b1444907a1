"""Registration against Open3D and small_gicp on the real Stanford bunny scans (the issue's
protocol), and projective against k-d-tree ICP on simulated organised scans.

Protocol (registration notes §6): the six pairs bun045→bun000, bun315→bun000,
ear_back→bun180, top3→bun045, bun315→bun270, bun090→bun045; per pair 30 starts at 5–30°
(≤ 5 mm) and 15 at 30–60° (≤ 10 mm) about the source's centroid, the same starts for every
method; success = RMSE of all source points under the estimate vs the reference < 1 mm.
End-to-end time includes downsampling, normals and search structures (loading excluded),
one thread. Peers: 1.5 mm voxels, normals from 5 mm / 30 neighbours, 5 mm gate, ≤ 50
iterations (their parameters of the notes).
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # the peers' OpenMP: one thread, like ours

import numpy as np
from scipy.spatial.transform import Rotation
from slscan.registration import ICPOptions, PointCloud, icp
from slscan.registration.multiview import median_pair_residual, register_all
from slscan.registration.pairwise import register_pair
from slscan.registration.poses import load_stanford_scans
from slscan.registration.transforms import invert, make_transform, point_rmse, random_pose

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "stanford-bunny-scans"
PAIRS = [
    ("bun045", "bun000"),
    ("bun315", "bun000"),
    ("ear_back", "bun180"),
    ("top3", "bun045"),
    ("bun315", "bun270"),
    ("bun090", "bun045"),
]


def _load():
    return load_stanford_scans(DATA, scale=1000)


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _starts(clouds, poses, quick):
    rng = np.random.default_rng(2026)
    out = []
    for s, t in PAIRS:
        ref = invert(poses[t]) @ poses[s]
        c = clouds[s].centroid
        for block, lo, hi, shift, n in (("5-30", 5, 30, 5, 30), ("30-60", 30, 60, 10, 15)):
            for _ in range(n // 5 if quick else n):
                R = Rotation.from_rotvec(_unit(rng) * np.radians(rng.uniform(lo, hi))).as_matrix()
                P = make_transform(R, c - R @ c + _unit(rng) * rng.uniform(0, shift))
                out.append((s, t, block, ref, ref @ P))
    return out


def _o3d_methods():
    try:
        import open3d as o3d
    except Exception as exc:  # missing, or libusb absent
        print(f"open3d unavailable: {exc}", file=sys.stderr)
        return {}
    reg = o3d.pipelines.registration

    def prep(c):
        p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c.points)).voxel_down_sample(1.5)
        p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=5, max_nn=30))
        return p

    crit = reg.ICPConvergenceCriteria(max_iteration=50)

    def p2l(src, tgt, init):
        return reg.registration_icp(
            prep(src), prep(tgt), 5, init, reg.TransformationEstimationPointToPlane(), crit
        ).transformation

    def gicp(src, tgt, init):
        return reg.registration_generalized_icp(
            prep(src), prep(tgt), 5, init, reg.TransformationEstimationForGeneralizedICP(), crit
        ).transformation

    return {"Open3D point-to-plane": p2l, "Open3D GICP": gicp}


def _small_gicp_method():
    try:
        import small_gicp
    except ImportError:
        return {}

    def run(src, tgt, init):
        r = small_gicp.align(
            tgt.points,
            src.points,
            init_T_target_source=init,
            registration_type="GICP",
            downsampling_resolution=1.5,
            max_correspondence_distance=5.0,
            num_threads=1,
            max_iterations=50,
        )
        return r.T_target_source

    return {"small_gicp GICP": run}


def fine_table(clouds, poses, quick) -> list[str]:
    starts = _starts(clouds, poses, quick)
    methods = {
        "slscan (default: GICP, gates 20→8→4 spacings)": lambda s, t, i: (
            icp(s, t, i).transformation
        ),
        "slscan point-to-plane": lambda s, t, i: (
            icp(s, t, i, ICPOptions(metric="point-to-plane")).transformation
        ),
        **_o3d_methods(),
        **_small_gicp_method(),
    }
    lines = [
        "## Registration: fine ICP on the real bunny scans (protocol of the registration issue)",
        "",
        f"{len(starts)} starts over the six pairs, the same for every method, one thread.",
        "",
        "| method | success 5–30° | success 30–60° | median error of successes | "
        "median end-to-end |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, fn in methods.items():
        lines.append(_protocol_row(name, fn, starts, clouds))
    return lines


VARIANTS = {
    "point-to-point, trimmed 80 %": ICPOptions(metric="point-to-point", trim=0.8),
    "point-to-plane, normal-space sampling": ICPOptions(
        metric="point-to-plane", selection="normal-space"
    ),
    "point-to-plane, stable sampling": ICPOptions(metric="point-to-plane", selection="stable"),
    "point-to-plane, random per iteration": ICPOptions(metric="point-to-plane", selection="random"),
    "point-to-plane, normal shooting": ICPOptions(
        metric="point-to-plane", matching="normal-shooting"
    ),
    "point-to-plane, trimmed 80 %": ICPOptions(metric="point-to-plane", trim=0.8),
    "point-to-plane, FICP": ICPOptions(metric="point-to-plane", fractional=True),
    "point-to-plane, Huber": ICPOptions(metric="point-to-plane", kernel="huber"),
    "point-to-plane, weights 1 − d/dmax": ICPOptions(metric="point-to-plane", weighting="distance"),
    "point-to-plane, Dorai neighbour test": ICPOptions(
        metric="point-to-plane", neighbour_consistency=True
    ),
    "sparse ICP (ℓ0.5)": ICPOptions(metric="sparse"),
    "GICP, with boundary rejection": ICPOptions(reject_boundary=True),
    "GICP, no normal-angle gate": ICPOptions(max_normal_angle=0),
    "GICP, one gate (4 spacings)": ICPOptions(gates=(4.0,)),
}


def variants_table(clouds, poses, quick) -> list[str]:
    """Rusinkiewicz & Levoy's comparison: one choice changed at a time from the default, on
    the same starts; EM-ICP and softassign on every fifth start (they take 0.2–0.5 s)."""
    from slscan.registration.probabilistic import em_icp, softassign

    starts = _starts(clouds, poses, quick)
    lines = [
        "",
        "## Registration: ICP variants on the same starts (one choice changed at a time)",
        "",
        "| variant | success 5–30° | success 30–60° | median error of successes | median time |",
        "|---|---:|---:|---:|---:|",
    ]
    methods = {
        name: (lambda s, t, i, o=o: icp(s, t, i, o).transformation, starts)
        for name, o in VARIANTS.items()
    }
    methods["EM-ICP (every 5th start)"] = (
        lambda s, t, i: em_icp(s, t, i).transformation,
        starts[::5],
    )
    methods["softassign (every 5th start)"] = (
        lambda s, t, i: softassign(s, t, i).transformation,
        starts[::5],
    )
    for name, (fn, subset) in methods.items():
        lines.append(_protocol_row(name, fn, subset, clouds))
    return lines


def _protocol_row(name, fn, starts, clouds) -> str:
    ok = {"5-30": [], "30-60": []}
    errors, times = [], []
    for s, t, block, ref, init in starts:
        src, tgt = clouds[s], clouds[t]
        t0 = time.perf_counter()
        try:
            T = np.asarray(fn(src, tgt, init))
        except Exception:
            T = init
        times.append(time.perf_counter() - t0)
        e = point_rmse(src.points, T, ref)
        ok[block].append(e < 1.0)
        if e < 1.0:
            errors.append(e)
    med = f"{statistics.median(errors):.3f} mm" if errors else "—"
    return (
        f"| {name} | {100 * np.mean(ok['5-30']):.1f} % | {100 * np.mean(ok['30-60']):.1f} % | "
        f"{med} | {1000 * statistics.median(times):.1f} ms |"
    )


def coarse_table(clouds, poses, quick) -> list[str]:
    rng = np.random.default_rng(7)
    trials = 5 if quick else 30
    cases = []
    for s, t in PAIRS:
        ref = invert(poses[t]) @ poses[s]
        for _ in range(trials):
            P = random_pose(rng, 100)
            cases.append((s, t, ref @ invert(P), P))
    methods = {
        "slscan FPFH + RANSAC + ICP": _slscan_coarse,
        "slscan spin images + RANSAC + ICP": lambda s, t, k: (
            register_pair(s, t, coarse="ransac", descriptor="spin", seed=k).transformation
        ),
        "slscan FPFH + RANSAC on surfel pairs + ICP": lambda s, t, k: (
            register_pair(s, t, coarse="surfels", seed=k).transformation
        ),
        "slscan FPFH + RANSAC on one pair with local frames + ICP": lambda s, t, k: (
            register_pair(s, t, coarse="frames", seed=k).transformation
        ),
        "slscan 4PCS + ICP": lambda s, t, k: (
            register_pair(s, t, coarse="4pcs", seed=k).transformation
        ),
        "slscan EGI rotation search + ICP": lambda s, t, k: (
            register_pair(s, t, coarse="egi", seed=k).transformation
        ),
        "slscan PCA + ICP": lambda s, t, k: (
            register_pair(s, t, coarse="pca", seed=k).transformation
        ),
    }
    o3d = _o3d_coarse()
    if o3d:
        methods["Open3D FPFH + RANSAC + ICP"] = o3d
    lines = [
        "",
        "## Registration: no initial guess (random pose of the source), the same six pairs",
        "",
        f"{trials} random poses per pair (any rotation, ±100 mm); success < 1 mm.",
        "",
        "| method | success | median error | median time per pair | max time |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, fn in methods.items():
        ok, errs, times = [], [], []
        for k, (s, t, truth, P) in enumerate(cases):
            moved = clouds[s].transformed(P)
            t0 = time.perf_counter()
            try:
                T = fn(moved, clouds[t], k)
            except Exception:
                T = np.eye(4)
            times.append(time.perf_counter() - t0)
            e = point_rmse(moved.points, T, truth)
            ok.append(e < 1)
            errs.append(e)
        lines.append(
            f"| {name} | {100 * np.mean(ok):.1f} % | {statistics.median(errs):.3f} mm | "
            f"{1000 * statistics.median(times):.0f} ms | {1000 * max(times):.0f} ms |"
        )
    return lines


def _slscan_coarse(src, tgt, seed):
    return register_pair(src, tgt, coarse="ransac", seed=seed).transformation


def _o3d_ransac(reg, ps, pt, fs, ft):
    """Open3D's FPFH + RANSAC with its mutual filter and both checkers (4.5 mm, 0.9)."""
    return reg.registration_ransac_based_on_feature_matching(
        ps,
        pt,
        fs,
        ft,
        True,
        4.5,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(4.5),
        ],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )


def _o3d_coarse():
    try:
        import open3d as o3d
    except Exception:
        return None
    reg = o3d.pipelines.registration

    def run(src, tgt, seed):
        o3d.utility.random.seed(seed)
        out = []
        for c in (src, tgt):
            p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c.points))
            p = p.voxel_down_sample(3.0)
            p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=6, max_nn=30))
            f = reg.compute_fpfh_feature(
                p, o3d.geometry.KDTreeSearchParamHybrid(radius=15, max_nn=100)
            )
            out.append((p, f))
        (ps, fs), (pt, ft) = out
        r = _o3d_ransac(reg, ps, pt, fs, ft)
        fine = []
        for c in (src, tgt):
            p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c.points)).voxel_down_sample(1.5)
            p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=5, max_nn=30))
            fine.append(p)
        return reg.registration_generalized_icp(
            fine[0],
            fine[1],
            5,
            r.transformation,
            reg.TransformationEstimationForGeneralizedICP(),
            reg.ICPConvergenceCriteria(max_iteration=50),
        ).transformation

    return run


def multiview_table(clouds, poses) -> list[str]:
    names = list(clouds)
    rng = np.random.default_rng(3)
    moves = [random_pose(rng, 100) for _ in names]
    moved = []
    for n, P in zip(names, moves, strict=True):
        m = clouds[n].transformed(P)
        m.name = n
        moved.append(m)
    truth = [
        moves[0] @ invert(poses[names[0]]) @ poses[n] @ invert(moves[i])
        for i, n in enumerate(names)
    ]
    lines = [
        "",
        "## Registration: all ten bunny scans from random poses, no reference used",
        "",
        "Pose error: RMSE of each scan's points, estimate vs Stanford's poses (bun000 fixed; "
        "the reference is itself good to about 0.3 mm). Wrong kept: edges kept more than 2 mm "
        "from the reference. Open3D's pose graph is built from the same pair results two ways: "
        "as its multiway tutorial builds it (consecutive scans in bun.conf's order as certain "
        "odometry edges, the other pairs as uncertain loop closures that its line process may "
        "prune; chin → ear_back overlap by 9 %, so one certain edge is wrong, which that "
        "scheme cannot recover from), and with the maximum-fitness spanning tree as the "
        "certain edges and its chained poses as the start.",
        "",
        "Residual: median over the pairs overlapping by ≥ 30 % of their median |point-to-plane| "
        "distance (1.5 mm gate); Stanford's own poses: "
        f"{median_pair_residual(moved, truth, 1.5):.4f} mm in this measure.",
        "",
        "| strategy | mean pose error | max | residual | edges kept | wrong kept | time |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    from slscan.registration.multiview import STRATEGIES, MultiviewOptions

    for strategy in STRATEGIES:
        t0 = time.perf_counter()
        try:
            res = register_all(moved, options=MultiviewOptions(strategy=strategy))
        except Exception as exc:
            lines.append(f"| slscan {strategy} | failed: {exc} | | | | | |")
            continue
        dt = time.perf_counter() - t0
        errs = [point_rmse(m.points, T, t) for m, T, t in zip(moved, res.poses, truth, strict=True)]
        kept = [e for e in res.edges if e.kept]
        wrong = sum(
            point_rmse(
                moved[e.source].points,
                e.transformation,
                invert(truth[e.target]) @ truth[e.source],
            )
            > 2
            for e in kept
        )
        lines.append(
            f"| slscan {strategy} | {np.mean(errs[1:]):.3f} mm | {max(errs):.3f} mm | "
            f"{median_pair_residual(moved, res.poses, 1.5):.4f} mm | "
            f"{len(kept)} of {len(res.edges)} | {wrong} | {dt:.1f} s |"
        )
    lines += _o3d_pose_graph(moved, truth)
    return lines


def _o3d_pose_graph(moved, truth) -> list[str]:
    """Open3D's multiway registration: FPFH + RANSAC then GICP for every pair, then a pose
    graph optimised with its line process (it prunes uncertain edges itself), built two ways
    from the same pair results: as its tutorial does (the chain i → i+1 in bun.conf's order
    as certain odometry, the other pairs as uncertain loop closures), and with the
    maximum-fitness spanning tree as the certain edges and its chained poses as the start."""
    try:
        import open3d as o3d
    except Exception:
        return []
    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    fine, coarse = [], []
    for c in moved:
        p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c.points)).voxel_down_sample(1.5)
        p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=5, max_nn=30))
        fine.append(p)
        q = p.voxel_down_sample(3.0)
        q.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=6, max_nn=30))
        f = reg.compute_fpfh_feature(q, o3d.geometry.KDTreeSearchParamHybrid(radius=15, max_nn=100))
        coarse.append((q, f))
    n = len(moved)
    pairs = []  # (i, j, transformation i → j, information, fitness)
    for i in range(n):
        for j in range(i + 1, n):
            o3d.utility.random.seed(i * 100 + j)
            r = _o3d_ransac(reg, coarse[i][0], coarse[j][0], coarse[i][1], coarse[j][1])
            g = reg.registration_generalized_icp(
                fine[i],
                fine[j],
                5,
                r.transformation,
                reg.TransformationEstimationForGeneralizedICP(),
                reg.ICPConvergenceCriteria(max_iteration=50),
            )
            info = reg.get_information_matrix_from_point_clouds(
                fine[i], fine[j], 5, g.transformation
            )
            pairs.append((i, j, np.asarray(g.transformation), info, g.fitness))
    shared = time.perf_counter() - t0
    rows = []
    # Prim's tree on Open3D's own fitness, recording which pairs it used.
    tree_poses: list = [None] * n
    tree_poses[0] = np.eye(4)
    in_tree = set()
    by_fitness = sorted(pairs, key=lambda p: -p[4])
    while any(P is None for P in tree_poses):
        for i, j, T, _, _ in by_fitness:
            if (tree_poses[i] is None) != (tree_poses[j] is None):
                if tree_poses[i] is None:
                    tree_poses[i] = tree_poses[j] @ T
                else:
                    tree_poses[j] = tree_poses[i] @ invert(T)
                in_tree.add((i, j))
                break
    for name, certain, start in (
        ("tutorial graph", lambda i, j: j == i + 1, None),
        ("spanning-tree graph", lambda i, j: (i, j) in in_tree, tree_poses),
    ):
        t1 = time.perf_counter()
        graph = reg.PoseGraph()
        odometry = np.eye(4)
        graph.nodes.append(reg.PoseGraphNode(np.eye(4)))
        for i, j, T, _, _ in pairs:
            if start is None and j == i + 1:
                odometry = T @ odometry
                graph.nodes.append(reg.PoseGraphNode(np.linalg.inv(odometry)))
        if start is not None:
            graph.nodes = o3d.pipelines.registration.PoseGraphNodeVector(
                [reg.PoseGraphNode(P) for P in start]
            )
        for i, j, T, info, _ in pairs:
            graph.edges.append(reg.PoseGraphEdge(i, j, T, info, uncertain=not certain(i, j)))
        option = reg.GlobalOptimizationOption(
            max_correspondence_distance=5, edge_prune_threshold=0.25, reference_node=0
        )
        reg.global_optimization(
            graph,
            reg.GlobalOptimizationLevenbergMarquardt(),
            reg.GlobalOptimizationConvergenceCriteria(),
            option,
        )
        dt = shared + time.perf_counter() - t1
        poses = [np.asarray(node.pose) for node in graph.nodes]
        errs = [point_rmse(m.points, T, t) for m, T, t in zip(moved, poses, truth, strict=True)]
        wrong = 0
        for e in graph.edges:
            s, t = e.source_node_id, e.target_node_id  # transformation: s into t
            rel = invert(truth[t]) @ truth[s]
            if point_rmse(moved[s].points, np.asarray(e.transformation), rel) > 2:
                wrong += 1
        rows.append(
            f"| Open3D pose graph (GICP edges), {name} | {np.mean(errs[1:]):.3f} mm | "
            f"{max(errs):.3f} mm | {median_pair_residual(moved, poses, 1.5):.4f} mm | "
            f"{len(graph.edges)} of {n * (n - 1) // 2} | {wrong} | {dt:.1f} s |"
        )
    return rows


def projective_table(quick: bool) -> list[str]:
    """Projective vs k-d-tree point-to-plane ICP on two simulated turntable range maps."""
    import tempfile

    from slscan.decode import make_codec
    from slscan.pipeline.jobs import reconstruct, simulate_views
    from slscan.registration.poses import load_poses, relative_pose_error
    from slscan.registration.transforms import rotation_from_vector
    from slscan.simulate.renderer import RenderSettings
    from slscan.simulate.scene import Scene
    from slscan.simulate.views import turntable_motions
    from slscan.triangulate.rig import default_rig

    rig = default_rig()
    scene = Scene.from_dict(
        {
            "ambient": 0.02,
            "objects": [
                {
                    "shape": "bunny",
                    "height": 150,
                    "pose": [[1, 0, 0, 10], [0, 1, 0, 75], [0, 0, 1, 500], [0, 0, 0, 1]],
                }
            ],
        }
    )
    codec = make_codec("phase", width=rig.projector.width, height=rig.projector.height)
    motions = turntable_motions(16, np.array([0.0, 1.0, 0.0]), scene.center())[:2]
    with tempfile.TemporaryDirectory() as tmp:
        folders = simulate_views(
            scene, rig, codec, Path(tmp) / "v", motions, RenderSettings(projector_filter="bilinear")
        )
        maps = [reconstruct(f)[0] for f in folders]
        truth = load_poses(Path(tmp) / "v" / "true_poses.json")
    b, a = (PointCloud.from_rangemap(m) for m in maps)  # view 1 (source) onto view 0
    ref = invert(truth["view_00"]) @ truth["view_01"]
    start = ref @ make_transform(rotation_from_vector(np.radians([2.0, 2.0, 1.0])), [2, 2, 1])
    lines = [
        "",
        "## Registration: projective vs k-d-tree ICP on organised range maps",
        "",
        "Two simulated 1280×1024 phase-shift range maps of the bunny 22.5° apart, start 3° and "
        "3 mm off, point-to-plane, 2000 samples, one thread; the target is the full organised "
        "map for projective matching and its 3-spacing voxel cloud for the k-d tree; time "
        "includes preparing the target.",
        "",
        "| matching | time | rotation error | translation error |",
        "|---|---:|---:|---:|",
    ]
    for matching in ("kdtree", "projective"):
        o = ICPOptions(metric="point-to-plane", matching=matching)
        times = []
        for _ in range(3 if quick else 7):
            t0 = time.perf_counter()
            r = icp(a, b, start, o)
            times.append(time.perf_counter() - t0)
        deg, mm = relative_pose_error(r.transformation, ref)
        lines.append(
            f"| {matching} | {1000 * statistics.median(times):.1f} ms | {deg:.4f}° | {mm:.4f} mm |"
        )
    return lines


def run(quick: bool = False) -> list[str]:
    if not DATA.is_dir():
        return ["## Registration", "", f"skipped: {DATA} not present"]
    clouds, poses = _load()
    lines: list[str] = []
    for section in (
        lambda: fine_table(clouds, poses, quick),
        lambda: variants_table(clouds, poses, quick),
        lambda: coarse_table(clouds, poses, quick),
        lambda: multiview_table(clouds, poses),
        lambda: projective_table(quick),
    ):
        try:
            part = section()
        except Exception as exc:  # a peer's API change must not lose the other tables
            part = ["", f"(a registration table failed: {type(exc).__name__}: {exc})"]
        lines += part
        print("\n".join(part), file=sys.stderr, flush=True)
    return lines


if __name__ == "__main__":
    print("\n".join(run(quick="--quick" in sys.argv)))
