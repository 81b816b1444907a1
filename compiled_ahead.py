"""slscan's kernels compiled ahead of time: loaded without importing Numba.

A process's first Numba kernel costs it Numba's start-up — importing Numba and loading its
CPU target's typing and lowering registries, about 1.9 s of CPU here even with every kernel
cached — more than a 1280×1024 decode command's own work. :mod:`slscan.build_kernels` (run by
the Makefile) compiles the kernels of :data:`slscan.compiled.KERNEL_MODULES` for the argument
types recorded in ``kernel_signatures.json`` into extension modules
``slscan._kernels_ahead_<i>``, which import in a millisecond and need no Numba.

The command line prefers these (:func:`slscan.compiled.prefer_ahead_of_time`) until Numba
starts for another reason (the simulator's kernels, registration's); a library user keeps
Numba's kernels, which run on every core (an ahead-of-time kernel runs its rows on one
thread: Numba's parallel loops need its runtime). A kernel called with argument types it was
not built for, one not built at all, a build older than the kernels' sources or one for
another NumPy falls back to Numba's kernel, with the same results (the tests hold them
equal array for array).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from .compiled import KERNEL_MODULES

ROOT = Path(__file__).parent
EXTENSION = "_kernels_ahead"  # the built extension modules: slscan._kernels_ahead_<i>
INDEX = ROOT / f"{EXTENSION}.json"  # what they hold: sources' digests, exports, constants
INDEX_FORMAT = 2


def source_file(module: str) -> Path:
    """The source of ``module`` (named relative to the package: ``decode.gray_kernel``)."""
    return ROOT.joinpath(*module.split(".")).with_suffix(".py")


def source_digests() -> dict[str, str]:
    """SHA-256 of each kernel module's source: a build is used only while they all match
    (a kernel inlines helpers from other kernel modules, so all of them count)."""
    return {m: hashlib.sha256(source_file(m).read_bytes()).hexdigest() for m in KERNEL_MODULES}


def cpu_features() -> list[str]:
    """This machine's CPU feature flags (Linux's ``/proc/cpuinfo``; empty elsewhere): a
    build is compiled for its machine's vector units and used only where all of them are."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("flags"):
                    return sorted(line.partition(":")[2].split())
    except OSError:
        pass
    return []


def argument_type(value: Any) -> Any:
    """The key of ``value``'s Numba type as the kernels see it (what Numba's ``typeof``
    gives for the arguments slscan passes): arrays by dtype (a structured one by its fields),
    dimensions, layout and read-only flag; scalars by dtype name; tuples element by element;
    None for others."""
    if isinstance(value, np.ndarray):
        flags = value.flags
        layout = "C" if flags.c_contiguous else "F" if flags.f_contiguous else "A"
        dtype = value.dtype.name if value.dtype.fields is None else str(value.dtype.descr)
        return ("array", dtype, value.ndim, layout, not flags.writeable)
    if isinstance(value, (bool, np.bool_)):
        return "bool"
    if isinstance(value, int):
        return "int64"
    if isinstance(value, float):
        return "float64"
    if isinstance(value, np.generic):
        return value.dtype.name
    if value is None:
        return "none"
    if isinstance(value, tuple):
        return ("tuple", *(argument_type(v) for v in value))
    return None


def _as_key(encoded: Any) -> Any:
    """A key read back from JSON (lists → tuples)."""
    return tuple(_as_key(e) for e in encoded) if isinstance(encoded, list) else encoded


class AheadOfTimeKernel:
    """One kernel: its builds by argument types, and Numba's kernel for any other types."""

    def __init__(self, module: str, name: str, builds: dict[Any, Any]) -> None:
        self.module, self.name, self.builds = module, name, builds

    def __call__(self, *args: Any) -> Any:
        # Where Numba has started anyway (the simulator's or registration's kernels), its
        # start-up is paid and its kernel runs on every core; else the build for these types.
        built = None if "numba" in sys.modules else self.builds.get(tuple(map(argument_type, args)))
        if built is None:  # Numba compiles (or loads from its cache) the kernel for these types
            return getattr(importlib.import_module(f"slscan.{self.module}"), self.name)(*args)
        return built(*args)

    def __repr__(self) -> str:
        return f"<ahead-of-time kernel slscan.{self.module}.{self.name}, {len(self.builds)} builds>"


class AheadOfTimeModule:
    """A kernel module's built kernels and constants; any other name is Numba's module's."""

    def __init__(self, module: str, kernels: dict[str, AheadOfTimeKernel], constants: dict):
        self._module = module
        self.__dict__.update(kernels)
        self.__dict__.update(constants)

    def __getattr__(self, name: str) -> Any:  # not built ahead: from the Numba module
        return getattr(importlib.import_module(f"slscan.{self._module}"), name)


def ahead_of_time_module(module: str) -> AheadOfTimeModule | None:
    """``module``'s kernels built ahead of time, None where no usable build exists."""
    return _modules().get(module)


@functools.cache
def _modules() -> dict[str, AheadOfTimeModule]:
    try:
        index = json.loads(INDEX.read_text())
        if (
            index.get("format") != INDEX_FORMAT
            or index.get("numpy") != np.__version__
            or index.get("sources") != source_digests()
            or not set(index.get("cpu", ())) <= set(cpu_features())
        ):
            return {}
        extensions = {e: importlib.import_module(f"slscan.{e}") for e in index["extensions"]}
    except (OSError, ValueError, KeyError, ImportError):
        return {}
    builds: dict[tuple[str, str], dict[Any, Any]] = {}
    for export in index["exports"]:
        kernel = builds.setdefault((export["module"], export["kernel"]), {})
        kernel[_as_key(export["key"])] = getattr(extensions[export["extension"]], export["symbol"])
    modules = {}
    for module, constants in index["constants"].items():
        kernels = {
            name: AheadOfTimeKernel(module, name, found)
            for (owner, name), found in builds.items()
            if owner == module
        }
        values = {name: np.dtype(dtype).type(value) for name, (dtype, value) in constants.items()}
        modules[module] = AheadOfTimeModule(module, kernels, values)
    return modules
