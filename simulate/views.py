"""Several views of one scene: a turntable, or arbitrary object poses.

A view's *motion* is the rigid transform (camera frame, mm) applied to the scene's objects;
its *pose* is the inverse, the transform carrying that view's camera-frame points into the
frame of the scene as given (view 0 of a turntable): what registration must recover.
"""

from __future__ import annotations

import numpy as np

from ..errors import SlscanError

AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def parse_axis(text: str) -> np.ndarray:
    """``x``, ``y``, ``z`` (optionally signed, e.g. ``-y``) or ``X,Y,Z``: a unit vector."""
    t = text.strip().lower()
    sign = -1.0 if t.startswith("-") else 1.0
    key = t.lstrip("+-")
    if key in AXES:
        return sign * np.asarray(AXES[key])
    try:
        v = np.asarray([float(x) for x in text.split(",")])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
        raise SlscanError(
            f"turntable axis must be x, y, z or X,Y,Z (a non-zero vector), got {text!r}"
        )
    return v / np.linalg.norm(v)


def turntable_motion(axis: np.ndarray, center: np.ndarray, angle: float) -> np.ndarray:
    """The motion of a turntable turned by ``angle`` (radians, right-handed) about ``axis``
    through ``center`` (camera frame, mm)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = np.asarray(center, float) - R @ np.asarray(center, float)
    return M


def turntable_motions(views: int, axis: np.ndarray, center: np.ndarray) -> list[np.ndarray]:
    """Motions of ``views`` turntable steps: view k turned by k·360°/views about ``axis``
    through ``center`` (right-handed)."""
    if views < 1:
        raise SlscanError(f"the number of views must be at least 1, got {views}")
    return [turntable_motion(axis, center, 2 * np.pi * k / views) for k in range(views)]


def orbit_motions(
    frames: int,
    axis: np.ndarray,
    center: np.ndarray,
    degrees: float = 360.0,
    wobble: float = 8.0,
) -> list[np.ndarray]:
    """A rig moving around the object, as object motions: ``frames`` steps over ``degrees``
    about ``axis`` through ``center``, with the view rising and falling by ±``wobble``
    degrees (two periods over the sweep, about an axis across the first view), so the path
    is not a turntable's. Frame 0 shows the scene as given."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    side = np.cross(a, [0.0, 0.0, 1.0])
    if np.linalg.norm(side) < 1e-9:
        side = np.cross(a, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    out = []
    for k in range(frames):
        frac = k / max(frames - 1, 1)
        turn = turntable_motion(a, center, np.radians(degrees) * k / frames)
        tilt = turntable_motion(side, center, np.radians(wobble) * np.sin(4 * np.pi * frac))
        out.append(tilt @ turn)
    return out


def view_pose(motion: np.ndarray) -> np.ndarray:
    """The pose of a view (its points into the common frame) from its motion."""
    R, t = motion[:3, :3], motion[:3, 3]
    P = np.eye(4)
    P[:3, :3] = R.T
    P[:3, 3] = -R.T @ t
    return P
