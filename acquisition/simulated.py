"""The simulated rig: a projector with display latency and a camera that renders, through
the virtual rig, whatever the projector emitted during each exposure.

With a :class:`VirtualClock` a capture takes no wall time and every run is the same. The
simulator records what each frame really saw, so tests can count wrong frames.

* :class:`SimProjector` swaps on vsync; the light changes one latency (± jitter) after the
  swap. Before the first pattern the screen is black.
* :class:`SimCamera` free-runs at its frame rate (or exposes on :meth:`~SimCamera.trigger`).
  Like a V4L2 driver, it queues up to ``buffered`` finished frames the host has not read and
  drops new ones while the queue is full, so a host that was busy reads old frames first.
  An exposure that straddles a pattern change blends the two patterns' light; optional
  dropped and torn frames.

A frame that saw one pattern ``i`` alone is the virtual rig's frame ``i`` (noise seeded by
``(seed, i)``), identical to an ideal capture's; blended and torn frames draw their own noise.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..simulate.renderer import FRAMES_IN_FLIGHT, RenderSettings, VirtualRig
from ..simulate.scene import Scene
from ..triangulate.rig import Rig
from .capture_folder import GROUND_TRUTH_FILE, RIG_FILE, CaptureWriter
from .devices import Clock, DeviceError, Frame, check_patterns
from .session import CaptureSession, Progress, SyncPolicy

if TYPE_CHECKING:
    from ..decode import Codec

BLACK = None  # what "pattern" the screen shows before the first one
BLACK_NOISE_KEY = 1_000_001  # noise stream of frames of the black screen


class SimProjector:
    """A projector of ``size`` (width, height) at ``refresh_hz`` whose light follows a swap
    by ``latency`` ± ``jitter`` seconds (uniform, seeded)."""

    def __init__(
        self,
        size: tuple[int, int],
        clock: Clock,
        refresh_hz: float = 60.0,
        latency: float = 0.0,
        jitter: float = 0.0,
        seed: int = 0,
    ) -> None:
        if latency < 0 or jitter < 0:
            raise DeviceError("simulated latency and jitter must be >= 0")
        self._size = (int(size[0]), int(size[1]))
        self.clock = clock
        self._refresh = float(refresh_hz)
        self.latency = float(latency)
        self.jitter = float(jitter)
        self._rng = np.random.default_rng(seed)
        self.patterns: list[np.ndarray] = []
        self.generation = 0
        # (time the light changed, pattern index or BLACK), in time order
        self.history: list[tuple[float, int | None]] = [(-math.inf, BLACK)]

    @property
    def size(self) -> tuple[int, int]:
        return self._size

    @property
    def refresh_hz(self) -> float:
        return self._refresh

    def upload(self, patterns: Sequence[np.ndarray]) -> None:
        check_patterns(patterns, self._size)
        self.patterns = [np.asarray(p) for p in patterns]
        self.generation += 1  # what an index means changed: cameras drop what they cached

    def show(self, index: int) -> float:
        if not 0 <= index < len(self.patterns):
            raise DeviceError(f"no uploaded pattern {index}")
        period = 1.0 / self._refresh
        swap = math.floor(self.clock.now() / period + 1.0) * period  # the next vsync
        self.clock.sleep_until(swap)
        delay = self.latency + (self._rng.uniform(-self.jitter, self.jitter) if self.jitter else 0)
        changes = max(swap + max(delay, 0.0), self.history[-1][0])  # light changes in order
        self.history.append((changes, index))
        return swap

    def emitted_during(self, t0: float, t1: float) -> list[tuple[int | None, float]]:
        """What the projector emitted during ``[t0, t1]``: (pattern index or ``None`` for
        black, fraction of the interval), in time order."""
        parts: list[tuple[int | None, float]] = []
        for n, (start, index) in enumerate(self.history):
            end = self.history[n + 1][0] if n + 1 < len(self.history) else math.inf
            overlap = min(end, t1) - max(start, t0)
            if overlap <= 0:
                continue
            if parts and parts[-1][0] == index:  # the same pattern shown again
                parts[-1] = (index, parts[-1][1] + overlap / (t1 - t0))
            else:
                parts.append((index, overlap / (t1 - t0)))
        return parts

    def close(self) -> None:
        pass


@dataclass
class FrameRecord:
    """What a simulated frame really saw: the patterns during its exposure (index or
    ``None`` for black, fraction), and whether it was torn."""

    sequence: int
    exposure_start: float
    seen: list[tuple[int | None, float]]
    torn: bool = False

    def pattern(self) -> int | None:
        """The one pattern the frame saw, or -1 when it saw a blend or was torn."""
        if self.torn or len(self.seen) != 1:
            return -1
        return self.seen[0][0]


class SimCamera:
    """A camera looking at ``rig``'s scene lit by ``projector``.

    Args:
        rig: the virtual rig that renders (its projector must match ``projector``'s size).
        frame_period: seconds between frames (free-running) or the minimum between triggers.
        exposure: seconds (default: 90 % of the frame period).
        triggered: expose on :meth:`trigger` instead of free-running.
        buffered: finished frames the driver holds until the host reads them (0: none).
        drop_rate, torn_rate: probability that a frame is lost, or torn (its top half from
            the frame before).
        timestamps: whether frames carry their exposure start (a camera without them leaves
            the session to flush).
    """

    def __init__(
        self,
        rig: VirtualRig,
        projector: SimProjector,
        clock: Clock,
        frame_period: float = 1 / 30,
        exposure: float | None = None,
        triggered: bool = False,
        buffered: int = 0,
        drop_rate: float = 0.0,
        torn_rate: float = 0.0,
        timestamps: bool = True,
        phase: float = 0.0,
        seed: int = 0,
    ) -> None:
        if frame_period <= 0 or buffered < 0:
            raise DeviceError("frame period must be > 0 and buffered frames >= 0")
        self.rig = rig
        self.projector = projector
        self.clock = clock
        self._period = float(frame_period)
        self.exposure = float(exposure) if exposure is not None else 0.9 * self._period
        self.base_exposure = self.exposure  # the virtual rig's sensor settings are for this
        self._triggered = triggered
        self.buffered = int(buffered)
        self.drop_rate, self.torn_rate = drop_rate, torn_rate
        self.timestamps = timestamps
        self.phase = float(phase)
        self.seed = seed
        self._rng = np.random.default_rng([seed, 7])
        self.records: dict[int, FrameRecord] = {}
        self._pure: dict[tuple[int, int | None, float], np.ndarray] = {}
        self._ahead: dict[tuple[int, int, float], Future[np.ndarray]] = {}
        self._queue: list[int] = []  # finished, unread frames (free-running)
        self._next_seq = self._first_after(clock.now())
        self._trigger_at: float | None = None
        self._last_image: np.ndarray | None = None

    # ------------------------------------------------------------------ Camera protocol
    @property
    def size(self) -> tuple[int, int]:
        return self.rig.rig.camera.size

    @property
    def triggered(self) -> bool:
        return self._triggered

    @property
    def frame_period(self) -> float:
        return self._period

    def configure(self, exposure: float | None = None, gain: float | None = None) -> dict:
        if exposure is not None:
            if exposure <= 0 or (not self._triggered and exposure > self._period):
                raise DeviceError(
                    f"exposure {exposure * 1e3:.1f} ms does not fit the camera's "
                    f"{self._period * 1e3:.1f} ms frame period"
                )
            self.exposure = float(exposure)
        return {"exposure": self.exposure, "gain": 0.0}

    def flush(self) -> None:
        self._advance(self.clock.now())
        self._queue.clear()

    def trigger(self) -> None:
        if not self._triggered:
            return
        self._trigger_at = self.clock.now()

    def read(self, timeout: float) -> Frame:
        now = self.clock.now()
        if self._triggered:
            if self._trigger_at is None:
                raise DeviceError("read from a triggered camera without a trigger")
            start, self._trigger_at = self._trigger_at, None
            seq = self._next_seq
            self._next_seq += 1
            self.clock.sleep_until(start + self.exposure)
            return self._frame(seq, start)
        self._advance(now)
        if self._queue:
            seq = self._queue.pop(0)
            return self._frame(seq, self._start(seq))
        while True:  # nothing queued: wait for the next frame to finish
            seq = self._next_seq
            self._next_seq += 1
            done = self._start(seq) + self.exposure
            if done - now > timeout:
                self.clock.sleep_until(now + timeout)
                raise DeviceError(f"no frame from the simulated camera within {timeout} s")
            self.clock.sleep_until(done)
            if not self._dropped():
                return self._frame(seq, self._start(seq))

    def close(self) -> None:
        pass

    # ------------------------------------------------------------------ internals
    def _start(self, seq: int) -> float:
        return self.phase + seq * self._period

    def _first_after(self, t: float) -> int:
        return max(0, math.ceil((t - self.phase - self.exposure) / self._period + 1e-9))

    def _dropped(self) -> bool:
        return self.drop_rate > 0 and self._rng.random() < self.drop_rate

    def _advance(self, t: float) -> None:
        """Queue the frames finished by ``t`` while the queue has room; drop the rest."""
        while self._start(self._next_seq) + self.exposure <= t:
            seq = self._next_seq
            self._next_seq += 1
            if len(self._queue) < self.buffered and not self._dropped():
                self._queue.append(seq)

    def _frame(self, seq: int, start: float) -> Frame:
        seen = self.projector.emitted_during(start, start + self.exposure)
        image = self._render(seen, seq)
        torn = False
        if self.torn_rate > 0 and self._rng.random() < self.torn_rate:
            top = slice(0, image.shape[0] // 2)  # the top half from the frame before
            if self._last_image is not None and not np.array_equal(
                image[top], self._last_image[top]
            ):
                image, torn = image.copy(), True
                image[top] = self._last_image[top]
        self.records[seq] = FrameRecord(seq, start, seen, torn)
        self._last_image = image
        return Frame(
            image=image,
            sequence=seq,
            exposure_start=start if self.timestamps else None,
            exposure=self.exposure,
            received=self.clock.now(),
        )

    def _pattern(self, index: int | None) -> np.ndarray:
        if index is None:
            return np.zeros_like(self.projector.patterns[0])
        return self.projector.patterns[index]

    def _render_ahead(self, index: int) -> None:
        """Start rendering the frames of the patterns after ``index`` on the virtual rig's
        worker threads (a capture shows its patterns in order): the same frames, while this
        one renders. Frames of an earlier upload are forgotten. (A rig that renders on the
        caller's thread, as full Mitsuba renders do, gains nothing by it: not called.)"""
        generation = self.projector.generation
        self._ahead = {k: f for k, f in self._ahead.items() if k[0] == generation}
        last = min(index + FRAMES_IN_FLIGHT, len(self.projector.patterns))
        for later in range(index + 1, last):
            key = (generation, later, self.exposure)
            if key not in self._pure and key not in self._ahead:
                self._ahead[key] = self.rig.frame_async(self._pattern(later), later)

    def _render(self, seen: list[tuple[int | None, float]], seq: int) -> np.ndarray:
        gain = self.exposure / self.base_exposure  # light collected ∝ exposure time
        if len(seen) == 1:
            index = seen[0][0]
            cached = (self.projector.generation, index, self.exposure)
            if gain == 1.0 and index is not None and self.rig.renders_in_background:
                self._render_ahead(index)
            if cached not in self._pure:
                key = BLACK_NOISE_KEY if index is None else index
                if gain == 1.0:
                    ahead = self._ahead.pop(cached, None)
                    self._pure[cached] = (
                        ahead.result()
                        if ahead is not None
                        else self.rig.frame(self._pattern(index), key)
                    )
                else:
                    rng = np.random.default_rng([self.rig.settings.seed, key, 7, round(gain * 1e6)])
                    radiance = gain * self.rig.radiance(self._pattern(index), key)
                    self._pure[cached] = self.rig.settings.sensor.capture(radiance, rng)
            return self._pure[cached]
        radiance = sum(w * self.rig.radiance(self._pattern(i), seq) for i, w in seen)
        rng = np.random.default_rng([self.rig.settings.seed, 1_000_003, seq])
        return self.rig.settings.sensor.capture(gain * radiance, rng)


def ideal_rig(
    virtual: VirtualRig, clock: Clock | None = None
) -> tuple[SimProjector, SimCamera, Clock]:
    """A simulated rig whose frames are exactly the virtual rig's: no display latency, and a
    triggered camera with a short exposure, so each frame sees one pattern."""
    from .devices import VirtualClock

    clock = clock or VirtualClock()
    projector = SimProjector(virtual.rig.projector.size, clock)
    camera = SimCamera(virtual, projector, clock, triggered=True, exposure=1e-3)
    return projector, camera, clock


def simulate_capture(
    scene: Scene,
    rig: Rig,
    codec: Codec,
    out: str | Path,
    settings: RenderSettings | None = None,
    progress: Callable[[str], Progress] | None = None,
    resume: bool = False,
    pose: np.ndarray | None = None,
    turntable: tuple[np.ndarray, np.ndarray, float] | None = None,
) -> Path:
    """Render ``codec``'s patterns through the virtual rig into a capture folder (frames, rig
    file, ground truth), through the capture session of a simulated rig with ideal timing.
    With ``resume``, frames already in the folder are kept.

    ``progress`` makes a progress callback for a named stage (e.g. a progress bar).
    ``pose`` is the view's pose stored in the ground truth (4×4 camera → common frame;
    identity for a single view); ``turntable`` (axis, centre in mm, angle in degrees) is
    recorded in the manifest, as a rig with a turntable records it.
    """
    from ..decode import CodecError

    if codec.width != rig.projector.width or codec.height != rig.projector.height:
        raise CodecError(
            f"the codec is for a {codec.width}x{codec.height} projector but the rig's projector "
            f"is {rig.projector.width}x{rig.projector.height}"
        )
    settings = settings or RenderSettings()
    out = Path(out)
    writer = CaptureWriter(
        out,
        codec.name,
        codec.params(),
        codec.pattern_names(),
        simulated_camera_info(scene, rig, settings, pose),
        resume=resume,
    )
    if resume and writer.manifest.get("complete") and not writer.missing_frames():
        return out  # resuming a complete capture does nothing
    truth = None
    try:
        virtual = VirtualRig(scene, rig, settings)
        n = settings.samples_per_axis
        virtual.precompute(progress(f"precompute ({n}x{n} sample passes)") if progress else None)
        # The ground truth is compressed (a second) while the frames render: zlib and the
        # PNG encoder release the GIL.
        truth = write_simulation_files(writer, virtual, pose, turntable, background=True)
        projector, camera, clock = ideal_rig(virtual)
        session = CaptureSession(projector, camera, clock, IDEAL)
        todo = len(writer.missing_frames())
        bar = progress(f"render {todo} frames") if progress else None
        session.capture(codec.patterns(), writer, bar)
        truth.result()
        writer.set_ground_truth(GROUND_TRUTH_FILE)
    except BaseException:
        if truth is not None:  # let it finish: its temporary file must not outlive abandon
            truth.exception()
        writer.abandon()  # a run that failed before its first frame leaves no stub
        raise
    writer.finish()
    return out


IDEAL = SyncPolicy(settle=0.0, verify=False)
"""The ideal simulated rig's policy: its timing is exact by construction."""


def simulated_camera_info(
    scene: Scene, rig: Rig, settings: RenderSettings, pose: np.ndarray | None = None
) -> dict[str, Any]:
    """The manifest's camera entry for a simulated capture: what a resumed capture must
    match (the writer compares it), with the sensor's settings."""
    return {
        "source": "slscan.simulate",
        "scene_sha256": _digest(repr(scene)),
        "rig_sha256": _digest(
            b"".join(np.ascontiguousarray(a, float).tobytes() for a in _rig_arrays(rig))
        ),
        "pose": None if pose is None else np.asarray(pose, float).round(9).tolist(),
        "width": rig.camera.width,
        "height": rig.camera.height,
        "bit_depth": settings.sensor.bits,
        "exposure": settings.sensor.exposure,
        "light": settings.light,
        "method": settings.method,
        "seed": settings.seed,
    }


def write_simulation_files(
    writer: CaptureWriter,
    virtual: VirtualRig,
    pose: np.ndarray | None = None,
    turntable: tuple[np.ndarray, np.ndarray, float] | None = None,
    background: bool = False,
) -> Future | None:
    """The rig file and the ground truth of a simulated capture, recorded in its manifest.
    With ``background``, the ground truth is written on a thread: the returned future
    finishes it, and the caller records it (``writer.set_ground_truth``) once it is done."""
    out = writer.folder
    virtual.rig.save(out / RIG_FILE)
    writer.set_rig(RIG_FILE)
    if turntable is not None:
        axis, center, angle = turntable
        writer.set_turntable(list(axis), list(center), angle)
    truth = virtual.ground_truth()
    if pose is not None:
        truth.pose = np.asarray(pose, float)
    if background:
        pool = ThreadPoolExecutor(1, thread_name_prefix="slscan-ground-truth")
        future = pool.submit(truth.save, out / GROUND_TRUTH_FILE)
        pool.shutdown(wait=False)  # the thread ends with the save
        return future
    truth.save(out / GROUND_TRUTH_FILE)
    writer.set_ground_truth(GROUND_TRUTH_FILE)
    return None


def _digest(data: str | bytes) -> str:
    return hashlib.sha256(data.encode() if isinstance(data, str) else data).hexdigest()


def _rig_arrays(rig: Rig) -> list[np.ndarray]:
    c, p = rig.camera, rig.projector
    return [c.K, c.dist, np.asarray(c.size), p.K, p.dist, np.asarray(p.size), rig.R, rig.t]
