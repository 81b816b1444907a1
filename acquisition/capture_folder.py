"""Capture folders: what a real or simulated capture writes, and how it is read back.

Layout::

    DIR/capture.json        manifest (format version, codec and parameters, frames in order,
                            camera settings, timestamps, rig file, completeness)
    DIR/frame_000.png ...   one PNG (8- or 16-bit) per pattern, in manifest order
    DIR/rig.yml             the rig, when known
    DIR/ground_truth.npz    exact ground truth, for simulated captures

Every frame is written to a temporary name and renamed, and the manifest is rewritten the same
way after each frame, so a capture interrupted at any point keeps every frame it wrote and
:class:`CaptureWriter` resumes it where it stopped.
"""

from __future__ import annotations

import errno
import json
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import SlscanError
from ..whole_file import whole_file
from .frame_file import frame_file, frames_in_memory_limit, release

Progress = Callable[[int, int], None]  # (done, total)

MANIFEST = "capture.json"
RIG_FILE = "rig.yml"  # the rig, where the capture knows it
GROUND_TRUTH_FILE = "ground_truth.npz"  # exact ground truth of simulated captures
FORMAT = "slscan-capture"
FORMAT_VERSION = 1


class CaptureError(SlscanError):
    """A capture folder that is missing, incomplete or inconsistent."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to a temporary file beside ``path``, flush it to disk, then rename: an
    interrupted write leaves the previous file, never half of one.

    On Linux the data goes to an unnamed file (``O_TMPFILE``) that is given a name only
    once complete, so even a process killed mid-write (SIGKILL) leaves no partial file;
    elsewhere a named ``.NAME.part`` file, which a killed process may leave behind (and
    which a resumed capture removes)."""
    with whole_file(path) as tmp:  # (a full disk or Ctrl-C: no half-written file left)
        if not _write_unnamed(path, tmp, data):
            with open(tmp, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())


def _write_unnamed(path: Path, tmp: Path, data: bytes) -> bool:
    """Write ``data`` to an unnamed file in ``path``'s folder, synced, then link it as
    ``tmp``; False where the system or file system has no ``O_TMPFILE``."""
    flag = getattr(os, "O_TMPFILE", 0)
    if not flag:
        return False
    try:
        fd = os.open(path.parent, flag | os.O_WRONLY, 0o644)
    except OSError as exc:
        if exc.errno in (errno.EOPNOTSUPP, errno.EISDIR, errno.EINVAL, errno.ENOENT):
            return False  # no O_TMPFILE here: the named way
        raise
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
        tmp.unlink(missing_ok=True)
        try:
            _link_fd(fd, tmp)
        except OSError as exc:
            if exc.errno in (errno.ENOENT, errno.EXDEV, errno.EPERM, errno.ENOSYS):
                return False  # no /proc here, or linkat refused: the named way
            raise
    finally:
        os.close(fd)
    return True


def _link_fd(fd: int, path: Path) -> None:
    """Give the open unnamed file ``fd`` the name ``path``: ``linkat`` of its
    ``/proc/self/fd`` entry with ``AT_SYMLINK_FOLLOW`` (``os.link`` would link the
    /proc symlink itself, which fails across file systems)."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    at_fdcwd, at_symlink_follow = -100, 0x400
    src = f"/proc/self/fd/{fd}".encode()
    if libc.linkat(at_fdcwd, src, at_fdcwd, os.fsencode(path), at_symlink_follow) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err), str(path))


def remove_partial_files(folder: str | Path) -> None:
    """Remove the ``.*.part`` files a killed writer may have left in ``folder``."""
    for part in Path(folder).glob(".*.part"):
        part.unlink(missing_ok=True)


def is_capture_folder(folder: str | Path) -> bool:
    """Whether ``folder`` holds a capture manifest."""
    return (Path(folder) / MANIFEST).is_file()


def frame_filename(index: int) -> str:
    return f"frame_{index:03d}.png"


class CaptureWriter:
    """Writes a capture folder frame by frame, crash-safe and resumable.

    Args:
        folder: the capture folder (created if absent).
        codec: codec name; params: its parameters; pattern_names: one name per frame.
        camera: camera settings to record (e.g. source, exposure, bit depth).
        resume: continue an existing capture of the same codec, parameters and camera
            settings (``camera`` must match what was recorded: the simulator records its scene,
            rig and seed there), keeping its frames; without it an existing manifest is an
            error (nothing is overwritten) — unless no frame was ever written, a stub that a
            failed run left, which is started afresh.
    """

    def __init__(
        self,
        folder: str | Path,
        codec: str,
        params: dict[str, Any],
        pattern_names: list[str],
        camera: dict[str, Any] | None = None,
        resume: bool = False,
    ) -> None:
        self.folder = Path(folder)
        self._created = not self.folder.exists()
        self.folder.mkdir(parents=True, exist_ok=True)
        manifest_path = self.folder / MANIFEST
        fresh = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "codec": {"name": codec, "params": params},
            "frames": [
                {"file": frame_filename(i), "pattern": name, "timestamp": None}
                for i, name in enumerate(pattern_names)
            ],
            "camera": camera or {},
            "rig": None,
            "ground_truth": None,
            "complete": False,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        old = _read_manifest(self.folder) if manifest_path.exists() else None
        if old is not None and not any(f.get("timestamp") for f in old["frames"]):
            old = None  # a stub that a failed run left before its first frame: start afresh
        if old is not None:
            if not resume:
                raise CaptureError(
                    f"{self.folder} already holds a capture; choose another folder or resume it"
                )
            if old["codec"] != fresh["codec"] or len(old["frames"]) != len(pattern_names):
                raise CaptureError(
                    f"cannot resume {self.folder}: it was captured with codec "
                    f"{old['codec']['name']} {old['codec']['params']}, not {codec} {params}"
                )
            before, now = old.get("camera", {}), fresh["camera"]
            changed = [
                f"{k} {before.get(k)!r}, now {now.get(k)!r}"
                for k in sorted(set(before) | set(now))
                if before.get(k) != now.get(k)
            ]
            if changed:
                raise CaptureError(
                    f"cannot resume {self.folder}: it was started with other settings "
                    f"({'; '.join(changed)}): resume with the same ones, or capture into "
                    "another folder"
                )
            self.manifest = old
            remove_partial_files(self.folder)
        else:
            self.manifest = fresh
            self._save_manifest()

    def abandon(self) -> None:
        """After a run that failed before its first frame: remove the manifest it wrote (and
        the folder, if this run created it and it is now empty), leaving no stub behind."""
        if any(f["timestamp"] is not None for f in self.manifest["frames"]):
            return  # frames were written: keep them, the capture resumes
        for name in (MANIFEST, RIG_FILE, GROUND_TRUTH_FILE):
            (self.folder / name).unlink(missing_ok=True)
        remove_partial_files(self.folder)
        if self._created and not any(self.folder.iterdir()):
            self.folder.rmdir()

    def _save_manifest(self) -> None:
        # Compact while frames are written (the C encoder: ~30x faster than indenting, which
        # mattered at 44 rewrites of a growing manifest); indented once complete.
        indent = 1 if self.manifest["complete"] else None
        data = json.dumps(self.manifest, indent=indent).encode()
        atomic_write_bytes(self.folder / MANIFEST, data)

    def missing_frames(self) -> list[int]:
        """Indices of frames not yet written (all of them for a new capture)."""
        return [
            i
            for i, f in enumerate(self.manifest["frames"])
            if f["timestamp"] is None or not (self.folder / f["file"]).is_file()
        ]

    def write_frame(
        self,
        index: int,
        image: np.ndarray,
        timestamp: float | None = None,
        info: dict[str, Any] | None = None,
    ) -> None:
        """Store frame ``index`` (uint8 or uint16, ``H×W`` or ``H×W×3`` RGB) as PNG;
        ``info`` (JSON values: when it was shown and exposed, its check) goes into its
        manifest entry."""
        img = np.asarray(image)
        if img.dtype not in (np.uint8, np.uint16):
            raise CaptureError(f"frame {index}: images must be uint8 or uint16, got {img.dtype}")
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        entry = self.manifest["frames"][index]
        ok, buf = cv2.imencode(".png", img)
        if not ok:
            raise CaptureError(f"frame {index}: PNG encoding failed")
        atomic_write_bytes(self.folder / entry["file"], buf.tobytes())
        entry["timestamp"] = time.time() if timestamp is None else float(timestamp)
        if info is not None:
            entry["acquisition"] = info
        self._save_manifest()

    def read_frame(self, index: int) -> np.ndarray:
        """A frame already written (to resume a capture whose checks need it)."""
        path = self.folder / self.manifest["frames"][index]["file"]
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise CaptureError(f"capture {self.folder}: cannot read {path.name}")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img

    def set_sync(self, sync: dict[str, Any]) -> None:
        """Record how the frames were synchronised (settle time, latency calibration)."""
        self.manifest["sync"] = sync
        self._save_manifest()

    def set_rig(self, filename: str) -> None:
        self.manifest["rig"] = filename
        self._save_manifest()

    def set_turntable(self, axis: list[float], center: list[float], angle_deg: float) -> None:
        """Record the turntable position of this view: axis (unit, camera frame), a point on
        it (mm) and the angle the object was turned by (degrees, right-handed about the
        axis); scan-to-model starts registration from it."""
        self.manifest["turntable"] = {
            "axis": [float(x) for x in axis],
            "center_mm": [float(x) for x in center],
            "angle_deg": float(angle_deg),
        }
        self._save_manifest()

    def set_ground_truth(self, filename: str) -> None:
        self.manifest["ground_truth"] = filename
        self._save_manifest()

    def finish(self) -> None:
        missing = self.missing_frames()
        if missing:
            raise CaptureError(f"capture {self.folder} still lacks frames {missing}")
        self.manifest["complete"] = True
        self._save_manifest()


def _read_manifest(folder: Path) -> dict[str, Any]:
    path = folder / MANIFEST
    if not folder.is_dir():
        raise CaptureError(f"capture folder not found: {folder}")
    if not path.is_file():
        raise CaptureError(f"{folder} is not a capture folder: no {MANIFEST}")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CaptureError(f"{path} is not valid JSON: {exc}") from None
    _check_manifest(manifest, path)
    return manifest


def _check_manifest(manifest: Any, path: Path) -> None:
    """The manifest's structure, field by field: a malformed one is refused naming the field
    (a hand-edited or truncated manifest must not surface as a KeyError or TypeError)."""

    def bad(field: str, want: str, got: Any) -> CaptureError:
        return CaptureError(f"{path}: '{field}' must be {want}, got {json.dumps(got)[:60]}")

    if not isinstance(manifest, dict):
        raise CaptureError(
            f"{path}: the manifest must be a JSON object, got {type(manifest).__name__}"
        )
    if manifest.get("format") != FORMAT:
        raise CaptureError(f"{path} is not an slscan capture manifest")
    version = manifest.get("format_version", 0)
    if isinstance(version, bool) or not isinstance(version, int):
        raise bad("format_version", "a whole number", version)
    if version > FORMAT_VERSION:
        raise CaptureError(
            f"{path} has format version {version}; this slscan reads up to "
            f"{FORMAT_VERSION}: upgrade slscan"
        )
    for key in ("codec", "frames"):
        if key not in manifest:
            raise CaptureError(f"{path} has no '{key}'")
    codec = manifest["codec"]
    if not isinstance(codec, dict) or not isinstance(codec.get("name"), str):
        raise bad("codec", 'an object with a "name"', codec)
    if not isinstance(codec.get("params", {}), dict):
        raise bad("codec.params", "an object", codec.get("params"))
    frames = manifest["frames"]
    if not isinstance(frames, list):
        raise bad("frames", "a list", frames)
    for i, frame in enumerate(frames):
        if not isinstance(frame, dict):
            raise bad(f"frames[{i}]", "an object", frame)
        if not isinstance(frame.get("file"), str) or not frame["file"]:
            raise bad(f"frames[{i}].file", "a file name", frame.get("file"))
    for key in ("rig", "ground_truth"):
        if manifest.get(key) is not None and not isinstance(manifest[key], str):
            raise bad(key, "a file name or null", manifest[key])
    for key in ("camera", "turntable"):
        if manifest.get(key) is not None and not isinstance(manifest[key], dict):
            raise bad(key, "an object", manifest[key])


@dataclass
class Capture:
    """A capture folder read back: its manifest and frames in order (an ``N×H×W`` or
    ``N×H×W×3`` stack as read from a folder; any sequence of frames where built in code)."""

    folder: Path
    manifest: dict[str, Any]
    frames: np.ndarray | list[np.ndarray]

    @property
    def codec_name(self) -> str:
        return self.manifest["codec"]["name"]

    @property
    def codec_params(self) -> dict[str, Any]:
        return dict(self.manifest["codec"].get("params", {}))

    @property
    def pattern_names(self) -> list[str]:
        """One name per frame: its pattern, else its file (a plain folder of frames), else
        ``frame N``."""
        return [
            str(f.get("pattern") or f.get("file") or f"frame {i}")
            if isinstance(f, dict)
            else f"frame {i}"
            for i, f in enumerate(self.manifest.get("frames", []))
        ] or [f"frame {i}" for i in range(len(self.frames))]

    @property
    def rig_path(self) -> Path | None:
        rig = self.manifest.get("rig")
        return self.folder / rig if rig else None

    @property
    def ground_truth_path(self) -> Path | None:
        gt = self.manifest.get("ground_truth")
        return self.folder / gt if gt else None

    @property
    def turntable(self) -> dict[str, Any] | None:
        """``{"axis", "center_mm", "angle_deg"}`` where the capture recorded a turntable
        position, else None."""
        t = self.manifest.get("turntable")
        return t if isinstance(t, dict) else None

    @property
    def size(self) -> tuple[int, int]:
        h, w = self.frames[0].shape[:2]
        return w, h


def read_capture(folder: str | Path, progress: Progress | None = None) -> Capture:
    """Read and check a capture folder (``progress``: see :func:`read_frame_stack`).

    Raises:
        CaptureError: no manifest, an incomplete capture, a missing or unreadable frame, or
            frames of mixed sizes, channels or bit depths, each naming the frame and the file.
    """
    folder = Path(folder)
    manifest = _read_manifest(folder)
    entries = manifest["frames"]
    if not entries:
        raise CaptureError(f"capture {folder} lists no frames")
    for i, entry in enumerate(entries):
        path = folder / entry["file"]
        if not path.is_file():
            label = f"frame {i} ({entry.get('pattern', '?')})"
            hint = "" if manifest.get("complete") else " (the capture is incomplete: resume it)"
            raise CaptureError(f"capture {folder}: {label} is missing: {path.name}{hint}")
    paths = [folder / entry["file"] for entry in entries]

    def problem(i: int, img: np.ndarray | None, first: np.ndarray) -> CaptureError:
        label = f"frame {i} ({entries[i].get('pattern', '?')})"
        if img is None:
            return CaptureError(
                f"capture {folder}: {label} cannot be read as an image: {paths[i].name}"
            )
        if img.shape[:2] != first.shape[:2]:
            h0, w0 = first.shape[:2]
            return CaptureError(
                f"capture {folder}: {label} ({paths[i].name}) is {img.shape[1]}x{img.shape[0]} "
                f"but frame 0 is {w0}x{h0}; all frames must have the same size"
            )
        return CaptureError(f"capture {folder}: {label} ({paths[i].name}) {_unlike(img, first)}")

    frames = read_frame_stack(paths, problem, progress)
    bits = (
        manifest.get("camera", {}).get("bit_depth")
        if isinstance(manifest.get("camera"), dict)
        else None
    )
    return Capture(folder, manifest, expand_bit_depth(frames, bits))


def _read_image(path: Path) -> np.ndarray | None:
    """One frame as OpenCV reads it in its own bit depth, colour as RGB (None: unreadable)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is not None and img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
    return img


def _unlike(img: np.ndarray, first: np.ndarray) -> str:
    """How a frame of the right size differs from frame 0 (channels or bit depth)."""
    kind = {2: "grey", 3: "colour"}
    if img.ndim != first.ndim:
        return (
            f"is a {kind.get(img.ndim, str(img.ndim) + '-d')} image but frame 0 is "
            f"{kind.get(first.ndim, str(first.ndim) + '-d')}; store every frame the same way"
        )
    return f"is {img.dtype} but frame 0 is {first.dtype}; store every frame at one bit depth"


def read_frame_stack(
    paths: list[Path],
    problem: Callable[[int, np.ndarray | None, np.ndarray], Exception],
    progress: Progress | None = None,
) -> np.ndarray:
    """The frames at ``paths`` as one ``N×H×W`` (grey) or ``N×H×W×3`` (RGB) stack in their
    own type, each decoded straight into its slot, in parallel (PNG decoding releases the
    GIL, and a 44-frame capture spends most of a decode command there). A stack, not a list:
    the decoders read it as it is, without a second copy of every frame. Past
    :func:`~slscan.acquisition.frame_file.frames_in_memory_limit` bytes the stack is a frame
    file on disk (:mod:`slscan.acquisition.frame_file`), written frame by frame; reading
    such a capture takes seconds, and ``progress`` (where given) is told (frames read,
    frames) as it goes.

    Raises:
        Exception: ``problem(i, image, frame 0)`` for the first frame that cannot be read
            (``image`` None) or differs from frame 0 in size, channels or type.
    """
    from concurrent.futures import ThreadPoolExecutor

    first = _read_image(paths[0])
    if first is None:
        raise problem(0, None, np.zeros((0, 0)))
    shape = (len(paths), *first.shape)
    on_disk = len(paths) * first.nbytes > frames_in_memory_limit()
    stack = frame_file(shape, first.dtype) if on_disk else np.empty(shape, first.dtype)
    stack[0] = first

    def read(i: int) -> np.ndarray | None:
        """None when frame i is in its slot, else what was read instead (a wrong image)."""
        img = _read_image(paths[i])
        if img is None or img.shape != first.shape or img.dtype != first.dtype:
            return img if img is not None else np.zeros(0)
        stack[i] = img
        release(stack)  # a frame file's pages written so far leave this process's memory
        return None

    workers = max(1, min(8, os.cpu_count() or 1, len(paths)))
    wrong = []
    with ThreadPoolExecutor(workers, thread_name_prefix="slscan-read") as pool:
        for done, img in enumerate(pool.map(read, range(1, len(paths))), start=2):
            wrong.append(img)  # (in frame order, as the reads finish)
            if on_disk and progress is not None:
                progress(done, len(paths))
    for i, img in enumerate(wrong, start=1):
        if img is not None:
            raise problem(i, img if img.size else None, first)
    return stack


def expand_bit_depth(
    frames: list[np.ndarray] | np.ndarray, bits: object = None
) -> list[np.ndarray] | np.ndarray:
    """16-bit frames of a camera with fewer bits, scaled up to the full 16-bit range.

    A 10-, 12- or 14-bit camera's frames are stored in 16-bit PNGs with their values in the
    low bits (0…1023, 4095, 16383): decoded as they are they look 64, 16 or 4 times too dark
    (nearly black to the decoders' contrast and saturation tests). ``bits`` is the manifest's
    ``bit_depth``; where it is absent (a plain folder of frames), the depth is the smallest of
    10, 12, 14, 16 whose range holds every value. Shifting left is exact: the saturated level
    of the camera becomes (nearly) full scale, as the decoders expect.
    """
    if not len(frames) or frames[0].dtype != np.uint16:
        return frames
    top = 0
    for f in frames:  # frame by frame: a frame file's pages are released as they are read
        top = max(top, int(f.max()))
        release(frames)
    if isinstance(bits, int) and not isinstance(bits, bool) and 8 < bits < 16 and top < 2**bits:
        depth = bits
    else:  # no depth recorded, or values beyond it (then the record is wrong: infer)
        depth = next(b for b in (10, 12, 14, 16) if top < 2**b)
    if depth >= 16:
        return frames
    shift = 16 - depth
    if isinstance(frames, np.ndarray):  # a stack read for this capture: shifted in place
        for f in frames:
            np.left_shift(f, shift, out=f)
            release(frames)
        return frames
    return [np.left_shift(f, shift) for f in frames]


LAYOUTS = ("slscan", "opencv-graycode")
IMAGE_SUFFIXES = (".png", ".bmp", ".tif", ".tiff", ".jpg", ".jpeg")  # frames of plain layouts


def _natural_key(path: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def image_files(folder: Path) -> list[Path]:
    """The images in ``folder``, sorted by name with numbers in numeric order."""
    return sorted(
        (p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key
    )


def read_frame_folder(
    folder: str | Path,
    layout: str,
    projector: tuple[int, int],
    progress: Progress | None = None,
) -> Capture:
    """Read a plain folder of frames written by another tool, as a :class:`Capture`.

    Layouts:
        ``opencv-graycode``: OpenCV ``structured_light.GrayCodePattern(W, H)`` order (column
        bits then row bits, most significant first, each pattern followed by its inverse),
        then an all-white and an all-black frame, as kamino410/procam-calibration captures.
        Frames are sorted by name with numbers in numeric order.

    Raises:
        CaptureError: an unknown layout, a wrong number of frames, or unreadable frames.
    """
    from ..decode.gray import opencv_frame_order

    folder = Path(folder)
    if layout not in LAYOUTS or layout == "slscan":
        if layout == "slscan":
            return read_capture(folder)
        raise CaptureError(f"unknown layout {layout!r}; known: {', '.join(LAYOUTS)}")
    if not folder.is_dir():
        raise CaptureError(f"capture folder not found: {folder}")
    files = image_files(folder)
    width, height = projector
    indices = opencv_frame_order(width, height)
    if len(files) != len(indices):
        raise CaptureError(
            f"{folder}: layout opencv-graycode for a {width}x{height} projector needs "
            f"{len(indices) - 2} patterns + white + black = {len(indices)} images, found "
            f"{len(files)}"
        )
    order = [files[i] for i in indices]

    def problem(i: int, img: np.ndarray | None, first: np.ndarray) -> CaptureError:
        if img is None:
            return CaptureError(f"{folder}: cannot read {order[i].name} as an image")
        if img.shape[:2] != first.shape[:2]:
            return CaptureError(
                f"{folder}: {order[i].name} has a different size from {order[0].name}"
            )
        return CaptureError(f"{folder}: {order[i].name} {_unlike(img, first)}")

    frames = read_frame_stack(order, problem, progress)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "codec": {"name": "gray", "params": {"width": width, "height": height}},
        "frames": [{"file": p.name, "pattern": None, "timestamp": None} for p in order],
        "camera": {"source": f"layout {layout}"},
        "rig": None,
        "ground_truth": None,
        "complete": True,
    }
    return Capture(folder, manifest, expand_bit_depth(frames))


def open_capture(
    folder: str | Path,
    layout: str = "slscan",
    projector: tuple[int, int] | None = None,
    progress: Progress | None = None,
) -> Capture:
    """A capture folder of any layout: ``slscan`` (with a manifest) or a plain folder of
    another tool's frames, which needs the projector size (``progress``: see
    :func:`read_frame_stack`)."""
    if layout == "slscan":
        return read_capture(folder, progress)
    if projector is None:
        raise CaptureError(f"--layout {layout} needs --projector WIDTHxHEIGHT")
    return read_frame_folder(folder, layout, projector, progress)
