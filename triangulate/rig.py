"""The projector-camera rig: intrinsics of both devices and the extrinsics between them.

Conventions (see design.md): millimetres, OpenCV pinhole + distortion model (k1, k2, p1, p2, k3),
pixel centres at integer coordinates, and ``X_proj = R @ X_cam + t``.

A rig is stored as an OpenCV FileStorage YAML so that ``cv2.FileStorage`` users can read and
write it; the kamino410/procam-calibration XML can be imported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from ..decode.response import response_lut
from ..errors import SlscanError
from ..opencv_log import quiet_opencv


class RigFileError(SlscanError):
    """A rig file is missing, unreadable or has a missing or malformed field."""


@dataclass(frozen=True)
class Device:
    """Intrinsics of a camera or of a projector seen as an inverse camera.

    Attributes:
        K: 3×3 intrinsic matrix in pixels.
        dist: 5 OpenCV distortion coefficients (k1, k2, p1, p2, k3).
        size: (width, height) in pixels.
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    size: tuple[int, int] = (0, 0)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        dist = np.zeros(5)
        d = np.asarray(self.dist, dtype=np.float64).ravel()
        if d.size > 5:
            raise SlscanError(f"only 5 distortion coefficients are supported, got {d.size}")
        dist[: d.size] = d
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "size", (int(self.size[0]), int(self.size[1])))

    @property
    def width(self) -> int:
        return self.size[0]

    @property
    def height(self) -> int:
        return self.size[1]

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def scaled(self, factor: float) -> Device:
        """The same lens on a sensor with ``factor`` times as many pixels along each axis.

        Pixel centres stay at integers, so ``c' = (c + 0.5) * factor - 0.5``.

        Raises:
            SlscanError: a factor that is not positive, or leaves fewer than 2×2 pixels.
        """
        size = (round(self.width * factor), round(self.height * factor))
        if not factor > 0 or min(size) < 2:
            raise SlscanError(
                f"scale factor {factor!r} leaves a {size[0]}x{size[1]} sensor "
                f"(from {self.width}x{self.height}): it must be > 0 and keep at least 2x2 pixels"
            )
        K = self.K.copy()
        K[0, 0] *= factor
        K[1, 1] *= factor
        K[0, 1] *= factor
        K[0, 2] = (K[0, 2] + 0.5) * factor - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * factor - 0.5
        return Device(K, self.dist.copy(), size)

    def cropped(self, x0: int, y0: int, width: int, height: int) -> Device:
        """The same camera reading out only the window ``[x0, x0+width) × [y0, y0+height)``
        (a region of interest): the principal point shifts by ``(x0, y0)``."""
        if x0 < 0 or y0 < 0 or x0 + width > self.width or y0 + height > self.height:
            raise SlscanError(f"crop window exceeds the {self.width}x{self.height} sensor")
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        return Device(K, self.dist.copy(), (width, height))


@dataclass(frozen=True)
class Rig:
    """A calibrated projector-camera pair.

    Attributes:
        camera: camera intrinsics; the camera frame is the world frame of a view.
        projector: projector intrinsics (an inverse camera, usually with cy near or past the
            bottom image edge).
        R: 3×3 rotation and ``t``: translation (mm) with ``X_proj = R @ X_cam + t``.
        projector_gamma: the projector-camera response's fitted gamma (None: not calibrated).
        projector_response: (256,) the measured normalised response per projector input
            level, 0 at level 0 and 1 at 255 (None: not calibrated); see
            :mod:`slscan.decode.response`.
    """

    camera: Device
    projector: Device
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    projector_gamma: float | None = None
    projector_response: np.ndarray | None = None

    def __post_init__(self) -> None:
        R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(self.t, dtype=np.float64).reshape(3)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise SlscanError("R is not a rotation matrix (R Rᵀ ≠ I or det(R) < 0)")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        if self.projector_response is not None:
            try:
                lut = np.array(response_lut(self.projector_response))
            except ValueError as exc:
                raise SlscanError(f"projector_response: {exc}") from None
            object.__setattr__(self, "projector_response", lut)

    @property
    def projector_center(self) -> np.ndarray:
        """Projector optical centre in the camera frame, mm, shape (3,)."""
        return -self.R.T @ self.t

    @property
    def baseline(self) -> float:
        """Distance between the camera and projector centres, mm."""
        return float(np.linalg.norm(self.t))

    def with_camera(self, camera: Device) -> Rig:
        return replace(self, camera=camera)

    # ------------------------------------------------------------------ file format
    def save(self, path: str | Path) -> None:
        """Write the rig as OpenCV FileStorage (YAML, or XML when the suffix is .xml)."""
        with quiet_opencv():  # its "Can't open file": the error below says it in one line
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        if not fs.isOpened():
            raise RigFileError(f"cannot write rig file {path}")
        fs.write("format", "slscan-rig-1")
        fs.write("camera_matrix", self.camera.K)
        fs.write("camera_distortion", self.camera.dist.reshape(1, 5))
        fs.write("camera_size", np.array([self.camera.size], dtype=np.int32))
        fs.write("projector_matrix", self.projector.K)
        fs.write("projector_distortion", self.projector.dist.reshape(1, 5))
        fs.write("projector_size", np.array([self.projector.size], dtype=np.int32))
        fs.write("R", self.R)
        fs.write("T", self.t.reshape(3, 1))
        if self.projector_gamma is not None:
            fs.write("projector_gamma", float(self.projector_gamma))
        if self.projector_response is not None:
            fs.write("projector_response", self.projector_response.reshape(1, 256))
        fs.release()

    def check_plausible(self, source: str = "the rig") -> None:
        """Refuse a rig no real projector-camera pair could have: a non-positive or
        non-finite focal length, a baseline under 1 mm (T given in metres rather than
        millimetres?) or over 20 m, or a projector that faces away from the camera's view.

        Raises:
            RigFileError: naming ``source`` and what is wrong.
        """
        for name, dev in (("camera", self.camera), ("projector", self.projector)):
            fx, fy = float(dev.K[0, 0]), float(dev.K[1, 1])
            if not (np.isfinite(fx) and np.isfinite(fy) and fx > 0 and fy > 0):
                raise RigFileError(
                    f"{source}: the {name}'s focal length must be positive, got fx {fx:g}, "
                    f"fy {fy:g} px"
                )
        baseline = float(np.linalg.norm(self.t))
        if baseline < 1.0:
            raise RigFileError(
                f"{source}: the camera–projector baseline is {baseline:g} mm: T must be in "
                "millimetres (a rig in metres? multiply T by 1000)"
            )
        if baseline > 20000.0:
            raise RigFileError(f"{source}: a baseline of {baseline / 1000:g} m is not a rig")
        axis = np.asarray(self.R, float).T @ np.array([0.0, 0.0, 1.0])  # projector z, camera frame
        if axis[2] <= 0:
            raise RigFileError(
                f"{source}: the projector looks away from the camera's view (its optical axis "
                f"is {np.degrees(np.arccos(np.clip(axis[2], -1, 1))):.0f}° from the camera's): "
                "check R (it maps camera coordinates to projector coordinates)"
            )

    @classmethod
    def load(cls, path: str | Path, projector_size: tuple[int, int] | None = None) -> Rig:
        """Read a rig written by :meth:`save`, by ``cv2.FileStorage`` with the same keys, or the
        kamino410/procam-calibration ``calibration_result.xml`` (which lacks the projector size:
        pass ``projector_size``, used only where the file has none).

        Raises:
            RigFileError: naming the file and the missing or malformed field.
        """
        path = Path(path)
        if not path.is_file():
            raise RigFileError(f"rig file not found: {path}")
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as exc:
            # OpenCV 5 wraps its parse error in a SystemError; the cause holds its message.
            raise RigFileError(
                f"rig file {path} is not OpenCV FileStorage YAML/XML: {_cv_reason(exc)}"
            ) from None
        if not fs.isOpened():
            raise RigFileError(f"rig file {path} could not be opened as OpenCV FileStorage")
        try:
            if not fs.getNode("cam_int").empty():
                rig = _load_kamino410(fs, path, projector_size)
                rig.check_plausible(f"rig file {path}")
                return rig
            cam = Device(
                _matrix(fs, path, "camera_matrix", (3, 3)),
                _matrix(fs, path, "camera_distortion", None, optional=True),
                _size(fs, path, "camera_size"),
            )
            proj = Device(
                _matrix(fs, path, "projector_matrix", (3, 3)),
                _matrix(fs, path, "projector_distortion", None, optional=True),
                _size(fs, path, "projector_size")
                if projector_size is None or not fs.getNode("projector_size").empty()
                else projector_size,
            )
            R = _matrix(fs, path, "R", (3, 3))
            t = _matrix(fs, path, "T", (3, 1))
            gamma, response = _response(fs, path)
            try:
                rig = cls(cam, proj, R, t, gamma, response)
            except ValueError as exc:
                field_name = "projector_response" if "response" in str(exc) else "R"
                raise RigFileError(f"rig file {path}: field '{field_name}': {exc}") from exc
            rig.check_plausible(f"rig file {path}")
            return rig
        finally:
            fs.release()


def _matrix(
    fs: cv2.FileStorage,
    path: Path,
    key: str,
    shape: tuple[int, int] | None,
    optional: bool = False,
) -> np.ndarray:
    try:
        node = fs.getNode(key)
        empty = node.empty()
        mat = None if empty else node.mat()
    except (cv2.error, SystemError) as exc:
        raise RigFileError(
            f"rig file {path}: field '{key}' cannot be read ({_cv_reason(exc)}): a rig file is "
            "a map of named matrices (slscan rig default writes one)"
        ) from None
    if empty:
        if optional:
            return np.zeros(5)
        raise RigFileError(f"rig file {path}: missing field '{key}'")
    if mat is None:
        raise RigFileError(f"rig file {path}: field '{key}' is not a matrix")
    mat = np.asarray(mat, dtype=np.float64)
    if shape is not None and mat.size != shape[0] * shape[1]:
        raise RigFileError(
            f"rig file {path}: field '{key}' has shape {mat.shape}, expected {shape}"
        )
    if not np.all(np.isfinite(mat)):
        raise RigFileError(f"rig file {path}: field '{key}' contains NaN or infinity")
    return mat.reshape(shape) if shape is not None else mat.ravel()


def _cv_reason(exc: BaseException) -> str:
    """OpenCV's own message from a ``cv2.error`` (OpenCV 5 wraps it in a SystemError)."""
    cause = exc.__cause__ if isinstance(exc, SystemError) and exc.__cause__ else exc
    text = str(cause).strip().splitlines()[-1] if str(cause).strip() else type(cause).__name__
    return text.split(" error: ", 1)[-1]


def _response(fs: cv2.FileStorage, path: Path) -> tuple[float | None, np.ndarray | None]:
    """The optional radiometric fields: ``projector_gamma`` and ``projector_response``."""
    gamma = None
    node = fs.getNode("projector_gamma")
    if not node.empty():
        gamma = node.real()
        if not np.isfinite(gamma) or gamma <= 0:
            raise RigFileError(f"rig file {path}: field 'projector_gamma' must be a number > 0")
    response = None
    if not fs.getNode("projector_response").empty():
        response = _matrix(fs, path, "projector_response", (1, 256)).ravel()
    return gamma, response


def _size(fs: cv2.FileStorage, path: Path, key: str) -> tuple[int, int]:
    node = fs.getNode(key)
    if node.empty():
        raise RigFileError(f"rig file {path}: missing field '{key}' (width, height)")
    mat = node.mat()
    values = np.asarray(mat).ravel() if mat is not None else np.array([])
    if values.size != 2 or np.any(values <= 0):
        raise RigFileError(f"rig file {path}: field '{key}' must be two positive integers")
    return int(values[0]), int(values[1])


def _load_kamino410(fs: cv2.FileStorage, path: Path, projector_size: tuple[int, int] | None) -> Rig:
    """kamino410/procam-calibration output: cam_int, cam_dist, proj_int, proj_dist,
    ``roration`` (sic), translation and img_shape = (height, width) of the camera."""
    if projector_size is None:
        raise RigFileError(
            f"rig file {path} is a procam-calibration result without the projector size: "
            "pass the projector resolution (e.g. --projector 1024x768)"
        )
    shape = _matrix(fs, path, "img_shape", None).astype(int)
    cam = Device(
        _matrix(fs, path, "cam_int", (3, 3)),
        _matrix(fs, path, "cam_dist", None),
        (int(shape[1]), int(shape[0])),
    )
    proj = Device(
        _matrix(fs, path, "proj_int", (3, 3)), _matrix(fs, path, "proj_dist", None), projector_size
    )
    rot_key = "roration" if not fs.getNode("roration").empty() else "rotation"
    return Rig(
        cam, proj, _matrix(fs, path, rot_key, (3, 3)), _matrix(fs, path, "translation", (3, 1))
    )


def default_rig() -> Rig:
    """The built-in virtual rig.

    Camera 1280×1024 (fx = fy = 2600 px, a 25 mm lens on 9.6 µm-equivalent pixels); projector
    1280×800 (fx = fy = 1900 px) with a vertical lens shift, ``cy = 795`` (near the bottom edge,
    so the image is thrown upwards as on real projectors); projector 150 mm to the right of the
    camera, toed in so that the centre of its image crosses the camera axis at 500 mm.
    """
    camera = Device(
        np.array([[2600.0, 0, 639.5], [0, 2600.0, 511.5], [0, 0, 1]]), np.zeros(5), (1280, 1024)
    )
    projector = Device(
        np.array([[1900.0, 0, 639.5], [0, 1900.0, 795.0], [0, 0, 1]]), np.zeros(5), (1280, 800)
    )
    R, t = toed_in_extrinsics(projector, baseline=150.0, crossing_distance=500.0)
    return Rig(camera, projector, R, t)


def toed_in_extrinsics(
    projector: Device, baseline: float, crossing_distance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Extrinsics of a projector at ``(baseline, 0, 0)`` in the camera frame, without roll,
    rotated so that the ray through its image centre hits ``(0, 0, crossing_distance)``.

    Returns:
        ``R`` (3×3) and ``t`` (3,) with ``X_proj = R @ X_cam + t``.
    """
    center = np.array([baseline, 0.0, 0.0])
    target = np.array([0.0, 0.0, crossing_distance])
    d = target - center
    d /= np.linalg.norm(d)
    # Ray through the image centre, in the projector frame.
    r = np.linalg.solve(projector.K, [(projector.width - 1) / 2, (projector.height - 1) / 2, 1.0])
    r /= np.linalg.norm(r)
    # cam_from_proj = Ry(yaw) @ Rx(pitch): pitch levels the ray (d_y = 0), yaw turns it onto d.
    pitch = math.atan2(r[1], r[2])
    rx = np.array(
        [[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]]
    )
    w = rx @ r
    yaw = math.atan2(d[0], d[2]) - math.atan2(w[0], w[2])
    ry = np.array(
        [[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]]
    )
    cam_from_proj = ry @ rx
    R = cam_from_proj.T
    return R, -R @ center
