"""PLY point clouds and meshes (binary little-endian out; binary or ASCII in).

Vertex properties written: ``x y z`` (float32, mm), optional ``nx ny nz`` (float32),
``red green blue`` (uchar) and any float32 scalars (e.g. ``confidence``); faces as
``list uchar int vertex_indices``. MeshLab and pymeshlab open these files.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SlscanError
from ..whole_file import whole_file

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


class PlyError(SlscanError):
    """A PLY file that cannot be read."""


@dataclass
class PlyData:
    """Contents of a PLY file: ``points`` N×3 and optional per-vertex arrays and faces."""

    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    scalars: dict[str, np.ndarray] = field(default_factory=dict)
    faces: np.ndarray | None = None
    header: list[str] = field(default_factory=list)
    range_grid: np.ndarray | None = None

    def obj_info(self, key: str) -> str | None:
        """The value of an ``obj_info KEY VALUE`` header line (range scans keep their grid size
        there), or None."""
        for line in self.header:
            parts = line.split()
            if len(parts) >= 3 and parts[0] == "obj_info" and parts[1] == key:
                return parts[2]
        return None


PLY_TYPES = {"<f4": "float", "|u1": "uchar"}  # the vertex properties' NumPy → PLY types


def vertex_dtype(normals: bool, colors: bool, scalars: list[str]) -> np.dtype:
    """The packed record of :func:`write_ply`'s vertices: x, y, z, then nx, ny, nz, red,
    green, blue where asked, then each scalar (float32)."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    fields += [(name, "<f4") for name in scalars]
    return np.dtype(fields)


def write_ply(
    path: str | Path,
    points: np.ndarray,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    scalars: dict[str, np.ndarray] | None = None,
    faces: np.ndarray | None = None,
) -> None:
    """Write a binary little-endian PLY.

    Args:
        points: N×3 positions (mm). normals: N×3 (NaN written as 0). colors: N×3 uint8.
        scalars: name → N float arrays, written as float32 vertex properties.
        faces: F×3 vertex indices (triangles).
    """
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = len(points)
    columns: list[np.ndarray] = [points[:, 0], points[:, 1], points[:, 2]]
    if normals is not None:
        nrm = np.nan_to_num(np.asarray(normals, dtype=np.float32).reshape(-1, 3))
        columns += [nrm[:, 0], nrm[:, 1], nrm[:, 2]]
    if colors is not None:
        col = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        columns += [col[:, 0], col[:, 1], col[:, 2]]
    for values in (scalars or {}).values():
        columns.append(np.asarray(values, dtype=np.float32).reshape(n))
    names = list(scalars or {})
    vertex = np.empty(n, dtype=vertex_dtype(normals is not None, colors is not None, names))
    for name, col in zip(vertex.dtype.names, columns, strict=True):
        vertex[name] = col
    write_ply_vertices(path, vertex, faces)


def write_ply_vertices(
    path: str | Path, vertex: np.ndarray, faces: np.ndarray | None = None
) -> None:
    """Write a binary little-endian PLY of ``vertex`` records (:func:`vertex_dtype`) and
    ``faces`` (F×3 vertex indices): :func:`write_ply_vertex_blocks` of one block."""
    write_ply_vertex_blocks(path, vertex.dtype, len(vertex), [vertex], faces)


def write_ply_vertex_blocks(
    path: str | Path,
    dtype: np.dtype,
    count: int,
    blocks: Iterable[np.ndarray],
    faces: np.ndarray | None = None,
) -> None:
    """Write a binary little-endian PLY of ``count`` vertex records of ``dtype``
    (:func:`vertex_dtype`) that ``blocks`` yields in order (a large scan's records need not
    be in memory at once), then ``faces`` (F×3 vertex indices), through a ``.NAME.part``
    file renamed when complete: an interrupted write leaves what was at ``path`` and no
    temporary file.

    Raises:
        ValueError: the blocks hold other than ``count`` records (nothing is written).
    """
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment written by slscan (units: mm)",
        f"element vertex {count}",
    ]
    header += [f"property {PLY_TYPES[t.str]} {name}" for name, (t, _) in dtype.fields.items()]
    face_data = None
    if faces is not None:
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        face_data = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
        face_data["n"] = 3
        face_data["idx"] = f
        header += [f"element face {len(f)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    with whole_file(path) as tmp, open(tmp, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        written = 0
        for block in blocks:
            if block.dtype != dtype:
                raise ValueError(f"PLY vertex block of {block.dtype}, not {dtype}")
            fh.write(np.ascontiguousarray(block).data)  # its own buffer: no copy
            written += len(block)
        if written != count:
            raise ValueError(f"{written} PLY vertex records for a header of {count}")
        if face_data is not None:
            fh.write(face_data.data)


def read_ply(path: str | Path) -> PlyData:
    """Read vertices (and triangle faces) of a binary little-endian or ASCII PLY."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise PlyError(f"PLY file not found: {path}") from None
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise PlyError(f"{path} is not a PLY file (no 'ply' magic or end_header)")
    nl = raw.find(b"\n", end)
    header = raw[:end].decode("ascii", "replace").splitlines()
    body = raw[nl + 1 :]
    fmt = next((ln.split()[1] for ln in header if ln.startswith("format")), "")
    elements: list[tuple[str, int, list[tuple[str, ...]]]] = []
    for ln in header:
        parts = ln.split()
        if not parts:
            continue
        if parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property" and elements:
            elements[-1][2].append(tuple(parts[1:]))
    if fmt == "ascii":
        return _read_ascii(path, header, body, elements)
    if fmt != "binary_little_endian":
        raise PlyError(f"{path}: PLY format {fmt!r} is not supported")
    offset = 0
    vertex = faces = grid = None
    for name, count, props in elements:
        if name == "range_grid":
            raise PlyError(f"{path}: binary range grids are not supported; convert to ASCII")
        if any(p[0] == "list" for p in props):
            if len(props) != 1:
                raise PlyError(f"{path}: element {name} mixes lists and scalars")
            _, ctype, itype, _ = props[0]
            cdt, idt = np.dtype(_PLY_TYPES[ctype]), np.dtype("<" + _PLY_TYPES[itype])
            first_n = int(np.frombuffer(body, cdt, 1, offset)[0]) if count else 3
            rec = np.dtype([("n", cdt), ("idx", idt, (first_n,))])
            data = np.frombuffer(body, rec, count, offset)
            if count and np.any(data["n"] != first_n):
                raise PlyError(f"{path}: faces of mixed sizes are not supported")
            offset += rec.itemsize * count
            if name == "face":
                faces = data["idx"].astype(np.int64)
        else:
            rec = np.dtype([(p[1], "<" + _PLY_TYPES[p[0]]) for p in props])
            data = np.frombuffer(body, rec, count, offset)
            offset += rec.itemsize * count
            if name == "vertex":
                vertex = data
    if vertex is None:
        raise PlyError(f"{path}: no vertex element")
    return _to_plydata(vertex, faces, header, grid)


def _read_ascii(
    path: Path,
    header: list[str],
    body: bytes,
    elements: list[tuple[str, int, list[tuple[str, ...]]]],
) -> PlyData:
    lines = body.decode("ascii", "replace").splitlines()
    pos = 0
    vertex = faces = grid = None
    for name, count, props in elements:
        chunk = lines[pos : pos + count]
        pos += count
        if len(chunk) < count:
            raise PlyError(f"{path}: element {name} has {len(chunk)} of its {count} rows")
        if any(p[0] == "list" for p in props):
            if name == "range_grid":
                grid = _range_grid(chunk)
            elif name == "face" and count:
                rows = [list(map(int, ln.split()))[1:] for ln in chunk]
                tris = [r[:3] for r in rows if len(r) >= 3]
                faces = np.asarray(tris, dtype=np.int64)
            continue
        if name == "vertex":
            arr = np.loadtxt(chunk, ndmin=2) if count else np.zeros((0, len(props)))
            rec = np.dtype([(p[1], "<" + _PLY_TYPES[p[0]]) for p in props])
            vertex = np.empty(count, rec)
            for i, p in enumerate(props):
                vertex[p[1]] = arr[:, i]
    if vertex is None:
        raise PlyError(f"{path}: no vertex element")
    return _to_plydata(vertex, faces, header, grid)


def _range_grid(rows: list[str]) -> np.ndarray:
    """A range scan's ``range_grid`` rows ("0", or "1 INDEX") → the vertex index of each grid
    cell in row-major order, −1 where empty."""
    grid = np.full(len(rows), -1, dtype=np.int64)
    for i, row in enumerate(rows):
        if row and row[0] != "0":
            grid[i] = int(row.split()[1])
    return grid


def _to_plydata(
    vertex: np.ndarray,
    faces: np.ndarray | None,
    header: list[str],
    grid: np.ndarray | None = None,
) -> PlyData:
    names = vertex.dtype.names or ()

    def cols(keys: tuple[str, ...]) -> np.ndarray | None:
        if all(k in names for k in keys):
            return np.stack([vertex[k] for k in keys], axis=-1)
        return None

    points = cols(("x", "y", "z"))
    if points is None:
        raise PlyError("PLY vertices have no x, y, z")
    known = {"x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"}
    scalars = {k: np.asarray(vertex[k], dtype=np.float64) for k in names if k not in known}
    return PlyData(
        points.astype(np.float64),
        cols(("nx", "ny", "nz")),
        cols(("red", "green", "blue")),
        scalars,
        faces,
        header,
        grid,
    )
