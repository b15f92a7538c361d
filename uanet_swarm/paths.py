"""Output paths checked before any work, so a long run never fails at its last write,
files replaced atomically, so a crash mid-write never corrupts the last good one, strict
JSON, and the host a result file was made on."""

from __future__ import annotations

import json
import math
import os
import platform
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

#: The folders :func:`writable_path` made inside :func:`folders_removed_on_error` blocks
#: (kept only while one runs: ``_WATCHING`` counts them).
_MADE_FOLDERS: list[Path] = []
_WATCHING = [0]


def writable_path(path: str | Path) -> Path:
    """``path`` as a ``Path`` once it is known to be writable: missing parent folders are
    made (nothing else is left on disk; inside :func:`folders_removed_on_error` they are
    removed again if the block fails), and an error naming the path is raised if it is a
    folder, a file stands where a folder should be, or it cannot be written."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"output path {str(path)!r} is a directory")
    missing = _missing_folders(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise NotADirectoryError(f"output path {str(path)!r}: a file stands where its "
                                 "folder should be") from None
    if _WATCHING[0]:
        _MADE_FOLDERS.extend(missing)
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


def _missing_folders(path: Path) -> list[Path]:
    """The real folders (symlinks and ".." resolved) above ``path`` that do not exist
    yet, deepest first."""
    return sorted({q.resolve() for q in (path.parent, *path.parent.parents)
                   if not q.resolve().exists()}, key=lambda q: len(q.parts), reverse=True)


@contextmanager
def folders_removed_on_error() -> Iterator[None]:
    """On an error or Ctrl-C in the block, remove the folders :func:`writable_path` made
    in it that are still empty, deepest first (then re-raise): the CLI runs each command
    so, and a command refused or stopped after it checked its outputs leaves no empty
    folder behind."""
    start = len(_MADE_FOLDERS)
    _WATCHING[0] += 1
    try:
        yield
    except BaseException:
        made = _MADE_FOLDERS[start:]
        for folder in sorted(set(made), key=lambda q: len(q.parts), reverse=True):
            try:
                folder.rmdir()  # only if still empty
            except OSError:
                pass
        raise
    finally:
        _WATCHING[0] -= 1
        del _MADE_FOLDERS[start:]


@contextmanager
def atomic_write(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` to write; once the block ends without an
    error it is flushed to disk and renamed onto ``path`` (``os.replace``, then the folder
    is synced). On an error it is removed and ``path`` keeps its previous content. A
    symlink stays a symlink: its target is what gets replaced."""
    path = Path(path).resolve()
    # the suffix stays last: writers that pick a format by it (ffmpeg, numpy) still can
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        _sync_folder(path.parent)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextmanager
def output_file(path: str | Path) -> Iterator[Path]:
    """:func:`writable_path` and :func:`atomic_write` together, for a file written over a
    long run: on an error ``path`` keeps its previous content, and the folders made for it
    are removed again (if still empty)."""
    with folders_removed_on_error():
        writable_path(path)
        with atomic_write(path) as tmp:
            yield tmp


def _sync_folder(folder: Path) -> None:
    try:  # makes the rename itself durable; not possible on every platform (Windows)
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def strict_json(value: Any, **kwargs: Any) -> str:
    """``json.dumps(value)`` with NaN and infinities as ``null``: strict JSON, which jq
    and JavaScript read (Python's ``NaN`` token is not JSON)."""
    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    return json.dumps(clean(value), allow_nan=False, **kwargs)


#: CPU features that change which kernels torch (ATen, oneDNN) runs, hence the last bits
#: of a training run (docs/dvin.md, the ``dvin-tf`` rerun).
_CPU_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "avx512_fp16", "amx_tile")


def platform_info() -> dict[str, Any]:
    """The host a result was made on, for the files that record one (weights, training
    checkpoints, ``compare`` JSON): Python, numpy, the CPU (model, cores, the kernel-choosing
    features of ``_CPU_FLAGS``; None where unknown) and torch's version, ATen CPU
    capability and threads (None if the run never imported torch). Two records that
    differ explain timings that differ and, by the kernels torch picks, training runs
    that differ in their last bits."""
    import numpy as np

    info: dict[str, Any] = {"python": platform.python_version(), "numpy": np.__version__,
                            "machine": platform.machine(), "cpu": platform.processor(),
                            "cpu_count": os.cpu_count(), "cpu_flags": None}
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            lines = f.read().splitlines()
    except OSError:
        lines = []
    fields: dict[str, str] = {}  # the first CPU's "key : value" lines
    for line in lines:
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    if "model name" in fields:
        info["cpu"] = fields["model name"]
    if "flags" in fields:
        present = set(fields["flags"].split())
        info["cpu_flags"] = [f for f in _CPU_FLAGS if f in present]
    torch = sys.modules.get("torch")  # None (not used) for a run that never imported it
    info.update(torch=torch and torch.__version__,
                torch_cpu_capability=torch and torch.backends.cpu.get_cpu_capability(),
                torch_threads=torch and torch.get_num_threads())
    return info
