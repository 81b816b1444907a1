"""The one error type of bad input: what the command line reports in one line.

Every stage's error (``CaptureError``, ``CodecError``, ``RigFileError``, ``SceneError``,
``RegistrationError`` …) is a :class:`SlscanError`: input that cannot be used (a malformed
file, an option out of range, a capture that does not decode), with a message that names the
file, frame, field or parameter and says what to do. ``slscan`` prints it as
``slscan: error: …`` and exits 2; any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations


class SlscanError(ValueError):
    """Input that slscan cannot use; the message says what is wrong and what to do.

    A ``ValueError`` too, so code that catches ``ValueError`` keeps working.
    """
