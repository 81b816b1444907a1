"""Dataset specs: what a synthetic scan dataset holds, and the random draws of each scan.

A spec is JSON (documented in the README, example in ``examples/dataset-small.json``)::

    {"scans": 6, "seed": 7, "camera_scale": 0.25,
     "objects": ["bunny", "sphere", "box", "meshes/"],
     "object": {"size_mm": [90, 150], "rotation_deg": [0, 40], "distance_mm": [470, 530]},
     "material": {"albedo": [0.4, 0.9], "glossy_probability": 0.3},
     "ambient": [0.0, 0.05],
     "sensor": {"read_noise": [2, 8], "bits": {"choice": [8, 12]}},
     "codecs": [{"name": "gray"}, {"name": "phase", "params": {"steps": {"choice": [4, 8]}}}],
     "keep": ["frames", "ground_truth", "correspondence", "rangemap", "ply"]}

A drawn value is written as a number or string (fixed), ``[min, max]`` (uniform; an integer
field draws integers) or ``{"choice": [a, b, ...]}``. Scan *i* is drawn from
``SeedSequence(seed, spawn_key=(i,))`` alone, so it is the same whichever worker makes it and
in whatever order. Every field is checked when the spec is loaded, before any work starts; an
error names the field.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..decode import CODECS, CodecError, make_codec
from ..errors import SlscanError, read_json

PRODUCTS = ("frames", "ground_truth", "correspondence", "rangemap", "ply")
PRIMITIVES = ("bunny", "sphere", "box")
MESH_SUFFIXES = (".ply", ".obj")
TEXTURE_SUFFIXES = (".png", ".jpg", ".jpeg")
# Codec parameters the dataset sets itself: the projector size comes from the rig.
_CODEC_FIXED = ("width", "height")


class DatasetSpecError(SlscanError):
    """A dataset spec that is malformed; the message names the field."""


@dataclass(frozen=True)
class Draw:
    """One spec value: fixed, uniform on ``[lo, hi]`` or a choice among values."""

    kind: str  # "fixed", "uniform" or "choice"
    values: tuple[Any, ...]
    integer: bool = False

    def sample(self, rng: np.random.Generator) -> Any:
        if self.kind == "fixed":
            return self.values[0]
        if self.kind == "choice":
            return self.values[int(rng.integers(len(self.values)))]
        lo, hi = self.values
        if self.integer:
            return int(rng.integers(lo, hi + 1))
        return float(rng.uniform(lo, hi))

    @property
    def extremes(self) -> tuple[Any, ...]:
        """Values that bound what :meth:`sample` gives (for checking them before any work)."""
        return self.values


def parse_draw(
    value: Any,
    field: str,
    lo: float | None = None,
    hi: float | None = None,
    integer: bool = False,
) -> Draw:
    """A spec value → :class:`Draw`, checked against the bounds ``[lo, hi]``."""
    if isinstance(value, dict):
        if set(value) == {"choice"} and isinstance(value["choice"], list) and value["choice"]:
            values = tuple(value["choice"])
            for v in values:
                _check_scalar(v, field, lo, hi, integer)
            return Draw("choice", values, integer)
        if set(value) == {"uniform"}:
            value = value["uniform"]
        else:
            raise DatasetSpecError(
                f"dataset spec: '{field}' must be a value, [min, max] or "
                f'{{"choice": [...]}}, got {json.dumps(value)}'
            )
    if isinstance(value, list):
        if len(value) != 2:
            raise DatasetSpecError(
                f"dataset spec: '{field}' as a list must be [min, max], got {json.dumps(value)}"
            )
        a, b = (_check_scalar(v, field, lo, hi, integer) for v in value)
        if a > b:
            raise DatasetSpecError(f"dataset spec: '{field}': min {a} is greater than max {b}")
        return Draw("uniform", (a, b), integer)
    return Draw("fixed", (_check_scalar(value, field, lo, hi, integer),), integer)


def _check_scalar(v: Any, field: str, lo: float | None, hi: float | None, integer: bool) -> Any:
    if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
        raise DatasetSpecError(f"dataset spec: '{field}' must be a number, got {v!r}")
    if integer and v != int(v):
        raise DatasetSpecError(f"dataset spec: '{field}' must be a whole number, got {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise DatasetSpecError(
            f"dataset spec: '{field}' must lie in [{lo if lo is not None else '-inf'}, "
            f"{hi if hi is not None else 'inf'}], got {v!r}"
        )
    return int(v) if integer else float(v)


def _whole_number(data: dict[str, Any], field: str, minimum: int, odd: bool = False) -> int:
    """``data[field]`` checked to be a whole number ≥ ``minimum`` (and odd, with ``odd``)."""
    v = data[field]
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum or (odd and v % 2 == 0):
        kind = "odd and" if odd else "a whole number"
        raise DatasetSpecError(f"dataset spec: '{field}' must be {kind} >= {minimum}, got {v!r}")
    return v


def _one_number(value: Any, field: str, lo: float, hi: float) -> float:
    """A spec value that must be one number in ``[lo, hi]`` (no range, no choice)."""
    draw = parse_draw(value, field, lo, hi)
    if draw.kind != "fixed":
        raise DatasetSpecError(f"dataset spec: '{field}' must be one number")
    return draw.values[0]


def _section(data: dict[str, Any], name: str, keys: dict[str, Any]) -> dict[str, Any]:
    """``data[name]`` as a dict with only the known ``keys`` (defaults filled in)."""
    section = data.get(name, {})
    if not isinstance(section, dict):
        raise DatasetSpecError(f"dataset spec: '{name}' must be an object")
    unknown = sorted(set(section) - set(keys))
    if unknown:
        raise DatasetSpecError(
            f"dataset spec: unknown field '{name}.{unknown[0]}' (known: {', '.join(keys)})"
        )
    return {**keys, **section}


@dataclass(frozen=True)
class ObjectSource:
    """Where an object comes from: a primitive, or one mesh file among ``meshes``."""

    kind: str  # "bunny", "sphere", "box" or "mesh"
    meshes: tuple[tuple[str, tuple[float, ...], float], ...] = ()  # (path, centre, diagonal)


@dataclass(frozen=True)
class DatasetSpec:
    """A parsed, checked dataset spec (see the module docstring); ``raw`` is the JSON it came
    from, with defaults filled in, and ``digest`` its SHA-256."""

    raw: dict[str, Any]
    scans: int
    seed: int
    camera_scale: float
    rigs: tuple[str | None, ...]
    sources: tuple[ObjectSource, ...]
    draws: dict[str, Draw]
    textures: tuple[str, ...]
    codecs: tuple[tuple[str, dict[str, Draw]], ...]
    light: str
    samples_per_axis: int
    global_spp: int
    projector_filter: str
    keep: tuple[str, ...]
    digest: str

    @classmethod
    def load(cls, path: str | Path) -> DatasetSpec:
        path = Path(path)
        return cls.from_dict(read_json(path, "dataset spec", DatasetSpecError), path.parent)

    @classmethod
    def from_dict(cls, data: Any, base_dir: Path | None = None) -> DatasetSpec:
        if not isinstance(data, dict):
            raise DatasetSpecError("dataset spec: the top level must be a JSON object")
        base = Path(base_dir or Path.cwd()).resolve()
        top = {
            "scans": None,
            "seed": 0,
            "camera_scale": 0.25,
            "rigs": None,
            "rig_perturbation": {},
            "objects": ["bunny"],
            "object": {},
            "background": {},
            "material": {},
            "ambient": 0.02,
            "projector": {},
            "sensor": {},
            "codecs": [{"name": "gray"}],
            "light": "direct",
            "samples_per_axis": 3,
            "global_spp": 64,
            "keep": list(PRODUCTS),
        }
        unknown = sorted(set(data) - set(top))
        if unknown:
            raise DatasetSpecError(
                f"dataset spec: unknown field '{unknown[0]}' (known: {', '.join(top)})"
            )
        raw = {**top, **data}
        scans = _whole_number(raw, "scans", 1)
        seed = _whole_number(raw, "seed", 0)
        camera_scale = _one_number(raw["camera_scale"], "camera_scale", 0.05, 4.0)
        rigs = _rigs(raw["rigs"], base)

        draws: dict[str, Draw] = {}
        pert = _section(
            raw,
            "rig_perturbation",
            {"rotation_deg": 0.0, "translation_mm": 0.0, "focal_percent": 0.0},
        )
        draws["rig.rotation_deg"] = parse_draw(
            pert["rotation_deg"], "rig_perturbation.rotation_deg", 0, 10
        )
        draws["rig.translation_mm"] = parse_draw(
            pert["translation_mm"], "rig_perturbation.translation_mm", 0, 50
        )
        draws["rig.focal_percent"] = parse_draw(
            pert["focal_percent"], "rig_perturbation.focal_percent", 0, 20
        )
        obj = _section(
            raw,
            "object",
            {
                "size_mm": [100, 150],
                "rotation_deg": [0, 30],
                "distance_mm": [480, 520],
                "offset_mm": [-10, 10],
            },
        )
        draws["object.size_mm"] = parse_draw(obj["size_mm"], "object.size_mm", 1, 2000)
        draws["object.rotation_deg"] = parse_draw(
            obj["rotation_deg"], "object.rotation_deg", 0, 180
        )
        draws["object.distance_mm"] = parse_draw(obj["distance_mm"], "object.distance_mm", 10, 1e5)
        draws["object.offset_mm"] = parse_draw(obj["offset_mm"], "object.offset_mm", -1e4, 1e4)
        bg = _section(
            raw, "background", {"probability": 0.5, "gap_mm": [40, 100], "albedo": [0.3, 0.8]}
        )
        draws["background.probability"] = Draw(
            "fixed", (_one_number(bg["probability"], "background.probability", 0, 1),)
        )
        draws["background.gap_mm"] = parse_draw(bg["gap_mm"], "background.gap_mm", 0, 1e4)
        draws["background.albedo"] = parse_draw(bg["albedo"], "background.albedo", 0, 1)
        mat = _section(
            raw,
            "material",
            {
                "albedo": [0.4, 0.9],
                "albedo_per_channel": False,
                "textures": None,
                "texture_probability": 0.0,
                "glossy_probability": 0.0,
                "roughness": [0.1, 0.4],
                "specular": [0.02, 0.08],
            },
        )
        draws["material.albedo"] = parse_draw(mat["albedo"], "material.albedo", 0, 1)
        if not isinstance(mat["albedo_per_channel"], bool):
            raise DatasetSpecError(
                "dataset spec: 'material.albedo_per_channel' must be true or false"
            )
        for name in ("texture_probability", "glossy_probability"):
            field = f"material.{name}"
            draws[field] = Draw("fixed", (_one_number(mat[name], field, 0, 1),))
        draws["material.roughness"] = parse_draw(mat["roughness"], "material.roughness", 0.001, 1)
        draws["material.specular"] = parse_draw(mat["specular"], "material.specular", 0, 1)
        textures = _textures(mat["textures"], base)
        if draws["material.texture_probability"].values[0] > 0 and not textures:
            raise DatasetSpecError(
                "dataset spec: 'material.texture_probability' > 0 needs 'material.textures' "
                "(a folder of PNG/JPEG images)"
            )
        draws["ambient"] = parse_draw(raw["ambient"], "ambient", 0, 10)
        proj = _section(
            raw, "projector", {"gamma": 2.2, "black_level": 0.002, "filter": "bilinear"}
        )
        draws["projector.gamma"] = parse_draw(proj["gamma"], "projector.gamma", 0.1, 5)
        draws["projector.black_level"] = parse_draw(
            proj["black_level"], "projector.black_level", 0, 0.5
        )
        if proj["filter"] not in ("nearest", "bilinear"):
            raise DatasetSpecError(
                "dataset spec: 'projector.filter' must be nearest or bilinear, got "
                f"{proj['filter']!r}"
            )
        sensor = _section(
            raw, "sensor", {"exposure": 0.7, "read_noise": 5.0, "full_well": 10000.0, "bits": 8}
        )
        draws["sensor.exposure"] = parse_draw(sensor["exposure"], "sensor.exposure", 1e-3, 100)
        draws["sensor.read_noise"] = parse_draw(sensor["read_noise"], "sensor.read_noise", 0, 1e4)
        draws["sensor.full_well"] = parse_draw(sensor["full_well"], "sensor.full_well", 1, 1e7)
        draws["sensor.bits"] = parse_draw(sensor["bits"], "sensor.bits", 8, 16, integer=True)
        for b in draws["sensor.bits"].extremes:
            if b not in (8, 10, 12, 14, 16):
                raise DatasetSpecError(
                    f"dataset spec: 'sensor.bits' must be 8, 10, 12, 14 or 16, got {b}"
                )
        if raw["light"] not in ("direct", "global"):
            raise DatasetSpecError(
                f"dataset spec: 'light' must be direct or global, got {raw['light']!r}"
            )
        spa = _whole_number(raw, "samples_per_axis", 1, odd=True)
        spp = _whole_number(raw, "global_spp", 1)
        keep = raw["keep"]
        if not isinstance(keep, list) or not keep or any(k not in PRODUCTS for k in keep):
            raise DatasetSpecError(
                f"dataset spec: 'keep' must list some of {', '.join(PRODUCTS)}, got {keep!r}"
            )
        spec = cls(
            raw=raw,
            scans=scans,
            seed=seed,
            camera_scale=camera_scale,
            rigs=rigs,
            sources=_sources(raw["objects"], base),
            draws=draws,
            textures=textures,
            codecs=_codecs(raw["codecs"]),
            light=raw["light"],
            samples_per_axis=spa,
            global_spp=spp,
            projector_filter=proj["filter"],
            keep=tuple(k for k in PRODUCTS if k in keep),
            digest=hashlib.sha256(json.dumps(raw, sort_keys=True).encode()).hexdigest(),
        )
        spec._check_codecs()
        return spec

    def _check_codecs(self) -> None:
        """Build every codec at every extreme of its parameters: a bad value fails here,
        before any scan is rendered."""
        from ..triangulate.rig import default_rig

        w, h = default_rig().projector.size
        for k, (name, params) in enumerate(self.codecs):
            base = {p: d.values[0] for p, d in params.items()}
            trials = [base] + [{**base, p: v} for p, d in params.items() for v in d.extremes]
            for trial in trials:
                try:
                    make_codec(name, width=w, height=h, **trial)
                except (CodecError, ValueError, TypeError) as exc:
                    raise DatasetSpecError(f"dataset spec: 'codecs[{k}]' ({name}): {exc}") from None


def _rigs(value: Any, base: Path) -> tuple[str | None, ...]:
    if value is None:
        return (None,)
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise DatasetSpecError("dataset spec: 'rigs' must be a rig file or a list of rig files")
    from ..triangulate.rig import Rig, RigFileError

    out = []
    for k, v in enumerate(value):
        path = Path(v) if Path(v).is_absolute() else base / v
        try:
            Rig.load(path)
        except (RigFileError, ValueError, FileNotFoundError) as exc:
            raise DatasetSpecError(f"dataset spec: 'rigs[{k}]': {exc}") from None
        out.append(str(path))
    return tuple(out)


def _sources(value: Any, base: Path) -> tuple[ObjectSource, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value:
        raise DatasetSpecError(
            "dataset spec: 'objects' must list object sources: bunny, sphere, box, a mesh file "
            "or a folder of meshes"
        )
    sources = []
    for k, v in enumerate(value):
        if not isinstance(v, str):
            raise DatasetSpecError(f"dataset spec: 'objects[{k}]' must be a string, got {v!r}")
        if v in PRIMITIVES:
            sources.append(ObjectSource(v))
            continue
        path = Path(v) if Path(v).is_absolute() else base / v
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
            if not files:
                raise DatasetSpecError(
                    f"dataset spec: 'objects[{k}]': folder {path} holds no .ply or .obj mesh"
                )
        elif path.is_file() and path.suffix.lower() in MESH_SUFFIXES:
            files = [path]
        elif path.suffix.lower() in MESH_SUFFIXES or v.endswith("/"):
            raise DatasetSpecError(f"dataset spec: 'objects[{k}]': mesh not found: {path}")
        else:
            raise DatasetSpecError(
                f"dataset spec: 'objects[{k}]' must be {', '.join(PRIMITIVES)}, a .ply/.obj "
                f"mesh or a folder of them, got {v!r}"
            )
        sources.append(ObjectSource("mesh", tuple(_mesh_bounds(p, k) for p in files)))
    return tuple(sources)


def _mesh_bounds(path: Path, k: int) -> tuple[str, tuple[float, ...], float]:
    """(path, bounding-box centre, diagonal) of a mesh file, read with pymeshlab."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    try:
        ms.load_new_mesh(str(path))
    except pymeshlab.PyMeshLabException as exc:
        raise DatasetSpecError(
            f"dataset spec: 'objects[{k}]': cannot read mesh {path}: {exc}"
        ) from None
    v = ms.current_mesh().vertex_matrix()
    if ms.current_mesh().face_number() == 0 or len(v) < 3:
        raise DatasetSpecError(f"dataset spec: 'objects[{k}]': {path} has no faces")
    lo, hi = v.min(axis=0), v.max(axis=0)
    diagonal = float(np.linalg.norm(hi - lo))
    if not diagonal > 0:
        raise DatasetSpecError(f"dataset spec: 'objects[{k}]': {path} is a single point")
    return str(path), tuple(float(c) for c in (lo + hi) / 2), diagonal


def _textures(value: Any, base: Path) -> tuple[str, ...]:
    if value is None:
        return ()
    if not isinstance(value, str):
        raise DatasetSpecError("dataset spec: 'material.textures' must be a folder of images")
    path = Path(value) if Path(value).is_absolute() else base / value
    if not path.is_dir():
        raise DatasetSpecError(f"dataset spec: 'material.textures': folder not found: {path}")
    files = sorted(str(p) for p in path.iterdir() if p.suffix.lower() in TEXTURE_SUFFIXES)
    if not files:
        raise DatasetSpecError(f"dataset spec: 'material.textures': {path} holds no PNG or JPEG")
    return tuple(files)


def _codecs(value: Any) -> tuple[tuple[str, dict[str, Draw]], ...]:
    if not isinstance(value, list) or not value:
        raise DatasetSpecError("dataset spec: 'codecs' must be a non-empty list of {\"name\": ...}")
    out = []
    for k, c in enumerate(value):
        if not isinstance(c, dict) or not isinstance(c.get("name"), str):
            raise DatasetSpecError(f"dataset spec: 'codecs[{k}]' must be an object with a 'name'")
        unknown = sorted(set(c) - {"name", "params"})
        if unknown:
            raise DatasetSpecError(f"dataset spec: unknown field 'codecs[{k}].{unknown[0]}'")
        if c["name"] not in CODECS:
            raise DatasetSpecError(
                f"dataset spec: 'codecs[{k}].name': unknown codec {c['name']!r} "
                f"(known: {', '.join(CODECS)})"
            )
        params = c.get("params", {})
        if not isinstance(params, dict):
            raise DatasetSpecError(f"dataset spec: 'codecs[{k}].params' must be an object")
        draws = {}
        for p, v in params.items():
            field = f"codecs[{k}].params.{p}"
            if p in _CODEC_FIXED:
                raise DatasetSpecError(
                    f"dataset spec: '{field}': the projector size comes from the rig"
                )
            if isinstance(v, str | bool) or v is None:
                draws[p] = Draw("fixed", (v,))
            elif isinstance(v, list | dict) or isinstance(v, int | float):
                integer = isinstance(v, int) or (
                    isinstance(v, list) and all(isinstance(x, int) for x in v)
                )
                if isinstance(v, dict) and "choice" in v:
                    choices = v["choice"]
                    if not isinstance(choices, list) or not choices:
                        raise DatasetSpecError(f"dataset spec: '{field}': empty choice")
                    draws[p] = Draw("choice", tuple(choices))
                else:
                    draws[p] = parse_draw(v, field, integer=integer)
            else:
                raise DatasetSpecError(f"dataset spec: '{field}': unsupported value {v!r}")
        out.append((c["name"], draws))
    return tuple(out)
