"""A scoped workaround for a defect of torch's compiler that costs the compiled loop of
steps (:class:`ftadp_torch.fused.FusedLoop`, robots-innermost layout) time at every step.

The defect (inductor's C++ wrapper, torch 2.13): a ``torch.while_loop`` body is generated
inline in the wrapper, and the wrapper's memory planning (``memory_plan_reuse``) drops the
allocation of a buffer only when the *outer* graph lists it as removed.  The buffers that
the body's own kernels keep in registers are listed as removed by the body's graph, so the
wrapper still allocates (and frees) each of them at every iteration, though no kernel reads
or writes them.  In the rows step that was 41 of its 61 allocations per step; without them
a step takes 34 instead of 58 us at 16 robots and 172 instead of 200 us at 256 (a 2-core
AMD EPYC, calls of 100 steps).

:func:`loop_buffers_dropped` makes the planning see the removed buffers of the inlined
subgraphs too, only while it is active (the compile of one of this library's graphs).
Subgraph buffers carry their graph's name (``while_loop_body_graph_0_buf7``), so a name
never stands for a buffer of another graph.  On a torch without these internals, or one
that plans subgraphs correctly, it changes nothing.  The on-disk cache keys a graph by its
code and the compiler's settings, not by this fix: a graph cached before it loads without it
(clear the cache, ``/tmp/torchinductor_$USER``, to recompile).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

_lock = threading.Lock()
_depth = 0
_saved: dict = {}


def _wrapper_codegen():
    """``(PythonWrapperCodegen, EnterSubgraphLine, V)`` or ``None`` where torch lacks them."""
    try:
        from torch._inductor.codegen.wrapper import EnterSubgraphLine, PythonWrapperCodegen
        from torch._inductor.virtualized import V
    except ImportError:
        return None
    if not hasattr(PythonWrapperCodegen, "memory_plan_reuse"):
        return None
    return PythonWrapperCodegen, EnterSubgraphLine, V


def _planning_with_subgraph_removals(plan, EnterSubgraphLine, V):
    def memory_plan_reuse(self):
        outer = V.graph.removed_buffers
        extra = []
        for line in self.lines:
            if isinstance(line, EnterSubgraphLine):
                removed = getattr(line.graph, "removed_buffers", ())
                extra.extend(n for n in removed if n not in outer and n not in extra)
        for name in extra:
            outer.add(name)
        try:
            return plan(self)
        finally:  # the outer graph's own list as it was
            for name in extra:
                outer.discard(name)

    return memory_plan_reuse


@contextlib.contextmanager
def loop_buffers_dropped() -> Iterator[None]:
    """While active, inductor's wrapper does not allocate the buffers that the kernels of
    an inlined ``while_loop``/``cond`` subgraph keep local (see the module's docstring).
    Re-entrant and thread-safe; restores torch's own planning when the last user leaves."""
    global _depth
    found = _wrapper_codegen()
    if found is None:
        yield
        return
    cls, enter_line, V = found
    with _lock:
        if _depth == 0:
            _saved["plan"] = cls.memory_plan_reuse
            cls.memory_plan_reuse = _planning_with_subgraph_removals(_saved["plan"], enter_line, V)
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                cls.memory_plan_reuse = _saved.pop("plan")
