"""Camera backends: OpenCV ``VideoCapture`` (a webcam, a stream URL or an image sequence)
and a replay camera that plays a folder of frames back; a projector that shows nothing, for
replays.

A free-running camera buffers frames the host has not read (V4L2 keeps four): an OpenCV
camera therefore reads in a thread that drains the driver continuously and stamps each frame
with the clock time it arrived, so that the session can tell frames exposed before the
pattern settled from those after. Without the camera's own timestamps, a frame's exposure
is taken to have begun two frame periods before it arrived (a frame of transfer, a frame of
exposure): erring early only makes the session wait one frame longer, never keep a stale one.
"""

from __future__ import annotations

import threading
import warnings
from collections import deque
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from ..opencv_log import quiet_opencv
from .devices import Clock, DeviceError, Frame, MonotonicClock, check_patterns


def _as_frame_image(img: np.ndarray, grey: bool) -> np.ndarray:
    """OpenCV's BGR (or BGRA) → grey or RGB."""
    if img.ndim == 3:
        img = img[..., :3]
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if grey else cv2.COLOR_BGR2RGB)
    elif not grey:
        img = np.repeat(img[..., None], 3, axis=-1)
    return img


class OpenCVCamera:
    """A camera through OpenCV ``VideoCapture``.

    Args:
        source: a device index, a stream URL, or an image sequence (``dir/frame_%03d.png``),
            which is read one image per :meth:`read`, in order.
        grey: frames as ``H×W`` (monochrome codecs) instead of ``H×W×3`` RGB.
        clock: the session's clock, for arrival times.

    Raises:
        DeviceError: nothing opens at ``source``.
    """

    def __init__(self, source: int | str, grey: bool = True, clock: Clock | None = None) -> None:
        self.source = source
        self.grey = grey
        self.clock = clock or MonotonicClock()
        self.sequence_file = isinstance(source, str) and "%" in source
        api = cv2.CAP_IMAGES if self.sequence_file else cv2.CAP_ANY
        with quiet_opencv():  # its "can't open camera by index": ours says it in one line
            self._cap = cv2.VideoCapture(source, api)
        if not self._cap.isOpened():
            what = f"index {source}" if isinstance(source, int) else repr(source)
            raise DeviceError(
                f"no camera at {what} (OpenCV opened nothing there): list cameras with "
                "slscan devices"
            )
        fps = self._cap.get(cv2.CAP_PROP_FPS)
        self._period = 1.0 / fps if fps and 1 <= fps <= 1000 else 1 / 30
        self._exposure: float | None = None
        self._seq = 0
        self._frames: deque[Frame] = deque(maxlen=8)
        self._ready = threading.Condition()
        self._error: str | None = None
        self._running = False
        first = self._grab()
        if first is None:
            raise DeviceError(f"the camera at {source!r} opened but delivers no frames")
        self._size = (first.image.shape[1], first.image.shape[0])
        if self.sequence_file:
            self._pending: Frame | None = first  # the sequence's first image, not yet read
        else:
            self._running = True
            self._thread = threading.Thread(target=self._reader, daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ Camera protocol
    @property
    def size(self) -> tuple[int, int]:
        return self._size

    @property
    def triggered(self) -> bool:
        return False

    @property
    def frame_period(self) -> float:
        return self._period

    def configure(self, exposure: float | None = None, gain: float | None = None) -> dict:
        """Manual exposure (s) and gain where the driver takes them; returns the values read
        back, warning where the driver ignored a request (V4L2 takes a manual exposure only
        after auto exposure is switched off, in 100 µs units on UVC cameras)."""
        got: dict = {}
        if exposure is not None:
            self._cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2/UVC: 1 = manual
            self._cap.set(cv2.CAP_PROP_EXPOSURE, exposure * 1e4)
            back = self._cap.get(cv2.CAP_PROP_EXPOSURE)
            got["exposure"] = back / 1e4 if back > 0 else None
            if back <= 0 or abs(back / 1e4 - exposure) > 0.1 * exposure:
                warnings.warn(
                    f"the camera did not take exposure {exposure * 1e3:.1f} ms (it reports "
                    f"{back!r}): set it with the camera's own tool",
                    stacklevel=2,
                )
            else:
                self._exposure = got["exposure"]
        if gain is not None:
            self._cap.set(cv2.CAP_PROP_GAIN, gain)
            got["gain"] = self._cap.get(cv2.CAP_PROP_GAIN)
        return got

    def flush(self) -> None:
        with self._ready:
            self._frames.clear()

    def trigger(self) -> None:
        pass

    def read(self, timeout: float) -> Frame:
        if self.sequence_file:  # one image per read, stamped when it is read
            frame, self._pending = self._pending, None
            frame = frame or self._grab()
            if frame is None:
                raise DeviceError(f"the image sequence {self.source!r} has no more frames")
            now = self.clock.now()
            return replace(frame, exposure_start=now, received=now)
        with self._ready:
            if not self._ready.wait_for(lambda: self._frames or self._error, timeout):
                raise DeviceError(f"no frame from camera {self.source!r} within {timeout} s")
            if self._error and not self._frames:
                raise DeviceError(self._error)
            return self._frames.popleft()

    def close(self) -> None:
        self._running = False
        if getattr(self, "_thread", None) is not None:
            self._thread.join(1.0)
        self._cap.release()

    # ------------------------------------------------------------------ internals
    def _grab(self) -> Frame | None:
        ok, img = self._cap.read()
        if not ok or img is None:
            return None
        now = self.clock.now()
        self._seq += 1
        start = now if self.sequence_file else now - 2 * self._period
        return Frame(_as_frame_image(img, self.grey), self._seq, start, self._exposure, now)

    def _reader(self) -> None:
        while self._running:
            frame = self._grab()
            with self._ready:
                if frame is None:
                    self._error = f"camera {self.source!r} stopped delivering frames"
                    self._ready.notify_all()
                    return
                self._frames.append(frame)
                self._ready.notify_all()


class ReplayCamera:
    """Plays back a folder of frames in order (a capture folder's, or any images sorted by
    name with numbers in numeric order), one per :meth:`read`: re-capturing a recorded scan
    through the session, as a regression test or to re-verify it."""

    def __init__(self, folder: str | Path, grey: bool = True, clock: Clock | None = None) -> None:
        from .capture_folder import image_files, is_capture_folder, read_capture

        folder = Path(folder)
        if not folder.is_dir():
            raise DeviceError(f"replay camera: {folder} is not a folder")
        if is_capture_folder(folder):
            self._images = list(read_capture(folder).frames)
        else:
            self._images = []
            for path in image_files(folder):
                img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
                if img is None:
                    raise DeviceError(f"replay camera: cannot read {path} as an image")
                self._images.append(_as_frame_image(img, grey))
        if not self._images:
            raise DeviceError(f"replay camera: no images in {folder}")
        self.folder = folder
        self.clock = clock or MonotonicClock()
        self._next = 0
        h, w = self._images[0].shape[:2]
        self._size = (w, h)

    @property
    def size(self) -> tuple[int, int]:
        return self._size

    @property
    def triggered(self) -> bool:
        return False

    @property
    def frame_period(self) -> float:
        return 0.0

    @property
    def frame_count(self) -> int:
        """How many frames it can play back."""
        return len(self._images)

    def configure(self, exposure: float | None = None, gain: float | None = None) -> dict:
        return {}

    def flush(self) -> None:
        pass

    def trigger(self) -> None:
        pass

    def read(self, timeout: float) -> Frame:
        if self._next >= len(self._images):
            raise DeviceError(f"replay camera: {self.folder} has only {len(self._images)} frames")
        image = self._images[self._next]
        self._next += 1
        now = self.clock.now()
        return Frame(image, self._next, now, None, now)

    def close(self) -> None:
        pass


class NullProjector:
    """A projector that shows nothing (replays: the frames already hold the patterns)."""

    def __init__(self, size: tuple[int, int], clock: Clock | None = None) -> None:
        self._size = (int(size[0]), int(size[1]))
        self.clock = clock or MonotonicClock()

    @property
    def size(self) -> tuple[int, int]:
        return self._size

    @property
    def refresh_hz(self) -> float:
        return 60.0

    def upload(self, patterns: Sequence[np.ndarray]) -> None:
        check_patterns(patterns, self._size)

    def show(self, index: int) -> float:
        return self.clock.now()

    def close(self) -> None:
        pass


def list_cameras(max_index: int = 8) -> list[tuple[int, int, int]]:
    """OpenCV camera indices that open and deliver a frame: (index, width, height)."""
    found = []
    with quiet_opencv():
        for i in range(max_index):
            cap = cv2.VideoCapture(i)
            if cap.isOpened():
                ok, img = cap.read()
                if ok and img is not None:
                    found.append((i, img.shape[1], img.shape[0]))
            cap.release()
    return found
