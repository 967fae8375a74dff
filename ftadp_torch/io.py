"""Atomic file writes: a crash at any moment leaves the previous file whole.

A file is written to a temporary name beside it, flushed and fsynced, renamed over the
target, then the folder is fsynced so the rename itself survives a power loss.  Its mode
is what ``open`` would give it: ``0666`` less the process's umask (``0644`` under the
usual ``022``), so the others of a shared cluster can read a run's outputs.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch


def _umask() -> int:
    mask = os.umask(0)  # the only portable read of the umask is to set it
    os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:  # a platform without directory handles (Windows)
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on a folder; the rename is still atomic
    finally:
        os.close(fd)


def _atomic(path: Path, write) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_json(path: Path | str, obj: Any) -> None:
    data = json.dumps(obj, indent=2, sort_keys=False, allow_nan=False).encode()
    _atomic(Path(path), lambda f: f.write(data + b"\n"))


def save_torch(path: Path | str, obj: Any) -> None:
    _atomic(Path(path), lambda f: torch.save(obj, f))


def save_npz(path: Path | str, **arrays: np.ndarray) -> None:
    _atomic(Path(path), lambda f: np.savez_compressed(f, **arrays))
