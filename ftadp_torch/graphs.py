"""Compiling the fused loop's graphs: the loop of steps (``torch.while_loop``, from
:data:`LOOP_SINCE`), the context a first call compiles in, and the code objects the
graphs are kept on (:func:`shared_code`: one per shape of run, shared by its loops)."""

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
    compile.  :func:`shared_code` gives the loops of one shape one copy (until it holds
    :data:`SHARED_GRAPHS` graphs) and each other shape its own."""
    f = getattr(fn, "__func__", fn)
    g = types.FunctionType(
        f.__code__.replace(), f.__globals__, f.__name__, f.__defaults__, f.__closure__
    )
    return types.MethodType(g, fn.__self__) if hasattr(fn, "__func__") else g


#: the most graphs kept on one shared code object (:func:`shared_code`) before the next
#: loop of that shape gets a fresh copy: below dynamo's ``recompile_limit`` (8), so a
#: graph that a loop's other constants (a plant's parameters, a delay) make anew always
#: compiles
SHARED_GRAPHS = 4
#: the most shapes whose shared code objects are kept (the oldest is forgotten first: its
#: graphs are freed with the last loop that runs them)
SHARED_KEYS = 64
_shared: dict[tuple, types.CodeType] = {}


def _graphs_on(code: types.CodeType) -> int | None:
    """How many compiled graphs dynamo keeps on ``code`` (``None`` where this torch does
    not say)."""
    try:
        from torch._C._dynamo.eval_frame import _debug_get_cache_entry_list
    except ImportError:  # pragma: no cover - another torch
        return None
    try:
        return len(_debug_get_cache_entry_list(code))
    except Exception:  # pragma: no cover - another torch
        return None


def shared_code(fn: Callable, key: tuple) -> Callable:
    """``fn`` on a code object shared by every call with the same ``fn`` code and
    ``key`` (the caller's: the shapes, dtypes, devices and strides of the run's tensors):
    dynamo keeps its graphs per code object, so a new loop of a shape already compiled in
    this process (a job of a sweep: another ``eps``, ``l1``, ``Q``, rate, whatever the
    steps read from tensors) runs the graph compiled for the first, after dynamo's guards
    (which check everything else the graph was specialised on) have passed.  A code
    object that holds :data:`SHARED_GRAPHS` graphs is retired for a new copy (the
    recompile limit, see :func:`own_code`); where this torch does not count them, a copy
    per call (:func:`own_code`)."""
    f = getattr(fn, "__func__", fn)
    k = (f.__code__, key)
    code = _shared.get(k)
    held = _graphs_on(f.__code__ if code is None else code)
    if held is None:
        return own_code(fn)
    if code is None or held >= SHARED_GRAPHS:
        _shared.pop(k, None)
        while len(_shared) >= SHARED_KEYS:
            _shared.pop(next(iter(_shared)))
        code = _shared[k] = f.__code__.replace()
    g = types.FunctionType(code, f.__globals__, f.__name__, f.__defaults__, f.__closure__)
    return types.MethodType(g, fn.__self__) if hasattr(fn, "__func__") else g


def loop_mode(compiled: bool, grads_inside: bool = False):
    """The autograd mode a loop's calls run in (a context manager): inference mode for
    eager steps (no autograd bookkeeping on their small tensors), ``no_grad`` where whole
    chunks run compiled (a graph is guarded on its inputs' dispatch keys, and the state
    an inference-mode step makes, inference tensors, would make it compile a second
    time) or where the step forms a gradient of its own inside (``grads_inside``: a
    trained basis's optimizer, under its own ``enable_grad``, which inference mode would
    not give).  The loop's state is changed in place only in the mode that made it (the
    loops' ``restart``)."""
    import torch

    return torch.no_grad() if compiled or grads_inside else torch.inference_mode()


def signature(*items) -> tuple:
    """A key for :func:`shared_code`: each tensor of ``items`` as its shape, dtype, device
    and strides (``None`` kept), anything else as itself (hashable)."""
    import torch

    return tuple(
        (tuple(t.shape), t.dtype, str(t.device), t.stride()) if isinstance(t, torch.Tensor) else t
        for t in items
    )


class Chunks:
    """``k`` steps as whole chunks of ``size`` steps, each one call of a compiled graph of
    the chunk, and the rest eagerly (the batch layout of
    :class:`~ftadp_torch.fused.FusedLoop` and :class:`~ftadp_torch.baseline_loop.
    BaselineLoop`).  ``chunk(j)`` is the eager function of ``j`` steps ``(n, x, *args) ->
    out`` (``out[0]`` the new state); the graph of ``chunk(size)`` is compiled on first
    use (on the code object :func:`shared_code` gives for ``key``) inside
    :func:`_compiling`; a compiler error there (raised before the graph runs) warns
    (``what`` says what runs instead), calls ``on_fallback(error)`` and runs every later
    chunk eagerly."""

    def __init__(
        self,
        chunk: Callable[[int], Callable],
        size: int,
        *,
        compile: bool,
        key: Callable[[], tuple],
        options: dict | None = None,
        what: str = "running eagerly",
        on_fallback: Callable[[Exception], None] | None = None,
    ) -> None:
        if int(size) < 1:
            raise ValueError(f"chunk must be >= 1 steps, got {size}")
        self.chunk, self.size, self.compile = chunk, int(size), bool(compile)
        self.key, self.options, self.what, self.on_fallback = key, options, what, on_fallback
        self.graph: Callable | None = None
        self.first = True  # the graph's first call (it compiles, or loads)

    def run(self, k: int, n, x, *args) -> tuple:
        """``k`` steps from grid index ``n`` (a 0-d tensor) and state ``x``: the last
        piece's outputs and ``n + k``."""
        whole = k // self.size if self.compile else 0
        out = None
        for _ in range(whole):
            out = self._whole(n, x, *args)
            x, n = out[0], n + self.size
        rest = k - whole * self.size
        if rest:
            out = self.chunk(rest)(n, x, *args)
            n = n + rest
        return out, n

    def _whole(self, n, x, *args):
        if not self.compile:  # (fallen back on an earlier chunk of this call)
            return self.chunk(self.size)(n, x, *args)
        if self.graph is None:
            import torch

            self.graph = torch.compile(
                shared_code(self.chunk(self.size), self.key()),
                fullgraph=True,
                dynamic=False,
                options=self.options,
            )
        if not self.first:
            return self.graph(n, x, *args)
        try:
            with _compiling():
                out = self.graph(n, x, *args)
        except Exception as e:  # a compiler error is raised before the graph runs
            warnings.warn(
                f"torch.compile failed ({type(e).__name__}: {str(e)[:200]}); {self.what}",
                stacklevel=4,
            )
            self.compile = False
            if self.on_fallback is not None:
                self.on_fallback(e)
            return self.chunk(self.size)(n, x, *args)
        self.first = False
        return out
