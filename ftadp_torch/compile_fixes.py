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
that plans subgraphs correctly, it changes nothing; nor on a torch before
:data:`VERIFIED_SINCE` (2.13, the first whose generated code these fixes were checked
against: torch 2.6 names the same internals, but its subgraph buffers and loop code
differ, and the fixed wrapper's code does not build there).  The on-disk cache keys a
graph by its code and the compiler's settings, not by this fix: a graph cached before it
loads without it (clear the cache, ``/tmp/torchinductor_$USER``, to recompile).

:func:`loop_buffers_on_stack` goes further for a loop graph: the wrapper that inductor
keeps for ahead-of-time models (``CppWrapperCpuArrayRef``, chosen once per process at the
first compile) can hold a graph's temporary buffers in stack arrays instead of allocating
tensors; in a loop body that removes, at every iteration, the allocation and freeing of
each temporary and of its tensor handle.  Used as torch ships it on a loop it fails to
build (a buffer on the stack moved into the loop's carried values, which are tensors), so
the fix's wrapper keeps the body's and condition's outputs off the stack, and the graph
compiles with :data:`STACK_OPTIONS` (no buffer handed on to another, so none of the
stack's becomes a carried value).  The temporaries of a graph go on the stack only while
they total at most :data:`STACK_BYTES`; beyond that the same wrapper allocates them.  The
kernels are the same: the same numbers, bit for bit; a rows step of 16 / 64 / 128 / 256
robots took 22 / 50 / 86 / 161 instead of 33 / 63 / 100 / 175 us (one thread, calls of 100
steps, a 2-core AMD EPYC).  The same wrapper also has the loop's condition and body read
their inputs through borrowed handles (:data:`_BORROW_TYPE`) where torch copies each of
them (23 here) into a new tensor handle twice per iteration: 20.1 / 84.9 / 156.2 instead
of 22.3 / 86.3 / 159.2 us at 16 / 128 / 256 robots (same machine and calls).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import os
import threading
import warnings
from collections.abc import Callable, Iterator

import torch

_lock = threading.Lock()
_users: collections.Counter = collections.Counter()  # the users of each patch now
_saved: dict = {}
_stack_saved: dict = {}

#: inductor settings of a graph compiled under :func:`loop_buffers_on_stack`: stack
#: arrays for the temporaries, and no buffer handed on to another (a stack array must
#: not become a carried value of the loop)
STACK_OPTIONS = {
    "aot_inductor.allow_stack_allocation": True,
    "allow_buffer_reuse": False,
    "inplace_buffers": False,
}
#: the most bytes of temporaries a graph keeps on the stack (a rows loop needs about
#: 650 bytes per robot: up to ~800 robots per shard; on Linux a thread's stack is the
#: process's stack limit, ``ulimit -s``, 8 MiB by default)
STACK_BYTES = 512 * 1024


#: the first torch whose inductor wrapper these fixes are checked against (the tests of
#: ``tests/test_compile_fixes.py`` passed on 2.13.0 and 2.14.1); before it they do nothing
VERIFIED_SINCE = (2, 13)
#: the first torch they were not checked against: from it on they stay off (and say so
#: once), since they patch inductor internals that a release may change
VERIFIED_BELOW = (2, 15)
#: the environment variable that turns the fixes off (``0``, ``off``, ``false``, ``no``);
#: the trainer's key is ``trainer.compile_fixes``
ENV = "FTADP_COMPILE_FIXES"

_switch: list[bool] = []  # the innermost :func:`switched` setting, if any
_said: set[str] = set()


def torch_at_least(release: tuple[int, int], version: str | None = None) -> bool:
    """Whether torch (or ``version``, a torch version string) is ``release`` or later; a
    version string of another form counts as not (it is not one that was checked)."""
    parts = (version or torch.__version__).split("+")[0].split(".")[:2]
    try:
        return tuple(int(v) for v in parts) >= tuple(release)
    except ValueError:
        return False


def verified(version: str | None = None) -> bool:
    """Whether this torch (``version``: torch's, by default) is in the verified range,
    :data:`VERIFIED_SINCE` <= version < :data:`VERIFIED_BELOW`."""
    return torch_at_least(VERIFIED_SINCE, version) and not torch_at_least(VERIFIED_BELOW, version)


def _env_off() -> bool:
    return os.environ.get(ENV, "1").strip().lower() in ("0", "off", "false", "no")


@contextlib.contextmanager
def switched(on: bool) -> Iterator[None]:
    """While active, the fixes are on (``True``: where the torch is verified and the
    environment variable does not turn them off) or off (``False``); the trainer runs a
    job inside ``switched(trainer.compile_fixes)``."""
    _switch.append(bool(on))
    try:
        yield
    finally:
        _switch.pop()


def active(version: str | None = None) -> bool:
    """Whether the fixes apply now: the torch in the verified range, not turned off by
    :data:`ENV` nor by :func:`switched`.  A torch beyond the range says so once."""
    if (_switch and not _switch[-1]) or _env_off():
        return False
    if verified(version):
        return True
    v = version or torch.__version__
    if torch_at_least(VERIFIED_BELOW, version) and v not in _said:
        _said.add(v)
        warnings.warn(
            f"torch {v} is newer than the compiler fixes were verified on "
            f"({'.'.join(map(str, VERIFIED_SINCE))} to below "
            f"{'.'.join(map(str, VERIFIED_BELOW))}): they stay off (ftadp_torch.compile_fixes)",
            RuntimeWarning,
            stacklevel=3,
        )
    return False


@contextlib.contextmanager
def scoped_patch(key: str, apply: Callable[[], None], undo: Callable[[], None]) -> Iterator[None]:
    """``apply()`` as the first of nested or concurrent users of the patch ``key`` enters,
    ``undo()`` as the last one leaves (thread-safe): what torch does is changed only
    while one of this library's graphs compiles.  The patches here and in
    :mod:`ftadp_torch.compile_cache` go through it."""
    with _lock:
        if _users[key] == 0:
            apply()
        _users[key] += 1
    try:
        yield
    finally:
        with _lock:
            _users[key] -= 1
            if _users[key] == 0:
                undo()


def _wrapper_codegen():
    """``(PythonWrapperCodegen, EnterSubgraphLine, V)`` or ``None`` where torch lacks them
    (or is outside the verified range, or turned off: :func:`active`)."""
    if not active():
        return None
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
    found = _wrapper_codegen()
    if found is None:
        yield
        return
    cls, enter_line, V = found

    def apply() -> None:
        _saved["plan"] = cls.memory_plan_reuse
        cls.memory_plan_reuse = _planning_with_subgraph_removals(_saved["plan"], enter_line, V)

    def undo() -> None:
        cls.memory_plan_reuse = _saved.pop("plan")

    with scoped_patch("plan", apply, undo):
        yield


def _array_ref_codegen():
    """``(common, array_ref module, EnterSubgraphLine, V)`` or ``None`` where torch lacks
    the internals :func:`loop_buffers_on_stack` works on (or is outside the verified
    range, or turned off: :func:`active`)."""
    if not active():
        return None
    try:
        from torch._inductor import config
        from torch._inductor.codegen import common
        from torch._inductor.codegen import cpp_wrapper_cpu_array_ref as aref
        from torch._inductor.codegen.wrapper import EnterSubgraphLine
        from torch._inductor.virtualized import V
    except ImportError:
        return None
    cls = getattr(aref, "CppWrapperCpuArrayRef", None)
    needed = (
        hasattr(config, "aot_inductor") and hasattr(config.aot_inductor, "allow_stack_allocation"),
        hasattr(config, "allow_buffer_reuse") and hasattr(config, "inplace_buffers"),
        hasattr(common, "device_codegens"),
        hasattr(common, "init_backend_registration"),
        hasattr(aref, "MAX_STACK_ALLOCATION_SIZE"),
        cls is not None and hasattr(cls, "can_stack_allocate_buffer"),
        cls is not None and hasattr(cls, "memory_plan_reuse"),
    )
    if not all(needed):
        return None
    return common, aref, EnterSubgraphLine, V


def _loop_stack_wrapper(aref, EnterSubgraphLine, V):
    """The array-ref wrapper with the loop's carried values off the stack and the unused
    buffers of its subgraphs dropped (as :func:`loop_buffers_dropped` does)."""
    from torch._inductor import ir

    base = aref.CppWrapperCpuArrayRef
    plan = _planning_with_subgraph_removals(base.memory_plan_reuse, EnterSubgraphLine, V)

    class LoopStackWrapper(base):
        @staticmethod
        def create(*args, **kwargs):  # (torch's makes its own class, not a subclass)
            return LoopStackWrapper()

        def memory_plan_reuse(self):
            self._loop_outputs = {
                name
                for line in self.lines
                if isinstance(line, EnterSubgraphLine)
                for name in line.graph.get_output_names()
            }
            return plan(self)

        def can_stack_allocate_buffer(self, buffer):
            if buffer.get_name() in getattr(self, "_loop_outputs", ()):
                return False
            return super().can_stack_allocate_buffer(buffer)

        def codegen_while_loop(self, while_loop, *args, **kwargs):  # (torch's own arguments)
            self._borrowing = f"{_BORROW_NAME}_{while_loop.get_name()}"  # one per loop
            self.writeline(_BORROW_TYPE.format(name=self._borrowing))
            try:
                return super().codegen_while_loop(while_loop, *args, **kwargs)
            finally:
                self._borrowing = None

        def codegen_subgraph_prefix(self, subgraph, outer_inputs, outer_outputs):
            if not getattr(self, "_borrowing", None):
                return super().codegen_subgraph_prefix(subgraph, outer_inputs, outer_outputs)
            assert len(subgraph.graph.graph_inputs) == len(outer_inputs)
            for (inner, value), outer in zip(subgraph.graph.graph_inputs.items(), outer_inputs):
                if isinstance(value, ir.TensorBox):
                    self.writeline(f"RAIIAtenTensorHandle {inner}_owned;")
                    self.writeline(
                        _BORROW_INPUT.format(name=self._borrowing, inner=inner, outer=outer)
                    )

    return LoopStackWrapper


#: the C++ type of a loop subgraph's input under :func:`loop_buffers_on_stack`: the
#: outer handle borrowed (a pointer), where torch copies it into a new tensor handle for
#: each input of the condition and of the body at every iteration (46 allocations and
#: freeings a rows step); the subgraph reads it as a handle and ``reset()`` at its last
#: use forgets it.  The borrowed handle outlives the subgraph: the outer carried values
#: are replaced only after the body, and torch's ``while_loop`` refuses a body that
#: returns an input (so none is moved into a carried value).  An input that is a view
#: made for the call (``reinterpret_tensor_wrapper`` of an outer tensor: a transposed
#: input, ``R.T``, read in the body) is a temporary handle: the subgraph takes it over
#: (borrowing it would leave a dangling handle once the expression ends: the loop read
#: freed memory and crashed, ``tests/test_compile_fixes.py``).  Anything else a subgraph
#: might do with it fails to build (then the loop compiles one step per call).  An input
#: held in a stack array gets its own handle, as torch does.
_BORROW_NAME = "FtadpBorrowedHandle"
_BORROW_TYPE = (
    "struct {name} {{ AtenTensorHandle h; operator AtenTensorHandle() const {{ return h; }} "
    "AtenTensorHandle get() const {{ return h; }} void reset() {{ h = nullptr; }} }};"
)
_BORROW_INPUT = (
    "{name} {inner}{{[&](auto&& _t) -> AtenTensorHandle {{ "
    "if constexpr (::torch::aot_inductor::is_arrayref_tensor_type_v"
    "<std::decay_t<decltype(_t)>>) {{ "
    "AtenTensorHandle h; AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_assign_tensors_out("
    "borrow_arrayref_tensor_as_tensor(_t), &h)); {inner}_owned = RAIIAtenTensorHandle(h); "
    "return h; }} else if constexpr (std::is_rvalue_reference_v<decltype(_t)> && "
    "std::is_same_v<std::decay_t<decltype(_t)>, RAIIAtenTensorHandle>) {{ "
    "{inner}_owned = std::move(_t); return {inner}_owned.get(); }} "
    "else {{ return _t.get(); }} }}({outer})}};"
)


def stack_supported() -> bool:
    """Whether this torch has what :func:`loop_buffers_on_stack` works on (else a graph
    must not be compiled with :data:`STACK_OPTIONS`: torch's own array-ref wrapper does
    not build a loop)."""
    return _array_ref_codegen() is not None


@contextlib.contextmanager
def loop_buffers_on_stack() -> Iterator[None]:
    """While active, a CPU graph compiled with the C++ wrapper and :data:`STACK_OPTIONS`
    keeps its temporaries (up to :data:`STACK_BYTES`) in stack arrays, a loop's carried
    values excepted (see the module's docstring).  Re-entrant and thread-safe; restores
    torch's own wrapper when the last user leaves.  On a torch without these internals
    (:func:`stack_supported` false) it changes nothing."""
    found = _array_ref_codegen()
    if found is None:
        yield
        return
    common, aref, enter_line, V = found
    common.init_backend_registration()

    def apply() -> None:
        cpu = common.device_codegens["cpu"]
        _stack_saved["cpu"], _stack_saved["max"] = cpu, aref.MAX_STACK_ALLOCATION_SIZE
        wrapper = _loop_stack_wrapper(aref, enter_line, V)
        common.device_codegens["cpu"] = dataclasses.replace(cpu, cpp_wrapper_codegen=wrapper)
        aref.MAX_STACK_ALLOCATION_SIZE = STACK_BYTES

    def undo() -> None:
        common.device_codegens["cpu"] = _stack_saved.pop("cpu")
        aref.MAX_STACK_ALLOCATION_SIZE = _stack_saved.pop("max")

    with scoped_patch("stack", apply, undo):
        yield
