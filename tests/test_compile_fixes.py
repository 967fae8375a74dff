"""The compiler workarounds of ``ftadp_torch.compile_fixes``: a compiled ``while_loop``
allocates only the buffers its kernels use, or with its temporaries on the stack only its
carried values; it computes the same numbers, and torch's own planning and wrapper are
back once the last user leaves."""

from __future__ import annotations

import contextlib
import re
import warnings

import pytest
import torch

from ftadp_torch import compile_fixes
from ftadp_torch.compile_fixes import STACK_OPTIONS, loop_buffers_dropped, loop_buffers_on_stack

try:  # torch's own (the library's fused.while_loop is None before fused.LOOP_SINCE)
    from torch._higher_order_ops.while_loop import while_loop
except ImportError:
    while_loop = None

pytestmark = [
    pytest.mark.skipif(while_loop is None, reason="torch without while_loop"),
    pytest.mark.compiler,
]
#: the fixes' effects, where they apply (the torch of CI and later); before it they must do
#: nothing (``test_the_fixes_leave_an_older_torch_alone``)
applies = pytest.mark.skipif(
    not compile_fixes.verified(),
    reason="the fixes apply from torch " + ".".join(map(str, compile_fixes.VERIFIED_SINCE)),
)


def _loop(n, stop, x, w):
    """A rows-style body like the rows step's: products of rows read by several sums, so
    the body's kernel keeps some of them local (its graph lists them as removed)."""

    def body(i, x):
        r = x.unbind(0)
        g = [r[k % 3] * (k + 1.0) + r[(k + 1) % 3] for k in range(4)]
        p = [g[a] * g[b] for a in range(4) for b in range(a, 4)]
        wr = w.unbind(0)
        s = [sum(p[j] * wr[(j + k) % 3] for j in range(len(p))) for k in range(3)]
        t = [torch.tanh(q) for q in s]
        return i + 1, torch.stack([r[k] + t[k] * g[k] + t[(k + 1) % 3] * p[k] for k in range(3)])

    return while_loop(lambda i, x: i < stop, body, (n, x))


def _loop_with_temporary(n, stop, x, w):
    """A body with a temporary that must be stored: a stacked ``[3, B]`` tensor (on a CPU
    torch always writes a stack out) read across its rows, as the rows step's ``psi``."""

    def body(i, x):
        r = x.unbind(0)
        t = torch.stack([torch.tanh(r[k] * w[k] + r[(k + 1) % 3]) for k in range(3)])
        m = t.amax(0)
        return i + 1, torch.stack([r[k] + 0.1 * m * t[(k + 2) % 3] for k in range(3)])

    return while_loop(lambda i, x: i < stop, body, (n, x))


def _compiled_body(fix: bool, stack: bool = False, loop=_loop):
    """Compile ``_loop`` afresh (no cache) with the C++ wrapper (``stack``: under
    :func:`loop_buffers_on_stack` with its options); returns the output, the buffers the
    loop body allocates as tensors, those of them that nothing reads or writes, the
    body's code and the whole wrapper's."""
    from torch._inductor.utils import run_and_get_code

    torch._dynamo.reset()
    gen = torch.Generator().manual_seed(0)
    x = 0.1 * torch.randn(3, 64, dtype=torch.float64, generator=gen)
    w = 0.1 * torch.randn(3, 64, dtype=torch.float64, generator=gen)
    n = torch.tensor(0)
    with (
        torch._inductor.config.patch(force_disable_caches=True),
        torch.no_grad(),
        warnings.catch_warnings(),
        loop_buffers_dropped() if fix else contextlib.nullcontext(),
        loop_buffers_on_stack() if stack else contextlib.nullcontext(),
    ):
        warnings.simplefilter("ignore")
        opts = {"cpp_wrapper": True, **(STACK_OPTIONS if stack else {})}
        fn = torch.compile(loop, fullgraph=True, options=opts)
        out, codes = run_and_get_code(fn, n, n + 7, x, w)
    code = "\n".join(codes)
    body = code[code.index("subgraph: while_loop_body") :]
    allocated = re.findall(r"aoti_torch_empty_strided\([^;]*&(\w+)_handle\)", body)
    # the name alone (not ``<name>_handle``) is on its RAII declaration line; a buffer in
    # use is also on a kernel call, an alias or a move into the loop's carried values
    unused = [b for b in allocated if len(re.findall(rf"\b{b}\b", body)) == 1]
    return out, allocated, unused, body, code


@applies
def test_loop_body_allocates_only_the_buffers_its_kernels_use():
    out0, alloc0, unused0, body0, _ = _compiled_body(fix=False)
    out1, alloc1, unused1, body1, _ = _compiled_body(fix=True)
    # the pattern finds every allocation of the body (a pattern that matched nothing
    # would pass the checks below on empty lists)
    for alloc, body in ((alloc0, body0), (alloc1, body1)):
        assert len(alloc) == body.count("aoti_torch_empty_strided(")
    # unfixed, the body allocates buffers that nothing uses; fixed, fewer and none unused
    assert len(unused0) >= 1 and len(alloc1) < len(alloc0)
    assert unused1 == []
    # exactly the unused ones are gone (torch 2.13 allocates 3 of 5 for nothing here)
    assert sorted(alloc1) == sorted(set(alloc0) - set(unused0))
    # the same kernels: the same numbers, bit for bit
    assert out1[0].item() == out0[0].item() == 7
    assert torch.equal(out1[1], out0[1])


@applies
def test_torch_planning_is_restored_after_the_last_user():
    found = compile_fixes._wrapper_codegen()
    assert found is not None  # torch 2.13 has the internals the fix works on
    cls = found[0]
    own = cls.memory_plan_reuse
    with loop_buffers_dropped():
        patched = cls.memory_plan_reuse
        assert patched is not own
        with loop_buffers_dropped():  # re-entrant: the same planning inside
            assert cls.memory_plan_reuse is patched
        assert cls.memory_plan_reuse is patched
    assert cls.memory_plan_reuse is own
    with pytest.raises(RuntimeError), loop_buffers_dropped():
        raise RuntimeError("a compile that fails")
    assert cls.memory_plan_reuse is own


@applies
def test_loop_temporaries_on_the_stack():
    """Under ``loop_buffers_on_stack`` the body allocates as tensors only the values it
    carries to the next iteration (the counter and ``x``: 2; without it also its
    temporaries), keeps the temporaries in stack arrays, the condition and the body read
    their inputs through borrowed handles, and it computes the same numbers bit for bit;
    torch's own wrapper is back after the last user."""
    from torch._inductor.codegen import common

    assert compile_fixes.stack_supported()  # torch 2.13 has what the fix works on
    out0, alloc0, _, _, _ = _compiled_body(fix=True, loop=_loop_with_temporary)
    common.init_backend_registration()
    own = common.device_codegens["cpu"]
    out1, alloc1, unused1, body, code1 = _compiled_body(
        fix=True, stack=True, loop=_loop_with_temporary
    )
    assert common.device_codegens["cpu"] is own
    assert len(alloc1) == 2 < len(alloc0) and unused1 == []
    assert "ArrayRefTensor<double>" in body  # the temporaries: stack arrays
    # the condition's and the body's inputs borrow the outer handles (torch: a new
    # handle for each, at every iteration); here the cond's 4 and the body's 4
    inputs = re.findall(r"(\w+) (while_loop_(?:cond|body)_graph_\w+_arg\d+_1)\b[({]", code1)
    assert len(inputs) == 8 and {t for t, _ in inputs} == {"FtadpBorrowedHandle_buf0"}
    assert out1[0].item() == out0[0].item() == 7
    assert torch.equal(out1[1], out0[1])
    with loop_buffers_on_stack():
        with loop_buffers_on_stack():  # re-entrant
            inner = common.device_codegens["cpu"]
        assert common.device_codegens["cpu"] is inner is not own
    assert common.device_codegens["cpu"] is own


def test_the_fixes_apply_in_the_verified_range_only():
    assert not compile_fixes.verified("2.6.0+cu124") and not compile_fixes.verified("2.12.1")
    assert compile_fixes.verified("2.13.0") and compile_fixes.verified("2.14.1+cu130")
    assert not compile_fixes.verified("2.15.0") and not compile_fixes.verified("3.0.0")
    assert not compile_fixes.verified("nightly")


def test_the_fixes_say_once_that_a_newer_torch_leaves_them_off(monkeypatch):
    monkeypatch.setattr(compile_fixes, "_said", set())
    with pytest.warns(RuntimeWarning, match="newer than the compiler fixes were verified") as w:
        assert not compile_fixes.active("2.15.0")
        assert not compile_fixes.active("2.15.0")  # said once
    assert len(w) == 1
    monkeypatch.setattr(torch, "__version__", "2.15.0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # already said for this version: silent now
        assert compile_fixes._wrapper_codegen() is None and not compile_fixes.stack_supported()


@pytest.mark.parametrize("value", ["0", "off", "false", "no"])
def test_the_fixes_turn_off_by_the_environment_and_the_switch(monkeypatch, value):
    from torch._inductor.codegen.wrapper import PythonWrapperCodegen

    own = PythonWrapperCodegen.memory_plan_reuse
    assert compile_fixes.active("2.13.0")
    monkeypatch.setenv(compile_fixes.ENV, value)
    assert not compile_fixes.active("2.13.0") and not compile_fixes.stack_supported()
    with loop_buffers_dropped():  # changes nothing while off
        assert PythonWrapperCodegen.memory_plan_reuse is own
    monkeypatch.delenv(compile_fixes.ENV)
    with compile_fixes.switched(False):
        assert not compile_fixes.active("2.13.0")
        with compile_fixes.switched(True):  # the innermost setting holds
            assert compile_fixes.active("2.13.0")
        assert compile_fixes._wrapper_codegen() is None
    assert compile_fixes.active("2.13.0")


def test_the_fixes_leave_an_older_torch_alone(monkeypatch):
    """Before :data:`VERIFIED_SINCE` both contexts change nothing: torch's own planning and
    wrapper stay, and a graph must not be compiled with the stack options."""
    from torch._inductor.codegen import common

    monkeypatch.setattr(torch, "__version__", "2.6.0+cu124")
    assert compile_fixes._wrapper_codegen() is None and not compile_fixes.stack_supported()
    common.init_backend_registration()
    own = common.device_codegens["cpu"]
    from torch._inductor.codegen.wrapper import PythonWrapperCodegen

    plan = PythonWrapperCodegen.memory_plan_reuse
    with loop_buffers_dropped(), loop_buffers_on_stack():
        assert PythonWrapperCodegen.memory_plan_reuse is plan
        assert common.device_codegens["cpu"] is own


_VIEW_LOOP = """
import warnings, torch
from torch._higher_order_ops.while_loop import while_loop
from ftadp_torch.compile_fixes import STACK_OPTIONS, loop_buffers_dropped, loop_buffers_on_stack

def loop(n, stop, x, R):
    def body(i, x):
        r, b = x.unbind(0), R.T  # a view of an input, made for the loop's call
        return i + 1, torch.stack([torch.tanh(r[0] * b[0][j] + r[1] * b[1][j]) for j in range(2)])
    return while_loop(lambda i, x: i < stop, body, (n, x))

gen = torch.Generator().manual_seed(0)
x = torch.randn(2, 64, dtype=torch.float64, generator=gen)
R = torch.randn(2, 2, dtype=torch.float64, generator=gen)
n = torch.tensor(0)
with torch._inductor.config.patch(force_disable_caches=True), torch.no_grad(), \\
        warnings.catch_warnings(), loop_buffers_dropped(), loop_buffers_on_stack():
    warnings.simplefilter("ignore")
    fn = torch.compile(loop, fullgraph=True, options={"cpp_wrapper": True, **STACK_OPTIONS})
    out = fn(n, n + 7, x, R)[1]
ref = x.clone()
for _ in range(7):
    ref = torch.tanh(R @ ref)  # out_j = sum_i R.T[i][j] r_i = (R r)_j
torch.testing.assert_close(out, ref, rtol=0, atol=1e-14)
print("same")
"""


@applies
def test_a_view_of_an_input_read_in_the_loop_on_the_stack_wrapper():
    """A loop body that reads a transposed input (``R.T``: a view the wrapper makes for
    the call, a temporary handle) under :func:`loop_buffers_on_stack` equals the eager
    loop.  Borrowing that temporary left a dangling handle and the compiled loop read
    freed memory (a segmentation fault): run in a subprocess, so a crash fails this test
    rather than the session."""
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-c", _VIEW_LOOP], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().endswith("same")
