"""Arrays to ``.npz`` whole or not at all (:mod:`slscan.npz_file`)."""

from __future__ import annotations

import numpy as np
import pytest
from slscan.npz_file import CHUNK, save_npz


def _arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "u": rng.normal(size=(300, 400)).astype(np.float32),
        "mask": rng.random((300, 400)) > 0.5,
        "fortran": np.asfortranarray(rng.normal(size=(7, 5))),
        "strided": np.arange(100, dtype=np.int16)[::3],
        "format": np.array("slscan-rangemap-1"),
        "empty": np.zeros((0, 3), np.uint8),
        "large": (np.arange(CHUNK + 12345) % 7).astype(np.uint8),  # several chunks
    }


@pytest.mark.parametrize("level", [0, 6])
def test_saved_arrays_load_as_numpy_saved_them(tmp_path, level):
    """Every array comes back from :func:`numpy.load` equal, with its dtype and shape, the
    file deflated or not; the same arrays give the same bytes."""
    arrays = _arrays()
    path = tmp_path / "a.npz"
    save_npz(path, arrays, compress_level=level)
    with np.load(path) as z:
        assert sorted(z.files) == sorted(arrays)
        for name, array in arrays.items():
            assert z[name].dtype == array.dtype and z[name].shape == array.shape
            assert np.array_equal(z[name], array)
    save_npz(tmp_path / "b.npz", arrays, compress_level=level)
    assert (tmp_path / "b.npz").read_bytes() == path.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "b.npz"]
    if level:
        assert path.stat().st_size < 0.8 * sum(a.nbytes for a in arrays.values())


def test_a_failed_write_leaves_the_previous_file(tmp_path):
    """A write that fails part way (here an object array after the others) leaves the file
    that was there, unchanged, and no temporary file."""
    path = tmp_path / "scan.npz"
    save_npz(path, {"u": np.ones(5)})
    before = path.read_bytes()
    with pytest.raises(ValueError, match="object arrays"):
        save_npz(path, {**_arrays(), "bad": np.array([None, 1], dtype=object)})
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["scan.npz"]


def test_a_full_disk_names_the_file(tmp_path, monkeypatch):
    """A write that runs out of room is an OSError naming the file asked for (the command
    line's one-line error), with nothing left behind."""
    import zipfile

    def full(self, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(zipfile._ZipWriteFile, "write", full)
    path = tmp_path / "corr.npz"
    with pytest.raises(OSError) as error:
        save_npz(path, _arrays())
    assert error.value.errno == 28 and error.value.filename == str(path)
    assert not list(tmp_path.iterdir())
