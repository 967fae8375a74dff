"""The warm start of ``ftadp_torch.compile_cache``: an instruction-set probe that loaded
once is not run again, a ``while_loop`` graph is cached by AOTAutograd (a new process
loads it without re-tracing it), the same numbers, and torch's own behaviour is back
outside."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from ftadp_torch import compile_cache, compile_fixes
from ftadp_torch.compile_cache import WHILE_LOOP, probe_marker, warm_start

applies = pytest.mark.skipif(
    not compile_fixes.verified() or compile_cache._vec_isa() is None,
    reason="the warm start applies from torch " + ".".join(map(str, compile_fixes.VERIFIED_SINCE)),
)


@applies
def test_a_loaded_probe_is_remembered_and_torch_restored(tmp_path, monkeypatch):
    import torch._inductor.config as inductor_config

    isa = compile_cache._vec_isa()
    calls = []

    def probe(self, path):
        calls.append(path)
        return path.endswith("good.so")

    monkeypatch.setattr(isa, "_probe_load", probe)
    good, bad = tmp_path / "good.so", tmp_path / "bad.so"
    for lib in (good, bad):
        lib.write_bytes(b"")
    assert WHILE_LOOP not in inductor_config.unsafe_marked_cacheable_functions
    with warm_start(), warm_start():  # re-entrant
        assert inductor_config.unsafe_marked_cacheable_functions[WHILE_LOOP] == torch_version()
        for _ in range(2):
            assert isa._probe_load(None, str(good)) is True
            assert isa._probe_load(None, str(bad)) is False
    assert calls == [str(good), str(bad), str(bad)]  # the good one probed once
    assert os.path.isfile(probe_marker(str(good))) and not os.path.exists(probe_marker(str(bad)))
    assert isa._probe_load is probe  # torch's own (here: the test's) back
    assert WHILE_LOOP not in inductor_config.unsafe_marked_cacheable_functions
    good.unlink()  # a marker without its library: probed again
    with warm_start():
        isa._probe_load(None, str(good))
    assert len(calls) == 4


def test_the_warm_start_is_off_where_the_fixes_are(monkeypatch):
    import torch._inductor.config as inductor_config

    monkeypatch.setenv(compile_fixes.ENV, "0")
    isa = compile_cache._vec_isa()
    before = None if isa is None else isa._probe_load
    with warm_start():
        assert WHILE_LOOP not in inductor_config.unsafe_marked_cacheable_functions
        assert isa is None or isa._probe_load is before


def torch_version() -> str:
    import torch

    return torch.__version__


#: a process that compiles a small loop of steps (its body writes its input in place, as
#: the rows loop's does) and prints its result and AOTAutograd's cache counters
PROGRAM = textwrap.dedent(
    """
    import json, sys, contextlib
    import torch
    from torch._higher_order_ops.while_loop import while_loop
    from torch._dynamo.utils import counters
    from ftadp_torch.compile_cache import warm_start

    def loop(n, stop, x):
        def body(i):
            x.mul_(0.5).add_(torch.sin(x) + i.to(x.dtype))
            return (i + 1,)
        return while_loop(lambda i: i < stop, body, (n,))[0]

    x = torch.linspace(0.0, 1.0, 8, dtype=torch.float64)
    f = torch.compile(loop, fullgraph=True, dynamic=False)
    with torch.no_grad(), warm_start() if sys.argv[1] == "warm" else contextlib.nullcontext():
        f(torch.tensor(0), torch.tensor(20), x)
    print(json.dumps({"x": x.tolist(), **dict(counters["aot_autograd"])}))
    """
)


@applies
def test_a_new_process_loads_the_loop_graph_without_retracing(tmp_path):
    """Three processes on one fresh cache: the first compiles under the warm start, the
    second hits AOTAutograd's cache (torch alone bypasses it for a ``while_loop``: the
    third), and all three compute the numbers of the eager loop."""
    import torch

    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "cache")}

    def run(mode: str) -> dict:
        out = subprocess.run(
            [sys.executable, "-c", PROGRAM, mode], env=env, capture_output=True, text=True
        )
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout.strip().splitlines()[-1])

    first, second, plain = run("warm"), run("warm"), run("plain")
    assert first.get("autograd_cache_miss") == 1 and first.get("autograd_cache_saved") == 1
    assert second.get("autograd_cache_hit") == 1
    assert plain.get("autograd_cache_bypass") == 1
    x = torch.linspace(0.0, 1.0, 8, dtype=torch.float64)
    for i in range(20):
        x.mul_(0.5).add_(torch.sin(x) + i)
    for got in (first, second, plain):
        got_x = torch.tensor(got["x"], dtype=torch.float64)
        torch.testing.assert_close(got_x, x, rtol=1e-14, atol=0)
