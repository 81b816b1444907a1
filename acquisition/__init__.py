"""Acquisition: capture folders (and, later, real-rig projector and camera backends)."""

from .capture_folder import Capture, CaptureError, CaptureWriter, read_capture

__all__ = ["Capture", "CaptureError", "CaptureWriter", "read_capture"]
