"""Compile slscan's kernels ahead of time (see :mod:`slscan.compiled_ahead`).

``python -m slscan.build_kernels`` (the Makefile runs it) compiles every kernel of
:data:`slscan.compiled.KERNEL_MODULES` for each argument-type signature listed in
``kernel_signatures.json`` with Numba's ahead-of-time compiler into extension modules
``slscan._kernels_ahead_<i>`` (one per core, compiled side by side), and writes their index
(the kernels' sources' digests, which export serves which kernel and types, the modules'
constants). Each kernel keeps its own compiler options (error model, fast math); its
``prange`` loops run in order, on one thread. Needs a C compiler and Python's headers; where
the build fails, slscan runs Numba's kernels as before.

The signature list is what slscan's commands and tests pass: a run with
``SLSCAN_RECORD_KERNELS=FOLDER`` set writes the signatures its Numba kernels compiled for,
one file per process, and ``python -m slscan.build_kernels --merge FOLDER/*.json`` adds them
to the list. A kernel called with types not on the list still works (Numba compiles it).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from .compiled import KERNEL_MODULES
from .compiled_ahead import (
    EXTENSION,
    INDEX,
    INDEX_FORMAT,
    ROOT,
    cpu_features,
    source_digests,
)

SIGNATURES = ROOT / "kernel_signatures.json"
# Target options that carry over to an ahead-of-time build; parallel loops do not (they need
# Numba's threading runtime). Every build releases the GIL while it runs, so that two of them
# (or one and NumPy) run side by side on two threads (see slscan.compiled.runs_ahead_of_time).
CARRIED_OPTIONS = ("nopython", "error_model", "fastmath", "boundscheck")


def encode_type(t: Any) -> Any:
    """A Numba argument type as JSON (arrays, scalars, tuples and None only)."""
    from numba.core import types

    if isinstance(t, types.Array):
        layout, readonly = t.layout, not t.mutable
        dtype = (
            {"record": _record_fields(t.dtype)}
            if isinstance(t.dtype, types.Record)
            else str(t.dtype)
        )
        return {"array": dtype, "ndim": t.ndim, "layout": layout, "readonly": readonly}
    if isinstance(t, (types.Integer, types.Float, types.Boolean)):
        return str(t)
    if isinstance(t, types.NoneType):
        return "none"
    if isinstance(t, types.BaseTuple):
        return {"tuple": [encode_type(e) for e in t]}
    raise TypeError(f"no ahead-of-time build for arguments of type {t}")


def _record_fields(record: Any) -> list[list[str]]:
    """A Numba record type's fields as NumPy's (name, type string) list."""
    from numba.np.numpy_support import as_dtype

    return [list(field) for field in as_dtype(record).descr]


def decode_type(encoded: Any) -> Any:
    """The Numba type of :func:`encode_type`'s JSON."""
    from numba.core import types

    def scalar(name: Any) -> Any:
        if isinstance(name, dict):  # a structured dtype's fields
            from numba.np.numpy_support import from_dtype

            return from_dtype(np.dtype([tuple(field) for field in name["record"]]))
        return types.boolean if name == "bool" else getattr(types, name)

    if isinstance(encoded, str):
        return types.none if encoded == "none" else scalar(encoded)
    if "array" in encoded:
        return types.Array(
            scalar(encoded["array"]),
            encoded["ndim"],
            encoded["layout"],
            readonly=encoded["readonly"],
        )
    return types.Tuple([decode_type(e) for e in encoded["tuple"]])


def type_key(t: Any) -> Any:
    """:func:`slscan.compiled_ahead.argument_type`'s key of a Numba type."""
    from numba.core import types

    if isinstance(t, types.Array):
        if isinstance(t.dtype, types.Record):
            fields = str([tuple(f) for f in _record_fields(t.dtype)])
            return ("array", fields, t.ndim, t.layout, not t.mutable)
        return ("array", str(t.dtype), t.ndim, t.layout, not t.mutable)
    if isinstance(t, types.BaseTuple):
        return ("tuple", *(type_key(e) for e in t))
    return "none" if isinstance(t, types.NoneType) else str(t)


def entry_kernels(module: Any) -> dict[str, Any]:
    """A kernel module's entry kernels (those called from Python, each wrapped by
    :func:`slscan.compiled.deferring_interrupts`) as Numba dispatchers, by name."""
    from numba.core.dispatcher import Dispatcher

    found = {}
    for name, value in vars(module).items():
        dispatcher = getattr(value, "kernel", None)
        if isinstance(dispatcher, Dispatcher):
            found[name] = dispatcher
    return found


def record_signatures(folder: Path) -> None:
    """Write the argument types the loaded kernel modules' kernels were compiled for in this
    process to ``folder/<pid>.json`` (see the module's docstring)."""
    recorded: dict[str, dict[str, list]] = {}
    for module in KERNEL_MODULES:
        loaded = sys.modules.get(f"{__package__}.{module}")
        if loaded is None:
            continue
        for name, dispatcher in entry_kernels(loaded).items():
            signatures = []
            for sig in dispatcher.signatures:
                try:
                    signatures.append([encode_type(t) for t in sig])
                except TypeError:
                    continue
            if signatures:
                recorded.setdefault(module, {})[name] = signatures
    if recorded:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"{os.getpid()}.json").write_text(json.dumps(recorded))


def merge_signatures(files: list[Path]) -> int:
    """Add the recorded signatures of ``files`` to ``kernel_signatures.json``; returns how
    many were new."""
    merged = json.loads(SIGNATURES.read_text()) if SIGNATURES.is_file() else {}
    added = 0
    for file in files:
        for module, kernels in json.loads(file.read_text()).items():
            for name, signatures in kernels.items():
                known = merged.setdefault(module, {}).setdefault(name, [])
                for sig in signatures:
                    if sig not in known:
                        known.append(sig)
                        added += 1
    for kernels in merged.values():
        for signatures in kernels.values():
            signatures.sort(key=json.dumps)
    SIGNATURES.write_text(_signature_list_text(merged))
    return added


def _signature_list_text(listed: dict[str, dict[str, list]]) -> str:
    """The signature list as JSON with one signature a line (readable diffs)."""
    modules = []
    for module in (m for m in KERNEL_MODULES if m in listed):
        kernels = []
        for name, signatures in sorted(listed[module].items()):
            lines = ",\n".join(f"      {json.dumps(sig)}" for sig in signatures)
            kernels.append(f"    {json.dumps(name)}: [\n{lines}\n    ]")
        modules.append(f"  {json.dumps(module)}: {{\n" + ",\n".join(kernels) + "\n  }")
    return "{\n" + ",\n".join(modules) + "\n}\n"


def _constants(module: Any) -> dict[str, tuple[str, Any]]:
    """A kernel module's upper-case numeric constants, as (dtype, value)."""
    constants = {}
    for name, value in vars(module).items():
        if name.isupper() and isinstance(value, (int, float, np.number)):
            dtype = np.asarray(value).dtype
            constants[name] = (dtype.name, value.item() if isinstance(value, np.generic) else value)
    return constants


def _compile_part(
    extension: str, plan: list[tuple[str, str, list]], folder: str, verbose: bool
) -> tuple[str, list[dict[str, Any]]]:
    """Compile the ``plan``'s (module, kernel, encoded argument types) into the extension
    module ``extension`` in ``folder``; returns its file name and exports."""
    import llvmlite.binding as llvm
    import numba.pycc.compiler as pycc_compiler
    from numba.core.cpu import CPUTargetOptions
    from numba.pycc import CC

    cc = CC(extension)
    cc.output_dir = folder
    cc.target_cpu = llvm.get_host_cpu_name()  # this machine's vector units, as Numba's JIT
    cc.verbose = verbose
    exports: list[dict[str, Any]] = []
    options: dict[Any, dict[str, Any]] = {}
    for module_name, name, encoded in plan:
        dispatcher = entry_kernels(importlib.import_module(f"{__package__}.{module_name}"))[name]
        args = tuple(decode_type(e) for e in encoded)
        symbol = f"k{len(exports)}"
        cc.export(symbol, args)(dispatcher.py_func)
        key = [type_key(t) for t in args]
        exports.append({"symbol": symbol, "module": module_name, "kernel": name, "key": key})
        carried = {k: v for k, v in dispatcher.targetoptions.items() if k in CARRIED_OPTIONS}
        carried["nogil"] = True
        options[dispatcher.py_func] = carried
    compile_extra = pycc_compiler.compile_extra

    def with_kernel_options(typingctx, targetctx, func, args, return_type, flags, **kw):
        flags = type(flags)(flags)  # a copy: pycc shares one Flags for every export
        CPUTargetOptions.parse_as_flags(flags, options.get(func, {}))
        return compile_extra(typingctx, targetctx, func, args, return_type, flags, **kw)

    pycc_compiler.compile_extra = with_kernel_options
    try:
        cc.compile()
    finally:
        pycc_compiler.compile_extra = compile_extra
    return Path(cc.output_file).name, exports


def build(verbose: bool = False, jobs: int | None = None) -> int:
    """Compile the listed kernels into the extension modules ``slscan._kernels_ahead_<i>``
    (one per process, ``jobs`` of them: one per core by default) and write their index;
    returns the number of builds (exports). The old build is used until the new one is
    complete, and never with the new one's index."""
    from concurrent.futures import ProcessPoolExecutor

    digests = source_digests()  # of the sources about to be compiled
    listed = json.loads(SIGNATURES.read_text())
    kernel_names = {}
    for module_name in KERNEL_MODULES:
        module = importlib.import_module(f"{__package__}.{module_name}")
        kernel_names[module_name] = set(entry_kernels(module))
    plan = []
    for module_name in KERNEL_MODULES:
        for name, signatures in listed.get(module_name, {}).items():
            if name not in kernel_names[module_name]:
                print(f"build_kernels: {module_name}.{name} is no kernel now; skipped")
                continue
            plan += [(module_name, name, encoded) for encoded in signatures]
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(plan)))
    names = [f"{EXTENSION}_{i}" for i in range(jobs)]
    with tempfile.TemporaryDirectory(prefix="slscan-kernels-") as tmp:
        # Numba is imported above, before the workers fork: each inherits it started.
        with ProcessPoolExecutor(jobs) as pool:
            parts = list(
                pool.map(
                    _compile_part,
                    names,
                    [plan[i::jobs] for i in range(jobs)],
                    [tmp] * jobs,
                    [verbose] * jobs,
                )
            )
        INDEX.unlink(missing_ok=True)  # the old index goes first, then its extensions
        for old in ROOT.glob(f"{EXTENSION}*"):
            old.unlink()
        exports = []
        for name, (file, part_exports) in zip(names, parts, strict=True):
            staged = ROOT / f"{file}.new"
            shutil.copyfile(Path(tmp) / file, staged)
            os.replace(staged, ROOT / file)
            exports += [{**e, "extension": name} for e in part_exports]
    index = {
        "format": INDEX_FORMAT,
        "numpy": np.__version__,
        "sources": digests,
        "cpu": cpu_features(),
        "extensions": names,
        "exports": exports,
        "constants": {
            m: _constants(importlib.import_module(f"{__package__}.{m}")) for m in KERNEL_MODULES
        },
    }
    staged_index = INDEX.with_name(INDEX.name + ".new")
    staged_index.write_text(json.dumps(index))
    os.replace(staged_index, INDEX)
    return len(exports)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m slscan.build_kernels", description=__doc__)
    parser.add_argument("--merge", nargs="+", type=Path, help="recorded signature files to add")
    parser.add_argument("--jobs", type=int, help="compiling processes (default: one per core)")
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args(argv)
    if args.merge:
        print(f"{merge_signatures(args.merge)} new signatures in {SIGNATURES.name}")
        return 0
    start = time.perf_counter()
    count = build(args.verbose, args.jobs)
    print(
        f"built {count} kernel exports ahead of time into slscan.{EXTENSION} "
        f"in {time.perf_counter() - start:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
