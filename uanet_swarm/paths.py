"""Output paths checked before any work, so a long run never fails at its last write."""

from __future__ import annotations

import os
from pathlib import Path


def writable_path(path: str | Path) -> Path:
    """``path`` as a ``Path`` once it is known to be writable: missing parent folders are
    made, and an error naming the path is raised if it is a folder, a file stands where a
    folder should be, or it cannot be opened for writing (checked by opening it)."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"output path {str(path)!r} is a directory")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise NotADirectoryError(f"output path {str(path)!r}: a file stands where its "
                                 "folder should be") from None
    existed = path.exists()
    try:
        with open(path, "a"):
            pass
    except OSError as err:
        raise PermissionError(f"cannot write output path {str(path)!r}: {err}") from err
    if not existed:
        os.remove(path)
    return path
