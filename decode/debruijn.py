"""One-shot De Bruijn colour stripes, decoded by multi-pass dynamic programming
(Zhang, Curless & Seitz, "Rapid shape acquisition using color structured light and multi-pass
dynamic programming", 3DPVT 2002).

The pattern is a sequence of vertical stripes of binary RGB colours. Consecutive colours
differ by a *transition* (the XOR of their channel bits) drawn from a De Bruijn sequence of
order ``n`` over ``k`` transition symbols, so every run of ``n`` consecutive transitions occurs
once. The decoder detects colour edges along each camera row (sub-pixel, from the peak of the
colour gradient), describes each by its signed per-channel change, and matches the row's
observed edges to the projected ones by dynamic programming: a monotone alignment that
maximises the summed similarity of matched edges and may skip edges on either side (shadows,
occlusions, spurious edges). A second pass aligns the edges the first pass left unmatched, for
surfaces seen out of order. Only runs of at least ``n`` matched edges with consecutive indices
are kept, which the De Bruijn property makes unambiguous, and a pixel must agree with the row
above or below it (rows are matched independently). Each matched edge gives an exact
projector column (a stripe boundary); pixels between two consecutive matched edges interpolate
linearly. One frame; columns only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..compiled import kernel, use_compiled
from ..errors import SlscanError
from .correspondence import Correspondence, assemble
from .frames import FrameError, full_scale
from .parameters import DEBRUIJN, default

# RMS error (camera px) of the three-point parabola through the colour gradient at a blurred
# step, over the step's sub-pixel phase, without noise: the peak of a sampled, blurred step is
# not a parabola. Measured noise-free on the virtual rig's lens-blurred stripes (0.04 projector
# px at about one projector pixel per camera pixel, from two edges of 0.05 px each).
EDGE_BIAS = np.float32(0.07)

# the compiled kernels (None where unavailable: the NumPy path)
_align_rows = kernel("decode.debruijn_kernel", "align_rows")
_interpolate_rows = kernel("decode.debruijn_kernel", "interpolate_rows")
_median_level = kernel("decode.debruijn_kernel", "median_level")
_row_edges = kernel("decode.debruijn_kernel", "row_edges")


def de_bruijn(k: int, n: int) -> list[int]:
    """The lexicographically least De Bruijn sequence B(k, n) (length kⁿ, cyclic), by the
    Fredricksen–Kessler–Maiorana concatenation of Lyndon words."""
    a = [0] * (k * n)
    seq: list[int] = []

    def db(t: int, p: int) -> None:
        if t > n:
            if n % p == 0:
                seq.extend(a[1 : p + 1])
        else:
            a[t] = a[t - p]
            db(t + 1, p)
            for j in range(a[t - p] + 1, k):
                a[t] = j
                db(t + 1, t)

    db(1, 1)
    return seq


# Transition symbols: channel masks (bit 2 = red, 1 = green, 0 = blue), strongest first; the
# two-colour variant uses red and green only (two near-infrared wavelengths on a real rig).
TRANSITIONS = {3: (0b111, 0b110, 0b011, 0b101, 0b100, 0b010, 0b001), 2: (0b110, 0b100, 0b010)}


@dataclass(frozen=True)
class DeBruijn:
    """One-shot colour-stripe codec.

    Attributes:
        width, height: projector resolution.
        k: transition symbols used (2 … 7 of the non-zero RGB channel masks; 2 … 3 with two
            channels).
        n: window: every n consecutive transitions are unique (kⁿ + 1 stripes at most).
        channels: 3 (RGB) or 2 (red and green: the two-colour near-infrared variant of
            Akasaka, Sagawa & Yagi; ``DeBruijn.nir(w, h)`` gives their n = 8, q = 2,
            150-symbol set).
        symbols: number of transitions used (0: kⁿ, the whole sequence).
        stripe: stripe width in projector pixels (0: the narrowest that covers the width);
            stripes must look at least 3 camera pixels wide.
        min_edge: minimum colour step at an edge, fraction of full scale.
        window: camera pixels along a row over which each channel's local range (the
            surface's colour) is measured; a few stripes wide.
    """

    width: int
    height: int
    k: int = default("debruijn", "k")
    n: int = default("debruijn", "n")
    channels: int = default("debruijn", "channels")
    symbols: int = default("debruijn", "symbols")
    stripe: int = default("debruijn", "stripe")
    min_edge: float = default("debruijn", "min_edge")
    window: int = default("debruijn", "window")
    max_sigma: float = default("debruijn", "max_sigma")

    name = "debruijn"
    parameters = DEBRUIJN

    @classmethod
    def nir(cls, width: int, height: int, **options: object) -> DeBruijn:
        """The two-colour near-infrared parameter set: n = 8, q = 2 symbols, 150 symbols
        (``options``: the decoder's other parameters)."""
        return cls(width, height, k=2, n=8, channels=2, symbols=150, **options)

    def __post_init__(self) -> None:
        if self.channels not in TRANSITIONS:
            raise SlscanError(f"channels must be 2 or 3, got {self.channels}")
        top = len(TRANSITIONS[self.channels])
        if not 2 <= self.k <= top:
            raise SlscanError(f"k must lie in [2, {top}] with {self.channels} channels")
        if self.n < 2:
            raise SlscanError(f"the window n must be at least 2, got {self.n}")
        if not self.max_sigma > 0:
            raise SlscanError(f"max_sigma must be > 0 projector px, got {self.max_sigma}")
        if not 0 <= self.symbols <= self.k**self.n:
            raise SlscanError(f"symbols must lie in [0, {self.k}^{self.n}]")
        if self.stripe_width * (self.sequence_length + 1) < self.width:
            raise SlscanError(
                f"{self.sequence_length + 1} stripes of {self.stripe_width} px "
                f"cannot cover {self.width} px: raise k, n or the stripe width"
            )

    @property
    def min_run(self) -> int:
        """Shortest run of consecutive matches kept: one longer than the window n."""
        return self.n + 1

    @property
    def sequence_length(self) -> int:
        return self.symbols or self.k**self.n

    @property
    def stripe_width(self) -> int:
        return self.stripe or max(2, int(np.ceil(self.width / (self.sequence_length + 1))))

    @property
    def frame_count(self) -> int:
        return 1

    def params(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "k": self.k,
            "n": self.n,
            "channels": self.channels,
            "symbols": self.symbols,
            "stripe": self.stripe,
            "min_edge": self.min_edge,
            "window": self.window,
            "max_sigma": self.max_sigma,
        }

    def pattern_names(self) -> list[str]:
        return ["debruijn"]

    def stripe_colors(self) -> np.ndarray:
        """Binary RGB colour of each stripe, ``S × 3`` (0/1)."""
        count = int(np.ceil(self.width / self.stripe_width))
        seq = de_bruijn(self.k, self.n)
        colors = np.zeros((count, 3), np.int64)
        alphabet = TRANSITIONS[self.channels]
        c = 0b100
        for s in range(count):
            colors[s] = [(c >> 2) & 1, (c >> 1) & 1, c & 1]
            c ^= alphabet[seq[s % self.sequence_length]]
        return colors

    def edge_vectors(self) -> np.ndarray:
        """Signed per-channel change at each projected stripe edge, ``(S−1) × 3`` in {−1, 0, 1};
        edge j lies at projector column ``(j + 1)·stripe − 0.5``."""
        c = self.stripe_colors()
        return c[1:] - c[:-1]

    def patterns(self) -> list[np.ndarray]:
        """The single RGB projector image (uint8 ``height×width×3``)."""
        col = np.repeat(self.stripe_colors(), self.stripe_width, axis=0)[: self.width]
        row = (col * 255).astype(np.uint8)
        return [np.ascontiguousarray(np.broadcast_to(row[None], (self.height, self.width, 3)))]

    # ------------------------------------------------------------------ decoder
    def decode(self, frames: Sequence[np.ndarray] | np.ndarray) -> Correspondence:
        """Decode one RGB frame to sub-pixel projector columns ``u`` (``v`` is all NaN).

        Raises:
            FrameError: not exactly one frame, not colour, or no colour edges.
        """
        if len(frames) != 1:
            raise FrameError(f"expected 1 frame for this codec, got {len(frames)}")
        img = np.asarray(frames[0])
        if img.ndim != 3 or img.shape[2] != 3:
            raise FrameError(f"De Bruijn colour stripes need an RGB frame, got shape {img.shape}")
        W = img.shape[1]
        # The compiled sliding window reflects once at each end: rows wider than it.
        compiled = use_compiled(_row_edges) and W > self.window
        if compiled:
            rgb, low, high, white, xs, vecs, edge_sigma, counts = self._edges_compiled(img)
        else:
            from scipy.ndimage import maximum_filter1d, minimum_filter1d

            rgb = img.astype(np.float32) / np.float32(full_scale(img.dtype))
            # Each channel's local range along the row: the surface colour, used by the edge
            # detector and by the stripe-colour check.
            low = minimum_filter1d(rgb, self.window, axis=1)
            high = maximum_filter1d(rgb, self.window, axis=1)
            xs, vecs, edge_sigma, counts = self._edges(rgb, high - low, _level(img.dtype))
            white = rgb.max(axis=2)
        if counts.max() == 0:
            raise FrameError(
                f"no colour edges above {self.min_edge:.0%} of full scale: the "
                "frame is black, saturated or not of this codec"
            )
        expected = self.edge_vectors().astype(np.float32)
        norm = np.linalg.norm(expected, axis=1, keepdims=True)
        expected /= np.where(norm > 0, norm, 1)
        match = self._match(vecs, counts, expected)
        if compiled:  # runs, interpolation and the rows' agreement in one pass
            u, sigma = _interpolate_rows(
                xs, match, edge_sigma.astype(np.float32), rgb, low, high,
                self.stripe_colors(), self.stripe_width, self.channels, self.min_run,
            )  # fmt: skip
        else:
            match = self._keep_runs(match, counts)
            u, sigma = self._interpolate(xs, match, edge_sigma, W, rgb, low, high)
            # Rows are matched independently; a run matched at a wrong offset disagrees with
            # the rows above and below, which a correct one agrees with (surfaces are
            # continuous in at least one vertical direction).
            tol = 2 * self.stripe_width
            with np.errstate(invalid="ignore"):
                up = np.zeros_like(u, bool)
                down = np.zeros_like(u, bool)
                up[1:] = np.abs(u[1:] - u[:-1]) <= tol
                down[:-1] = np.abs(u[:-1] - u[1:]) <= tol
            u[~(up | down)] = np.nan
        # A run matched at a wrong offset bends and disagrees with its neighbours, which its
        # σ shows: on the NIR preset's sphere the σ of pixels decoded 10 stripes off has a
        # median of 0.68 px, against 0.04 for the rest (a 0.5 px limit drops 58 % of them
        # and 0.03 % of the good pixels).
        with np.errstate(invalid="ignore"):
            mask = np.isfinite(u) & (sigma <= self.max_sigma)
        return assemble(mask, u, None, sigma, None, white=white)

    def _edges_compiled(self, img: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(rgb, low, high, white, xs, vecs, edge_sigma, counts)`` of the frame ``img``:
        the NumPy path's float frame, local ranges, white and :meth:`_edges`, by one
        compiled pass over the rows."""
        full = np.float32(full_scale(img.dtype))  # refuses an unsupported type first
        if img.dtype not in (np.uint8, np.uint16, np.float32):
            img = img.astype(np.float32)  # another float type: full scale 1 as well
        # 8-bit frames: the noise samples counted by camera level (see the kernel).
        levels = 256 if img.dtype == np.uint8 else 0
        rgb, low, high, white, xs, vecs, den, counts, samples, level_counts = _row_edges(
            np.ascontiguousarray(img),
            full,
            int(self.window),
            np.float32(self.min_edge),
            self.channels,
            levels,
        )
        lit = int(level_counts.sum()) if levels else samples.size
        lsb = _level(img.dtype)
        if levels and lit >= MIN_NOISE_SAMPLES:
            noise = _noise_from_level_counts(level_counts.sum(axis=0), lsb)
        else:
            if lit < MIN_NOISE_SAMPLES:  # a dim capture: NumPy, as pixel_noise does
                d = np.abs(rgb[:, 1:] - rgb[:, :-1])
                samples = _dim_samples(d, (high - low)[:, 1:].max(axis=2))
            noise = _noise_from_samples(samples, lsb, in_place=True)
        filled = np.arange(xs.shape[1])[None, :] < counts[:, None]
        curvature = np.maximum(-den, np.float32(1e-3))
        edge_sigma = np.where(
            filled, np.sqrt(EDGE_BIAS**2 + (noise / curvature) ** 2), np.float32(0.0)
        )
        return rgb, low, high, white, xs, vecs, edge_sigma, counts

    def _edges(
        self, rgb: np.ndarray, local_range: np.ndarray, lsb: float = 0.0
    ) -> tuple[np.ndarray, ...]:
        """Per row: sub-pixel edge positions, unit change vectors, the standard deviation of
        each position (camera px) and counts (padded to the row with most edges); ``lsb``:
        one camera level as a fraction of full scale (0 for float frames)."""
        H = rgb.shape[0]
        d = rgb[:, 1:] - rgb[:, :-1]  # change between pixel x and x + 1
        e = np.linalg.norm(d, axis=2)
        # Local maxima over ±2 pixels: noise must not split one blurred edge into two (edges
        # are a stripe, several camera pixels, apart).
        peak = np.zeros_like(e, bool)
        peak[:, 1:-1] = (e[:, 1:-1] >= e[:, :-2]) & (e[:, 1:-1] > e[:, 2:])
        peak[:, 2:-2] &= (e[:, 2:-2] >= e[:, :-4]) & (e[:, 2:-2] > e[:, 4:])
        # The step across a blurred edge: from one pixel before to one pixel after.
        wide = np.zeros_like(d)
        wide[:, 1:-1] = rgb[:, 3:] - rgb[:, :-3]
        step = np.linalg.norm(wide, axis=2)
        # Coloured surfaces scale each channel's step by their albedo: divide by the local
        # range of each channel along the row (every channel is on and off within a few
        # stripes), so the change vector compares with the projected one. A real edge swings
        # at least one channel over most of its range; noise bumps do not.
        span = np.float32(0.01) + local_range
        relative = np.abs(wide) / span[:, 1:]
        peak &= (step >= self.min_edge) & (relative.max(axis=2) >= 0.4)
        counts = peak.sum(axis=1)
        m = int(counts.max()) if counts.size else 0
        xs = np.full((H, max(m, 1)), np.nan, np.float32)
        vecs = np.zeros((H, max(m, 1), 3), np.float32)
        edge_sigma = np.zeros((H, max(m, 1)), np.float32)
        rows, cols = np.nonzero(peak)
        slot = np.arange(rows.size) - np.searchsorted(rows, rows)  # index within its row
        # Parabola through the gradient magnitude around the peak.
        e0, e1, e2 = e[rows, cols - 1], e[rows, cols], e[rows, cols + 1]
        den = e0 - 2 * e1 + e2
        offset = np.where(den < 0, 0.5 * (e0 - e2) / np.where(den < 0, den, -1), 0.0)
        xs[rows, slot] = cols + 0.5 + np.clip(offset, -0.5, 0.5)
        # The offset's noise: ∂offset/∂e0 ≈ −∂offset/∂e2 ≈ 0.5/den at the peak, and each
        # gradient sample carries the noise of a two-pixel difference (√2 σ of one pixel).
        noise = pixel_noise(rgb, local_range, lsb)
        curvature = np.maximum(-den, np.float32(1e-3))
        edge_sigma[rows, slot] = np.sqrt(EDGE_BIAS**2 + (noise / curvature) ** 2)
        w = wide[rows, cols] / span[rows, cols + 1]
        if self.channels == 2:
            w[:, 2] = 0.0  # blue carries only crosstalk in the two-colour set
        vecs[rows, slot] = w / np.linalg.norm(w, axis=1, keepdims=True)
        return xs, vecs, edge_sigma, counts

    def _match(self, vecs: np.ndarray, counts: np.ndarray, expected: np.ndarray) -> np.ndarray:
        """Projected edge index per observed edge (−1: unmatched), ``R×m`` int64: the
        alignment of :meth:`_align` run twice (the second pass matches what the first left),
        by the compiled kernel on all rows at once, or by NumPy in blocks of 64 rows."""
        # Cosine threshold halfway between a perfect match and the closest other symbol.
        distinct = np.unique(np.round(expected, 6), axis=0)
        cos = distinct @ distinct.T
        np.fill_diagonal(cos, -1.0)
        threshold = np.float32(0.5 * (1.0 + cos.max()))
        # A match that continues the previous one (i−1 ↔ j−1) earns a bonus, so contiguous
        # runs win over fragmented alignments with as many matches (small alphabets have many).
        bonus = np.float32(0.5)
        untaken = np.full(vecs.shape[:2], -1, np.int64)
        if use_compiled(_align_rows):
            return _align_rows(
                np.ascontiguousarray(vecs, np.float32),
                np.ascontiguousarray(counts, np.int64),
                np.ascontiguousarray(expected, np.float32),
                untaken, threshold, bonus, 2,
            )  # fmt: skip
        match = untaken
        for chunk in range(0, len(vecs), 64):
            rows = slice(chunk, chunk + 64)
            for _ in range(2):
                match[rows] = self._align(
                    vecs[rows], counts[rows], expected, match[rows], threshold, bonus
                )
        return match

    def _align(
        self,
        vecs: np.ndarray,
        counts: np.ndarray,
        expected: np.ndarray,
        taken: np.ndarray,
        threshold: np.float32,
        bonus: np.float32,
    ) -> np.ndarray:
        """Monotone DP alignment of each row's observed edges to projected edges, for the edges
        not ``taken`` yet (``taken[r, i] >= 0``: already matched; kept). Returns updated
        matches (projected index per observed edge, −1 unmatched); a similarity above
        ``threshold`` matches, a match continuing the previous one earns ``bonus``. The NumPy
        reference of the compiled kernel."""
        R, m = vecs.shape[:2]
        N = expected.shape[0]
        free = taken < 0
        used = np.zeros((R, N), bool)
        rr, ii = np.nonzero(~free)
        used[rr, taken[rr, ii]] = True
        # S: best score over edges ≤ i and ≤ j; M: best score with i matched to j.
        S = np.zeros((m + 1, R, N + 1), np.float32)
        M = np.full((R, N + 1), -np.inf, np.float32)
        chained = np.zeros((m + 1, R, N + 1), bool)
        for i in range(m):
            # > 0: this symbol, no other. The dot product summed in a fixed order (not BLAS),
            # as the compiled kernel sums it, so that both give the same ties.
            v = vecs[:, i, :]
            sim = (
                v[:, 0:1] * expected[:, 0] + v[:, 1:2] * expected[:, 1] + v[:, 2:3] * expected[:, 2]
            ) - threshold
            ok = free[:, i] & (i < counts)
            sim = np.where(ok[:, None] & ~used & (sim > 0), sim, -np.inf)
            prev = S[i]
            chain = M[:, :-1] + bonus
            fresh = prev[:, :-1]
            new_m = np.full((R, N + 1), -np.inf, np.float32)
            new_m[:, 1:] = sim + np.maximum(chain, fresh)
            chained[i + 1, :, 1:] = chain > fresh
            M = new_m
            cur = np.maximum(prev, M)
            S[i + 1] = np.maximum.accumulate(cur, axis=1)
        # Backtrack all rows at once from (m, N): a cell equal to its left or upper
        # neighbour came from there, otherwise it is a match.
        out = taken.copy()
        i = np.full(R, m)
        j = np.full(R, N)
        rows = np.arange(R)
        in_chain = np.zeros(R, bool)  # the previous step was a chained match: must match
        for _ in range(m + N):
            active = (i > 0) & (j > 0)
            if not active.any():
                break
            s = S[i, rows, j]
            left = S[i, rows, j - 1]
            up = S[i - 1, rows, j]
            go_left = active & ~in_chain & (s == left)
            go_up = active & ~in_chain & ~go_left & (s == up)
            take = active & ~go_left & ~go_up
            out[rows[take], i[take] - 1] = j[take] - 1
            in_chain = take & chained[i, rows, j]
            j = np.where(go_left | take, j - 1, j)
            i = np.where(go_up | take, i - 1, i)
        return out

    def _keep_runs(self, match: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """Keep matches in runs of at least n consecutive observed edges with consecutive
        projected indices (or one skipped edge between), which a De Bruijn sequence makes
        unique; drop the rest."""
        R, m = match.shape
        good = match >= 0
        link = np.zeros((R, m), bool)  # edge i continues the run of edge i − 1
        link[:, 1:] = good[:, 1:] & good[:, :-1] & (match[:, 1:] - match[:, :-1] == 1)
        # Run lengths by a forward and a backward pass over the links.
        fwd = np.zeros((R, m), np.int32)
        for i in range(m):
            fwd[:, i] = np.where(good[:, i], np.where(link[:, i], fwd[:, i - 1] + 1, 1), 0)
        length = fwd.copy()
        for i in range(m - 2, -1, -1):
            length[:, i] = np.where(link[:, i + 1], length[:, i + 1], length[:, i])
        return np.where(length >= self.min_run, match, -1)

    def _curvature(
        self,
        xs: np.ndarray,
        match: np.ndarray,
        rr: np.ndarray,
        ii: np.ndarray,
        x0: np.ndarray,
        x1: np.ndarray,
        reach: np.ndarray,
        edge_sigma: np.ndarray,
    ) -> np.ndarray:
        """Half the second derivative of u(x) (projector px per camera px²) on each segment
        (edges ``ii``, ``ii + 1`` of row ``rr``), or 0 where it cannot be estimated.

        A curved or slanted surface bends the camera-to-projector mapping, which a straight
        line between two edges several pixels apart misses by up to an eighth of the bend.
        The bend comes from the slopes of the chords to the matched edges ``reach`` slots
        before and after the segment (a chord's slope is the derivative at its middle): chords
        about 10 camera px wide, because edge positions carry noise that a second difference
        amplifies, and no wider, because the bend itself changes across the surface. Where
        only one side has a matched edge (a run's first and last segments, often the limb of
        a curved object), the segment's own chord stands in for the missing one, and the bend
        is used only where it moves the middle of the segment by more than the edges' noise
        (``edge_sigma``, camera px per edge slot): a narrow own chord is noisy, and on a flat
        surface it would add more noise than it removes.
        """
        sw = np.float32(self.stripe_width)
        m = xs.shape[1]
        a0, a1 = match[rr, ii], match[rr, ii + 1]
        left = np.clip(ii - reach, 0, m - 1)
        right = np.clip(ii + 1 + reach, 0, m - 1)
        ml, mr = match[rr, left], match[rr, right]
        ok_l = (ii - reach >= 0) & (ml >= 0) & (ml < a0) & (a0 - ml <= 2 * reach)
        ok_r = (ii + 1 + reach < m) & (mr >= 0) & (mr > a1) & (mr - a1 <= 2 * reach)
        xl, xr = xs[rr, left], xs[rr, right]
        with np.errstate(divide="ignore", invalid="ignore"):
            slope_l = (a0 - ml) * sw / (x0 - xl)
            slope_r = (mr - a1) * sw / (xr - x1)
            slope_own = np.float64(sw) / (x1 - x0)
            both = 0.5 * (slope_r - slope_l) / (0.5 * (x1 + xr) - 0.5 * (xl + x0))
            left_only = 0.5 * (slope_own - slope_l) / (0.5 * (x1 + x0) - 0.5 * (xl + x0))
            right_only = 0.5 * (slope_r - slope_own) / (0.5 * (x1 + xr) - 0.5 * (x0 + x1))
        bend = np.where(ok_l, np.where(ok_r, both, left_only), right_only)
        noise = (sw / (x1 - x0)) * np.maximum(edge_sigma[rr, ii], edge_sigma[rr, ii + 1])
        weak = np.abs(0.25 * (x1 - x0) ** 2 * bend) < noise
        # Across a narrower stripe the bend moves u by less than the noise it brings.
        ok = (ok_l | ok_r) & ~((ok_l ^ ok_r) & weak) & np.isfinite(bend) & (x1 - x0 >= 6.0)
        return np.where(ok, bend, 0).astype(np.float32)

    def _interpolate(
        self,
        xs: np.ndarray,
        match: np.ndarray,
        edge_sigma: np.ndarray,
        W: int,
        rgb: np.ndarray,
        low: np.ndarray,
        high: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel u between consecutive matched edges (consecutive projected indices) whose
        stripe shows the projected colour (a run matched one stripe off shows the neighbour's,
        and consecutive stripes always differ)."""
        R = match.shape[0]
        u = np.full((R, W), np.nan, np.float32)
        sigma = np.full((R, W), np.nan, np.float32)
        sw = self.stripe_width
        a, b = match[:, :-1], match[:, 1:]
        pair = (a >= 0) & (b >= 0) & (b - a == 1)
        rr, ii = np.nonzero(pair)
        x0, x1 = xs[rr, ii], xs[rr, ii + 1]
        # The stripe between edges j and j+1 is stripe j+1: compare its observed colour (each
        # channel against its local range) at the middle of the segment.
        mid = np.clip(np.rint(0.5 * (x0 + x1)).astype(np.int64), 0, W - 1)
        seen = (rgb[rr, mid] - low[rr, mid]) > 0.5 * (high[rr, mid] - low[rr, mid])
        want = self.stripe_colors()[a[rr, ii] + 1].astype(bool)
        used = slice(0, self.channels)
        same = np.all(seen[:, used] == want[:, used], axis=1)
        rr, ii, x0, x1 = rr[same], ii[same], x0[same], x1[same]
        u0 = (a[rr, ii] + 1) * sw - 0.5
        # Each camera pixel x with x0 <= x < x1 gets a linear blend of the two edges.
        lo = np.ceil(x0).astype(np.int64)
        hi = np.floor(x1).astype(np.int64)
        n_pix = np.clip(hi - lo + 1, 0, None)
        total = int(n_pix.sum())
        if total == 0:
            return u, sigma
        seg = np.repeat(np.arange(rr.size), n_pix)
        x = lo[seg] + np.arange(total) - np.repeat(np.cumsum(n_pix) - n_pix, n_pix)
        inside = (x >= 0) & (x < W)
        seg, x = seg[inside], x[inside]
        frac = (x - x0[seg]) / (x1[seg] - x0[seg])
        reach = np.clip(np.ceil(10.0 / np.maximum(x1 - x0, 1.0)), 1, 3).astype(np.int64)
        curve = self._curvature(xs, match, rr, ii, x0, x1, reach, edge_sigma)
        bent = (x - x0[seg]) * (x - x1[seg]) * curve[seg]
        u[rr[seg], x] = u0[seg] + frac * sw + bent
        # The two edges' errors are independent: weight each by its share of the blend.
        s0, s1 = edge_sigma[rr, ii][seg], edge_sigma[rr, ii + 1][seg]
        px = (sw / (x1 - x0))[seg]  # projector px per camera px
        edges = px * np.sqrt(((1 - frac) * s0) ** 2 + (frac * s1) ** 2)
        # The bend is a second difference of noisy edges and changes along the surface: trust
        # its correction no further than its own size. Measured (NIR preset, RMS error over
        # RMS σ by fifths of σ): sphere 1.27–2.44 before, 0.94–1.10 after; bunny 1.30–2.03
        # before, 0.83–1.51 after; the plane's and the RGB preset's within 0.04 of before.
        sigma[rr[seg], x] = np.sqrt(edges**2 + bent**2)
        return u, sigma


def _level(dtype: np.dtype) -> float:
    """One camera level as a fraction of full scale: 1/255 for 8-bit frames, 1/65535 for
    16-bit ones; 0 for float frames (not quantised)."""
    return 1.0 / full_scale(dtype) if np.issubdtype(dtype, np.integer) else 0.0


def pixel_noise(rgb: np.ndarray, local_range: np.ndarray, lsb: float = 0.0) -> np.float32:
    """Noise of one pixel's channel (fraction of full scale), from the differences of
    horizontal neighbours where the pattern is lit: the stripes are several pixels wide, so
    most neighbours see the same stripe and their difference is noise (√2 σ; the median of
    its absolute value is 0.674 of its σ). ``lsb``: one camera level (fraction of full
    scale; 0 for float frames), for the median of quantised differences."""
    d = np.abs(rgb[:, 1:] - rgb[:, :-1])
    reach = local_range[:, 1:].max(axis=2)
    samples = d[reach > LIT_RANGE]
    if samples.size < MIN_NOISE_SAMPLES:
        samples = _dim_samples(d, reach)
    return _noise_from_samples(samples, lsb, in_place=True)


LIT_RANGE = np.float32(0.1)
"""Local range (fraction of full scale) above which a pixel counts as lit for the noise."""
MIN_NOISE_SAMPLES = 1000
"""Fewer samples than this at :data:`LIT_RANGE` (a dark surface, a dim projector): the
threshold follows the capture's own range instead (:func:`_dim_samples`)."""


def _dim_samples(d: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """The neighbour differences ``d`` (H×(W−1)×3) where the local range ``reach``
    (H×(W−1)) exceeds a quarter of its 99th percentile: the lit part of a dim capture."""
    return d[reach > np.float32(0.25) * np.percentile(reach, 99).astype(np.float32)]


def _noise_from_samples(samples: np.ndarray, lsb: float, in_place: bool = False) -> np.float32:
    """:func:`pixel_noise` from its samples (the absolute neighbour differences); with
    ``in_place`` the samples (flat, finite) are reordered without a copy of the 3.5 M samples
    of a 1280×1024 frame.

    The differences of quantised frames are whole camera levels, so their plain median moves
    in steps of one level (a noise of 0.6 levels read as 0 or as 1: σ half or twice what it
    is on a dark surface); with ``lsb`` > 0 the median is interpolated within its level (the
    median of grouped data, each level standing for the half-level either side of it)."""
    samples = samples.ravel()
    if not samples.size:
        return np.float32(0.0)
    if not in_place:
        samples = samples.copy()
    half = samples.size // 2
    if lsb > 0:
        # The level of the middle sample and the counts below its two bounds: from a
        # histogram of the levels (compiled: 3.7 M samples, −35 %) or a partial sort.
        compiled = use_compiled(_median_level) and samples.dtype == np.float32
        level_counts = _median_level if compiled else _median_level_numpy
        level, below, below_upper = level_counts(samples, float(lsb), half)
        median = _grouped_median(level, below, below_upper, samples.size, lsb)
    else:
        middle = [half - 1, half] if samples.size % 2 == 0 else [half]
        samples.partition(middle)
        median = samples[middle[0] : half + 1].mean()  # as np.median: the float32 mean
    return _sigma_of_median(median)


def _noise_from_level_counts(level_counts: np.ndarray, lsb: float) -> np.float32:
    """:func:`_noise_from_samples` of quantised samples given as how many lie at each
    camera level (``level_counts[k]``: samples of level ``k``, one level = ``lsb``): the
    same median and σ, from the counts alone."""
    total = np.cumsum(level_counts, dtype=np.int64)
    size = int(total[-1])
    if not size:
        return np.float32(0.0)
    level = int(np.searchsorted(total, size // 2, side="right"))  # first level past the middle
    below = int(total[level - 1]) if level > 0 else 0
    median = _grouped_median(level, below, int(total[level]), size, lsb)
    return _sigma_of_median(median)


def _sigma_of_median(median: float) -> np.float32:
    """σ of one pixel's noise from the median absolute neighbour difference: the difference
    of two noisy pixels has √2 σ, and its absolute value's median is 0.6745 of that."""
    return np.float32(median / (0.6745 * np.sqrt(2.0)))


def _grouped_median(level: int, below: int, below_upper: int, size: int, lsb: float) -> float:
    """The median of ``size`` quantised samples as grouped data: ``level`` holds the middle
    one, ``below`` samples lie under its lower bound and ``below_upper`` under its upper
    one; each level stands for the half-level either side of it (level 0 for [0, ½))."""
    lower = (level - 0.5) * lsb if level > 0 else 0.0
    width = lsb if level > 0 else 0.5 * lsb
    return lower + width * (size / 2 - below) / max(below_upper - below, 1)


def _median_level_numpy(samples: np.ndarray, lsb: float, rank: int) -> tuple[int, int, int]:
    """:func:`slscan.decode.debruijn_kernel.median_level` by a partial sort (reorders
    ``samples``): the level ``round(s / lsb)`` of the ``rank``-th smallest sample and the
    samples below ``(level − 0.5)·lsb`` (0 at level 0) and below ``(level + 0.5)·lsb``."""
    samples.partition(rank)
    level = round(float(samples[rank]) / lsb)
    lower = np.float32((level - 0.5) * lsb)
    below = int(np.count_nonzero(samples < lower)) if level > 0 else 0
    return level, below, int(np.count_nonzero(samples < np.float32((level + 0.5) * lsb)))
