"""The virtual rig: Mitsuba renders of pattern sequences through a calibrated :class:`Rig`.

Two ways to render a frame:

* ``transport`` (default for direct light): the direct light transport from projector texels
  to camera pixels is linear in the pattern and, for a pinhole projector, each surface point
  sees exactly one texel. So one pass of Mitsuba renders (one per pixel sub-sample, with a
  white projector) gives a sparse matrix ``L = M @ T``: each camera pixel's radiance as a
  weighted sum of the emitted texel values. Every frame is then one sparse product: exact
  for direct light on any BSDF, and milliseconds per pattern.
* ``mitsuba``: a full Mitsuba path-traced render per frame (the scene loaded once, only the
  projector texture swapped); required for global illumination (interreflections).

Frames then pass through the projector response and the camera sensor model.
"""

from __future__ import annotations

import os
import weakref
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import cache

import numpy as np
import scipy.sparse as sp

from ..compiled import use_compiled
from ..errors import SlscanError
from ..triangulate.lens import project
from ..triangulate.rig import Rig
from .direct_samples import (
    CHANNELS,
    AmbientRays,
    direct_sample_planes,
    interleave,
    mitsuba_sensor_samples,
)
from .ground_truth import GroundTruth
from .mitsuba_scene import PROJECTOR_ID, pad_pattern, scene_dict, sensor_dict
from .radiometry import ProjectorResponse, SensorModel
from .scene import Scene, SceneError
from .variant import is_jit, mitsuba

try:  # the compiled transport assembly (the same matrix, 20× faster); NumPy otherwise
    from .transport_kernel import store_pass as _store_pass
    from .transport_kernel import transport_csr as _transport_kernel
    from .transport_kernel import transport_product as _transport_product
except ImportError:  # pragma: no cover - depends on the environment
    _transport_kernel = _transport_product = _store_pass = None

Progress = Callable[[int, int], None]

LIGHT_MODES = ("direct", "global")
MIXED_DEPTH_MM = 3.0
METHODS = ("transport", "mitsuba")


@dataclass(frozen=True)
class RenderSettings:
    """How the virtual rig renders.

    Attributes:
        light: ``direct`` (single bounce) or ``global`` (interreflections, path tracing).
        method: ``transport`` (precomputed direct light transport) or ``mitsuba`` (a full
            render per frame). Global light always renders with Mitsuba.
        samples_per_axis: n for an n×n grid of samples inside each pixel (odd, so that the
            pixel centre is one of them) in direct light; integrates the pixel footprint.
        global_spp: samples per pixel for global-illumination renders.
        max_depth: Mitsuba path depth for global illumination (2 is direct light).
        projector_filter: ``bilinear`` (default: neighbouring projector pixels blend over one
            pixel, like the blur of a real lens; phase-shift codecs need it, or any blur, to
            leave the piecewise-constant staircase) or ``nearest`` (an ideal pixelated
            projector with sharp pixel edges, as Mitsuba's projector with nearest texels).
        ambient_spp: samples per pixel of the ambient-light image (with the transport
            method, spread over the pixel's sub-sample positions).
        reference_distance: mm at which a white surface facing the projector under full
            white has radiance 1.0 (defaults to the projector-to-scene working distance 500).
        projector: projector response; sensor: camera sensor model.
        seed: seeds noise and Monte-Carlo sampling, so a capture is reproducible.
    """

    light: str = "direct"
    method: str = "transport"
    samples_per_axis: int = 3
    global_spp: int = 64
    max_depth: int = 6
    projector_filter: str = "bilinear"
    ambient_spp: int = 4
    reference_distance: float = 500.0
    projector: ProjectorResponse = field(default_factory=ProjectorResponse)
    sensor: SensorModel = field(default_factory=SensorModel)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.light not in LIGHT_MODES:
            raise SlscanError(f"light must be one of {LIGHT_MODES}, got {self.light!r}")
        if self.method not in METHODS:
            raise SlscanError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.samples_per_axis < 1 or self.samples_per_axis % 2 == 0:
            raise SlscanError("samples_per_axis must be odd (1, 3, 5, ...)")
        if self.max_depth < 2:
            raise SlscanError("max_depth must be >= 2")
        for name in ("global_spp", "ambient_spp"):  # 0 samples: a floating-point exception
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise SlscanError(f"{name} (samples per pixel) must be >= 1, got {value!r}")
        if self.projector_filter not in ("bilinear", "nearest"):
            raise SlscanError("projector_filter must be 'bilinear' or 'nearest'")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise SlscanError(f"seed must be a whole number >= 0, got {self.seed!r}")


class VirtualRig:
    """A scene seen by a rig's camera under its projector, rendered by Mitsuba 3.

    The Mitsuba scene is loaded once; each pattern only swaps the projector texture (or, with
    the transport method, is one sparse matrix product).
    """

    def __init__(self, scene: Scene, rig: Rig, settings: RenderSettings | None = None) -> None:
        if rig.camera.has_distortion or rig.projector.has_distortion:
            raise SceneError(
                "the renderer models distortion-free lenses; the rig has non-zero distortion "
                "(set camera_distortion and projector_distortion to zero to simulate it)"
            )
        self.scene = scene
        self.rig = rig
        self.settings = settings or RenderSettings()
        self.mi = mitsuba()
        scale = self.settings.reference_distance**2
        self._mi_scene = self.mi.load_dict(
            scene_dict(self.mi, scene, rig, scale, texel_filter=self.settings.projector_filter)
        )
        self._params = self.mi.traverse(self._mi_scene)
        self._texture_key = f"{PROJECTOR_ID}.irradiance.data"
        self._ground_truth: GroundTruth | None = None
        self._transport: sp.csr_matrix | None = None
        self._ambient: np.ndarray | None = None
        self._mitsuba_points: np.ndarray | None = None
        self._transport_rgb: list[sp.csr_matrix] | None = None
        self._ambient_camera: np.ndarray | None = None

    # ------------------------------------------------------------------ scene state
    @property
    def uses_transport(self) -> bool:
        return self.settings.light == "direct" and self.settings.method == "transport"

    @property
    def renders_in_background(self) -> bool:
        """Whether :meth:`frame_async` renders on worker threads (the transport method, on
        more than one core) rather than at once on the caller's."""
        return self.uses_transport and _frame_pool() is not None

    def _set_emitted(self, emitted: np.ndarray) -> None:
        self._params[self._texture_key] = self.mi.TensorXf(pad_pattern(emitted))
        self._params.update()

    def _render(
        self, sensor: dict, integrator: dict, seed: int = 0, scene: object | None = None
    ) -> np.ndarray:
        try:
            img = self.mi.render(
                scene if scene is not None else self._mi_scene,
                sensor=self.mi.load_dict(sensor),
                integrator=self.mi.load_dict(integrator),
                seed=seed,
            )
        except RuntimeError as exc:  # Dr.Jit wraps a Ctrl-C inside the render in its error
            if isinstance(exc.__cause__, KeyboardInterrupt):
                raise KeyboardInterrupt from None
            raise
        # A view of Dr.Jit's buffer, not a copy: its allocator reuses memory between renders,
        # where a fresh NumPy image per pass pays the page faults of 47 MB each time.
        return np.asarray(img, dtype=np.float32)

    def _sample_offsets(self) -> list[tuple[float, float]]:
        n = self.settings.samples_per_axis
        steps = [(i + 0.5) / n - 0.5 for i in range(n)]
        return [(ox, oy) for oy in steps for ox in steps]

    # ------------------------------------------------------------------ ground truth
    def precompute(self, progress: Progress | None = None) -> None:
        """Render the ground truth and the direct light transport now (otherwise done on first
        use), reporting one step per pixel sub-sample pass."""
        if self.uses_transport and self._ambient is None and not self._ambient_in_passes:
            self._ambient_image()  # first: no other big buffer yet
            self._release_render_memory()
        if self._ground_truth is None:
            self._precompute(progress)

    @property
    def _ambient_in_passes(self) -> bool:
        """Whether the precompute's sample passes also trace the ambient light (the
        transport method on a JIT variant of Mitsuba), rather than a render of its own."""
        return self.uses_transport and is_jit(self.mi) and self.scene.ambient != 0

    def _ambient_rays(self, k: int, passes: int) -> AmbientRays | None:
        """The ambient rays of sample pass ``k`` of ``passes``: ``ambient_spp`` rays per
        pixel in all, spread evenly over the passes (none in some where fewer)."""
        spp = self.settings.ambient_spp
        rays = (k + 1) * spp // passes - k * spp // passes
        if rays == 0:
            return None
        return AmbientRays(self.scene.ambient, rays, (self.settings.seed + 7919) * passes + k)

    def _release_render_memory(self) -> None:
        """Hand Dr.Jit's cache of freed render buffers back to the system (after the ambient
        render and after the sample passes, each of which leaves some 0.1–0.3 GB cached at
        1280×1024), before NumPy allocates the transport matrix and the frames."""
        if is_jit(self.mi):
            import drjit as dr

            dr.flush_malloc_cache()

    def _precompute(self, progress: Progress | None = None) -> None:
        """Ground truth and the direct light-transport matrix, from one render per sample."""
        cam, proj = self.rig.camera, self.rig.projector
        W, H = cam.size
        Wp, Hp = proj.size
        n_pix = W * H
        self._set_emitted(np.ones((Hp, Wp), dtype=np.float32))
        offsets = self._sample_offsets()
        # Pinhole projection into the projector (the renderer refuses distortion):
        # [u·w, v·w, w] = K (R X + t).
        KR = proj.K @ self.rig.R
        Kt = proj.K @ self.rig.t
        rows, cols, vals, rgb_vals = [], [], [], []
        centre = len(offsets) // 2
        z_min = np.full((H, W), np.inf)
        z_max = np.full((H, W), -np.inf)
        compiled = use_compiled(_transport_kernel)
        color = self.settings.sensor.color
        camera = np.array([cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]])
        if compiled:
            along = np.empty((len(offsets), H, W))  # hit distance along each exact ray
            values = np.empty((len(offsets), H, W, 4 if color else 1), np.float32)
        out = None
        ambient_sum = None
        if self._ambient_in_passes and self._ambient is None:
            ambient_sum = np.zeros((H, W, 3), np.float32)
        for k, offset in enumerate(offsets):
            if is_jit(self.mi):  # the pass's channels as Dr.Jit left them
                rays = None if ambient_sum is None else self._ambient_rays(k, len(offsets))
                planes, ambient = direct_sample_planes(self.mi, self._mi_scene, cam, offset, rays)
                for c in range(3 if ambient is not None else 0):
                    ambient_sum[..., c] += ambient[c]
                if not compiled:
                    out = interleave(planes, out)
            else:  # Mitsuba's own sensor and `aov` film, in the scalar variant
                out = mitsuba_sensor_samples(self._render, self.mi, self.rig.camera, offset)
                planes = tuple(out[..., c] for c in range(CHANNELS))
            if compiled:  # what the kernel needs of each pass: hit distances, white radiance
                _store_pass(planes, np.asarray(offset), camera, along[k], values[k], z_min, z_max)
                if k == centre:
                    samples = interleave(planes) if out is None else out
                    self._mitsuba_points = samples[..., 3:6].copy()
                    self._ground_truth = self._make_ground_truth(samples, values[k, ..., 0] > 0)
                    del samples
                del planes
                if progress is not None:
                    progress(k + 1, len(offsets))
                continue
            z = np.where(np.any(out[..., 3:6] != 0, axis=-1), out[..., 5], np.inf)
            np.minimum(z_min, z, out=z_min)
            np.maximum(z_max, z, out=z_max)
            weight = out[..., 0:3].mean(axis=-1).ravel()
            if k == centre:
                self._mitsuba_points = out[..., 3:6].copy()
                self._ground_truth = self._make_ground_truth(out, weight > 0)
            lit = np.flatnonzero(weight > 0)
            points = self._on_exact_rays(out[..., 3:6].reshape(-1, 3)[lit], lit, offset)
            uvw = points @ KR.T + Kt
            u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
            rgb = out[..., 0:3].reshape(-1, 3)
            for pix, tex, w in self._texel_weights(u, v):
                rows.append(lit[pix])
                cols.append(tex)
                vals.append(weight[lit[pix]] * w / len(offsets))
                if self.settings.sensor.color:
                    rgb_vals.append(rgb[lit[pix]] * (w / len(offsets))[:, None])
            if progress is not None:
                progress(k + 1, len(offsets))
        del out
        if ambient_sum is not None:
            self._ambient = ambient_sum / np.float32(self.settings.ambient_spp)
        self._release_render_memory()  # before the transport matrix is assembled
        # Footprints whose samples lie more than MIXED_DEPTH_MM apart in depth (or partly miss)
        # straddle a depth discontinuity: their pixel-centre truth is ambiguous.
        with np.errstate(invalid="ignore"):  # inf − inf where every sample misses
            spread = z_max - z_min
        self._ground_truth.mixed_mask = self._ground_truth.hit_mask & (spread > MIXED_DEPTH_MM)
        shape = (n_pix, Wp * Hp)
        if compiled:
            indptr, indices, data = _transport_kernel(
                along, values, np.asarray(offsets, np.float64), camera, KR, Kt, Wp, Hp,
                self.settings.projector_filter == "bilinear",
            )  # fmt: skip
            del along, values
            matrices = [
                sp.csr_matrix((data[:, ch], indices, indptr), shape=shape)
                for ch in range(data.shape[1])
            ]
            self._transport = matrices[0]
            self._transport_rgb = matrices[1:] or None
            return
        r, c = np.concatenate(rows), np.concatenate(cols)
        self._transport = sp.csr_matrix(
            (np.concatenate(vals), (r, c)), shape=shape, dtype=np.float32
        )
        if rgb_vals:  # one matrix per projector primary for a colour camera
            data = np.concatenate(rgb_vals)
            self._transport_rgb = [
                sp.csr_matrix((data[:, ch], (r, c)), shape=shape, dtype=np.float32)
                for ch in range(3)
            ]

    def _texel_weights(
        self, u: np.ndarray, v: np.ndarray
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """For sample points at projector coordinates (u, v): (sample index, texel index,
        weight) triples of the texture lookup, with weights normalised over the texels inside
        the image (the white render already carries the fall-off into the black border)."""
        Wp, Hp = self.rig.projector.size
        if self.settings.projector_filter == "nearest":
            col, row = np.floor(u + 0.5), np.floor(v + 0.5)
            ok = np.flatnonzero((col >= 0) & (col < Wp) & (row >= 0) & (row < Hp))
            tex = (row[ok] * Wp + col[ok]).astype(np.int64)
            return [(ok, tex, np.ones(len(ok)))]
        c0, r0 = np.floor(u), np.floor(v)
        fu, fv = u - c0, v - r0
        corners = [
            (0, 0, (1 - fu) * (1 - fv)),
            (1, 0, fu * (1 - fv)),
            (0, 1, (1 - fu) * fv),
            (1, 1, fu * fv),
        ]
        inside = [
            (c0 + dc >= 0) & (c0 + dc < Wp) & (r0 + dr >= 0) & (r0 + dr < Hp)
            for dc, dr, _ in corners
        ]
        total = sum(np.where(ins, w, 0.0) for ins, (_, _, w) in zip(inside, corners, strict=True))
        out = []
        for ins, (dc, dr, w) in zip(inside, corners, strict=True):
            ok = np.flatnonzero(ins & (w > 0))
            tex = ((r0[ok] + dr) * Wp + (c0[ok] + dc)).astype(np.int64)
            out.append((ok, tex, w[ok] / total[ok]))
        return out

    def _on_exact_rays(
        self, raw: np.ndarray, pixels: np.ndarray, offset: tuple[float, float]
    ) -> np.ndarray:
        """Mitsuba's float32 camera rays stray up to ~1e-3 px from the exact ones; keep its hit
        distance but put each point on the exact float64 ray of its (sub-)pixel."""
        W = self.rig.camera.width
        K = self.rig.camera.K
        x = pixels % W + offset[0]
        y = pixels // W + offset[1]
        d = np.stack([(x - K[0, 2]) / K[0, 0], (y - K[1, 2]) / K[1, 1], np.ones(len(x))], -1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return np.einsum("ij,ij->i", raw.astype(np.float64), d)[:, None] * d

    def _on_pixel_rays(self, raw: np.ndarray) -> np.ndarray:
        """:meth:`_on_exact_rays` for a whole ``H×W×3`` image of hit points at the pixel
        centres, with the rays' separable x and y parts (float64 ``H×W×3``)."""
        K = self.rig.camera.K
        H, W = raw.shape[:2]
        dx = (np.arange(W) - K[0, 2]) / K[0, 0]
        dy = ((np.arange(H) - K[1, 2]) / K[1, 1])[:, None]
        # Along the ray d = (dx, dy, 1): X = (raw · d / |d|²) d.
        along = raw[..., 0] * dx + raw[..., 1] * dy + raw[..., 2].astype(np.float64)
        along /= dx * dx + dy * dy + 1.0
        points = np.empty((H, W, 3))
        np.multiply(along, dx, out=points[..., 0])
        np.multiply(along, dy, out=points[..., 1])
        points[..., 2] = along
        return points

    def _make_ground_truth(self, out: np.ndarray, lit: np.ndarray) -> GroundTruth:
        H, W = out.shape[:2]
        raw = out[..., 3:6]
        hit = np.any(raw != 0, axis=-1)
        points = self._on_pixel_rays(raw)
        normals = out[..., 6:9].astype(np.float64)
        lit = lit.reshape(H, W) & hit
        # Orient normals towards the camera (Mitsuba's geometric normals are not).
        facing = np.einsum("ijk,ijk->ij", normals, points)
        norm = np.sqrt(np.einsum("ijk,ijk->ij", normals, normals))
        scale = np.divide(
            np.where(facing > 0, -1.0, 1.0), norm, out=np.zeros_like(norm), where=norm > 0
        )
        normals *= scale[..., None]
        points[~hit] = np.nan
        normals[~hit] = np.nan
        uv = project(points @ self.rig.R.T + self.rig.t, self.rig.projector)
        u, v = uv[..., 0], uv[..., 1]
        u[~lit] = np.nan
        v[~lit] = np.nan
        return GroundTruth(
            u=u,
            v=v,
            depth=points[..., 2].copy(),
            points=points,
            normals=normals,
            hit_mask=hit,
            lit_mask=lit,
        )

    def mitsuba_hit_points(self) -> np.ndarray:
        """Mitsuba's own float32 hit points at the pixel centres (``H×W×3``, zero where
        nothing is hit), before :meth:`ground_truth` moves them onto the exact pixel rays;
        for checking the camera model."""
        self.ground_truth()
        return self._mitsuba_points

    def ground_truth(self) -> GroundTruth:
        """Exact ground truth at the camera's pixel centres (computed once)."""
        if self._ground_truth is None:
            self._precompute()
        assert self._ground_truth is not None
        return self._ground_truth

    # ------------------------------------------------------------------ radiance
    def _ambient_image(self) -> np.ndarray:
        if self._ambient is None:
            H, W = self.rig.camera.height, self.rig.camera.width
            if self.scene.ambient == 0:
                self._ambient = np.zeros((H, W, 3), dtype=np.float32)
            elif self._ambient_in_passes:
                self._precompute()  # traces the ambient light with the sample passes
            else:
                ambient_scene = self.mi.load_dict(
                    scene_dict(self.mi, self.scene, self.rig, 0.0, light="ambient")
                )
                img = self._render(
                    sensor_dict(
                        self.mi, self.rig.camera, spp=self.settings.ambient_spp, jitter=True
                    ),
                    {"type": "path", "max_depth": self._depth(), "hide_emitters": True},
                    seed=self.settings.seed + 7919,
                    scene=ambient_scene,
                )
                self._ambient = img
        return self._ambient

    def _ambient_in_camera(self) -> np.ndarray:
        """The ambient image as a monochrome camera sees it (``H×W`` float32, once)."""
        if self._ambient_camera is None:
            camera = self.settings.sensor.to_camera(self._ambient_image())
            self._ambient_camera = camera.astype(np.float32)
        return self._ambient_camera

    def _depth(self) -> int:
        return 2 if self.settings.light == "direct" else self.settings.max_depth

    def _check_pattern(self, pattern: np.ndarray) -> None:
        proj = self.rig.projector
        if pattern.shape[:2] != (proj.height, proj.width):
            raise SlscanError(
                f"pattern is {pattern.shape[1]}x{pattern.shape[0]} but the projector is "
                f"{proj.width}x{proj.height}"
            )

    def radiance(self, pattern: np.ndarray, index: int = 0) -> np.ndarray:
        """Noise-free camera radiance for one projector pattern: ``H×W`` float32, or
        ``H×W×3`` for a colour camera (after its crosstalk).

        Args:
            pattern: the projector image ``H_p×W_p`` or ``H_p×W_p×3`` (RGB) (uint8/uint16 or
                float in [0, 1]).
            index: frame number, seeds the Monte-Carlo sampling of full renders.
        """
        pat = np.asarray(pattern)
        self._check_pattern(pat)
        color = self.settings.sensor.color
        if pat.ndim == 3 and not color:
            pat = pat.mean(axis=-1).astype(pat.dtype)
        if pat.ndim == 2 and color:
            pat = np.repeat(pat[..., None], 3, axis=-1)
        emitted = self.settings.projector.emitted(pat)
        H, W = self.rig.camera.height, self.rig.camera.width
        sensor = self.settings.sensor
        if self.uses_transport:
            if self._transport is None:
                self._precompute()
            assert self._transport is not None
            if color:
                assert self._transport_rgb is not None
                rgb = np.stack(
                    [
                        (m @ emitted[..., ch].ravel()).reshape(H, W)
                        for ch, m in enumerate(self._transport_rgb)
                    ],
                    axis=-1,
                )
                return sensor.to_camera(rgb + self._ambient_image())
            T = self._transport
            if not use_compiled(_transport_product):
                return (T @ emitted.ravel()).reshape(H, W) + self._ambient_in_camera()
            flat = np.ascontiguousarray(emitted, dtype=np.float32).reshape(-1)
            ambient = self._ambient_in_camera().reshape(-1)
            return _transport_product(T.indptr, T.indices, T.data, flat, ambient).reshape(H, W)
        self._set_emitted(emitted)
        if self.settings.light == "direct":
            n = self.settings.samples_per_axis
            cam = sensor_dict(self.mi, self.rig.camera, spp=n * n, jitter=False)
        else:
            cam = sensor_dict(self.mi, self.rig.camera, spp=self.settings.global_spp, jitter=True)
        integrator = {"type": "path", "max_depth": self._depth(), "hide_emitters": True}
        img = self._render(cam, integrator, seed=self.settings.seed * 100003 + index)
        return sensor.to_camera(img + self._ambient_image())

    def capture(
        self, patterns: Sequence[np.ndarray], progress: Progress | None = None
    ) -> list[np.ndarray]:
        """Camera frames (uint8/uint16 ``H×W``) of a pattern sequence, with sensor noise.

        Frame ``i`` draws its noise from a generator seeded by ``(seed, i)``, so any frame of
        a capture can be re-rendered identically. Up to :data:`FRAMES_IN_FLIGHT` frames are
        rendered at once (see :meth:`frame_async`): the same frames, sooner.

        The frames are the rows of one ``N×H×W`` array, copied in as they arrive (while the
        next ones render), so that a decoder reads them as its stack without a copy of its
        own (13–16 ms of a 1280×1024 44-frame decode); the list and its arrays behave as
        separate frames, but keep that one array alive while any of them is.
        """
        stack: np.ndarray | None = None
        done = 0
        pending: deque[Future[np.ndarray]] = deque()

        def collect_oldest() -> None:
            nonlocal stack, done
            frame = pending.popleft().result()
            if stack is None:
                stack = np.empty((len(patterns), *frame.shape), frame.dtype)
            stack[done] = frame
            done += 1
            if progress is not None:
                progress(done, len(patterns))

        for i, pattern in enumerate(patterns):
            pending.append(self.frame_async(pattern, i))
            if len(pending) >= FRAMES_IN_FLIGHT:
                collect_oldest()
        while pending:
            collect_oldest()
        return [] if stack is None else list(stack)

    def frame(self, pattern: np.ndarray, index: int) -> np.ndarray:
        """Camera frame ``index`` of a capture (noise seeded by ``(seed, index)``)."""
        rng = np.random.default_rng([self.settings.seed, index])
        return self.settings.sensor.capture(self.radiance(pattern, index), rng)

    def frame_async(self, pattern: np.ndarray, index: int) -> Future[np.ndarray]:
        """:meth:`frame` on a worker thread, so that several frames render at once: their
        noise draws (NumPy's generator: one thread per frame, ~60 % of a frame's time) then
        use every core. The same frame as :meth:`frame`, bit for bit.

        Only the transport method renders on workers (read-only matrices, kernels and
        NumPy calls that release the GIL); a full Mitsuba render runs here and now, and a
        bad pattern raises here too. The precompute runs on the calling thread first.
        """
        if not self.renders_in_background:
            done: Future[np.ndarray] = Future()
            done.set_result(self.frame(pattern, index))
            return done
        self._check_pattern(np.asarray(pattern))
        self.precompute()  # what frames share, computed once, here
        if not self.settings.sensor.color:
            self._ambient_in_camera()
        # The worker holds the rig weakly: the last reference, and with it the Mitsuba
        # scene's release, stays with the caller's thread (a scene freed on a worker while
        # the caller loads the next one through Mitsuba is a race inside Dr.Jit).
        return _frame_pool().submit(_frame_of, weakref.ref(self), pattern, index)


def _frame_of(rig: weakref.ref[VirtualRig], pattern: np.ndarray, index: int) -> np.ndarray:
    """:meth:`VirtualRig.frame` of a weakly held rig, on a worker thread; its local reference
    is gone when it returns, before the caller sees the frame."""
    virtual_rig = rig()
    if virtual_rig is None:  # (its caller gave it up: nobody waits for this frame)
        raise SlscanError("the virtual rig was released before its frame was rendered")
    return virtual_rig.frame(pattern, index)


FRAMES_IN_FLIGHT = max(1, min(4, os.cpu_count() or 1))


@cache
def _frame_pool() -> ThreadPoolExecutor | None:
    """The worker threads of :meth:`VirtualRig.frame_async`, shared by every virtual rig
    (none on a single core)."""
    if FRAMES_IN_FLIGHT < 2:
        return None
    return ThreadPoolExecutor(FRAMES_IN_FLIGHT, thread_name_prefix="slscan-frame")
