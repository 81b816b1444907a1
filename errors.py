"""The one error type of bad input: what the command line reports in one line.

Every stage's error (``CaptureError``, ``CodecError``, ``RigFileError``, ``SceneError``,
``RegistrationError`` …) is a :class:`SlscanError`: input that cannot be used (a malformed
file, an option out of range, a capture that does not decode), with a message that names the
file, frame, field or parameter and says what to do. ``slscan`` prints it as
``slscan: error: …`` and exits 2; any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import json
from pathlib import Path


class SlscanError(ValueError):
    """Input that slscan cannot use; the message says what is wrong and what to do.

    A ``ValueError`` too, so code that catches ``ValueError`` keeps working.
    """


def read_json(path: Path, what: str, error: type[SlscanError] = SlscanError) -> object:
    """The JSON value in the file ``path``, or ``error`` naming ``what`` (e.g.
    ``"scene file"``) when the file is missing, a folder, or not valid JSON."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{what} not found: {path}") from None
    except IsADirectoryError:
        raise error(f"{what} {path} is a folder, not a JSON file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{what} {path} is not valid JSON: {exc}") from None
