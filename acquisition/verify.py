"""Is this frame the one its pattern should give? Checks from the images alone.

Direct and global light transport are linear in the light the projector emits, plus ambient
light that does not change. So whenever the patterns of a capture obey an *affine* relation,
``e_k = Σ c_j e_j`` with ``Σ c_j = 1`` (``e`` = emitted light, the pattern through the
projector's response), the camera frames obey it too, ``f_k = Σ c_j f_j``, pixel by pixel,
whatever the scene, the lens blur or the ambient light: a pattern and its inverse sum to the
white and black frames (``I = W + B − P``), an inverse pair to the previous pair
(``I_j = P_{j-1} + I_{j-1} − P_j``), and the fourth shifted sinusoid of one period to the
three before it. A stale frame (an earlier pattern), a blend of two patterns (an exposure
that straddles a change) or a torn frame breaks the relation on most lit pixels.

Relations are found among the *patterns* (each frame against the few frames just before it,
so a failure names few frames) before any capture. Binary patterns obey theirs for any
projector response; grey-level ones (sinusoids, triangles) only in emitted light, so the
projector's gamma must be known for them (with a wrong gamma they are merely not found, never
wrongly imposed: relations are sought in emitted light). A frame with no relation is checked
against the frame before it: where the patterns differ, the frames must differ too.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .devices import SATURATED, white_level

TEXEL_SAMPLES = 8192  # projector texels the relations are fitted on
CAMERA_SAMPLES = 65536  # camera pixels a frame is checked on (a regular sub-grid)
RELATION_WINDOW = 8  # how many preceding frames a relation may use
EXACT = 0.01  # a relation holds in the patterns when its RMS residual is below 1 % of full scale
OUTLIER = 0.2  # a pixel breaks a relation when it misses by 20 % of its range over the frames
MAX_OUTLIERS = 0.03  # a frame fails when more of its lit pixels than this break the relation
MIN_CHANGE = 0.01  # a frame whose pattern changed must change on at least 1 % of lit pixels
NOISE_SIGMAS = 4.0  # a pixel changed when it differs by more than 4 σ of the noise
FULL_WELL_E = 5000.0  # electrons at full scale assumed for the shot noise
LIT = 0.2  # lit pixels: range over the frames ≥ 20 % of the 99th percentile of ranges


_RELATIONS: dict[str, list[dict[int, float] | None]] = {}  # by the sampled patterns' digest


@dataclass
class Check:
    """One frame's verification: ``kind`` is ``relation`` (with the frames and coefficients
    it used), ``change`` (against the frame before it) or ``none`` (nothing to compare with);
    ``bad`` is the fraction of lit pixels that broke it."""

    ok: bool
    kind: str
    frames: list[int] = field(default_factory=list)
    bad: float = 0.0
    reason: str = ""

    def record(self) -> dict:
        return {
            "ok": self.ok,
            "check": self.kind,
            "frames": self.frames,
            "bad_fraction": round(float(self.bad), 4),
        }


def emitted(pattern: np.ndarray, gamma: float) -> np.ndarray:
    """Pattern values (uint8/uint16/float in [0, 1]) → relative emitted light ``p ** gamma``
    (the black level is affine, so affine relations ignore it)."""
    p = np.asarray(pattern)
    x = p.astype(np.float64) / (np.iinfo(p.dtype).max if p.dtype.kind in "ui" else 1.0)
    return x if gamma == 1.0 else np.clip(x, 0.0, 1.0) ** gamma


class FrameVerifier:
    """Relations among ``patterns`` (found once) and the checks of captured frames.

    Args:
        patterns: the capture's patterns in frame order (``H_p×W_p`` or ``H_p×W_p×3``).
        gamma: the projector's response exponent (1.0: linear, or unknown; binary patterns
            are checked exactly whatever it is).
        white_level: the camera's saturation level in DN (``None``: the frames' dtype maximum);
            saturated pixels are left out of relations.
    """

    def __init__(
        self,
        patterns: Sequence[np.ndarray],
        gamma: float = 1.0,
        white_level: float | None = None,
        seed: int = 0,
    ) -> None:
        rng = np.random.default_rng(seed)
        first = np.asarray(patterns[0])
        h, w = first.shape[:2]
        n = min(TEXEL_SAMPLES, h * w)
        idx = rng.choice(h * w, n, replace=False)
        self.texels = np.stack(
            [emitted(np.asarray(p).reshape(h * w, -1)[idx], gamma).ravel() for p in patterns]
        )
        self.white_level = white_level
        key = hashlib.sha1(self.texels.tobytes()).hexdigest()
        if key not in _RELATIONS:  # the same codec captured again: its relations are known
            _RELATIONS[key] = [self._relation(k) for k in range(len(patterns))]
        self.relations = _RELATIONS[key]

    def _relation(self, k: int) -> dict[int, float] | None:
        """The affine relation of pattern ``k`` with the fewest recent frames before it (and
        any constant pattern before it), or ``None``."""
        target = self.texels[k]
        constant = [j for j in range(k) if np.ptp(self.texels[j]) < EXACT]
        for m in range(1, min(k, RELATION_WINDOW) + 1):
            support = sorted({*range(k - m, k), *constant})
            a = self.texels[support].T
            # Affine: append the constraint Σc = 1 as a heavily weighted row.
            rows = np.vstack([a, np.full((1, len(support)), 100.0)])
            rhs = np.append(target, 100.0)
            c, *_ = np.linalg.lstsq(rows, rhs, rcond=None)
            if np.sqrt(np.mean((a @ c - target) ** 2)) < EXACT and abs(c.sum() - 1) < 1e-3:
                return {j: float(x) for j, x in zip(support, c, strict=True) if abs(x) > 1e-3}
        return None

    def sample(self, image: np.ndarray) -> np.ndarray:
        """The camera pixels a frame is checked on, as float32 (a regular sub-grid)."""
        img = np.asarray(image)
        step = max(1, round(float(np.sqrt(img.shape[0] * img.shape[1] / CAMERA_SAMPLES))))
        return img[::step, ::step].astype(np.float32).ravel()

    def check(
        self,
        k: int,
        frame: np.ndarray,
        accepted: dict[int, np.ndarray],
        previous: tuple[int | None, np.ndarray] | None,
        dtype: np.dtype | None = None,
    ) -> Check:
        """Check sampled frame ``k`` (:meth:`sample`) against the accepted samples of other
        frames (index → sample) — by its relation when all its frames are accepted, else
        against ``previous``: (pattern index or ``None`` for black, its sample), the frame
        shown just before."""
        full = white_level(dtype, self.white_level)
        relation = self.relations[k]
        if relation is not None and all(j in accepted for j in relation):
            return self._check_relation(k, frame, relation, accepted, full)
        if previous is None:
            return Check(True, "none")
        return self._check_change(k, frame, previous, full)

    def _check_relation(
        self,
        k: int,
        frame: np.ndarray,
        relation: dict[int, float],
        accepted: dict[int, np.ndarray],
        full: float,
    ) -> Check:
        stack = np.stack([accepted[j] for j in relation] + [frame])
        prediction = np.tensordot(np.array(list(relation.values()), np.float32), stack[:-1], 1)
        span = stack.max(axis=0) - stack.min(axis=0)
        usable = stack.max(axis=0) < SATURATED * full
        lit = usable & (span >= LIT * np.percentile(span, 99))
        frames = sorted([*relation, k])
        if lit.mean() < 0.005:
            return Check(True, "none", frames, reason="too few lit pixels to check")
        bad = float(np.mean(np.abs(frame - prediction)[lit] > OUTLIER * span[lit]))
        ok = bad <= MAX_OUTLIERS
        reason = "" if ok else f"{bad:.0%} of lit pixels break its relation with frames {frames}"
        return Check(ok, "relation", frames, bad, reason)

    def _check_change(
        self, k: int, frame: np.ndarray, previous: tuple[int | None, np.ndarray], full: float
    ) -> Check:
        j, before = previous
        e_before = 0.0 if j is None else self.texels[j]
        if np.mean(np.abs(self.texels[k] - e_before) > 0.2) < 0.1:
            return Check(True, "none")  # the patterns barely differ: nothing to expect
        diff = np.abs(frame - before)
        # A change must stand out of the two frames' noise, even where the scene is dark:
        # shot noise of a sensor with a small full well (most hold more, so this errs on the
        # side of calling a change noise), and two steps of 8-bit quantisation.
        noise = np.sqrt(np.maximum(frame, before) * np.float32(full / FULL_WELL_E))
        floor = 2.0 * full / 255.0
        changed = float(np.mean(diff > np.maximum(NOISE_SIGMAS * np.sqrt(2) * noise, floor)))
        frames = [k] if j is None else [j, k]
        if changed < MIN_CHANGE:
            what = "the black screen" if j is None else f"frame {j}"
            return Check(
                False,
                "change",
                frames,
                1.0 - changed,
                f"it is the same image as {what} though its pattern differs (a stale frame)",
            )
        return Check(True, "change", frames, 1.0 - changed)
