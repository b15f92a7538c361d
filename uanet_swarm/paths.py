"""Output paths checked before any work, so a long run never fails at its last write."""

from __future__ import annotations

import os
from pathlib import Path


def writable_path(path: str | Path) -> Path:
    """``path`` as a ``Path`` once it is known to be writable: missing parent folders are
    made (nothing else is left on disk), and an error naming the path is raised if
    it is a folder, a file stands where a folder should be, or it cannot be written."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"output path {str(path)!r} is a directory")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise NotADirectoryError(f"output path {str(path)!r}: a file stands where its "
                                 "folder should be") from None
    target = path.resolve()  # a symlink's target, even a dangling one
    if target.is_dir():
        raise IsADirectoryError(f"output path {str(path)!r} leads to a directory")
    existed = target.exists()
    try:  # opened as the real write will open it; a file made for the test is removed
        with open(target, "a"):
            pass
    except OSError as err:
        raise PermissionError(f"cannot write output path {str(path)!r}: {err}") from err
    if not existed:
        os.remove(target)
    return path
