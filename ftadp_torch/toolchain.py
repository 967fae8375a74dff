"""Whether this machine can run ``torch.compile``'s code: on a CPU inductor builds C++
against Python's headers (a C++ compiler and ``Python.h``), on a GPU it generates Triton
kernels.  :func:`compiler_missing` says what is missing (``None`` when nothing is);
:func:`warn_once` tells the user once per process that the compiled backend runs its
eager step instead."""

from __future__ import annotations

import functools
import os
import sysconfig
import warnings


@functools.cache
def compiler_missing(device_type: str = "cpu") -> str | None:
    """The reason ``torch.compile`` cannot build for ``device_type`` here, or ``None``."""
    if device_type == "cuda":
        try:
            import triton  # noqa: F401
        except ImportError:
            return "Triton is not installed (torch.compile's GPU code generator)"
        return None
    try:
        from torch._inductor.cpp_builder import get_cpp_compiler

        get_cpp_compiler()  # inductor's own search (config.cpp.cxx, $CXX)
    except Exception as e:  # no compiler on the search path
        return f"no C++ compiler for torch.compile ({type(e).__name__}: {str(e)[:120]})"
    include = sysconfig.get_paths().get("include") or ""
    if not os.path.exists(os.path.join(include, "Python.h")):
        return f"Python's headers are missing (no Python.h in {include or 'an include folder'})"
    return None


_warned: set[str] = set()


def warn_once(reason: str) -> None:
    """One warning per reason and process: the compiled backend runs the eager step."""
    if reason in _warned:
        return
    _warned.add(reason)
    warnings.warn(
        f"trainer.backend=compiled: {reason}; running the fused step eagerly instead",
        RuntimeWarning,
        stacklevel=3,
    )
