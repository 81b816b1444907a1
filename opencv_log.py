"""OpenCV's own log silenced for a while: where slscan reports a failure itself, in one line,
OpenCV's C++ warning for the same failure ("can't open camera by index", "Can't open file …
in write mode") would otherwise reach the terminal before it."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import cv2


@contextmanager
def quiet_opencv() -> Iterator[None]:
    """OpenCV's log level set to silent inside the block, restored after it."""
    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    if logging is None:
        yield
        return
    level = logging.getLogLevel()
    logging.setLogLevel(logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        logging.setLogLevel(level)
