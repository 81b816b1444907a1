"""A capture from device names: ``screen:1`` / ``sim`` / ``none`` for the projector;
``opencv:0`` / ``opencv:URL`` / ``opencv:dir/frame_%03d.png`` / ``genicam:0[@producer.cti]`` /
``folder:DIR`` / ``sim`` for the camera; through the capture session into a capture folder
(what ``slscan capture`` and ``slscan calibrate-latency`` run).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .capture_folder import RIG_FILE, CaptureWriter
from .devices import Camera, Clock, DeviceError, MonotonicClock, Projector, VirtualClock
from .latency import LatencyCalibration, calibrate_latency
from .session import CaptureSession, Progress, SyncPolicy

if TYPE_CHECKING:
    from ..decode import Codec
    from ..simulate.renderer import RenderSettings
    from ..simulate.scene import Scene
    from ..triangulate.rig import Rig

PROJECTORS = "screen:N (monitor N), sim (the virtual rig) or none (replays)"
CAMERAS = (
    "opencv:INDEX, opencv:URL, opencv:PATTERN%03d.png, genicam:INDEX[@PRODUCER.cti], "
    "folder:DIR or sim"
)


@dataclass
class VirtualRigOptions:
    """The simulated rig behind ``sim`` devices: scene, rig, render settings, and the timing
    faults of a real one (display latency and jitter in s, stale frames the camera buffers,
    its frame rate); ``realtime`` runs on the wall clock instead of a virtual one."""

    scene: Scene
    rig: Rig
    settings: RenderSettings
    latency: float = 0.03
    jitter: float = 0.002
    buffered: int = 2
    camera_fps: float = 30.0
    realtime: bool = False
    virtual: Any = field(default=None, repr=False)

    def renderer(self):
        """The virtual rig, precomputed once."""
        if self.virtual is None:
            from ..simulate.renderer import VirtualRig

            self.virtual = VirtualRig(self.scene, self.rig, self.settings)
            self.virtual.precompute()
        return self.virtual

    def record(self) -> dict[str, Any]:
        from .simulated import simulated_camera_info

        return simulated_camera_info(self.scene, self.rig, self.settings) | {
            "latency_ms": self.latency * 1e3,
            "jitter_ms": self.jitter * 1e3,
            "buffered": self.buffered,
            "camera_fps": self.camera_fps,
        }


@dataclass
class Devices:
    projector: Projector
    camera: Camera
    clock: Clock
    sim: VirtualRigOptions | None = None

    def close(self) -> None:
        for device in (self.camera, self.projector):
            device.close()


def open_devices(
    projector: str,
    camera: str,
    size: tuple[int, int] | None,
    grey: bool = True,
    sim: VirtualRigOptions | None = None,
) -> Devices:
    """Open the named projector (of ``size``, width × height; ``None``: the monitor's) and
    camera.

    Raises:
        DeviceError: an unknown name, ``sim`` without a scene, a device that does not open.
    """
    uses_sim = "sim" in (projector, camera)
    if uses_sim and sim is None:
        raise DeviceError("the simulated projector and camera need a scene (--scene)")
    if uses_sim and (projector, camera) != ("sim", "sim"):
        raise DeviceError("the simulated camera sees only the simulated projector: use both")
    clock: Clock = VirtualClock() if uses_sim and not sim.realtime else MonotonicClock()
    if projector == "sim":
        from .simulated import SimCamera, SimProjector

        virtual = sim.renderer()
        proj = SimProjector(
            sim.rig.projector.size,
            clock,
            latency=sim.latency,
            jitter=sim.jitter,
            seed=sim.settings.seed,
        )
        cam = SimCamera(
            virtual,
            proj,
            clock,
            1.0 / sim.camera_fps,
            buffered=sim.buffered,
            phase=0.0123,
            seed=sim.settings.seed,
        )
        return Devices(proj, cam, clock, sim)
    proj = _open_projector(projector, size, clock)
    try:
        cam = _open_camera(camera, grey, clock)
    except BaseException:
        proj.close()
        raise
    return Devices(proj, cam, clock)


def _open_projector(spec: str, size: tuple[int, int] | None, clock: Clock) -> Projector:
    kind, _, arg = spec.partition(":")
    if kind == "screen":
        from .screen import ScreenProjector

        if not arg.isdigit():
            raise DeviceError(f"--projector {spec}: give the monitor's number, e.g. screen:1")
        return ScreenProjector(int(arg), size, clock)
    if spec == "none":
        from .cameras import NullProjector

        if size is None:
            raise DeviceError("--projector none needs the projector's size (--projector-size)")
        return NullProjector(size, clock)
    raise DeviceError(f"unknown projector {spec!r}: use {PROJECTORS}")


def _open_camera(spec: str, grey: bool, clock: Clock) -> Camera:
    kind, _, arg = spec.partition(":")
    if kind == "opencv" and arg:
        from .cameras import OpenCVCamera

        return OpenCVCamera(int(arg) if arg.isdigit() else arg, grey, clock)
    if kind == "folder" and arg:
        from .cameras import ReplayCamera

        return ReplayCamera(arg, grey, clock)
    if kind == "genicam":
        from .genicam import GenICamCamera

        index, _, cti = arg.partition("@")
        if not index.isdigit():
            raise DeviceError(f"--camera {spec}: give the camera's number, e.g. genicam:0")
        return GenICamCamera(int(index), cti or None, grey, clock)
    raise DeviceError(f"unknown camera {spec!r}: use {CAMERAS}")


def run_capture(
    codec: Codec,
    devices: Devices,
    out: str | Path,
    policy: SyncPolicy,
    camera_info: dict[str, Any],
    rig: Rig | None = None,
    calibrate: bool = False,
    resume: bool = False,
    progress: Callable[[str], Progress] | None = None,
) -> Path:
    """Capture ``codec``'s patterns through ``devices`` into ``out``; with ``calibrate``,
    measure the display latency first and use its settle time. ``rig`` (its camera must
    fit the camera's frames) is written with the capture; a simulated capture also gets its
    ground truth.

    Raises:
        DeviceError: the camera's frames differ from the rig's camera or the projector's
            size from the codec's.
        CaptureError: a frame that fails its checks after the retries (see the session).
    """
    if devices.projector.size != (codec.width, codec.height):
        w, h = devices.projector.size
        raise DeviceError(
            f"the projector is {w}x{h} but the patterns are for {codec.width}x{codec.height}: "
            "give the codec the projector's resolution"
        )
    if rig is not None and tuple(devices.camera.size) != rig.camera.size:
        w, h = devices.camera.size
        raise DeviceError(
            f"the camera's frames are {w}x{h} but the rig's camera is "
            f"{rig.camera.width}x{rig.camera.height}: use the rig calibrated for this camera"
        )
    available = getattr(devices.camera, "frame_count", None)  # a replay's frames
    if available is not None and available != codec.frame_count:
        raise DeviceError(
            f"the replayed folder has {available} frames but the {codec.name} patterns are "
            f"{codec.frame_count}: replay a capture of the same codec and parameters"
        )
    out = Path(out)
    camera_info = {**camera_info, "width": devices.camera.size[0], "height": devices.camera.size[1]}
    writer = CaptureWriter(
        out, codec.name, codec.params(), codec.pattern_names(), camera_info, resume=resume
    )
    if resume and writer.manifest.get("complete") and not writer.missing_frames():
        return out
    try:
        return _capture_into(codec, devices, writer, policy, rig, calibrate, progress)
    except BaseException:
        writer.abandon()  # failed before its first frame: no stub left behind
        raise


def _capture_into(
    codec: Codec,
    devices: Devices,
    writer: CaptureWriter,
    policy: SyncPolicy,
    rig: Rig | None,
    calibrate: bool,
    progress: Callable[[str], Progress] | None,
) -> Path:
    out = writer.folder
    sync: dict[str, Any] = {}
    if calibrate:
        cal = calibrate_latency(devices.projector, devices.camera, devices.clock)
        policy = replace(policy, settle=cal.settle)
        sync["latency_calibration"] = cal.record()
    if devices.sim is not None:
        from .simulated import write_simulation_files

        write_simulation_files(writer, devices.sim.renderer())
    elif rig is not None:
        rig.save(out / RIG_FILE)
        writer.set_rig(RIG_FILE)
    session = CaptureSession(devices.projector, devices.camera, devices.clock, policy)
    todo = len(writer.missing_frames())
    t0 = devices.clock.now()
    records = session.capture(
        codec.patterns(), writer, progress(f"capture {todo} frames") if progress else None
    )
    elapsed = devices.clock.now() - t0
    sync.update(
        settle_ms=round(session.settle * 1e3, 3),
        policy={
            "flush": policy.flush,
            "timestamps": policy.use_timestamps,
            "verify": policy.verify,
            "retries": policy.retries,
        },
        camera_settings=session.camera_settings,
        frames_read=session.frames_taken,
        retakes=session.retakes,
        seconds_per_pattern=round(elapsed / max(1, len(records)), 6),
    )
    writer.set_sync(sync)
    writer.finish()
    return out


def measure_latency(devices: Devices, steps: int = 10, hold: float = 0.5) -> LatencyCalibration:
    """The display latency of ``devices`` (see :mod:`.latency`)."""
    return calibrate_latency(devices.projector, devices.camera, devices.clock, steps, hold)
