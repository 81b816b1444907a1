"""A moving scanner: the pose of every frame of a sequence of one-shot scans, and the fused
model, as KinectFusion does it (Newcombe et al. 2011; with point-based fusion, Keller et al.
2013).

*Frame-to-model*: the model fused so far is rendered into the camera at the predicted pose
(constant velocity), giving an organised map of model points and normals; the new range map
is aligned to it by projective point-to-plane ICP, then fused at the pose found. Each frame
is aligned to everything seen before, so errors do not add up. *Frame-to-frame*: each range
map aligned to the previous one, the poses chained; its small errors accumulate (drift).
The first frame's camera frame is the model's frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..errors import SlscanError
from ..triangulate.lens import project
from ..triangulate.rig import Device
from .fusion import FusedModel, FusionOptions, PointFusion
from .icp import ICPOptions, icp, prepare_target
from .pointcloud import OrganisedGrid, PointCloud, RegistrationError, grid_spacing
from .transforms import apply, invert, rotate, rotation_angle

TRACKING_MODES = ("frame-to-model", "frame-to-frame")
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class TrackingOptions:
    """Attributes:
    mode: one of :data:`TRACKING_MODES`.
    icp: the projective point-to-plane ICP of each frame.
    fusion: the model's association gates (every point kept: ``min_views`` applies only
        to the final model).
    constant_velocity: predict each pose by repeating the last step (else the last pose:
        ICP's first gate, 20 spacings, covers a step of several degrees).
    refine: after tracking, register each frame with the frames ``neighbours`` steps on
        and with every earlier frame seen from within ``loop_angle`` degrees (the loop
        closures a full orbit makes), optimise all poses as a pose graph (robust weights),
        and fuse again: the drift that frame-to-model tracking leaves mid-sequence, and
        that only the loop closure reveals, is spread over the loop.
    """

    mode: str = "frame-to-model"
    icp: ICPOptions = field(
        default_factory=lambda: ICPOptions(
            metric="point-to-plane",
            matching="projective",
            samples=4000,
            gates=(20.0, 8.0, 4.0, 2.0),
            max_iterations=80,
            tolerance=1e-5,
        )
    )
    fusion: FusionOptions = field(default_factory=lambda: FusionOptions(min_views=2))
    constant_velocity: bool = False
    refine: bool = True
    neighbours: tuple[int, ...] = (1, 2, 4)
    loop_angle: float = 30.0

    def __post_init__(self) -> None:
        if self.mode not in TRACKING_MODES:
            raise SlscanError(f"unknown tracking mode {self.mode!r}; use one of {TRACKING_MODES}")


@dataclass
class TrackingResult:
    """``poses[k]`` carries frame k's camera-frame points into frame 0's (after the
    refinement, if run; ``tracked`` holds the poses as tracking found them); ``model`` the
    fused points; per frame the ICP's inlier share and point-to-plane RMSE; the refinement's
    ``edges`` and, among them, ``loop_closures``."""

    poses: list[np.ndarray]
    model: FusedModel
    fitness: list[float]
    rmse: list[float]
    mode: str
    tracked: list[np.ndarray] = field(default_factory=list)
    edges: int = 0
    loop_closures: int = 0


def render_model(
    points: np.ndarray, normals: np.ndarray, camera: Device, world_to_camera: np.ndarray
) -> PointCloud:
    """The model as the camera at ``world_to_camera`` would see it: each model point
    projected to its nearest pixel, the nearest point kept per pixel (a z-buffer), in that
    camera's frame — an organised cloud for projective matching."""
    local = apply(world_to_camera, points)
    nrm = rotate(world_to_camera, normals)
    front = local[:, 2] > 0
    # Points seen from behind belong to the far side of the model.
    front &= np.einsum("ij,ij->i", nrm, local) < 0
    local, nrm = local[front], nrm[front]
    W, H = camera.size
    uv = project(local, camera)
    col = np.round(uv[:, 0]).astype(np.int64)
    row = np.round(uv[:, 1]).astype(np.int64)
    ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    local, nrm, flat = local[ok], nrm[ok], (row * W + col)[ok]
    order = np.argsort(-local[:, 2])  # far to near: the nearest is written last and wins
    grid_pts = np.full((H * W, 3), np.nan)
    grid_nrm = np.full((H * W, 3), np.nan)
    grid_pts[flat[order]] = local[order]
    grid_nrm[flat[order]] = nrm[order]
    grid_pts = grid_pts.reshape(H, W, 3)
    grid_nrm = grid_nrm.reshape(H, W, 3)
    mask = np.all(np.isfinite(grid_pts), axis=-1)
    grid = OrganisedGrid(camera, grid_pts, grid_nrm, mask)
    return PointCloud(
        grid_pts[mask],
        grid_nrm[mask],
        spacing=grid_spacing(grid_pts, mask),
        grid=grid,
        pixels=np.argwhere(mask),
        grid_shape=mask.shape,
        name="the model rendered into the predicted view",
    )


def track(
    clouds: list[PointCloud],
    options: TrackingOptions | None = None,
    progress: Progress | None = None,
) -> TrackingResult:
    """Track a sequence of organised scans (``PointCloud.from_rangemap``, in capture order).

    Raises:
        RegistrationError: fewer than two frames, a frame without its organised grid, or a
            frame that loses track (too few correspondences: the motion between frames was
            too fast, or the view left the object), named.
    """
    o = options or TrackingOptions()
    if len(clouds) < 2:
        raise RegistrationError("tracking needs at least two frames")
    for c in clouds:
        if c.grid is None:
            raise RegistrationError(
                f"{c.name}: tracking needs organised range maps with their camera (.npz)"
            )
    spacing = float(np.median([c.spacing for c in clouds]))
    fusion = PointFusion(spacing, o.fusion, all(c.colors is not None for c in clouds))
    poses = [np.eye(4)]
    fitness, rmse = [1.0], [0.0]
    fusion.add(clouds[0], poses[0])
    for k in range(1, len(clouds)):
        frame = clouds[k]
        step = np.eye(4)
        if o.constant_velocity and len(poses) > 1:
            step = invert(poses[-2]) @ poses[-1]  # the last step again
        predicted = poses[-1] @ step
        if o.mode == "frame-to-model":
            target = render_model(fusion.X, fusion.N, frame.grid.camera, invert(predicted))
            start = np.eye(4)  # the frame's motion relative to the predicted camera
        else:
            target = clouds[k - 1]
            start = step
        try:
            result = icp(frame, prepare_target(target, o.icp), start, o.icp)
        except RegistrationError as exc:
            raise RegistrationError(f"lost track at {frame.name} (frame {k}): {exc}") from None
        if result.fitness < 0.2:
            raise RegistrationError(
                f"lost track at {frame.name} (frame {k}): only {result.fitness:.0%} of it "
                "matched the model (moved too far between frames?)"
            )
        if o.mode == "frame-to-model":
            pose = predicted @ result.transformation
        else:
            pose = poses[-1] @ result.transformation
        poses.append(pose)
        fitness.append(result.fitness)
        rmse.append(result.point_to_plane_rmse)
        fusion.add(frame, pose)
        if progress:
            progress(f"track ({o.mode})", k, len(clouds) - 1)
    if not o.refine:
        return TrackingResult(poses, fusion.model(), fitness, rmse, o.mode, poses)
    refined, edges, closures = refine_trajectory(clouds, poses, o, progress)
    fusion = PointFusion(spacing, o.fusion, fusion.colors)
    for frame, pose in zip(clouds, refined, strict=True):
        fusion.add(frame, pose)
    return TrackingResult(refined, fusion.model(), fitness, rmse, o.mode, poses, edges, closures)


def refine_trajectory(
    clouds: list[PointCloud],
    poses: list[np.ndarray],
    o: TrackingOptions,
    progress: Progress | None = None,
) -> tuple[list[np.ndarray], int, int]:
    """A pose graph over the tracked frames: edges to the next ``o.neighbours`` frames and
    loop closures to earlier frames whose viewing direction is within ``o.loop_angle``
    degrees, each a projective ICP started from the tracked poses; edges with less than a
    third of overlap are dropped; the graph optimised with robust weights, frame 0 fixed.

    Returns:
        The refined poses, the number of edges and of loop closures among them.
    """
    from .multiview import Edge, optimise_pose_graph

    n = len(clouds)
    pairs = {(i, i + d) for d in o.neighbours for i in range(n - d)}
    closures = set()
    cos_loop = np.cos(np.radians(o.loop_angle))
    for i in range(n):
        for j in range(i + max(o.neighbours) + 1, n):
            # The angle between the two cameras' viewing axes in the common frame.
            if poses[i][:3, 2] @ poses[j][:3, 2] >= cos_loop:
                closures.add((i, j))
    prepared: dict[int, object] = {}
    edges = []
    todo = sorted(pairs | closures)
    for count, (i, j) in enumerate(todo, 1):
        if j not in prepared:
            prepared[j] = prepare_target(clouds[j], o.icp)
        start = invert(poses[j]) @ poses[i]
        try:
            result = icp(clouds[i], prepared[j], start, o.icp)  # type: ignore[arg-type]
        except RegistrationError:
            continue
        if result.fitness >= 1 / 3:
            edges.append(Edge(i, j, result))
        if progress:
            progress("refine the trajectory", count, len(todo))
    refined, _ = optimise_pose_graph(edges, poses, 0)
    kept = sum(1 for e in edges if (e.source, e.target) in closures)
    return refined, len(edges), kept


def drift(estimated: np.ndarray, truth: np.ndarray, at: np.ndarray) -> tuple[float, float]:
    """Rotation (degrees) and translation at the point ``at`` (the object's centre, mm)
    between an estimated and a true pose."""
    E = invert(truth) @ estimated
    angle = np.degrees(rotation_angle(E[:3, :3]))
    return float(angle), float(np.linalg.norm(E[:3, :3] @ at + E[:3, 3] - at))
