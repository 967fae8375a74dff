"""Two versions of the compiled loop timed in one process, interleaved.

    python benchmarks/interleave.py 9cbf51a HEAD --batch 256
    python benchmarks/interleave.py HEAD . --batch 1 --calls 200   # "." is the work tree

On a shared machine two ``ftadp-bench`` processes run minutes apart differ by 10-20 %
(the machine's load moves between them).  Here both versions' loops (``git archive`` of
each revision's ``ftadp_torch``, imported under other names: the package imports itself
relatively) step in the same process, call block by call block, alternating, so a
disturbance falls on both.  What is left is a bias of the place: in one process the loop
built second has run up to 15 % faster than the first, whichever it was.  So each pair
runs twice, in both orders, and the figure is the geometric mean of the two ratios,
where that bias cancels.  Prints each order's best and median robot-steps/s and that
mean (B against A, > 1: B is faster).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def export(rev: str, name: str, into: Path) -> None:
    """``rev``'s package (``.``: the work tree) as the package ``name`` under ``into``."""
    if rev == ".":
        shutil.copytree(ROOT / "ftadp_torch", into / name)
        return
    tar = subprocess.run(
        ["git", "-C", str(ROOT), "archive", rev, "ftadp_torch"], check=True, capture_output=True
    ).stdout
    with tarfile.open(fileobj=BytesIO(tar)) as t:
        t.extractall(into / "_x", filter="data")
    (into / "_x" / "ftadp_torch").rename(into / name)


def worker(
    names: list[str], batch: int, rounds: int, calls: int, workload: str, threads: int
) -> None:
    """Build each name's compiled loop, warm it, then time ``calls`` calls of 100 steps
    per loop, ``rounds`` times, alternating the order; print the walls as JSON."""
    import torch

    torch.set_num_threads(threads)  # (the loops' shards: one worker per thread)
    loops = {}
    for nm in names:
        bench = importlib.import_module(nm + ".bench")
        fused = importlib.import_module(nm + ".fused")
        extra = [] if workload == "wmr" else [workload]
        sim = bench.torch_loop(batch, "cpu", torch.float64, *extra)
        loop = fused.FusedLoop(sim, compile=True, call_steps=100)
        for _ in range(6):
            loop.advance(100)  # the first compiles (or loads)
        loops[nm] = loop
    walls: dict[str, list[float]] = {nm: [] for nm in names}
    with torch.no_grad():
        for r in range(rounds):
            for nm in names if r % 2 == 0 else names[::-1]:
                t0 = time.perf_counter()
                for _ in range(calls):
                    loops[nm].advance(100)
                walls[nm].append(time.perf_counter() - t0)
    print(json.dumps({"walls": walls, "layouts": {n: loops[n].layout for n in names}}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", help="the revision to compare against (git rev, or . for the work tree)")
    p.add_argument("b", help="the revision measured")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--rounds", type=int, default=30)
    p.add_argument("--calls", type=int, default=None, help="calls of 100 steps per block")
    p.add_argument("--workload", default="wmr")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the loops' workers)")
    p.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    a = p.parse_args()
    calls = a.calls or max(2, 5000 // a.batch)
    if a.worker:
        worker(a.worker, a.batch, a.rounds, calls, a.workload, a.threads)
        return
    with tempfile.TemporaryDirectory() as tmp:
        export(a.a, "ftadp_rev_a", Path(tmp))
        export(a.b, "ftadp_rev_b", Path(tmp))
        env = dict(os.environ, PYTHONPATH=tmp)
        ratios = []
        for order in (["ftadp_rev_a", "ftadp_rev_b"], ["ftadp_rev_b", "ftadp_rev_a"]):
            cmd = [sys.executable, __file__, a.a, a.b, "--batch", str(a.batch), "--rounds",
                   str(a.rounds), "--calls", str(calls), "--workload", a.workload,
                   "--threads", str(a.threads), "--worker", *order]  # fmt: skip
            out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
            res = json.loads(out.stdout.strip().splitlines()[-1])
            w = res["walls"]
            rs = a.batch * 100 * calls
            for nm in order:
                rev = a.a if nm.endswith("_a") else a.b
                print(f"  {rev:>10s} ({res['layouts'][nm]}, built {order.index(nm) + 1}): "
                      f"best {rs / min(w[nm]):.3e}, median {rs / statistics.median(w[nm]):.3e}"
                      " robot-steps/s")  # fmt: skip
            ratios.append(statistics.median(w["ftadp_rev_a"]) / statistics.median(w["ftadp_rev_b"]))
        g = math.sqrt(ratios[0] * ratios[1])
        print(f"{a.b} against {a.a}, {a.batch} robots, {a.threads} thread(s): medians' ratio "
              f"{ratios[0]:.3f} and {ratios[1]:.3f} by order, geometric mean {g:.3f} "
              f"({100 * (g - 1):+.1f} %)")  # fmt: skip


if __name__ == "__main__":
    main()
