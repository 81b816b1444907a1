"""One scan of a synthetic dataset: its random draws (a JSON-able plan) and the task that
renders, decodes and triangulates it into its own capture folder.

The plan of scan *i* depends only on the spec and *i* (``SeedSequence(seed, spawn_key=(i,))``),
and rendering is deterministic given the plan, so a scan's frames and ground truth are the same
bytes whichever process makes it. A scan is done when its ``scan.json`` says so: that record is
written last, after every product, so a folder without it is unfinished and is resumed.
"""

from __future__ import annotations

import gc
import hashlib
import json
import os
import resource
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..acquisition.capture_folder import atomic_write_bytes, frame_filename
from ..errors import SlscanError
from ..registration.transforms import random_rotation
from .dataset_spec import DatasetSpec, ObjectSource

SCAN_RECORD = "scan.json"


class ScanFailed(Exception):
    """A scan that cannot succeed with its drawn parameters (retrying would fail the same way);
    its message says why."""


def scan_name(index: int, scans: int) -> str:
    """``scan_0003``: zero-padded to at least four digits, enough for ``scans``."""
    return f"scan_{index:0{max(4, len(str(scans - 1)))}d}"


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def plan_scan(spec: DatasetSpec, index: int) -> dict[str, Any]:
    """The drawn parameters of scan ``index``: a JSON-able dict from which :func:`run_scan`
    builds the scene, rig, codec and render settings (lengths in mm, angles in degrees)."""
    from ..triangulate.rig import Rig, default_rig

    rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(index,)))
    d = spec.draws

    def draw(name: str) -> Any:
        return d[name].sample(rng)

    rig_path = spec.rigs[int(rng.integers(len(spec.rigs)))]
    rig = Rig.load(rig_path) if rig_path is not None else default_rig()
    if spec.camera_scale != 1.0:
        rig = rig.with_camera(rig.camera.scaled(spec.camera_scale))
    perturbation = {
        "rotation_deg": draw("rig.rotation_deg"),
        "translation_mm": draw("rig.translation_mm"),
        "focal_percent": draw("rig.focal_percent"),
    }
    R = random_rotation(rng, np.radians(perturbation["rotation_deg"])) @ rig.R
    t = rig.t.reshape(3) + _unit(rng) * perturbation["translation_mm"]
    cam_K, proj_K = rig.camera.K.copy(), rig.projector.K.copy()
    for K in (cam_K, proj_K):
        f = 1.0 + rng.uniform(-1, 1) * perturbation["focal_percent"] / 100.0
        K[0, 0] *= f
        K[1, 1] *= f

    source: ObjectSource = spec.sources[int(rng.integers(len(spec.sources)))]
    size = draw("object.size_mm")
    rotation = draw("object.rotation_deg")
    distance = draw("object.distance_mm")
    offset = [draw("object.offset_mm"), draw("object.offset_mm")]
    Robj = random_rotation(rng, np.radians(rotation))
    target = np.array([offset[0], offset[1], distance])
    obj: dict[str, Any]
    if source.kind == "sphere":
        obj = {"shape": "sphere", "center": target.tolist(), "radius": size / 2}
    elif source.kind == "box":
        sides = size * rng.uniform(0.5, 1.0, 3)
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = Robj, target
        obj = {"shape": "box", "center": [0, 0, 0], "size": sides.tolist(), "pose": pose.tolist()}
    elif source.kind == "bunny":
        # The bunny's local frame has its base centre at the origin, up along -y.
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = Robj, target - Robj @ np.array([0.0, -size / 2, 0.0])
        obj = {"shape": "bunny", "height": size, "pose": pose.tolist()}
    else:
        path, centre, diagonal = source.meshes[int(rng.integers(len(source.meshes)))]
        scale = size / diagonal
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = Robj, target - Robj @ (scale * np.asarray(centre))
        obj = {"shape": "mesh", "path": path, "scale": scale, "pose": pose.tolist()}
    obj.update(_draw_material(spec, rng, draw, texturable=source.kind in ("sphere", "box")))
    objects = [obj]
    if rng.uniform() < d["background.probability"].values[0]:
        z = distance + size / 2 + draw("background.gap_mm")
        w, h = rig.camera.size
        extent = 2.4 * z * max(w / cam_K[0, 0], h / cam_K[1, 1])
        background = {
            "shape": "plane",
            "point": [0.0, 0.0, z],
            "normal": [0.0, 0.0, -1.0],
            "size": [extent, extent],
            "albedo": draw("background.albedo"),
        }
        objects.insert(0, background)

    codec_index = int(rng.integers(len(spec.codecs)))
    codec_name, codec_draws = spec.codecs[codec_index]
    codec_params = {p: dr.sample(rng) for p, dr in codec_draws.items()}
    gamma = draw("projector.gamma")
    if codec_name in ("gray", "xor02", "xor04"):
        codec_params["code"] = codec_name
    if codec_name in ("phase", "triangular") and "gamma" not in codec_params:
        # The virtual rig knows its projector's response, as a calibrated real one would.
        codec_params["gamma"] = gamma
    plan = {
        "index": index,
        "render_seed": int(rng.integers(2**31 - 1)),
        "rig": {
            "source": rig_path or "default",
            "camera_matrix": cam_K.tolist(),
            "camera_size": list(rig.camera.size),
            "projector_matrix": proj_K.tolist(),
            "projector_size": list(rig.projector.size),
            "R": R.tolist(),
            "t": t.tolist(),
            "perturbation": perturbation,
        },
        "object": {
            "source": source.kind if source.kind != "mesh" else obj["path"],
            "size_mm": size,
            "rotation_deg": rotation,
            "distance_mm": distance,
            "offset_mm": offset,
        },
        "scene": {"ambient": draw("ambient"), "objects": objects},
        "projector": {
            "gamma": gamma,
            "black_level": draw("projector.black_level"),
            "filter": spec.projector_filter,
        },
        "sensor": {
            "exposure": draw("sensor.exposure"),
            "read_noise": draw("sensor.read_noise"),
            "full_well": draw("sensor.full_well"),
            "bits": draw("sensor.bits"),
            "color": codec_name == "debruijn",
        },
        "codec": {"name": codec_name, "params": codec_params},
        "light": spec.light,
        "samples_per_axis": spec.samples_per_axis,
        "global_spp": spec.global_spp,
        "keep": list(spec.keep),
    }
    plan["digest"] = plan_digest(plan)
    return plan


def _draw_material(spec: DatasetSpec, rng: np.random.Generator, draw, texturable: bool) -> dict:
    d = spec.draws
    material: dict[str, Any] = {}
    if texturable and rng.uniform() < d["material.texture_probability"].values[0]:
        material["texture"] = spec.textures[int(rng.integers(len(spec.textures)))]
    elif spec.raw["material"].get("albedo_per_channel", False):
        material["albedo"] = [draw("material.albedo") for _ in range(3)]
    else:
        material["albedo"] = draw("material.albedo")
    if rng.uniform() < d["material.glossy_probability"].values[0]:
        material["roughness"] = draw("material.roughness")
        material["specular"] = draw("material.specular")
    return material


def plan_digest(plan: dict[str, Any]) -> str:
    body = {k: v for k, v in plan.items() if k != "digest"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def read_record(folder: Path) -> dict[str, Any] | None:
    """A scan folder's ``scan.json`` (None when absent or unreadable: not done)."""
    try:
        record = json.loads((folder / SCAN_RECORD).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) else None


def write_json(path: Path, data: Any) -> None:
    """``data`` as indented JSON, written atomically (see ``atomic_write_bytes``)."""
    atomic_write_bytes(path, (json.dumps(data, indent=1, sort_keys=True) + "\n").encode())


def write_record(folder: Path, record: dict[str, Any]) -> None:
    write_json(folder / SCAN_RECORD, record)


def is_done(record: dict[str, Any] | None, plan: dict[str, Any]) -> bool:
    """Whether ``record`` (a folder's ``scan.json``) says its scan of ``plan`` is made."""
    return (
        record is not None
        and record.get("status") == "ok"
        and record.get("digest") == plan["digest"]
    )


def scan_record(plan: dict[str, Any], folder: Path) -> dict[str, Any]:
    """The fields of a scan's record that its plan fixes: id, folder, seed, digest, and the
    drawn parameters in a compact form."""
    scene = plan["scene"]
    materials = [
        {k: v for k, v in o.items() if k in ("albedo", "texture", "roughness", "specular")}
        for o in scene["objects"]
    ]
    return {
        "id": plan["index"],
        "folder": folder.name,
        "seed": plan["render_seed"],
        "digest": plan["digest"],
        "params": {k: plan[k] for k in ("object", "projector", "sensor", "codec", "light")}
        | {
            "ambient": scene["ambient"],
            "background": len(scene["objects"]) > 1,
            "materials": materials,
            "rig": {"source": plan["rig"]["source"], **plan["rig"]["perturbation"]},
        },
    }


def build_scan(plan: dict[str, Any]):
    """(scene, rig, codec, render settings) of a plan."""
    from ..decode import make_codec
    from ..simulate.radiometry import ProjectorResponse, SensorModel
    from ..simulate.renderer import RenderSettings
    from ..simulate.scene import Scene
    from ..triangulate.rig import Device, Rig

    r = plan["rig"]
    rig = Rig(
        Device(np.asarray(r["camera_matrix"]), np.zeros(5), tuple(r["camera_size"])),
        Device(np.asarray(r["projector_matrix"]), np.zeros(5), tuple(r["projector_size"])),
        np.asarray(r["R"]),
        np.asarray(r["t"]),
    )
    scene = Scene.from_dict(plan["scene"])
    pw, ph = rig.projector.size
    codec = make_codec(plan["codec"]["name"], width=pw, height=ph, **plan["codec"]["params"])
    p, s = plan["projector"], plan["sensor"]
    settings = RenderSettings(
        light=plan["light"],
        samples_per_axis=plan["samples_per_axis"],
        global_spp=plan["global_spp"],
        projector_filter=p["filter"],
        seed=plan["render_seed"],
        projector=ProjectorResponse(gamma=p["gamma"], black_level=p["black_level"]),
        sensor=SensorModel(
            exposure=s["exposure"],
            read_noise=s["read_noise"],
            full_well=s["full_well"],
            bits=s["bits"],
            color=s["color"],
        ),
    )
    return scene, rig, codec, settings


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters


def tune_malloc() -> bool:
    """Keep glibc from returning every large array to the system as soon as it is freed.

    A Dask nanny starts its workers with ``MALLOC_TRIM_THRESHOLD_=65536``; any fixed trim
    threshold also switches off glibc's adaptive mmap threshold, so every array above 128 KiB
    is mapped and unmapped afresh: a scan then takes 1.3× as long (measured: 16 scans 32.4 s
    instead of 23.4 s in one process). Arrays up to 32 MiB from the heap, and up to 256 MiB
    of free heap kept, restore the speed (22.1 s) at the same peak memory. Returns whether
    glibc took the settings (False on other C libraries).
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, 32 << 20)) and bool(
        mallopt(_M_TRIM_THRESHOLD, 256 << 20)
    )


def _set_threads(threads: int | None) -> None:
    """Render with ``threads`` threads (None: Dr.Jit's default, one per core)."""
    if threads is None:
        return
    import drjit as dr

    if dr.thread_count() != threads:
        dr.set_thread_count(threads)


def run_scan(
    plan: dict[str, Any], folder: str | Path, threads: int | None = None
) -> dict[str, Any]:
    """Render, decode and triangulate one planned scan into ``folder`` and return its record
    (also written as ``folder/scan.json``, last).

    A scan already done with the same plan is returned as it is; an unfinished one (a killed
    run) resumes, keeping its frames. A scan whose drawn parameters cannot give a scan (nothing
    decodes, say) is recorded as failed and raises :class:`ScanFailed`; other errors (out of
    memory, a killed process) propagate, for the caller to retry.
    """
    folder = Path(folder)
    record = read_record(folder)
    if is_done(record, plan):
        return record
    _set_threads(threads)
    from ..acquisition.capture_folder import GROUND_TRUTH_FILE
    from ..acquisition.simulated import simulate_capture
    from .jobs import load_ground_truth, reconstruct

    start = time.monotonic()
    base = scan_record(plan, folder) | {"worker": f"{socket.gethostname()}:{os.getpid()}"}
    try:
        scene, rig, codec, settings = build_scan(plan)
        simulate_capture(scene, rig, codec, folder, settings, resume=True)
        render_s = time.monotonic() - start
        rangemap, corr, capture = reconstruct(folder)
        stats = _scan_stats(rangemap, corr, load_ground_truth(capture))
        keep = set(plan["keep"])
        if "correspondence" in keep:
            corr.save(folder / "correspondence.npz")
        if "rangemap" in keep:
            rangemap.save_npz(folder / "rangemap.npz")
        if "ply" in keep:
            rangemap.save_ply(folder / "scan.ply")
        if "frames" not in keep:
            for i in range(codec.frame_count):
                (folder / frame_filename(i)).unlink(missing_ok=True)
        if "ground_truth" not in keep:
            (folder / GROUND_TRUTH_FILE).unlink(missing_ok=True)
    except SlscanError as exc:  # bad draws, not a crash: trying again would fail alike
        record = {**base, "status": "failed", "error": str(exc)}
        record["seconds"] = round(time.monotonic() - start, 3)
        write_record(folder, record)
        raise ScanFailed(str(exc)) from None
    finally:
        _release()
    record = {
        **base,
        "status": "ok",
        "error": None,
        "seconds": round(time.monotonic() - start, 3),
        "render_seconds": round(render_s, 3),
        "bytes": sum(p.stat().st_size for p in folder.iterdir() if p.is_file()),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        **stats,
    }
    write_record(folder, record)
    return record


def _scan_stats(rangemap, corr, gt) -> dict[str, Any]:
    """Coverage and accuracy of a scan against its ground truth."""
    stats: dict[str, Any] = {"points": int(rangemap.count)}
    if gt is None:
        return stats
    lit = gt.lit_mask
    stats["coverage"] = round(float((corr.mask & lit).sum() / max(1, lit.sum())), 5)
    m = rangemap.mask & gt.hit_mask & ~gt.mixed_mask
    if m.any():
        err = np.linalg.norm(rangemap.points[m] - gt.points[m], axis=1)
        stats["point_error_mm_median"] = round(float(np.median(err)), 5)
        stats["point_error_mm_p95"] = round(float(np.percentile(err, 95)), 5)
    return stats


def _release() -> None:
    """Let go of the scene's heavy parts (Mitsuba scene, transport matrix) after a task."""
    gc.collect()
    try:
        import drjit as dr

        dr.flush_malloc_cache()
    except ImportError:  # pragma: no cover - Mitsuba is a dependency
        pass
