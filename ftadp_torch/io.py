"""Atomic file writes: a crash at any moment leaves the previous file whole."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch


def _atomic(path: Path, write) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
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
