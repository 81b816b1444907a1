"""A moving scanner: 60 one-shot De Bruijn frames orbiting the bunny, tracked frame to frame
and frame to model, against the simulator's exact trajectory."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from conftest import BUNNY_SCENE, small_rig
from slscan.registration.mesh import Mesh
from slscan.registration.meshing import distances_to_mesh
from slscan.registration.pointcloud import PointCloud, RegistrationError
from slscan.registration.poses import load_poses
from slscan.registration.tracking import TrackingOptions, drift, track
from slscan.registration.transforms import point_rmse
from slscan.simulate.scene import Scene
from slscan.simulate.truth_mesh import scene_mesh
from slscan.simulate.views import orbit_motions, view_pose
from slscan.triangulate.rangemap import RangeMap


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    """60 De Bruijn frames (one colour frame each) from a scanner orbiting the bunny once,
    rising and falling by 8°; camera at half resolution, one sample per pixel (the
    benchmark's configuration: frame-to-frame drift is a random walk, so the test reproduces
    the measured run rather than a cheaper one). Returns the
    range maps as clouds, their .npz paths, the true poses and the scene."""
    from slscan.decode import make_codec
    from slscan.pipeline.jobs import reconstruct, simulate_views
    from slscan.simulate.radiometry import SensorModel
    from slscan.simulate.renderer import RenderSettings

    out = tmp_path_factory.mktemp("orbit")
    rig = small_rig(0.5)
    scene = Scene.from_dict(BUNNY_SCENE)
    codec = make_codec("debruijn", width=rig.projector.width, height=rig.projector.height)
    settings = RenderSettings(
        projector_filter="bilinear", samples_per_axis=1, sensor=SensorModel(color=True)
    )
    motions = orbit_motions(60, np.array([0.0, 1.0, 0.0]), scene.center())
    folders = simulate_views(scene, rig, codec, out / "views", motions, settings)
    paths, clouds = [], []
    for f in folders:
        rangemap = reconstruct(f)[0]
        rangemap.save_npz(out / f"{f.name}.npz")
        paths.append(out / f"{f.name}.npz")
        clouds.append(PointCloud.from_rangemap(rangemap, name=f.name))
    true = load_poses(out / "views" / "true_poses.json")
    return clouds, paths, [true[f.name] for f in folders], scene, out


def test_orbit_path_is_not_a_turntable():
    motions = orbit_motions(60, np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 500.0]))
    assert np.allclose(motions[0], np.eye(4))
    steps = [view_pose(a) @ b for a, b in itertools.pairwise(motions)]
    angles = [np.degrees(np.arccos((np.trace(s[:3, :3]) - 1) / 2)) for s in steps]
    assert 5.5 < min(angles) and max(angles) < 8.5  # 6° a step, and the wobble on top
    tilts = [np.degrees(np.arcsin(abs(m[1, 2]))) for m in motions]
    assert 6 < max(tilts) <= 8.01


def test_frame_to_model_drifts_far_less_than_frame_to_frame(orbit):
    """Drift at the last frame (RMS of its points, estimate vs truth): frame-to-model at most
    0.15 mm and half the mean of frame-to-frame over three ICP seeds, and ≤ 0.5 mm / 0.2° at
    the object; after the loop-closure refinement the fused model is within 0.1 mm of the
    true mesh on average. Frame-to-frame drift is a random walk, so one run of it proves
    little: over ICP seeds 0–5 it ended 0.09–0.55 mm (mean 0.33) and frame-to-model
    0.04–0.11 mm (mean 0.07); model 0.057 mm."""
    clouds, _, truth, scene, _ = orbit
    last = clouds[-1].points
    walks = []
    for seed in range(3):
        icp = replace(TrackingOptions().icp, seed=seed)
        f2f = track(clouds, TrackingOptions(mode="frame-to-frame", refine=False, icp=icp))
        walks.append(point_rmse(last, f2f.poses[-1], truth[-1]))
    f2m = track(clouds, TrackingOptions(mode="frame-to-model"))
    d_f2m = point_rmse(last, f2m.tracked[-1], truth[-1])
    print(f"last-frame drift: frame-to-frame {np.round(walks, 3)} mm, frame-to-model {d_f2m:.3f}")
    assert d_f2m <= 0.15 and d_f2m <= np.mean(walks) / 2
    angle, shift = drift(f2m.tracked[-1], truth[-1], scene.center())
    assert angle <= 0.2 and shift <= 0.5
    assert f2m.loop_closures > 0
    V, F = scene_mesh(scene)
    d = distances_to_mesh(f2m.model.points, Mesh(V, F))
    print(f"fused model to the truth: mean {d.mean():.4f} mm")
    assert d.mean() <= 0.1


def test_track_command(orbit, tmp_path):
    """`slscan track` on the first 20 range maps: the model and the trajectory written,
    poses keyed by file name, within 0.2° of the truth; too few frames and a non-capture
    folder refused."""
    _, paths, truth, _, _ = orbit
    paths, truth = paths[:20], truth[:20]
    model, trajectory = tmp_path / "model.ply", tmp_path / "trajectory.json"
    cli = [sys.executable, "-m", "slscan.pipeline.cli", "track"]
    run = subprocess.run(
        [*cli, *map(str, paths), "--out", str(model), "--trajectory-out", str(trajectory)],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    assert "tracked 20 frames" in run.stdout
    poses = json.loads(trajectory.read_text())["poses"]
    assert len(poses) == 20 and Mesh.load(model).vertices.shape[0] > 10000
    for T, P in zip(list(poses.values()), truth, strict=True):
        assert drift(np.asarray(T), P, np.array([10.0, 0.0, 500.0]))[0] < 0.2
    one = subprocess.run([*cli, str(paths[0]), "--out", str(model)], capture_output=True, text=True)
    assert one.returncode == 2 and "at least two frames" in one.stderr
    bad = subprocess.run(
        [*cli, str(tmp_path), str(paths[0]), "--out", str(model)], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "not a capture folder" in bad.stderr
    with pytest.raises(RegistrationError, match="organised range maps"):
        track([PointCloud(RangeMap.load_npz(paths[0]).points.reshape(-1, 3))] * 2)
