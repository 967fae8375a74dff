"""Compiling the fused loop's graphs: the loop of steps (``torch.while_loop``, from
:data:`LOOP_SINCE`), the context a first call compiles in, and a code object per loop."""

from __future__ import annotations

import contextlib
import types
import warnings
from collections.abc import Callable

from .compile_cache import warm_start
from .compile_fixes import loop_buffers_dropped, loop_buffers_on_stack, torch_at_least

#: the first torch whose compiled loop of steps (``while_loop``, the stores updated in
#: place) was checked to equal the generic loop (``tests/test_fused.py`` on 2.13.0 and
#: 2.14.1); torch 2.6 compiles the same loop but loses the body's in-place writes (its
#: states do not advance), so before this release the rows layout runs one graph per step
LOOP_SINCE = (2, 13)
try:  # a loop of steps inside one compiled graph
    from torch._higher_order_ops.while_loop import while_loop
except ImportError:  # pragma: no cover - older torch: one graph per step
    while_loop = None
if not torch_at_least(LOOP_SINCE):  # pragma: no cover - older torch: one graph per step
    while_loop = None


@contextlib.contextmanager
def _compiling(loop: bool = False):
    """Silence the deprecation notices that the compiler's own lowerings raise while it
    compiles (``torch._prims_common.check``: about torch internals, not this code), and
    keep the compiled loop of steps from allocating buffers that none of its kernels uses
    (:func:`~ftadp_torch.compile_fixes.loop_buffers_dropped`); for the CPU loop of steps
    (``loop``, compiled with :data:`~ftadp_torch.compile_fixes.STACK_OPTIONS`) its
    temporaries go in stack arrays
    (:func:`~ftadp_torch.compile_fixes.loop_buffers_on_stack`); a warm cache loads without
    the per-process probes and re-tracing (:func:`~ftadp_torch.compile_cache.warm_start`)."""
    stack = loop_buffers_on_stack() if loop else contextlib.nullcontext()
    with warnings.catch_warnings(), loop_buffers_dropped(), stack, warm_start():
        warnings.filterwarnings("ignore", message=".*_prims_common.check", category=FutureWarning)
        yield


def own_code(fn: Callable) -> Callable:
    """``fn`` (a function or a bound method) with a code object of its own.  Dynamo keeps
    the graphs it compiled per code object and allows ``recompile_limit`` (8) of them: with
    one shared ``_step_rows``, the ninth loop of another shape in a process would fail to
    compile.  A copy per :class:`FusedLoop` gives each its own graphs, freed with it."""
    f = getattr(fn, "__func__", fn)
    g = types.FunctionType(
        f.__code__.replace(), f.__globals__, f.__name__, f.__defaults__, f.__closure__
    )
    return types.MethodType(g, fn.__self__) if hasattr(fn, "__func__") else g
