"""The capture session: show each pattern, capture the frame that belongs to it, verify it,
write it — the same loop for a real rig and a simulated one.

Software synchronisation (no hardware trigger between projector and camera):

1. ``show`` returns when the pattern was handed to the display; the light changes one
   *display latency* later (input lag, scan-out, settling). The session waits the *settle
   time* (the latency's high percentile plus one refresh, from :mod:`.latency`).
2. It then drops every buffered frame and takes the first frame whose exposure began after
   the settle time (by the camera's timestamps; a camera without them loses one more frame),
   or triggers a triggerable camera.
3. Every frame is verified from the images alone (:mod:`.verify`). A failed check retakes
   the frame at a longer settle time (then also the frames its relation used); after
   ``retries`` the capture stops with the frame named, never keeping a wrong frame.

Each written frame records when its pattern was shown, when its exposure began, the settle
time, its check and its retries, in the capture manifest.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from .capture_folder import CaptureError, CaptureWriter
from .devices import Camera, Clock, DeviceError, Frame, Projector, white_level
from .hdr import hdr_frame
from .verify import Check, FrameVerifier

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class SyncPolicy:
    """How the session synchronises and checks.

    Attributes:
        settle: seconds from a pattern's buffer swap to the first exposure that may see it.
        exposure: requested exposure (s), rounded to a whole number of refresh periods
            (a DLP projector's grey levels and colours are time-multiplexed within one);
            ``None`` leaves the camera as it is.
        flush: drop buffered frames after the settle time.
        use_timestamps: skip frames whose exposure began before the settle time.
        verify: check every frame (:mod:`.verify`) and retake the ones that fail.
        retries: retakes of a failing frame before the capture stops.
        growth: each retake multiplies the settle time by this and adds one refresh.
        gamma: the projector's response exponent, for checking grey-level patterns.
        timeout: seconds to wait for one frame.
        dark_reference: before the first pattern, take a frame of the black projector (not
            written) for the first frame's check; off for replays, whose frames are given.
        hdr: exposures (s) to take of every pattern and merge into one linear 16-bit frame
            (:mod:`.hdr`); empty for one exposure.
    """

    settle: float = 0.1
    exposure: float | None = None
    flush: bool = True
    use_timestamps: bool = True
    verify: bool = True
    retries: int = 4
    growth: float = 2.0
    gamma: float = 1.0
    timeout: float = 5.0
    dark_reference: bool = True
    hdr: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not (self.settle >= 0 and math.isfinite(self.settle)):
            raise CaptureError(f"settle time must be >= 0 s, got {self.settle}")
        if self.exposure is not None and not self.exposure > 0:
            raise CaptureError(f"exposure must be > 0 s, got {self.exposure}")
        if self.retries < 0 or self.growth < 1:
            raise CaptureError("retries must be >= 0 and growth >= 1")
        if len(self.hdr) == 1 or any(not e > 0 for e in self.hdr):
            raise CaptureError(f"HDR needs two or more exposures > 0 s, got {list(self.hdr)}")


NAIVE = SyncPolicy(settle=0.1, flush=False, use_timestamps=False, verify=False)
"""What peers do (SLStudio, scan3d-capture): show, sleep 100 ms, take the next frame."""


def whole_refreshes(exposure: float, refresh_hz: float) -> float:
    """``exposure`` rounded to a whole number (≥ 1) of refresh periods, in seconds."""
    period = 1.0 / refresh_hz
    return max(1, round(exposure / period)) * period


class CaptureSession:
    """Drives ``projector`` and ``camera`` on ``clock`` under ``policy``.

    Args:
        white_level: the camera's saturation level in DN for the checks (``None``: the
            frames' dtype maximum).
    """

    def __init__(
        self,
        projector: Projector,
        camera: Camera,
        clock: Clock,
        policy: SyncPolicy | None = None,
        white_level: float | None = None,
    ) -> None:
        self.projector = projector
        self.camera = camera
        self.clock = clock
        self.policy = policy or SyncPolicy()
        self.white_level = white_level
        self.camera_settings: dict[str, Any] = {}
        if self.policy.exposure is not None:
            exposure = whole_refreshes(self.policy.exposure, projector.refresh_hz)
            self.camera_settings = camera.configure(exposure=exposure)
        self.settle = self.policy.settle  # grows where a retake needed longer
        self.frames_taken = 0  # every frame read, kept or not (retakes, stale frames)
        self.retakes = 0

    # ------------------------------------------------------------------ one frame
    def acquire(self, index: int, settle: float | None = None) -> tuple[Frame, float]:
        """Show pattern ``index`` and take its frame; returns (frame, time shown).

        Raises:
            DeviceError: the camera delivered a frame of another size than it says.
        """
        policy = self.policy
        settle = policy.settle if settle is None else settle
        shown = self.projector.show(index)
        not_before = shown + settle
        self.clock.sleep_until(not_before)
        if not policy.hdr:
            return self._check_size(self._fresh_frame(not_before)), shown
        frames = []
        for exposure in policy.hdr:  # the pattern stays on: each exposure right after
            self.camera.configure(exposure=exposure)
            frames.append(self._check_size(self._fresh_frame(max(not_before, self.clock.now()))))
        white = white_level(frames[0].image.dtype, self.white_level)
        merged = hdr_frame([f.image for f in frames], policy.hdr, white)
        first = frames[0]
        return Frame(merged, first.sequence, first.exposure_start, None, frames[-1].received), shown

    def _fresh_frame(self, not_before: float) -> Frame:
        """The first frame whose exposure began at or after ``not_before``."""
        policy = self.policy
        if policy.flush:
            self.camera.flush()
        if self.camera.triggered:
            self.camera.trigger()
            return self._read()
        frame = self._read()
        if policy.use_timestamps:
            if frame.exposure_start is None:
                frame = self._read()  # unknown start: the frame after the flush may predate it
            else:
                for _ in range(64):
                    if frame.exposure_start >= not_before - 1e-9:
                        break
                    frame = self._read()
                else:
                    raise DeviceError("the camera keeps delivering frames older than the pattern")
        return frame

    def _read(self) -> Frame:
        self.frames_taken += 1
        return self.camera.read(self.policy.timeout)

    # ------------------------------------------------------------------ a sequence
    def capture(
        self,
        patterns: Sequence[np.ndarray],
        writer: CaptureWriter,
        progress: Progress | None = None,
    ) -> list[dict[str, Any]]:
        """Capture ``patterns`` into ``writer``'s folder (only the frames it still lacks, so
        an interrupted capture resumes), verifying each; returns the per-frame records.

        Raises:
            CaptureError: a frame still fails its check after the retries, naming it and why.
            DeviceError: the camera stops delivering frames, or delivers the wrong size.
        """
        policy = self.policy
        n = len(patterns)
        black = np.zeros_like(np.asarray(patterns[0]))
        self.projector.upload([*patterns, black])  # black last: the pre-roll's reference
        verifier = (
            FrameVerifier(patterns, policy.gamma, self.white_level) if policy.verify else None
        )
        todo = writer.missing_frames()
        accepted: dict[int, np.ndarray] = {}
        if verifier is not None:  # a resumed capture: the written frames later checks use
            needed = {j for k in todo for j in (verifier.relations[k] or {}) if j not in todo}
            accepted = {j: verifier.sample(writer.read_frame(j)) for j in sorted(needed)}
        previous: tuple[int | None, np.ndarray] | None = None
        if verifier is not None and policy.dark_reference:
            dark, _ = self.acquire(n)
            previous = (None, verifier.sample(dark.image))
        records: dict[int, dict[str, Any]] = {}
        with BackgroundWriter(writer) as background:
            for done, k in enumerate(todo):
                previous = self._take(k, verifier, accepted, previous, background, records)
                if progress is not None:
                    progress(done + 1, len(todo))
        return [records[k] for k in todo]

    def _take(
        self,
        k: int,
        verifier: FrameVerifier | None,
        accepted: dict[int, np.ndarray],
        previous: tuple[int | None, np.ndarray] | None,
        writer: BackgroundWriter,
        records: dict[int, dict[str, Any]],
    ) -> tuple[int | None, np.ndarray] | None:
        """Frame ``k``: acquired, verified (retaken as needed), written, its record in
        ``records``; returns what the next frame's change check compares with."""
        policy = self.policy
        settle = self.settle
        retries = 0
        while True:
            frame, shown = self.acquire(k, settle)
            t0 = time.perf_counter()
            check = Check(True, "none")
            sample = None
            if verifier is not None:
                sample = verifier.sample(frame.image)
                check = verifier.check(k, sample, accepted, previous, frame.image.dtype)
            verify_s = time.perf_counter() - t0
            if check.ok:
                break
            retries += 1
            self.retakes += 1
            if retries > policy.retries:
                raise CaptureError(
                    f"frame {k} failed verification {retries} times ({check.reason}; last "
                    f"settle time {settle * 1e3:.0f} ms): the display latency may be longer "
                    "than calibrated (run slscan calibrate-latency), the camera may be "
                    "buffering frames, or the projector response may not be linear (pass "
                    "its gamma)"
                )
            settle = settle * policy.growth + 1.0 / self.projector.refresh_hz
            if retries >= 2 and check.kind == "relation":
                # Retaking this frame alone did not help: one of the frames its relation
                # used may be the wrong one. Retake those too (in order), then this one.
                for j in check.frames[:-1]:
                    redo, redo_shown = self.acquire(j, settle)
                    info = _frame_info(redo, redo_shown, settle)
                    old = records.get(j, {})
                    info.update(
                        check=old.get("check"), retries=old.get("retries", 0), retaken_for=k
                    )
                    writer.write(j, redo.image, info)
                    records[j] = info
                    accepted[j] = verifier.sample(redo.image)
        self.settle = settle  # a retake that worked: keep its settle time from now on
        info = _frame_info(frame, shown, settle)
        info.update(check=check.record(), retries=retries, verify_ms=round(verify_s * 1e3, 2))
        t0 = time.perf_counter()
        writer.write(k, frame.image, info)  # in the background: see BackgroundWriter
        info["queue_ms"] = round((time.perf_counter() - t0) * 1e3, 3)
        records[k] = info
        if sample is None:
            return None
        accepted[k] = sample
        return k, sample

    def _check_size(self, frame: Frame) -> Frame:
        h, w = frame.image.shape[:2]
        if (w, h) != tuple(self.camera.size):
            raise DeviceError(
                f"the camera delivered a {w}x{h} frame but says it is "
                f"{self.camera.size[0]}x{self.camera.size[1]}"
            )
        return frame


class BackgroundWriter:
    """Writes frames through ``writer`` in one background thread, in order, while the
    session shows the next pattern and waits for it to settle (PNG encoding of a 1280×1024
    frame takes ~12 ms; the GIL is released meanwhile). Leaving the ``with`` block waits
    for every write (also on Ctrl-C: the frame being written is finished, not lost) and
    raises the first write error (a full disk)."""

    def __init__(self, writer: CaptureWriter) -> None:
        self.writer = writer
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="slscan-writer")
        self._pending: list[Future] = []

    def write(self, index: int, image: np.ndarray, info: dict[str, Any]) -> None:
        """Queue frame ``index``; ``info`` gets its ``write_ms`` once written."""
        self._raise_errors()
        self._pending.append(self._pool.submit(self._write, index, image, info))

    def _write(self, index: int, image: np.ndarray, info: dict[str, Any]) -> None:
        t0 = time.perf_counter()
        self.writer.write_frame(index, image, info=info)
        info["write_ms"] = round((time.perf_counter() - t0) * 1e3, 2)

    def _raise_errors(self) -> None:
        done = [f for f in self._pending if f.done()]
        self._pending = [f for f in self._pending if not f.done()]
        for f in done:
            f.result()

    def __enter__(self) -> BackgroundWriter:
        return self

    def __exit__(self, kind, exc, tb) -> None:
        self._pool.shutdown(wait=True)
        if kind is None:
            for f in self._pending:
                f.result()


def _frame_info(frame: Frame, shown: float, settle: float) -> dict[str, Any]:
    return {
        "shown": round(shown, 6),
        "settle_ms": round(settle * 1e3, 3),
        "exposure_start": None if frame.exposure_start is None else round(frame.exposure_start, 6),
        "exposure_ms": None if frame.exposure is None else round(frame.exposure * 1e3, 3),
        "sequence": frame.sequence,
    }
