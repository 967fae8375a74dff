"""A warm start of the compiled loop: what a process spends before it runs a cached graph.

With a warm on-disk cache, the compiled loop of steps (:class:`ftadp_torch.fused.FusedLoop`,
robots-innermost layout on a CPU) still cost a new process 6.4 s before its first step
(torch 2.13, a 2-core Intel Xeon, the default run; ``torch._dynamo.utils.compile_times``):
1.8 s tracing the Python step (Dynamo), 4.5 s in AOTAutograd and inductor, of which

* 1.7 s checking which vector instruction sets the C++ compiler and the CPU support: at
  the first compile of every process, inductor builds (cached) and then loads each
  candidate's test library in a new Python interpreter (``VecISA._probe_load``), a dozen
  interpreter starts;
* 1.4 s re-tracing the graph through AOTAutograd: its cache (``autograd_cache``) is
  bypassed for any graph holding a ``while_loop`` ("Unsupported call_function target
  while_loop"), though the key it hashes already holds the loop's body and condition
  graphs (a ``GraphModule`` pickles with its submodules, their code included).

:func:`warm_start` removes both while one of this library's graphs compiles: a probe that
loaded once is remembered beside its library (a file named for the library and the CPU's
flags, so a cache shared by machines of other CPUs probes again), and ``while_loop`` is
marked cacheable (``torch._inductor.config.unsafe_marked_cacheable_functions``, keyed by the
torch version).  Measured the same way (a 2-core Intel Xeon): 3.6 s instead of 6.4 s in
Dynamo's ``_compile.compile_inner`` (1.8-2.5 s of it the tracing that remains); the
trainer's ``warmup_s`` 3.2 s instead of 7.0 s.  The marker changes the compiler's
settings, so a graph cached before it compiles once more.

The same scope as :mod:`ftadp_torch.compile_fixes`: only in its verified torch range and
not turned off (:func:`ftadp_torch.compile_fixes.active`); elsewhere it changes nothing.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections.abc import Iterator

import torch

from .compile_fixes import active, scoped_patch

_saved: dict = {}

#: the higher-order operator marked cacheable for AOTAutograd while a graph compiles
WHILE_LOOP = "torch.ops.higher_order.while_loop"


def _cpu_flags() -> str:
    """A short hash of the CPU's model and flags (``/proc/cpuinfo``; ``""`` elsewhere)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            lines = [
                ln for ln in f if ln.startswith(("flags", "model name", "Features", "CPU part"))
            ]
    except OSError:
        return ""
    return hashlib.sha256("".join(sorted(set(lines))).encode()).hexdigest()[:16]


def probe_marker(library: str) -> str:
    """The file that says ``library`` (a built test library of one instruction set)
    loaded on this CPU."""
    return f"{library}.loads-{_cpu_flags()}"


def _remembered(probe):
    def _probe_load(self, output_path: str) -> bool:
        marker = probe_marker(output_path)
        if os.path.isfile(marker) and os.path.isfile(output_path):
            return True
        ok = probe(self, output_path)
        if ok:
            with contextlib.suppress(OSError):
                open(marker, "w").close()
        return ok

    return _probe_load


def _vec_isa():
    try:
        from torch._inductor.cpu_vec_isa import VecISA
    except ImportError:  # pragma: no cover - a torch without these internals
        return None
    return VecISA if hasattr(VecISA, "_probe_load") else None


@contextlib.contextmanager
def warm_start() -> Iterator[None]:
    """While active (and :func:`~ftadp_torch.compile_fixes.active`): instruction-set
    probes remembered on disk, ``while_loop`` graphs cached by AOTAutograd (see the
    module's docstring).  Re-entrant and thread-safe; torch's own behaviour is restored
    when the last user leaves."""
    if not active():
        yield
        return
    import torch._inductor.config as inductor_config

    isa = _vec_isa()

    def apply() -> None:
        if isa is not None:
            _saved["probe"] = isa._probe_load
            isa._probe_load = _remembered(_saved["probe"])
        marked = dict(inductor_config.unsafe_marked_cacheable_functions)
        _saved["marked"] = inductor_config.unsafe_marked_cacheable_functions
        marked.setdefault(WHILE_LOOP, torch.__version__)
        inductor_config.unsafe_marked_cacheable_functions = marked

    def undo() -> None:
        if "probe" in _saved:
            isa._probe_load = _saved.pop("probe")
        inductor_config.unsafe_marked_cacheable_functions = _saved.pop("marked")

    with scoped_patch("warm_start", apply, undo):
        yield
