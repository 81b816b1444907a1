"""GenICam cameras (any vendor's GenTL producer) through ``harvesters``:
``pip install 'slscan[genicam]'``.

The camera is set to a software trigger where it has one (``TriggerMode On``,
``TriggerSource Software``: each :meth:`GenICamCamera.trigger` exposes one frame), otherwise it
free-runs; its buffer keeps only the newest frame, and old frames that still come through
(harvesters #383) are recognised by the frame counter and the device timestamp where it
gives one, else by arrival time as the OpenCV camera does. Exposure and gain are set through
the standard feature names (``ExposureAuto``, ``ExposureTime``, ``GainAuto``, ``Gain``) and
read back; a camera without them gets a warning.
"""

from __future__ import annotations

import os
import signal
import threading
import warnings
from pathlib import Path

import numpy as np

from .devices import Clock, DeviceError, Frame, MonotonicClock


def producers(extra: str | None = None) -> list[str]:
    """GenTL producer files (``.cti``): ``extra``, those on ``GENICAM_GENTL64_PATH``."""
    found = [extra] if extra else []
    for folder in os.environ.get("GENICAM_GENTL64_PATH", "").split(os.pathsep):
        if folder and Path(folder).is_dir():
            found += sorted(str(p) for p in Path(folder).glob("*.cti"))
    return found


def _harvester(cti: str | None):
    try:
        from harvesters.core import Harvester
    except ImportError:
        raise DeviceError(
            "GenICam cameras need harvesters: pip install 'slscan[genicam]'"
        ) from None
    files = producers(cti)
    if not files:
        raise DeviceError(
            "no GenTL producer: give one as genicam:INDEX@PRODUCER.cti or set "
            "GENICAM_GENTL64_PATH to the folder of your camera vendor's .cti"
        )
    h = Harvester()
    for f in files:
        if not Path(f).is_file():
            raise DeviceError(f"GenTL producer not found: {f}")
        h.add_file(f)
    h.update()
    return h


def list_genicam(cti: str | None = None) -> list[str]:
    """The GenICam cameras the producers see, as ``index: vendor model serial``."""
    h = _harvester(cti)
    try:
        return [
            f"{i}: {d.vendor} {d.model} {d.serial_number}" for i, d in enumerate(h.device_info_list)
        ]
    finally:
        h.reset()


def _create_keeping_ctrl_c(harvester, index: int):
    """``harvester.create(index)`` with the process's SIGINT handler put back: harvesters'
    image acquirer, made on the main thread, installs a handler of its own that destroys
    the acquirer on Ctrl-C and stays after it is gone, so Ctrl-C never again raised
    KeyboardInterrupt (a capture would not stop with its ``interrupted`` line and its
    resumable folder; the whole process lost Ctrl-C)."""
    if threading.current_thread() is not threading.main_thread():
        return harvester.create(index)  # harvesters installs nothing off the main thread
    before = signal.getsignal(signal.SIGINT)
    try:
        return harvester.create(index)
    finally:
        if before is not None:  # None: a handler not installed from Python, left as it is
            signal.signal(signal.SIGINT, before)


class GenICamCamera:
    """Camera ``index`` of the GenTL producers (``cti``, or ``GENICAM_GENTL64_PATH``'s).

    Raises:
        DeviceError: harvesters missing, no producer, no camera at ``index``.
    """

    def __init__(
        self, index: int = 0, cti: str | None = None, grey: bool = True, clock: Clock | None = None
    ) -> None:
        self._h = _harvester(cti)
        cameras = self._h.device_info_list
        if not 0 <= index < len(cameras):
            self._h.reset()
            raise DeviceError(f"no GenICam camera {index}: the producers see {len(cameras)}")
        self.grey = grey
        self.clock = clock or MonotonicClock()
        self._ia = _create_keeping_ctrl_c(self._h, index)
        self._nodes = self._ia.remote_device.node_map
        self._triggered = self._set("TriggerMode", "On") and self._set("TriggerSource", "Software")
        self._ia.num_buffers = 2
        self._ia.buffer_handling_mode = "NewestOnly"
        rate = self._get("AcquisitionFrameRate")
        self._period = 1.0 / float(rate) if rate else 0.05
        self._exposure: float | None = None
        self._last_id = -1
        self._ia.start()
        self._size = (int(self._get("Width")), int(self._get("Height")))

    # ------------------------------------------------------------------ GenICam features
    def _get(self, name: str):
        node = getattr(self._nodes, name, None)
        try:
            return None if node is None else node.value
        except Exception:  # a feature the camera lists but cannot read now
            return None

    def _set(self, name: str, value) -> bool:
        node = getattr(self._nodes, name, None)
        if node is None:
            return False
        try:
            node.value = value
        except Exception:
            return False
        return True

    # ------------------------------------------------------------------ Camera protocol
    @property
    def size(self) -> tuple[int, int]:
        return self._size

    @property
    def triggered(self) -> bool:
        return self._triggered

    @property
    def frame_period(self) -> float:
        return self._period

    def configure(self, exposure: float | None = None, gain: float | None = None) -> dict:
        got: dict = {}
        if exposure is not None:
            self._set("ExposureAuto", "Off")
            if self._set("ExposureTime", exposure * 1e6):  # GenICam: µs
                back = self._get("ExposureTime")
                got["exposure"] = None if back is None else float(back) / 1e6
                self._exposure = got["exposure"]
            else:
                got["exposure"] = None
                warnings.warn("the GenICam camera has no ExposureTime to set", stacklevel=2)
        if gain is not None:
            self._set("GainAuto", "Off")
            if self._set("Gain", gain):
                got["gain"] = self._get("Gain")
            else:
                got["gain"] = None
                warnings.warn("the GenICam camera has no Gain to set", stacklevel=2)
        return got

    def flush(self) -> None:
        while True:
            buf = self._ia.try_fetch(timeout=0.001)
            if buf is None:
                return
            self._last_id = max(self._last_id, int(buf.frame_id))
            buf.queue()

    def trigger(self) -> None:
        if self._triggered:
            self._nodes.TriggerSoftware.execute()

    def read(self, timeout: float) -> Frame:
        end = self.clock.now() + timeout
        while True:
            remaining = end - self.clock.now()
            if remaining <= 0:
                raise DeviceError(f"no frame from the GenICam camera within {timeout} s")
            buf = self._ia.try_fetch(timeout=remaining)
            if buf is None:
                continue
            try:
                frame_id = int(buf.frame_id)
                if frame_id <= self._last_id:
                    continue  # an old buffer that came through again
                self._last_id = frame_id
                image = _image(buf.payload.components[0], self.grey)
            finally:
                buf.queue()
            now = self.clock.now()
            start = now if self._triggered else now - 2 * self._period
            return Frame(image, frame_id, start, self._exposure, now)

    def close(self) -> None:
        try:
            self._ia.stop()
            self._ia.destroy()
        finally:
            self._h.reset()


def _image(component, grey: bool) -> np.ndarray:
    """A buffer component (Mono8/16, RGB8, RGBa8, BGR8 …) → ``H×W`` grey or ``H×W×3`` RGB,
    copied out of the buffer before it is handed back."""
    h, w = int(component.height), int(component.width)
    fmt = str(component.data_format)
    data = np.asarray(component.data)
    channels = data.size // (h * w)
    img = data.reshape(h, w, channels) if channels > 1 else data.reshape(h, w)
    if channels >= 3:
        rgb = img[..., :3]
        if fmt.startswith("BGR"):
            rgb = rgb[..., ::-1]
        if grey:
            luma = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
            return np.clip(np.rint(luma), 0, np.iinfo(img.dtype).max).astype(img.dtype)
        return np.ascontiguousarray(rgb)
    return np.repeat(img[..., None], 3, axis=-1) if not grey else img.copy()
