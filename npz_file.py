"""Arrays written to an ``.npz`` file whole or not at all, without a copy of any array.

:func:`numpy.savez` writes straight to the path it is given (an interrupted write leaves half
a file there) and copies each array into a bytes object on its way into the zip entry: 5 MB
per 1.3-megapixel map, which set the peak memory of a decode command. :func:`save_npz` writes
a temporary file beside the path and renames it once complete, each array's bytes read in
place. The file is an ordinary ``.npz`` (:func:`numpy.load` reads it), its entries dated
1980-01-01 so that the same arrays give the same bytes.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from .whole_file import whole_file

CHUNK = 4 << 20  # bytes of an array handed to the zip entry at once (and to its compressor)


def save_npz(path: str | Path, arrays: dict[str, np.ndarray], compress_level: int = 0) -> None:
    """Write ``arrays`` (name → array; no object arrays) to the ``.npz`` file ``path``:
    uncompressed (``compress_level`` 0) or deflated at that level (1–9). The file appears
    only when complete: a write interrupted (an error, a full disk, Ctrl-C) leaves what was
    at ``path`` before and no temporary file."""
    method = zipfile.ZIP_DEFLATED if compress_level else zipfile.ZIP_STORED
    with (
        whole_file(path) as tmp,
        zipfile.ZipFile(tmp, "w", compression=method, allowZip64=True) as zf,
    ):
        for name, array in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = method
            if compress_level:
                level = "compress_level" if hasattr(info, "compress_level") else "_compresslevel"
                setattr(info, level, compress_level)  # public from Python 3.13
            with zf.open(info, "w", force_zip64=True) as entry:
                _write_npy(entry, np.asarray(array))


def _write_npy(entry, array: np.ndarray) -> None:
    """One array in the ``.npy`` format (version 1.0, as :func:`numpy.save` writes it where
    it can) to a writable binary stream, its data in :data:`CHUNK` slices of the array's own
    memory (C order)."""
    if array.dtype.hasobject:
        raise ValueError(f"object arrays are not saved (dtype {array.dtype})")
    if not array.flags.c_contiguous:  # (the maps written here are: no copy)
        array = np.ascontiguousarray(array)  # (which would make a 0-d array 1-d)
    header = np.lib.format.header_data_from_array_1_0(array)
    try:
        np.lib.format.write_array_header_1_0(entry, header)
    except ValueError:  # a header too long for version 1.0 (a dtype of many fields)
        np.lib.format.write_array(entry, array, allow_pickle=False)
        return
    data = array.reshape(-1).view(np.uint8)
    for start in range(0, data.size, CHUNK):
        entry.write(data[start : start + CHUNK])
