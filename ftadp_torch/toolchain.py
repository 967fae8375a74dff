"""Whether this machine can run ``torch.compile``'s code: on a CPU inductor builds C++
against Python's headers (a C++ compiler and ``Python.h``), on a GPU it generates Triton
kernels.  :func:`compiler_missing` says what is missing (``None`` when nothing is);
:func:`compile_pays` is ``trainer.backend=auto``'s rule of when compiling pays;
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


def compile_pays(min_steps: int, device_type: str, steps: int) -> bool:
    """Whether ``trainer.backend=auto`` compiles a loop that would otherwise run ``steps``
    steps of the eager fused step: on a CPU with a C++ compiler, where they reach
    ``min_steps`` (``trainer.compile_min_steps``, 30000 by default: about 25 s of the
    eager fused step on a 2-core CPU, as long as a compilation on a cold cache there).
    On a GPU ``auto`` keeps the eager fused step.  The one rule of the trainer's run
    (its steps and its value check's) and of the policy evaluator
    (:class:`~ftadp_torch.class_optimum.Population`: its calls times its steps)."""
    if device_type != "cpu" or compiler_missing("cpu") is not None:
        return False
    return int(steps) >= int(min_steps)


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
