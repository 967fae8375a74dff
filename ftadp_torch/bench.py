"""``ftadp-bench``: the speed of the closed loop of the default WMR controller.

Workload: the WMR plant (delay 0.5 s), the FT-ADP controller with a quadratic basis on the
whole Gamma (36 features), RK4, dt = 1e-3, both laws at every step (``--workloads``: also
the same with an RBF or MLP basis, a linear plant, or that plant with the critic's replay
stack, :data:`WORKLOADS`).  Reported: steps/s
for one robot, robot-steps/s for batches, the memory the run's tensors hold, the ATen
operations a step of the eager loops dispatches (:func:`count_ops`), and the same
workload as a plain NumPy per-step loop (written below) measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import time
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from .bases import MLPBasis, PolynomialBasis, RBFBasis
from .bench_numpy import CFG, time_numpy
from .config import ConfigError, check_device, int_at_least
from .controller import FTADPController
from .graphs import loop_mode
from .io import save_json
from .networks import Actor, Critic
from .sim import Simulator
from .systems import ConstantReference, LinearSystem, SinusoidReference, WheeledMobileRobot

#: the timed workloads: the default (the robot, the quadratic basis on the whole Gamma,
#: the case the robots-innermost loop takes) and the others the fused step takes, each a
#: change of one part of it: the basis (RBF on a grid of 2^8 centres, an MLP of 64 and 36
#: tanh units) or the plant (a lightly damped linear plant, two states, one input, the
#: same delay, regulated to zero); and an option, the critic's replay stack on the linear
#: plant (``experiment=lqr_check``'s: 50 windows, a recording every 10 critic steps, the
#: largest kept, the least-squares form, the actor waiting for a spanning stack)
WORKLOADS = ("wmr", "rbf", "mlp", "linear", "replay")


def torch_loop(batch: int, device: str, dtype: torch.dtype, workload: str = "wmr"):
    """The timed (simulator, controller) pair of a workload (:data:`WORKLOADS`)."""
    if workload not in WORKLOADS:
        raise ValueError(f"workload must be one of {', '.join(WORKLOADS)}, got {workload!r}")
    basis = {
        "rbf": lambda: RBFBasis(8, per_dim=2, low=-1.0, high=1.0, width=1.0),
        "mlp": lambda: MLPBasis(8, hidden=(64, 36)),
    }.get(workload, lambda: PolynomialBasis(8, 2))()
    args = dict(CFG)
    if workload in ("linear", "replay"):
        mats = dict(A=[[0.0, 1.0], [-1.0, -0.2]], B=[[0.0], [1.0]], delay=0.5)
        plant, nominal, ref = LinearSystem(**mats), LinearSystem(**mats), ConstantReference()
        args["l1"] = 1.0
    else:
        plant, nominal, ref = WheeledMobileRobot(), WheeledMobileRobot(), SinusoidReference()
    if workload == "replay":
        args.update(replay_size=50, replay_every=10, replay_keep="largest")
        args.update(replay_solver="least_squares", replay_actor_waits=True, replay_rcond=1e-10)
    critic = Critic(basis, 2, batch_size=batch, seed=0)
    actor = Actor(basis, 2, batch_size=batch, seed=10_000)
    ctrl = FTADPController(nominal, ref, critic, actor, **args)
    plant.to(device=device, dtype=dtype)
    ctrl.to(device=device, dtype=dtype)
    x0 = torch.zeros(batch, 2, dtype=dtype, device=device)
    return Simulator(plant, CFG["dt"], history=x0, controller=ctrl)


class _OpCounter(TorchDispatchMode):
    """Counts the ATen operations dispatched while it is active (after autograd and the
    composite operations' decompositions: what the kernels' dispatcher runs)."""

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += 1
        return func(*args, **(kwargs or {}))


def count_ops(fn, *args) -> int:
    """The ATen operations ``fn(*args)`` dispatches: the per-call cost of an eager loop
    that a timing on a busy machine does not show (each costs some microseconds on a
    CPU whatever its size; ``ftadp-bench``'s ``ops/step`` column)."""
    with _OpCounter() as counter:
        fn(*args)
    return counter.count


def state_bytes(sim: Simulator) -> int:
    """Bytes held by the run's tensors: plant state and history, controller buffers, weights."""
    ctrl = sim.controller
    tensors = [
        sim.x,
        sim.buffer.values,
        sim.buffer.rates,
        ctrl.critic.weight,
        ctrl.actor.weight,
        ctrl.psi_buf.values,
        ctrl.gamma_buf.values,
        ctrl.r_buf.values,
    ]
    return sum(t.numel() * t.element_size() for t in tensors if t is not None)


def time_torch(
    batch: int,
    steps: int,
    device: str,
    dtype: torch.dtype,
    backend: str = "eager",
    chunk: int = 5,
    repeats: int = 1,
    call_steps: int = 100,
    shards: int | None = None,
    record_every: int = 0,
    workload: str = "wmr",
) -> dict:
    """Steps/s of the torch loop: ``eager`` (``Simulator.step``), ``fused``
    (:class:`~ftadp_torch.fused.FusedLoop`, eager) or ``compiled`` (``torch.compile``, the
    loop's own layout: on a CPU, and from ``FusedLoop.ROWS_MIN_BATCH`` robots on a GPU,
    the robots-innermost loop, ``call_steps`` steps per call (the trainer's: its
    ``log_every``) in ``shards`` shards (``None``: the loop's choice); else chunks of
    ``chunk`` steps; the first call, which compiles, is timed apart).
    ``record_every > 0``: the fused loops record as the trainer's do, every
    ``record_every`` steps into a :class:`~ftadp_torch.samples.Recorder` (4 robots in
    detail); 0 (the default): the loop alone, as the NumPy baseline."""
    from .fused import FusedLoop
    from .samples import Recorder

    sim = torch_loop(batch, device, dtype, workload)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    warm = 0.0
    layout = "batch"
    if backend == "eager":
        advance = lambda k: [sim.step() for _ in range(k)]  # noqa: E731
        unit, loop = 1, None
    else:
        loop = FusedLoop(
            sim,
            compile=backend == "compiled",
            chunk=chunk,
            shards=shards if batch > 1 else None,
            call_steps=call_steps,
        )
        layout = loop.layout
        unit = chunk if backend == "compiled" and layout == "batch" else call_steps
        advance = loop.advance
        if record_every:  # slots for every step this function runs
            total = unit * (1 + max(1, 50 // unit)) + max(1, repeats) * max(unit, steps)
            ctrl = sim.controller
            ls = (ctrl.critic.weight.shape[1], ctrl.actor.weight.shape[1])
            shape = (batch, min(batch, 4), sim.x.shape[1], ctrl.n, ctrl.m, *ls)
            rec = Recorder(record_every, total // record_every + 1, *shape, dtype, sim.x.device)
            w = (ctrl.critic.weight, ctrl.actor.weight)
            rec.record(sim.t, sim.x, ctrl.reference(sim.t), sim.u, *w, ctrl.n)
            advance = lambda k: loop.advance(k, rec=rec)  # noqa: E731
    t0 = time.perf_counter()
    advance(unit)  # warm-up (the compilation)
    sync()
    warm = time.perf_counter() - t0
    for _ in range(max(1, 50 // unit)):
        advance(unit)
    steps = max(unit, steps // unit * unit)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    walls = []
    for _ in range(max(1, repeats)):  # the best of the repeats: the least disturbed
        sync()
        t0 = time.perf_counter()
        with loop_mode(backend == "compiled"):  # the trainer's mode for the eager step
            for _ in range(steps // unit):
                advance(unit)
        sync()
        walls.append(time.perf_counter() - t0)
    wall = min(walls)
    ops = None  # the ATen operations a step of the eager loops dispatches (10 steps or more)
    if backend == "eager" or (backend == "fused" and not record_every):
        calls = max(1, 10 // unit)
        with loop_mode(False):
            ops = count_ops(lambda: [advance(unit) for _ in range(calls)]) / (calls * unit)
    out = {
        "workload": workload,
        "backend": backend,
        "layout": layout,
        "shards": 1 if loop is None else loop.shards,
        "workers": 1 if loop is None else loop.workers,
        "steps_per_call": unit,
        "chunk": None if loop is None else loop.chunk,  # the loop's (a replay stack's tiles)
        "record_every": 0 if loop is None else record_every,
        "batch": batch,
        "steps": steps,
        "ops_per_step": ops,
        "wall_s": wall,
        "walls_s": walls,
        "warmup_s": warm,
        "steps_per_s": steps / wall,
        "robot_steps_per_s": steps * batch / wall,
        "state_MiB": state_bytes(sim) / 2**20,
        "finite": bool(torch.isfinite(sim.x).all()),
    }
    if device.startswith("cuda"):
        out["peak_cuda_MiB"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def compiled_call_floor(device: str, dtype: torch.dtype, calls: int = 2000) -> float:
    """Microseconds per call of a compiled graph that only adds four 16-element tensors:
    what every compiled call costs before any work (the step's fixed cost starts here)."""
    xs = [torch.ones(16, dtype=dtype, device=device) for _ in range(4)]
    options = {"cpp_wrapper": True} if device == "cpu" else {}
    fn = torch.compile(lambda a, b, c, d: a + b + c + d, fullgraph=True, options=options)
    fn(*xs)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    sync()
    t0 = time.perf_counter()
    for _ in range(calls):
        fn(*xs)
    sync()
    return (time.perf_counter() - t0) / calls * 1e6


def main(argv=None) -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument(
        "--sizes",
        type=int_at_least(1),
        nargs="+",
        default=[16, 256, 4096],
        help="the batches (robots) timed besides one robot",
    )
    p.add_argument("--steps", type=int_at_least(1), default=1000, help="timed steps, one robot")
    p.add_argument(
        "--batch-steps", type=int_at_least(1), default=200, help="timed steps, the batches"
    )
    p.add_argument(
        "--repeats", type=int_at_least(1), default=3, help="timed runs a row; the best counts"
    )
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    p.add_argument(
        "--threads",
        type=int_at_least(1),
        default=None,
        help="torch threads (%(default)s: torch's own count)",
    )
    p.add_argument(
        "--backends",
        nargs="+",
        default=["eager", "fused", "compiled"],
        choices=["eager", "fused", "compiled"],
        help="the torch loops to time",
    )
    p.add_argument(
        "--compile-chunk",
        type=int_at_least(0),
        default=5,
        help="steps per compiled graph of the batch layout (one robot on a GPU; a CPU runs "
        "the robots-innermost loop at every size); 0 = skip the compiled rows; compiled on "
        "first use, cached on disk",
    )
    p.add_argument(
        "--call-steps",
        type=int_at_least(1),
        default=100,
        help="steps per call of the compiled robots-innermost loop (the trainer makes one "
        "call per trainer.log_every steps, 100 by default)",
    )
    p.add_argument(
        "--record-every",
        type=int_at_least(0),
        default=0,
        help="steps between the samples the fused loops record as the trainer's do "
        "(trainer.record_every: 10); 0: no samples, the loop alone as the NumPy baseline",
    )
    p.add_argument(
        "--shards",
        type=int_at_least(1),
        default=None,
        help="shards (blocks of robots) of the compiled robots-innermost loop on a CPU for "
        "the --sizes, run by the torch threads (%(default)s: the loop's choice, a worker per "
        "thread from 64 robots each, blocks of at most 256; 1 = one loop)",
    )
    p.add_argument(
        "--workloads",
        nargs="+",
        default=["wmr"],
        choices=list(WORKLOADS),
        help="what is timed: wmr (the robot, the quadratic basis: the robots-innermost "
        "loop's case), rbf / mlp (the robot with that basis), linear (a linear plant); the "
        "NumPy peer is the wmr workload's",
    )
    p.add_argument("--json", default="bench.json", help="where the figures go (JSON)")
    a = p.parse_args(argv)
    try:
        check_device("--device", a.device)
    except ConfigError as e:
        p.error(f"--device {a.device!r}: {e.allowed}")
    if a.threads:
        torch.set_num_threads(a.threads)
    dtype = getattr(torch, a.dtype)
    results = {
        "machine": f"{platform.processor() or platform.machine()}, "
        f"{torch.get_num_threads()} torch threads",
        "device": a.device,
        "dtype": a.dtype,
        "torch": torch.__version__,
    }
    if a.shards is not None and "compiled" in a.backends:
        if any(b % a.shards for b in a.sizes):
            p.error(f"--shards {a.shards} must divide every size of --sizes {a.sizes}")
        if a.shards > 1 and not a.device.startswith("cpu"):
            p.error(f"--shards {a.shards} > 1 is the CPU loop's, not {a.device}'s")
    out = Path(a.json)
    # the last check, before any timing: a path that cannot be written fails now
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        p.error(f"--json {a.json}: cannot make its folder ({e.strerror})")
    if out.is_dir() or not os.access(out.parent, os.W_OK):
        p.error(f"--json {a.json}: not a file this user can write")
    if a.device.startswith("cuda"):
        results["gpu"] = torch.cuda.get_device_name()
    results["complete"] = False
    print(
        f"ftadp-bench: {' / '.join(a.workloads)} + FT-ADP, RK4, dt=1e-3; {results['machine']}, "
        f"{a.device}, {a.dtype}" + (f" ({results['gpu']})" if "gpu" in results else "")
    )
    head = f"{'loop':<48}{'B':>6}{'steps/s':>11}{'robot-steps/s':>15}{'x NumPy':>9}"
    print(head + f"{'us/robot-step':>15}{'MiB':>8}{'warm-up s':>11}{'ops/step':>10}", flush=True)
    results["numpy_B1"] = time_numpy(a.steps, a.repeats)
    base = results["numpy_B1"]["steps_per_s"]
    print(_row_line("numpy per-step", results["numpy_B1"], base, a.compile_chunk), flush=True)
    results["torch"] = runs = []
    for workload in a.workloads:
        for backend in a.backends:
            if backend == "compiled" and not a.compile_chunk:
                continue
            for b in [1] + a.sizes:
                runs.append(
                    time_torch(
                        b,
                        a.steps if b == 1 else a.batch_steps,
                        a.device,
                        dtype,
                        backend,
                        a.compile_chunk if b == 1 else 1,  # a batch step outweighs the call
                        a.repeats,
                        a.call_steps,
                        a.shards,
                        a.record_every,
                        workload,
                    )
                )
                # each row as it is measured, and the figures so far on disk: a crash or
                # Ctrl-C later keeps them ("complete": false)
                name = f"torch {backend}" + ("" if workload == "wmr" else f" {workload}")
                print(_row_line(name, runs[-1], base, a.compile_chunk), flush=True)
                save_json(out, results)
    if a.record_every:
        print(f"the fused loops record a sample every {a.record_every} steps, as the trainer's do")
    if "compiled" in a.backends and a.compile_chunk:
        results["compiled_call_floor_us"] = compiled_call_floor(a.device, dtype)
        print(
            f"one compiled call with no work: {results['compiled_call_floor_us']:.0f} us "
            "(a floor under every compiled call)"
        )
    results["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {results['peak_rss_MiB']:.0f} MiB")
    results["complete"] = True
    save_json(out, results)
    print(f"wrote {out}")


def _row_line(name: str, r: dict, base: float, compile_chunk: int) -> str:
    """One row of the printed table (``r``: a timing of :func:`time_torch` or
    :func:`~ftadp_torch.bench_numpy.time_numpy`; ``base``: the NumPy loop's steps/s)."""
    rs = r.get("robot_steps_per_s", r["steps_per_s"])
    if r.get("backend") == "compiled":
        if r.get("layout") == "rows":
            name += f" (rows, {r['steps_per_call']}/call"
            if r["shards"] > 1:
                name += f", {r['shards']} shards on {r['workers']}"
            name += ")"
        else:
            name += f" (chunk {r.get('chunk') or (compile_chunk if r['batch'] == 1 else 1)})"
    return (
        f"{name:<48}{r['batch']:>6}{r['steps_per_s']:>11.0f}{rs:>15.3g}"
        f"{rs / base:>9.2f}{1e6 / rs:>15.2f}{r.get('state_MiB', float('nan')):>8.1f}"
        f"{r.get('warmup_s', float('nan')):>11.2f}"
        + (f"{r['ops_per_step']:>10.1f}" if r.get("ops_per_step") is not None else f"{'-':>10}")
    )


if __name__ == "__main__":
    main()
