"""Shared fixtures: small virtual rigs and simulated captures rendered once per session.

Test rigs keep the default projector (1280×800, full resolution, so depth quantisation is the
real one) and shrink only the camera (fewer pixels, or a window of the full-resolution sensor),
which keeps renders to a fraction of a second.
"""

from __future__ import annotations

import gzip
import shutil
import signal
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from slscan.decode import Correspondence, GrayCode
from slscan.pipeline.demo_model import BUNNY_ON_TURNTABLE
from slscan.simulate import GroundTruth, RenderSettings, VirtualRig, plane_scene, sphere_scene
from slscan.triangulate import Rig, default_rig
from worker_crashes import (  # noqa: F401 - hooks: a crashed worker's stacks, one rerun
    pytest_runtest_logreport,
    pytest_sessionfinish,
    pytest_terminal_summary,
    record_worker_crashes,
)

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.hookimpl(trylast=True)  # after pytest's own fault handler, which a worker's replaces
def pytest_configure(config: pytest.Config) -> None:
    """Ctrl-C as a terminal sends it, also where the suite was started in the background:
    a shell starts background jobs with SIGINT ignored, Python then installs no handler, and
    the commands the interrupt tests start would inherit the ignored signal. A worker's
    fault handler writes to a file of its own (see :mod:`worker_crashes`)."""
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    record_worker_crashes(config)


# The ten Stanford bunny scans at half resolution, in the repository (tests/data/…/README.md).
BUNNY_HALF = Path(__file__).resolve().parent / "data" / "stanford_bunny_half"


def swap_files(a: Path, b: Path) -> None:
    """Exchange two files' contents by renaming (a user's frame mix-up)."""
    tmp = a.with_name(a.name + ".swap")
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)


def swap_frames(folder: Path, i: int, j: int) -> None:
    """Exchange frames ``i`` and ``j`` of a capture folder."""
    swap_files(folder / f"frame_{i:03d}.png", folder / f"frame_{j:03d}.png")


def small_rig(scale: float = 0.25) -> Rig:
    """The default rig with the camera resolution scaled by ``scale`` (same field of view)."""
    rig = default_rig()
    return rig.with_camera(rig.camera.scaled(scale))


def roi_rig(width: int, height: int) -> Rig:
    """The default rig, camera at full resolution but reading only a centred window: the
    pixel footprint (about 0.7 projector pixels) of the real rig, with few pixels."""
    rig = default_rig()
    cam = rig.camera
    return rig.with_camera(
        cam.cropped((cam.width - width) // 2, (cam.height - height) // 2, width, height)
    )


@dataclass
class SimulatedGray:
    rig: Rig
    codec: GrayCode
    frames: list[np.ndarray]
    gt: GroundTruth
    corr: Correspondence


def _simulate(scene, rig: Rig, subpixel: bool = False) -> SimulatedGray:
    codec = GrayCode(*rig.projector.size, subpixel=subpixel)
    # The ideal pixelated projector (sharp pixel edges): the integer decode must be exact.
    vr = VirtualRig(scene, rig, RenderSettings(projector_filter="nearest"))
    frames = vr.capture(codec.patterns())
    return SimulatedGray(rig, codec, frames, vr.ground_truth(), codec.decode(frames))


@pytest.fixture(scope="session")
def bunny_half_folder(tmp_path_factory) -> Path:
    """The repository's half-resolution bunny scans unpacked: ``bun.conf`` and ten ASCII PLYs
    with their range grids, as Stanford ships them."""
    folder = tmp_path_factory.mktemp("stanford_bunny_half")
    for packed in BUNNY_HALF.glob("*.ply.gz"):
        (folder / packed.stem).write_bytes(gzip.decompress(packed.read_bytes()))
    shutil.copy(BUNNY_HALF / "bun.conf", folder)
    return folder


@pytest.fixture(scope="session")
def gray_plane() -> SimulatedGray:
    """Gray code on a fronto-parallel plane at 500 mm, default noise, 320×256 window."""
    return _simulate(plane_scene(), roi_rig(320, 256))


@pytest.fixture(scope="session")
def gray_sphere() -> SimulatedGray:
    """Gray code on a 25 mm sphere at 500 mm, default noise, 300×300 window around it."""
    return _simulate(sphere_scene(), roi_rig(300, 300))


BUNNY_SCENE = BUNNY_ON_TURNTABLE  # the demo's scene: the bunny alone, on a turntable


@pytest.fixture(scope="session")
def turntable(tmp_path_factory):
    """8 turntable views of the bunny (about −y through its base), phase shift N = 8,
    through the default rig with the camera at half resolution, each manifest recording its
    turntable angle; range maps as .npz. Returns (folder, [npz paths])."""
    from slscan.decode import make_codec
    from slscan.pipeline.jobs import reconstruct, simulate_turntable
    from slscan.simulate.renderer import RenderSettings
    from slscan.simulate.scene import Scene

    out = tmp_path_factory.mktemp("turntable")
    rig = small_rig(0.5)
    codec = make_codec("phase", width=rig.projector.width, height=rig.projector.height, steps=8)
    settings = RenderSettings(projector_filter="bilinear")
    folders = simulate_turntable(
        Scene.from_dict(BUNNY_SCENE), rig, codec, out / "views", settings=settings
    )
    scans = []
    for f in folders:
        rangemap, _, _ = reconstruct(f)
        rangemap.save_npz(out / f"{f.name}.npz")
        scans.append(out / f"{f.name}.npz")
    return out, scans
