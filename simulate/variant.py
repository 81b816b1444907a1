"""Choosing Mitsuba's variant: the fast LLVM JIT one when a usable libLLVM (≥ 16) exists.

Dr.Jit's LLVM backend aborts the whole process with LLVM 15 ("Cannot select: fminimum") and
refuses LLVM 14, and it may pick either up by itself, so the path is always set explicitly
before Mitsuba is imported.
"""

from __future__ import annotations

import glob
import os
import re
import sys
from functools import cache
from types import ModuleType

MIN_LLVM = 16
_SEARCH = (
    "/usr/lib/x86_64-linux-gnu/libLLVM.so.*",
    "/usr/lib/x86_64-linux-gnu/libLLVM-*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM.so.*",
    "/usr/lib/aarch64-linux-gnu/libLLVM-*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
)


def find_libllvm() -> str | None:
    """Path of the newest libLLVM with major version ≥ 16 on this machine, or None."""
    best: tuple[int, str] | None = None
    for pattern in _SEARCH:
        for path in glob.glob(pattern):
            m = re.search(r"libLLVM[.-]?(?:so\.)?(\d+)", os.path.basename(path))
            if m is None:
                continue
            major = int(m.group(1))
            if major >= MIN_LLVM and (best is None or major > best[0]):
                best = (major, path)
    return best[1] if best else None


@cache
def mitsuba(prefer_llvm: bool = True) -> ModuleType:
    """Import Mitsuba with the best available RGB variant set and return the module.

    ``llvm_ad_rgb`` when ``DRJIT_LIBLLVM_PATH`` is set by the user or a libLLVM ≥ 16 is
    found (for example Debian's ``libllvm19``); otherwise ``scalar_rgb`` with a warning.
    ``SLSCAN_MITSUBA_VARIANT`` forces a variant.
    """
    forced = os.environ.get("SLSCAN_MITSUBA_VARIANT")
    if forced:  # e.g. scalar_rgb, to test the fallback path
        import mitsuba as mi

        mi.set_variant(forced)
        return mi
    use_llvm = False
    if prefer_llvm:
        if os.environ.get("DRJIT_LIBLLVM_PATH"):
            use_llvm = True
        else:
            path = find_libllvm()
            if path is not None:
                os.environ["DRJIT_LIBLLVM_PATH"] = path
                use_llvm = True
    import mitsuba as mi

    if use_llvm:
        try:
            mi.set_variant("llvm_ad_rgb")
            return mi
        except (ImportError, AttributeError, RuntimeError) as exc:
            reason = f"llvm_ad_rgb failed to start ({exc})"
    else:
        reason = f"no libLLVM >= {MIN_LLVM} found (install Debian's libllvm19)"
    print(f"warning: Mitsuba falls back to scalar_rgb (about 5x slower): {reason}", file=sys.stderr)
    mi.set_variant("scalar_rgb")
    return mi


def is_jit(mi: ModuleType) -> bool:
    return mi.variant().startswith(("llvm", "cuda"))
