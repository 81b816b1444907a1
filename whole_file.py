"""Files written whole or not at all: through a temporary ``.NAME.part`` beside the path,
renamed over it once complete and removed when the write fails."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def whole_file(path: str | Path) -> Iterator[Path]:
    """Yield the temporary path ``.NAME.part`` beside ``path`` to write; when the block ends,
    rename it to ``path``. A write interrupted (an error, a full disk, Ctrl-C) leaves what was
    at ``path`` before and no temporary file; an ``OSError`` (a full disk) then names
    ``path``, the file the user asked for, not the temporary one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.part")
    try:
        yield tmp
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
