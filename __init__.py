"""slscan: structured-light 3D scanning with a projector and a camera, and a virtual rig to test it.

The stages are sub-packages: :mod:`slscan.decode` (pattern codecs), :mod:`slscan.triangulate`
(rig model and geometry), :mod:`slscan.simulate` (Mitsuba virtual rig), :mod:`slscan.acquisition`
(capture folders and rig drivers), :mod:`slscan.registration` (aligning views) and
:mod:`slscan.pipeline` (the ``slscan`` command).
"""

__version__ = "0.1.0"

import os as _os

# Numba's compiled kernels run on OpenMP threads where available (thread-safe; Numba would
# otherwise first try the TBB that Mitsuba loads, warn that it is too old, and fall back).
_os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp tbb workqueue")
