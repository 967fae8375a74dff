r"""The closed loop of the robot and the FT-ADP controller as one fixed-shape step.

:class:`FusedLoop` runs exactly the steps of :class:`~ftadp_torch.sim.Simulator` with an
:class:`~ftadp_torch.controller.FTADPController` (same equations, same order, same
buffers: it works in place on the simulator's and controller's tensors), written for
speed in the common case:

* the quadratic polynomial basis is specialised: ``phi_j = g_{a_j} g_{b_j}`` (48), and
  ``grad_z (w^T phi)`` of (62) and the actor's gradient (67)-(68) come from the two
  factors ``g_{a_j}``, ``g_{b_j}`` (products of Gamma with one-hot ``[4n, l]`` matrices)
  and two ``[l, n]`` selections, instead of the generic ``[B, l, d]`` Jacobian;
* the delays are whole numbers of steps, so every history look-up of RK4 is a stored
  point or the Hermite midpoint (fixed weights), and every ring index is computed from
  a step-counter tensor: the step has no Python branch on data and no host sync;
* in the batch layout the critic and actor share their gathers and matrix products
  (stacked ``[2, B, ...]``).

Because the step is one function of fixed-shape tensors (it updates the buffers and
weights in place), ``compile=True`` hands it to :func:`torch.compile` (cached on disk
across runs; the first call pays the compilation, which ``ftadp-bench`` and
``metrics.json`` report apart), in one of two layouts:

* ``layout="batch"`` (the default for fewer than ``ROWS_MIN_BATCH`` robots on a GPU):
  the tensors as the simulator holds them, ``[B, ...]``; a chunk of ``chunk`` steps is
  one graph, other lengths run eagerly;
* ``layout="rows"`` (the default on a CPU, from one robot, and from ``ROWS_MIN_BATCH``
  robots on a GPU): the run's per-robot
  tensors are re-laid robots-innermost (:func:`robots_innermost`: the same ``[B, ...]``
  tensors to every reader, strided views of ``[..., B]`` stores) and
  :meth:`FusedLoop._step_rows` runs on the stores, every per-monomial quantity a static
  row ``[B]``: the compiler then emits loops over the robots with the robots in the vector
  lanes (in the batch layout it vectorises over the 2-36 values of one robot).  On a
  CPU a call of :meth:`FusedLoop.advance` runs its ``k`` steps as one
  ``torch.while_loop`` in one compiled graph (:meth:`FusedLoop._loop_rows`, looped in
  the C++ wrapper): the cost of a call (~300 us on a slow CPU) is paid once per ``k``
  steps, the graph compiles as fast as one step (an unrolled graph of ``k`` steps
  compiles for minutes), and the loop carries the step index alone (the state and the
  step's outputs are written in place: a carried value is a new tensor per step), so
  one robot's step costs a few microseconds.  On a GPU the loop's condition would be
  read on the host at every step, so there each step is one graph (no host-device
  sync).  A large batch runs in shards (``shards``: by default one worker per thread,
  from :attr:`FusedLoop.SHARD_MIN_ROBOTS` robots per shard, and blocks of at most
  :attr:`FusedLoop.SHARD_MAX_ROBOTS` robots, several per worker): a shard is a block of
  columns of the same stores (its weights, reward window and accumulators copied into
  its own tensors for the call, :meth:`FusedLoop._views_of_shards`, and its state and
  outputs in its own tensor), its ``k`` steps one call of the same graph compiled for
  one thread, the workers' calls at the same time in a pool's threads (the compiled
  call releases the GIL), a worker's blocks one after another (a block's arrays stay in
  the core's cache for its ``k`` steps).  One batch on a team of threads meets at a
  barrier after each of a step's ~20 loops, which costs more than the work of a few
  hundred robots; shards never meet inside a call, only at its end.

Tried on the rows loop, no faster (a 2-core AMD EPYC): glibc ``mallopt`` and a larger
thread cache, inductor's ``memory_planning`` (the compiled loop crashes),
``aggressive_fusion``, two steps per loop iteration (a 60 s compilation), a step with
every row stored by itself (the compiler then writes each row in a loop of its own),
torch's pointwise ``cat``.

``advance(k, rec=recorder)`` also writes the run's decimated samples
(:class:`~ftadp_torch.samples.Recorder`) of the ``k`` steps: the CPU loop inside its
compiled graph (:meth:`FusedLoop._sample_rows`), every other form in pieces that end on
the samples.  So the trainer calls the loop once per logging interval (100 steps by
default), not once per sample.

:meth:`FusedLoop.supports` says whether a (simulator, controller) pair has the structure;
anything else runs on the generic eager loop.

Every step equals the generic loop's to rounding (``tests/test_fused.py``).  With
``b < 1`` the sampled loop chatters in a small band around ``z = 0``, where
``sig(z)^(2b-1)`` has an infinite slope: there rounding decides signs, so two correct
runs (fused and eager, or eager on two machines) agree to the width of that band, not
to rounding; the metrics agree (the default run: tail RMS equal to 4e-7 relative).
"""

from __future__ import annotations

import contextlib
import types
import warnings
import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait

import torch
from torch import Tensor

from .bases import PolynomialBasis
from .compile_cache import warm_start
from .compile_fixes import (
    STACK_OPTIONS,
    loop_buffers_dropped,
    loop_buffers_on_stack,
    stack_supported,
    torch_at_least,
)
from .controller import FTADPController, sig
from .cost import saturation_cost
from .metrics import add_step_cost, add_step_energy
from .samples import SERIES, Recorder
from .sim import Simulator
from .sim.integrators import RK4
from .step import Step, refusal, steps_of
from .systems import SinusoidReference, WheeledMobileRobot
from .systems.base import small_matmul
from .toolchain import compiler_missing, warn_once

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


def _row(buf: Tensor, i: Tensor) -> Tensor:
    """``buf[i]`` for a 0-d index tensor, as a tensor op (no host read of ``i``)."""
    return buf.index_select(0, i.reshape(1)).squeeze(0)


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


def _no_grad_call(fn: Callable, *args):
    """``fn(*args)`` with autograd off (grad mode is per thread: a pool's thread starts
    with it on, and the compiled graph is guarded on it)."""
    with torch.no_grad():
        return fn(*args)


def _own_copy(cols: Tensor, own: list[tuple[Tensor, Tensor]]) -> Tensor:
    """A contiguous tensor shaped as ``cols`` (a shard's columns), paired with them in
    ``own``: the shard steps on the copy (see :meth:`FusedLoop._views_of_shards`)."""
    own.append((torch.empty_like(cols, memory_format=torch.contiguous_format), cols))
    return own[-1][0]


def _rowsum(terms: list[Tensor]) -> Tensor | float:
    """``terms[0] + terms[1] + ...`` (``0.0`` for none): a sum over rows the compiler fuses
    into one pointwise loop over the robots (a reduction over a ``[l, B]`` tensor makes it
    write and re-read the whole tensor)."""
    out: Tensor | float = 0.0
    for i, q in enumerate(terms):
        out = q if i == 0 else out + q
    return out


def _linear_rows(a: list[Tensor] | tuple[Tensor, ...], b: list[list[float]]) -> list[Tensor]:
    """``b^T a`` on rows for a constant ``b [k][j]`` given as numbers: ``out_j = sum_i
    a_i b[i][j]`` (``a``: ``k`` rows ``[B]``; ``j`` rows out)."""
    return [_rowsum([a[i] * b[i][j] for i in range(len(a))]) for j in range(len(b[0]))]  # type: ignore[misc]


def _quadratic_rows(z: list[Tensor] | tuple[Tensor, ...], Q: list[list[float]]) -> Tensor:
    """``z^T Q z`` on rows ``z [n]`` of ``[B]``, ``Q`` as numbers."""
    Qz = _linear_rows(z, Q)
    return _rowsum([Qz[j] * z[j] for j in range(len(z))])  # type: ignore[return-value]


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


def _perm_rows(t: Tensor, bdim: int) -> list[int]:
    return [d for d in range(t.ndim) if d != bdim] + [bdim]


def robots_innermost(t: Tensor, bdim: int) -> Tensor:
    """``t`` (same shape and values) with its robot axis ``bdim`` innermost in memory: a
    strided view of a ``[..., B]`` store (``t`` itself if already so).  Every op sees the
    same ``[B, ...]`` tensor; :meth:`FusedLoop.advance` works on the contiguous store."""
    perm = _perm_rows(t, bdim)
    if t.permute(perm).is_contiguous():
        return t
    inv = sorted(range(t.ndim), key=perm.__getitem__)
    return t.permute(perm).contiguous().permute(inv)


def _accumulate(
    acc: Tensor, u: Tensor, r: Tensor, t: Tensor, chi: float, dt: float, dim: int
) -> None:
    """``acc [B]``: the energy (:func:`~ftadp_torch.metrics.add_step_energy`, the inputs
    along ``dim``); ``acc [2, B]``: the energy and the discounted cost
    (:func:`~ftadp_torch.metrics.add_step_cost`); the left rules the eager loop uses."""
    if acc.ndim == 1:
        add_step_energy(acc, u, dt, dim)
        return
    add_step_energy(acc[0], u, dt, dim)
    add_step_cost(acc[1], r, t, chi, dt)


def _sync_rates(loop) -> None:
    """Copy the optimizers' ``lr``/``eta`` into ``loop.hyper`` where they changed (a copy
    to the device only then)."""
    ctrl = loop.ctrl
    now = (
        float(ctrl.critic_opt.param_groups[0]["lr"]),
        float(ctrl.actor_opt.param_groups[0]["lr"]),
        float(ctrl.actor_opt.param_groups[0]["eta"]),
    )
    if now != loop._hyper_host:
        loop.hyper.copy_(torch.tensor(now, dtype=loop.hyper.dtype))
        loop._hyper_host = now


class FusedLoop:
    """Advance a (simulator, FT-ADP controller) pair ``k`` steps at a time, in place.

    After :meth:`advance` the simulator and controller are exactly as if ``k`` calls of
    ``sim.step()`` had run (counters, buffers, weights, ``sim.u`` and ``ctrl.last``), so
    logging, checkpoints and metrics read them as usual.  ``energy [B]`` and ``max_u [B]``
    accumulate ``int |u|^2 dt`` and ``max |u|`` over the steps when given; an ``energy``
    of ``[2, B]`` also accumulates the realised discounted cost of (8) in its second row
    (:func:`~ftadp_torch.metrics.add_step_cost`, the trainer's accumulators).

    ``shards`` (compiled rows layout on a CPU only): how many blocks of robots the loop
    splits the batch into, each block's ``k`` steps one call of the loop graph on one
    thread; it must divide the batch.  The blocks run on :attr:`workers` threads at a
    time (``min(shards, torch.get_num_threads())``; block ``i`` on worker ``i %
    workers``, worker 0 the caller's thread).  ``None``: first the most workers, up to
    the threads, that split the batch evenly into blocks of at least
    :attr:`SHARD_MIN_ROBOTS` robots (below that a block's call costs more in the
    threads' hand-over than it saves), then as many blocks per worker as bring a block
    to at most :attr:`SHARD_MAX_ROBOTS` robots (a block's arrays then stay in the core's
    cache for its ``k`` steps), splitting evenly and keeping :attr:`SHARD_MIN_ROBOTS`;
    the blocks only where the calls are of :attr:`BLOCK_MIN_STEPS` steps or more
    (``call_steps``: the ``k`` the caller mostly advances by, the trainer's
    ``log_every``).
    """

    #: on a GPU, the smallest batch for which ``layout="auto"`` takes the robots-innermost
    #: step (one graph per step; below, chunks of the batch layout); on a CPU the compiled
    #: loop of steps takes every batch (one robot, 1000 steps per call: ~3 us a step in
    #: the loop, ~90 us in chunks of 5 steps of the batch layout)
    ROWS_MIN_BATCH = 16
    #: below this batch the robots-innermost step runs on one CPU thread (unsharded)
    ROWS_THREADED_BATCH = 1024
    #: the fewest robots per shard that ``shards=None`` splits a batch into (us per
    #: robot-step, 2 shards vs 1, each shard with its own weights, 100 steps per call;
    #: a 2-core Intel Xeon: B = 64: 0.33 vs 0.30, 128: 0.18 vs 0.23; a 2-core AMD EPYC:
    #: B = 32: 0.83 vs 0.94, 64: 0.57-0.63 vs 0.73-0.75, 128: 0.45 vs 0.64, and at 10
    #: steps per call, where a call's cost counts more, B = 64: 1.52 vs 1.14, 128: 0.95
    #: vs 0.85; the trainer calls the loop once per ``log_every``, 100 steps)
    SHARD_MIN_ROBOTS = 64
    #: the most robots per block that ``shards=None`` leaves (more blocks per worker
    #: above it): a step rewrites or reads whole its block's weights, reward window and
    #: temporaries, which for many robots outgrow the core's cache (2 MiB of L2 a core:
    #: one thread, median us per robot-step at 100 steps per call, B = 4096 in 1 / 8 /
    #: 16 / 32 blocks: 0.307 / 0.254 / 0.239 / 0.237; 2 threads, 2 / 8 / 16 / 32
    #: blocks: 0.172 / 0.151 / 0.149 / 0.154)
    SHARD_MAX_ROBOTS = 256
    #: the fewest steps per call (``call_steps``) for which ``shards=None`` cuts the
    #: workers' robots into blocks of :attr:`SHARD_MAX_ROBOTS`: each block's call has its
    #: own fixed cost (~100-150 us), which the cache repays over enough steps (2 threads,
    #: median us per robot-step, 2 blocks vs 16 at 4096 robots: 100 steps per call 0.172
    #: vs 0.149; 10 steps 0.251 vs 0.301; 1024 robots in 2 vs 4, 10 steps: 0.29 vs 0.34)
    BLOCK_MIN_STEPS = 50

    def __init__(
        self,
        sim: Simulator,
        *,
        compile: bool = False,
        chunk: int = 10,
        layout: str = "auto",
        shards: int | None = None,
        call_steps: int = 100,
    ) -> None:
        why = self.supports(sim)
        if why:
            raise ValueError(f"the fused loop does not support this run: {why}")
        ctrl: FTADPController = sim.controller  # type: ignore[assignment]
        self.sim, self.ctrl = sim, ctrl
        x = sim.x
        dtype, device = x.dtype, x.device
        self.dt = sim.dt
        #: the step of the batch layout, eager and compiled (:class:`~ftadp_torch.step.Step`)
        self.step = Step(sim)
        self.K, self.Kc, self.M = self.step.K, self.step.Kc, ctrl.window_steps
        #: why the robots-innermost step cannot take this run ("" if it can)
        self.rows_refusal = self.rows_supports(sim)
        if not self.rows_refusal:
            self._rows_constants()
        self.hist0 = sim.buffer.history  # the constant history [B, n] (= x0)
        self.t_start = sim.t_start
        self.mask_ones = torch.ones(x.shape[0], dtype=torch.bool, device=device)
        self.zero = torch.zeros((), dtype=dtype, device=device)
        self._compiled: dict[int, Callable] = {}
        self._pending: Callable | None = None  # compiled, not yet called
        self._n_host, self._n_dev = -1, torch.zeros((), dtype=torch.long, device=device)
        #: the laws' rates and leakage ``[alpha_c, alpha_a, eta]`` as a tensor the steps
        #: read (a graph input, not a constant; the rows layout's as an operand): a
        #: scheduler or a caller that changes the optimizers' param_groups between calls
        #: changes them without a recompilation (:func:`_sync_rates` at each call)
        self.hyper = torch.zeros(3, dtype=dtype, device=device)
        self._hyper_host: tuple[float, ...] | None = None
        self.compile = bool(compile)
        self.compile_missing = compiler_missing(device.type) if self.compile else None
        if self.compile_missing is not None:  # no compiler here: the eager fused step
            warn_once(self.compile_missing)
            self.compile = False
            layout = "batch" if layout == "rows" else layout
        if int(chunk) < 1:
            raise ValueError(f"chunk must be >= 1 steps, got {chunk}")
        self.chunk = int(chunk)
        if layout not in ("auto", "batch", "rows"):
            raise ValueError(f"layout must be auto, batch or rows, got {layout!r}")
        if layout == "rows" and not self.compile:
            raise ValueError("layout='rows' is the compiled step's: it needs compile=True")
        #: the rows layout runs ``k`` steps as one compiled loop, else one graph per step:
        #: on a CPU the loop runs in the C++ wrapper; on a GPU its condition would be read
        #: on the host at every step (a sync), so there the step graph runs (no sync)
        self._rows_loop = while_loop is not None and device.type == "cpu"
        if layout == "auto":
            big = x.shape[0] >= self.ROWS_MIN_BATCH
            rows = self.compile and (big or self._rows_loop) and not self.rows_refusal
            layout = "rows" if rows else "batch"
        if layout == "rows" and self.rows_refusal:
            raise ValueError(f"layout='rows' does not take this run: {self.rows_refusal}")
        self.layout = layout
        self.hist0_rows = (
            self.hist0.T.contiguous() if self.hist0.ndim == 2 else self.hist0.reshape(-1, 1)
        )
        self._rows_fns: dict[str, Callable] = {}
        self._every = 0  # the recorder's sample interval, read by the sampled loop graph
        self._rows_key: tuple | None = None
        self._rows_bufs: tuple[Tensor, ...] = ()
        # (the learning mask, its version, the mask as numbers): the mask is held, so a
        # new one is never taken for it
        self._live: tuple[Tensor, int, Tensor] | None = None
        # the rows of the state and the step's outputs in the loop's tensor (_outs_of)
        N, m, nz = x.shape[1], ctrl.m, ctrl.n
        self._out_rows = (N, m, nz, 1, 1, m, 1)
        if layout == "rows":
            self._relayout()
        if isinstance(call_steps, bool) or not isinstance(call_steps, int) or call_steps < 1:
            raise ValueError(f"call_steps must be an int >= 1, got {call_steps!r}")
        threads = max(1, torch.get_num_threads())
        self.shards = self._shards_of(shards, x.shape[0], threads, call_steps)
        #: the threads that run the blocks at a time (the caller's and a pool's)
        self.workers = min(self.shards, threads)
        self._pool: ThreadPoolExecutor | None = None
        self._shard_key: tuple | None = None
        self._shard_views: list[tuple] = []
        self._shard_held: tuple = ()
        # a C++ wrapper around the kernels: the Python one costs more than a small step
        self.options = {"cpp_wrapper": True} if x.device.type == "cpu" else {}
        if self.shards > 1:  # one thread per block
            self.options["cpp.threads"] = 1
        elif layout == "rows" and x.device.type == "cpu" and x.shape[0] < self.ROWS_THREADED_BATCH:
            # a step of a few hundred robots is shorter than the hand-offs of its ~20
            # parallel loops between threads: one thread (us per step, 1 vs 2 threads, a
            # 2-core AMD EPYC: B = 256: 202 vs 269; 512: 350 vs 447; 1024: 640 vs 527,
            # the other way)
            self.options["cpp.threads"] = 1

    def _shards_of(
        self, shards: int | None, batch: int, threads: int, call_steps: int = 100
    ) -> int:
        """The number of blocks the CPU rows loop splits the robots into (1: no split).
        ``shards=None``: the most workers ``w``, up to ``threads``, that split the batch
        evenly into blocks of at least :attr:`SHARD_MIN_ROBOTS` robots; then, for calls
        of at least :attr:`BLOCK_MIN_STEPS` steps (``call_steps``), the fewest blocks, a
        multiple of ``w`` that splits the batch evenly into blocks of that many robots or
        more, whose blocks have at most :attr:`SHARD_MAX_ROBOTS` robots (else the most
        such blocks); an int is taken as given."""
        can = self.layout == "rows" and self._rows_loop
        if shards is None:
            if not can:
                return 1
            lo = self.SHARD_MIN_ROBOTS
            w = max(1, int(threads))
            while w > 1 and (batch % w or batch // w < lo):
                w -= 1
            if call_steps < self.BLOCK_MIN_STEPS:
                return w
            even = [s for s in range(w, batch // lo + 1, w) if batch % s == 0] or [1]
            return next((s for s in even if batch // s <= self.SHARD_MAX_ROBOTS), even[-1])
        if isinstance(shards, bool) or not isinstance(shards, int) or shards < 1:
            raise ValueError(f"shards must be an int >= 1 or None, got {shards!r}")
        if shards > 1 and not can:
            raise ValueError(
                "shards > 1 needs the compiled loop of the rows layout on a CPU "
                "(compile=True, a CPU tensor); "
                f"this loop has the {self.layout!r} layout"
                + ("" if self.layout != "rows" else " with one graph per step")
            )
        if batch % shards:
            raise ValueError(f"shards={shards} must divide the batch of {batch} robots")
        return shards

    # ----------------------------------------------------------------- support
    #: the allow-list of the robots-innermost step (the batch layout's is
    #: :data:`ftadp_torch.step.OPTIONS`): each controller option with the values it has
    #: been shown (tests/test_fused.py) to run; another value runs the batch layout
    ROWS_OPTIONS: dict[str, Callable] = {
        "mode": lambda v: v == "sliding",
        "probing": lambda v: v is None,
        "probing_correction": lambda v: True,  # only read with probing noise
        "basis_opt": lambda v: v is None,
        "replay_size": lambda v: v == 0,
        "learn_critic": lambda v: True,
        "learn_actor": lambda v: True,
        "leak_to_critic": lambda v: True,
        "has_q2": lambda v: True,
        "share_basis": lambda v: v is True,
        "G_const": lambda v: v is not None,
    }

    @staticmethod
    def supports(sim: Simulator) -> str:
        """``""`` if the fused loop can run this simulator (its batch-layout step,
        :func:`ftadp_torch.step.refusal`), else the reason it cannot."""
        return refusal(sim)

    @staticmethod
    def rows_supports(sim: Simulator) -> str:
        """``""`` if the robots-innermost step (:meth:`_step_rows`, the CPU's compiled loop)
        can also run it, else the reason (the run then takes the batch layout)."""
        why = refusal(sim)
        if why:
            return why
        ctrl = sim.controller
        for name in ctrl.OPTIONS:
            check = FusedLoop.ROWS_OPTIONS.get(name)
            if check is None or not check(getattr(ctrl, name)):
                value = getattr(ctrl, name)
                return f"the robots-innermost step does not implement {name}={value!r}"
        if type(sim.system) is not WheeledMobileRobot or sim.system.disturbance is not None:
            return "the plant is not the undisturbed WheeledMobileRobot"
        if type(ctrl.reference) is not SinusoidReference:
            return "the reference is not a SinusoidReference"
        if type(sim.integrator) is not RK4:
            return "the integrator is not rk4"
        if steps_of(sim.delay, sim.dt) in (None, 0):
            return "the plant's delay is not a positive whole number of steps"
        if steps_of(ctrl.delay_estimate, sim.dt) is None:
            return "the delay estimate is not a whole number of steps"
        b = ctrl.critic.basis
        if not (type(b) is PolynomialBasis and b.degree == b.min_degree == 2):
            return "the basis is not the quadratic polynomial one"
        return ""

    def _rows_constants(self) -> None:
        """The robots-innermost step's constants: the quadratic basis's factors as Python
        indices (static rows of the graph) and the controller's matrices as numbers."""
        ctrl, device = self.ctrl, self.sim.x.device
        basis: PolynomialBasis = ctrl.critic.basis  # type: ignore[assignment]
        ia = torch.tensor([a for a, _ in basis.monomials], device=device)
        ib = torch.tensor([b for _, b in basis.monomials], device=device)
        z = torch.tensor(ctrl.critic.zpos.tolist(), device=device)
        Sa = (ia.unsqueeze(1) == z).to(self.sim.x.dtype)  # [l, n]
        Sb = (ib.unsqueeze(1) == z).to(self.sim.x.dtype)
        cols = ctrl.critic.cols.to(device)
        self.ca, self.cb = cols[ia], cols[ib]  # the Gamma columns of each factor
        self.SaT, self.SbT = Sa.T.contiguous(), Sb.T.contiguous()
        self.ca_l, self.cb_l = self.ca.tolist(), self.cb.tolist()
        # for each z_i, the monomials whose first (second) factor is z_i
        self.ja_l = [torch.nonzero(Sa[:, i]).flatten().tolist() for i in range(ctrl.n)]
        self.jb_l = [torch.nonzero(Sb[:, i]).flatten().tolist() for i in range(ctrl.n)]
        self.plant = self.sim.system
        self.has_q2 = bool(ctrl.Q2.any())
        # the controller's constants as numbers, for the robots-innermost step
        sref = ctrl.reference
        self._c = {
            "ref": (
                sref.offset[0].tolist(),
                sref.amplitude[0].tolist(),
                sref.phase[0].tolist(),
                float(sref.frequency),
            ),
            "Xi": ctrl.Xi_const[0].tolist(),
            "l1": ctrl.l1.tolist(),
            "Q1": ctrl.Q1.tolist(),
            "Q2": ctrl.Q2.tolist(),
            "R": torch.diagonal(ctrl.R).tolist(),
            "RT": ctrl.R.T.tolist(),
        }

    def _step(self, n: Tensor, x, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, mask, energy, max_u):
        """One step of the batch layout: :class:`~ftadp_torch.step.Step` with the laws'
        rates from :attr:`hyper`."""
        return self.step(
            n, x, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, mask, energy, max_u, self.hyper
        )

    # ------------------------------------------------------ robots innermost
    def _relayout(self) -> None:
        """Store the run's per-robot tensors robots-innermost (:func:`robots_innermost`),
        in place of the simulator's and controller's own: the same ``[B, ...]`` tensors to
        every reader (logs, checkpoints, the generic step), whose memory the compiled
        step runs through with the robots in the vector lanes.  Idempotent."""
        sim, ctrl = self.sim, self.ctrl
        sim.buffer.values = robots_innermost(sim.buffer.values, 1)
        sim.buffer.rates = robots_innermost(sim.buffer.rates, 1)
        ctrl.psi_buf.values = robots_innermost(ctrl.psi_buf.values, 1)
        ctrl.gamma_buf.values = robots_innermost(ctrl.gamma_buf.values, 1)
        ctrl.r_buf.values = robots_innermost(ctrl.r_buf.values, 1)
        for p in (ctrl.critic.weight, ctrl.actor.weight):  # the optimisers keep the Parameter
            p.data = robots_innermost(p.data, 0)

    def _run_tensors(self) -> tuple[Tensor, ...]:
        sim, ctrl = self.sim, self.ctrl
        return (
            sim.buffer.values,
            sim.buffer.rates,
            ctrl.psi_buf.values,
            ctrl.gamma_buf.values,
            ctrl.r_buf.values,
            ctrl.critic.weight,
            ctrl.actor.weight,
        )

    def _rows_args(self) -> tuple:
        """The robots-innermost views ``[..., B]`` of the run's tensors, re-laid first if
        something replaced one (a tensor, or a weight's ``.data``): reused while the same
        tensors hold the run (checked by identity, storage and strides; the cached views
        keep the storages alive, so a replacement never shares an address with them)."""
        run = self._run_tensors()
        key = tuple((id(t), t.data_ptr(), t.stride()) for t in run)
        if self._rows_key != key:
            sim, ctrl = self.sim, self.ctrl
            self._relayout()
            T = lambda t: t.permute(_perm_rows(t, 1))  # noqa: E731
            self._rows_bufs = (
                T(sim.buffer.values),
                T(sim.buffer.rates),
                T(ctrl.psi_buf.values),
                T(ctrl.gamma_buf.values),
                ctrl.r_buf.values[..., 0],
                ctrl.critic.weight.T,
                ctrl.actor.weight.T,
            )
            run = self._run_tensors()
            self._rows_key = tuple((id(t), t.data_ptr(), t.stride()) for t in run)
        return self._rows_bufs

    def _step_rows(
        self, n: Tensor, x, hx, hf, psi_b, gam_b, r_b, w_c, w_a, live, energy, max_u, h0, hyp
    ):
        """:meth:`_step` on robots-innermost tensors (``x [N, B]``, ``hx [cap, n, B]``,
        ``w_c [l, B]``, ...), written for the compiler: every per-monomial quantity is a
        static row ``[B]`` (``phi`` and ``dphi``, which several loops read, computed once
        as ``[l, B]`` and read as rows), every sum over the monomials a sum of rows, the
        RK4 stages rows (:meth:`WheeledMobileRobot.f_rows`), and the controller's
        constant matrices (``Xi``, ``Q``, ``R``, the gains, the reference) numbers in the
        expressions (:attr:`_c`), so the step compiles to a few loops over the robots with
        the robots in the vector lanes, few stored temporaries and no constant tensors to
        pass.  Same equations, same order; returns the step's outputs
        with the robots last and the next step index.  ``live [B]`` is the learning mask
        as numbers (1 learns, 0 frozen): a compare of numbers vectorises where a mask of
        bools is read byte by byte in every ``[l, B]`` loop.  ``h0 [n, B]`` (or ``[n, 1]``)
        is the constant history before the run (an argument, so a shard gets its
        columns)."""
        ctrl, dt, nz, c = self.ctrl, self.dt, self.ctrl.n, self._c
        K, Kc, M = self.K, self.Kc, self.M
        cap, capp, Mp = hx.shape[0], psi_b.shape[0], M + 1
        t = n.to(x.dtype) * dt + self.t_start
        # ---- the controller at t_n: Gamma (6)-(7), the features (48), the control (62)
        off, amp, ph, fr = c["ref"]
        y = x[:nz].unbind(0)
        xd = [off[i] + amp[i] * torch.sin(ph[i] + fr * t) for i in range(nz)]
        zr = [y[i] - xd[i] for i in range(nz)]  # z, rows [B]
        psi = torch.stack([*zr, *(xd[i].expand_as(zr[i]) for i in range(nz))])  # [2n, B]
        psi_b.index_copy_(0, (n % capp).reshape(1), psi.unsqueeze(0))
        psi_del = psi if Kc == 0 else _row(psi_b, torch.clamp(n - Kc, min=0) % capp)
        G = torch.cat((psi, psi_del), dim=0)  # [4n, B]
        g = G.unbind(0)
        Pa = [g[j] for j in self.cb_l]  # d phi_j / d g_{a_j}
        Pb = [g[j] for j in self.ca_l]  # d phi_j / d g_{b_j}
        Pa_t, Pb_t = G.index_select(0, self.cb), G.index_select(0, self.ca)  # the same, [l, B]
        L = len(Pa)
        phi_t = Pa_t * Pb_t  # (48), [l, B]
        phi = phi_t.unbind(0)
        z = torch.stack(zr)  # [n, B]
        ft = (sig(z, 2 * ctrl.b - 1)).unbind(0)
        Xi, l1 = c["Xi"], c["l1"]  # [m][n], [n]

        def preactivation(w: tuple[Tensor, ...]) -> Tensor:  # Xi (grad_z(w^T phi) + ft), [m, B]
            gz = [
                _rowsum([w[j] * Pa[j] for j in self.ja_l[i]])
                + _rowsum([w[j] * Pb[j] for j in self.jb_l[i]])
                + ft[i] * l1[i]
                for i in range(nz)
            ]
            rows = [_rowsum([Xi[k][i] * gz[i] for i in range(nz)]) for k in range(len(Xi))]
            return torch.stack(rows).clamp(-ctrl.a_max, ctrl.a_max)

        wc, wa = w_c.unbind(0), w_a.unbind(0)
        tanh_c, tanh_a = torch.tanh(preactivation(wc)), torch.tanh(preactivation(wa))
        u = tanh_a * (-ctrl.eps)  # [m, B]
        ur = u.unbind(0)
        U = [saturation_cost(ur[k].unsqueeze(-1), ctrl.eps) * c["R"][k] for k in range(len(ur))]
        r = _quadratic_rows(zr, c["Q1"]) + _rowsum(U)  # (9) per input, R diagonal
        if self.has_q2:
            r = r + _quadratic_rows(g[2 * nz : 3 * nz], c["Q2"])
        slot = (n % Mp).reshape(1)
        gam_b.index_copy_(0, slot, G.unsqueeze(0))
        r_b.index_copy_(0, slot, r.unsqueeze(0))
        learns = live > 0
        active = live * (n >= M).to(live.dtype) > 0  # (compares of numbers only, see above)
        # ---- the IRL residual (63) and the critic law (65)
        value = _rowsum([q * p for q, p in zip(wc, phi)])  # w_c^T phi (before the update)
        if ctrl.learn_critic:
            integral = (_row(ctrl.window_table, n % Mp).unsqueeze(-1) * r_b).sum(0)  # [B]
            Go = _row(gam_b, (n + 1) % Mp)  # Gamma one window back, [4n, B]
            Go_a, Go_b = Go.index_select(0, self.ca), Go.index_select(0, self.cb)
            dphi_t = phi_t * ctrl.discount_T - Go_a * Go_b
            dphi = dphi_t.unbind(0)
            z_B = integral * ctrl.kappa + _rowsum([wc[j] * dphi[j] for j in range(L)])
            norm = 1.0 + _rowsum([d * d for d in dphi])
            coef = torch.where(active, z_B / (norm * norm) * (hyp[0] * (-dt)), 0.0)
            # the update as one [l, B] expression (the rows only feed the sums above); a
            # frozen robot keeps its weights exactly, even when its state is not finite
            w_c.add_(torch.where(active, dphi_t * coef, 0.0))
            # w_c^T phi with the updated weights, from the old ones (no re-read of w_c)
            value = value + coef * _rowsum([d * p for d, p in zip(dphi, phi)])
        else:
            z_B = None
        # ---- the input error (66) and the actor law (68)
        z_u = u + tanh_c * ctrl.eps
        if ctrl.learn_actor:
            ta = tanh_a.unbind(0)
            Rz = _linear_rows(z_u.unbind(0), c["RT"])  # R z_u
            v = [(1 - ta[k] * ta[k]) * Rz[k] for k in range(len(ta))]
            xtv = torch.stack(_linear_rows(v, Xi))  # Xi^T v, [n, B]
            mm = small_matmul
            g_w = Pa_t * mm(xtv, self.SaT, 0) + Pb_t * mm(xtv, self.SbT, 0)  # (67), [l, B]
            rate_a = g_w * (-ctrl.eps)
            rate_a = rate_a + hyp[2] * (w_a - w_c if ctrl.leak_to_critic else w_a)
            rate_a = rate_a * (-hyp[1])
            w_a.add_(torch.where(learns, rate_a, 0.0), alpha=dt)
        # ---- the plant over [t_n, t_n + dt] (RK4 on (104), the delayed state from history)
        pre = n < K
        j1 = n - K
        # (row by row: the stages stay in registers, only x_new is stored)
        d1 = torch.where(pre, h0, _row(hx, torch.clamp(j1, min=0) % cap))
        f = self.plant.f_rows
        xr, ur = x.unbind(0), u.unbind(0)
        k1 = f(t, xr, d1.unbind(0), ur)
        idx = (n % cap).reshape(1)
        hx.index_copy_(0, idx, x[:nz].unsqueeze(0))
        hf.index_copy_(0, idx, torch.stack(k1[:nz]).unsqueeze(0))
        i0, i1 = torch.clamp(j1, min=0) % cap, torch.clamp(j1 + 1, min=0) % cap
        herm = (_row(hx, i0) + _row(hx, i1)) * 0.5 + (_row(hf, i0) - _row(hf, i1)) * (0.125 * dt)
        dm = torch.where(pre, h0, herm).unbind(0)
        d4 = torch.where(n + 1 < K, h0, _row(hx, torch.clamp(j1 + 1, min=0) % cap)).unbind(0)
        hstep = 0.5 * dt
        N = len(xr)
        k2 = f(t, [xr[i] + hstep * k1[i] for i in range(N)], dm, ur)
        k3 = f(t, [xr[i] + hstep * k2[i] for i in range(N)], dm, ur)
        k4 = f(t, [xr[i] + dt * k3[i] for i in range(N)], d4, ur)
        x_new = torch.stack(
            [xr[i] + (dt / 6.0) * ((k2[i] + k3[i]) * 2.0 + k1[i] + k4[i]) for i in range(N)]
        )
        if energy is not None:
            _accumulate(energy, u, r, t, ctrl.chi, dt, 0)
            torch.maximum(max_u, u.abs().amax(0), out=max_u)
        return x_new, u, z, r, z_B, z_u, value, n + 1

    def _loop_rows(
        self, n, stop, flat, hx, hf, psi_b, gam_b, r_b, w_c, w_a, live, energy, max_u, h0, hyp, smp
    ):
        """:meth:`_step_rows` from step ``n`` to ``stop`` (0-d int64 tensors) as one
        ``torch.while_loop``, the buffers and weights updated in place: one compiled call
        runs any number of steps (a call costs 250-420 us on a slow CPU before any work;
        a graph of several unrolled steps compiles for minutes).  ``flat`` holds the
        state and the last step's outputs as rows (:meth:`_outs_of`): the state ``x
        [N, B]`` is read from it and each step writes its new state and outputs over it
        (``z_B`` zero where the critic does not learn), so the loop carries the step
        index alone: a carried value is a new tensor at every iteration (allocated and
        freed, with its handle: a third of a 16-robot step), and one tensor, not seven
        views of one (which the loop refuses as aliased inputs).  ``smp`` is ``None`` or
        the recorder's series that the loop writes as it goes (:meth:`_sample_rows`);
        returns ``stop``."""
        # an int: the graph guards on nothing of sim.x (its strides change after a call)
        N = self._out_rows[0]

        def cond(i):
            return i < stop

        def body(i):
            x1, u, z, r, z_B, z_u, value, i1 = self._step_rows(
                i, flat[:N], hx, hf, psi_b, gam_b, r_b, w_c, w_a, live, energy, max_u, h0, hyp
            )
            if smp is not None:
                self._sample_rows(i1, x1, u, w_c, w_a, *smp)
            row = lambda v: v.unsqueeze(0)  # noqa: E731
            z_B = torch.zeros_like(r) if z_B is None else z_B
            flat.copy_(torch.cat((x1, u, z, row(r), row(z_B), z_u, row(value))))
            return (i1,)

        return while_loop(cond, body, (n,))[0]

    def _sample_rows(self, c, x, u, w_c, w_a, err_s, x_s, xd_s, u_s, wc_s, wa_s) -> None:
        """:meth:`Recorder.write` inside the loop, after the step that ends at step count
        ``c`` (0-d): if ``c`` is a multiple of the recorder's ``every``, slot
        ``c // every`` gets the error norm ``|y - y_d(t_c)|`` of the robots (``err_s
        [K+1, B]``), the reference at ``t_c`` (``xd_s [K+1, n]``) and the state, the step's
        input and the updated weights of the first ``R`` robots (``x_s [K+1, R, N]``,
        ``u_s [K+1, R, m]``, ``wc_s``/``wa_s [K+1, R, l]``), the same numbers the trainer's
        :meth:`Recorder.record` writes after the step; else the recorder's scratch row
        (row ``K``, never read) gets them: a store with no branch and no read, and no
        slot but the sample's is touched.  The robots are rows: ``x [N, B]``,
        ``u [m, B]``, ``w [l, B]``.  The times (host) and the recorder's count are the
        caller's."""
        nz, every = self.ctrl.n, self._every
        off, amp, ph, fr = self._c["ref"]
        t = c.to(x.dtype) * self.dt + self.t_start
        xd = [off[i] + amp[i] * torch.sin(ph[i] + fr * t) for i in range(nz)]  # 0-d each
        err = torch.sqrt(_rowsum([(x[i] - xd[i]) * (x[i] - xd[i]) for i in range(nz)]))
        K = err_s.shape[0] - 1  # (the slots of a run's recorder never wrap: see _check_rec)
        s = torch.where(c % every == 0, (c // every) % K, K).reshape(1)
        R = x_s.shape[1]
        for buf, v in (
            (err_s, err),
            (xd_s, torch.stack(xd)),
            (x_s, x[:, :R].T),
            (u_s, u[:, :R].T),
            (wc_s, w_c[:, :R].T),
            (wa_s, w_a[:, :R].T),
        ):
            buf.index_copy_(0, s, v.unsqueeze(0))

    def _chunk(self, k: int) -> Callable:
        def run(n, x, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, mask, energy, max_u):
            out = None
            for i in range(k):
                out = self._step(
                    n + i, x, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, mask, energy, max_u
                )
                x = out[0]
            return out

        return run

    def _compiled_chunk(self) -> Callable:
        if self.chunk not in self._compiled:
            self._compiled[self.chunk] = self._pending = torch.compile(
                own_code(self._chunk(self.chunk)),
                fullgraph=True,
                dynamic=False,
                options=self.options,
            )
        return self._compiled[self.chunk]

    def _outs_of(self, flat: Tensor) -> tuple[Tensor, ...]:
        """The state and the last step's outputs of a call of the loop
        (:meth:`_loop_rows`) as rows of one tensor ``flat [N + 2 m + n + 3, B]``:
        ``(x [N, B], u [m, B], z [n, B], r [B], z_B [B], z_u [m, B], value [B])``, each
        contiguous (one allocation, and one ``cat`` joins the shards' outputs)."""
        x, u, z, r, z_B, z_u, value = flat.split_with_sizes(self._out_rows)
        return x, u, z, r[0], z_B[0], z_u, value[0]

    def _flat_of(self, B: int) -> Tensor:
        """A new ``[N + 2 m + n + 3, B]`` tensor for :meth:`_outs_of`."""
        return self.sim.x.new_empty(sum(self._out_rows), B)

    def _rows_compiled(self, sampled: bool) -> Callable:
        """The compiled rows graph: the loop of steps (with or without the recorder's
        samples: two graphs) or, where the loop does not compile, one step."""
        key = ("loop+samples" if sampled else "loop") if self._rows_loop else "step"
        if key not in self._rows_fns:
            fn = self._loop_rows if self._rows_loop else self._step_rows
            # (the loop runs on a CPU only: its temporaries on the stack, see _compiling)
            stack = self._rows_loop and stack_supported()
            opts = {**self.options, **STACK_OPTIONS} if stack else self.options
            self._rows_fns[key] = self._pending = torch.compile(
                own_code(fn), fullgraph=True, dynamic=False, options=opts
            )
        return self._rows_fns[key]

    def _fallback(self, e: Exception) -> None:
        warnings.warn(
            f"torch.compile failed ({type(e).__name__}: {str(e)[:200]}); "
            "running the fused loop eagerly",
            stacklevel=3,
        )
        self.compile, self.layout, self._pending = False, "batch", None

    def _advance_rows(
        self, k: int, mask: Tensor, energy, max_u, rec: Recorder | None
    ) -> tuple | None:
        """``k`` compiled robots-innermost steps: one call of the loop graph (per shard,
        :meth:`_run_shards`; or, where the loop does not compile, ``k`` calls of the
        one-step graph); ``None`` if the compiler failed (then nothing has run).  With
        ``rec`` the loop writes its samples (:meth:`_sample_rows`; the step graph: after
        each step that ends on one)."""
        sim = self.sim
        bufs = self._rows_args()
        x = sim.x.T.contiguous()  # [N, B]: a view of the last step's output, no copy
        if self._live is None or self._live[0] is not mask or self._live[1] != mask._version:
            self._live = (mask, mask._version, mask.to(x.dtype))
        live = self._live[2]
        n, h0 = self._n_dev, self.hist0_rows
        smp = None if rec is None else tuple(rec.data[key] for key in SERIES[1:])
        if rec is not None:
            self._every = rec.every
        while True:
            fn = self._rows_compiled(rec is not None)
            first = fn is self._pending  # this call compiles
            try:
                with _compiling(self._rows_loop) if first else contextlib.nullcontext():
                    if self._rows_loop and self.shards > 1:
                        out = self._run_shards(fn, n, k, x, bufs, live, energy, max_u, smp, first)
                    elif self._rows_loop:
                        # a new tensor at every call: what a caller holds is kept
                        flat = self._flat_of(x.shape[1])
                        flat[: x.shape[0]].copy_(x)  # (stepped in place)
                        stop = fn(n, n + k, flat, *bufs, live, energy, max_u, h0, self.hyper, smp)
                        out = (stop, *self._outs_of(flat))
                    else:
                        out = fn(n, x, *bufs, live, energy, max_u, h0, self.hyper)
            except Exception as e:  # a compiler error is raised before the graph runs
                if not first:
                    raise
                if self._rows_loop:  # the loop did not compile: one graph per step
                    warnings.warn(
                        f"the compiled loop of steps failed ({type(e).__name__}: "
                        f"{str(e)[:200]}); compiling one step per call",
                        stacklevel=3,
                    )
                    self._rows_loop, self.shards, self._rows_fns = False, 1, {}
                    self.workers = 1
                    if x.shape[1] >= self.ROWS_THREADED_BATCH:
                        self.options.pop("cpp.threads", None)
                    continue
                self._fallback(e)
                return None
            self._pending = None
            break
        if self._rows_loop:
            n, x, u, z, r, z_B, z_u, value = out
        else:
            c = sim.n + 1  # the step count after the step just run
            for j in range(k):
                if j:
                    out = fn(out[-1], out[0], *bufs, live, energy, max_u, h0, self.hyper)
                if rec is not None and (c + j) % rec.every == 0:
                    self._write_sample(rec, c + j, out[0].T, out[1].T)
            x, u, z, r, z_B, z_u, value, n = out
        self._n_dev = n
        if not self.ctrl.learn_critic:
            z_B = None
        t = lambda a: None if a is None else a.T  # noqa: E731
        return x.T, u.T, z.T, r, z_B, t(z_u), value, r  # (no probing: r is the applied one)

    def _run_shards(self, fn, n, k, x, bufs, live, energy, max_u, smp, first: bool) -> tuple:
        """The loop graph on each shard's robots (:meth:`_views_of_shards`): worker ``j``
        runs shards ``j, j + W, ...`` one after another (``W`` = :attr:`workers`), worker
        0 in this thread and the others in the pool's threads at the same time, the
        outputs joined along the robots; the same tuple as one call on the whole batch.

        Each shard's kernels run on one thread, so no thread waits for another between
        the ~20 loops of a step (a thread team on one batch meets at a barrier after each,
        which costs more than a few hundred robots' work); the compiled call releases the
        GIL for its whole loop.  The robots are independent (no sum across robots in a
        step), so a shard computes what the whole batch computes for its robots.  The
        first call, which compiles, runs the shards one after another (the others then
        find the graph); every shard has the same shape and strides: one graph.  The only
        state the compiled kernels share across threads is torch's integer-division error
        flag, which a step of constant divisors never sets."""
        S = self.shards
        views = self._views_of_shards(bufs, live, energy, max_u, smp)
        b = x.shape[1] // S
        stop = n + k

        def call(i: int) -> tuple:
            args, flat, x1, (mine, cols) = views[i]
            # (one call: the GIL let go once, not per copy; the state's columns in too)
            torch._foreach_copy_([*mine, x1], [*cols, x[:, i * b : (i + 1) * b]])
            try:
                return fn(n, stop, flat, *args)
            finally:  # the steps that ran, back in the run's tensors (also on an error)
                torch._foreach_copy_(cols, mine)

        W = self.workers

        def calls(j: int) -> list:  # worker j's blocks, one after another
            return [call(i) for i in range(j, S, W)]

        if first or W == 1:
            stops = calls(0) if W == 1 else [call(i) for i in range(S)]
        else:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(W - 1, thread_name_prefix="ftadp-shard")
                weakref.finalize(self, self._pool.shutdown, wait=False)
            futures = [self._pool.submit(_no_grad_call, calls, j) for j in range(1, W)]
            try:
                stops = calls(0)
            finally:  # never return while a shard still runs on the run's tensors
                wait(futures)
            for f in futures:
                stops += f.result()
        # the shards' states and outputs (their own tensors, reused by the next call)
        # joined in one new tensor
        return (stops[0], *self._outs_of(torch.cat([v[1] for v in views], dim=1)))

    def _views_of_shards(self, bufs, live, energy, max_u, smp) -> list[tuple]:
        """Per shard, ``(args, flat, x, (mine, cols))``: ``args`` the inputs of the loop
        graph after ``flat``: the columns of the run's stores (views, updated in
        place), of the mask, the accumulators and the constant history, and last the
        recorder's series (or ``None``): the error's columns, and the series of the first
        ``R`` robots for shard 0 (which holds them, ``R <= B / shards``), a scratch copy
        of them for the others (same graph, never read); ``flat`` the shard's own state
        and outputs (:meth:`_outs_of`; the caller gets them joined in a new tensor), ``x``
        its state's rows.  Reused while the same tensors come (the tensors are held, so an
        id is never another tensor's).

        The arrays that every step rewrites or reads whole (the weights, the window of
        rewards, the accumulators: ``(2 l + M + 3) B`` numbers) are the shard's own
        contiguous copies (``mine``) instead of columns (``cols``, in the same order):
        :meth:`_run_shards` copies them in before the call and back after it.
        A row of columns ends where the next shard's begins, and two cores writing the
        two ends of a row at every step contend (most likely for the cache lines about
        the border, where one core's prefetching reaches into the other's half): at 128
        robots per shard (1 KiB a row) that made each shard's loop 30-40 %
        slower than alone; with these arrays apart, nearly as fast as one alone
        (``FusedLoop`` rows, 2 shards of 128 robots on a 2-core AMD EPYC, us per robot-step:
        0.89 shared, 0.70-0.75 own copies, 0.67 all tensors apart, 0.63-0.66 one shard
        alone).  The history rings stay columns: a step touches a few of their rows."""
        key = (self._rows_key, id(live), id(energy), id(max_u), None if smp is None else id(smp[0]))
        if self._shard_key != key:
            B = live.shape[0]
            b, h0 = B // self.shards, self.hist0_rows
            hx, hf, psi_b, gam_b, r_b, w_c, w_a = bufs
            self._shard_views = []
            for i in range(self.shards):
                s = slice(i * b, (i + 1) * b)
                own: list[tuple[Tensor, Tensor]] = []
                args = (
                    *(t[..., s] for t in (hx, hf, psi_b, gam_b)),
                    *(_own_copy(t[..., s], own) for t in (r_b, w_c, w_a)),
                    live[s],
                    None if energy is None else _own_copy(energy[..., s], own),
                    None if max_u is None else _own_copy(max_u[s], own),
                    h0[:, s] if h0.shape[1] == B else h0,
                    self.hyper,
                    None
                    if smp is None
                    else (smp[0][:, s], *(t if i == 0 else torch.empty_like(t) for t in smp[1:])),
                )
                flat = self._flat_of(b)
                own_ = ([m for m, _ in own], [c for _, c in own])
                self._shard_views.append((args, flat, self._outs_of(flat)[0], own_))
            self._shard_key, self._shard_held = key, (live, energy, max_u, smp)
        return self._shard_views

    @torch.no_grad()
    def advance(
        self,
        k: int,
        energy: Tensor | None = None,
        max_u: Tensor | None = None,
        rec: Recorder | None = None,
    ):
        """Run ``k >= 1`` steps; returns the input of the last one ``[B, m]``.  With
        ``compile=True`` the robots-innermost layout runs the ``k`` steps in one compiled
        call (any ``k``, one graph); the batch layout runs the whole chunks of ``chunk``
        steps compiled and the rest eagerly.

        ``rec``: a :class:`~ftadp_torch.samples.Recorder` of this run whose slots up to
        the current step are written (``rec.k == n // rec.every + 1`` after ``n`` steps);
        every step of the ``k`` that ends on a multiple of ``rec.every`` is recorded as
        :meth:`Recorder.record` would after it, so a caller runs a whole logging interval
        in one call.  The CPU loop of the rows layout writes the samples inside its
        compiled loop (if ``rec.R`` robots fit in one shard); elsewhere the steps run
        in pieces that end on the samples."""
        sim, ctrl = self.sim, self.ctrl
        k = int(k)
        if k < 1:
            raise ValueError(f"k must be >= 1 steps, got {k}")
        n0 = sim.n
        _sync_rates(self)
        if rec is not None:
            self._check_rec(rec, k)
            if not self._samples_in_loop(rec):
                return self._advance_in_pieces(k, energy, max_u, rec)
        mask = self.mask_ones if ctrl.diverged_mask is None else ctrl.diverged_mask
        if self._n_host != sim.n:  # the step counter lives on the device (no copy per chunk)
            self._n_dev = torch.tensor(sim.n, device=sim.x.device)
        res = None
        if self.layout == "rows":
            res = self._advance_rows(k, mask, energy, max_u, rec)
        if res is None:
            if rec is not None:  # the compiler failed before a step ran: in pieces
                return self._advance_in_pieces(k, energy, max_u, rec)
            res = self._advance_batch(k, mask, energy, max_u)
        x, u, z, r, z_B, z_u, value, r_applied = res
        self._n_host = sim.n + k
        sim.x, sim.u = x, u
        sim.n += k
        sim.buffer.count += k
        for buf in (ctrl.psi_buf, ctrl.gamma_buf, ctrl.r_buf, ctrl.q_buf):
            if buf is not None:
                buf.count += k
        ctrl.count += k
        last = {"u": u, "r": r, "r_applied": r_applied, "z": z, "value": value}
        if z_B is not None and ctrl.count > ctrl.window_steps:
            last["z_B"] = z_B  # (sampled: the residual of the last update, as the eager)
        if ctrl.learn_actor:
            last["z_u"] = z_u
        ctrl.last.update(last)
        if rec is not None and not rec.wraps:  # the samples' times (host), the count
            times = [sim.t_start + (j * rec.every) * sim.dt for j in rec.slots(n0, sim.n)]
            if times:
                s0 = n0 // rec.every + 1
                rec.data["t"][s0 : s0 + len(times)] = torch.tensor(times, dtype=torch.float64)
            rec.k = sim.n // rec.every + 1
        return u

    @torch.no_grad()
    def restart(self, x0: Tensor) -> None:
        """Start the run again at ``t_start`` from the constant history ``x0 [B, n]`` (the
        controlled states; the plant's initial auxiliary states and a zero input), the
        weights and the learning mask as they are: the simulator and controller are then
        what a new run of the same configuration would be, in the same tensors, so the
        compiled graphs go on without a recompilation.  The rings are zeroed in place, as
        a new run's are."""
        sim, ctrl = self.sim, self.ctrl
        x, n = sim.x, ctrl.n
        if tuple(x0.shape) != (x.shape[0], n):
            raise ValueError(f"x0 must be [{x.shape[0]}, {n}], got {list(x0.shape)}")
        x0 = x0.to(dtype=x.dtype, device=x.device)
        aux = sim.system.initial_aux(x.shape[0], x.dtype, x.device)
        sim.x = torch.cat((x0, aux), dim=-1)
        sim.u = sim.system.zero_input(x.shape[0], x.dtype, x.device)
        for buf in (sim.buffer, ctrl.psi_buf, ctrl.gamma_buf, ctrl.r_buf, ctrl.q_buf):
            if buf is None:
                continue
            buf.count = 0
            for ring in (buf.values, buf.rates):
                if ring is not None:
                    ring.zero_()
        self.step.z_B_held.zero_()
        sim.n = ctrl.count = 0
        self.hist0.copy_(x0)  # (the simulator's constant history: the same tensor)
        self.hist0_rows.copy_(x0.reshape(self.hist0_rows.shape[::-1]).T)
        ctrl.last.clear()
        self._n_host = -1

    # ----------------------------------------------------------------- samples
    def _check_rec(self, rec: Recorder, k: int) -> None:
        n, B = self.sim.n, self.sim.x.shape[0]
        if rec.B != B or rec.device != self.sim.x.device or rec.dtype != self.sim.x.dtype:
            raise ValueError(
                f"the recorder holds {rec.B} robots of {rec.dtype} on {rec.device}; "
                f"this run has {B} of {self.sim.x.dtype} on {self.sim.x.device}"
            )
        if rec.wraps:  # a scratch recorder: any step count
            return
        if rec.k != n // rec.every + 1:
            raise ValueError(
                f"the recorder has {rec.k} samples; after {n} steps, every {rec.every}, "
                f"it should have {n // rec.every + 1}"
            )
        if (n + k) // rec.every >= rec.K:
            raise ValueError(
                f"{k} more steps reach step {n + k}, past the recorder's last slot "
                f"({rec.K - 1} x {rec.every} steps)"
            )

    def _samples_in_loop(self, rec: Recorder) -> bool:
        """Whether the compiled CPU loop writes ``rec``'s samples (shard 0 holds the
        first ``R`` robots)."""
        B = self.sim.x.shape[0]
        return self.layout == "rows" and self._rows_loop and rec.R <= B // self.shards

    def _write_sample(self, rec: Recorder, c: int, x: Tensor, u: Tensor) -> None:
        """:meth:`Recorder.write` of slot ``c // every`` after step count ``c``, from the
        state ``x [B, N]`` and the last input ``u [B, m]``."""
        sim, ctrl = self.sim, self.ctrl
        t = sim.t_start + c * sim.dt
        w = (ctrl.critic.weight, ctrl.actor.weight)
        slot = c // rec.every
        rec.write(slot % rec.K if rec.wraps else slot, t, x, ctrl.reference(t), u, *w, ctrl.n)

    def _advance_in_pieces(self, k: int, energy, max_u, rec: Recorder):
        """``k`` steps in pieces that end on the recorder's samples, each recorded after
        its piece (:meth:`Recorder.record`)."""
        sim, e = self.sim, rec.every
        end, u = sim.n + k, None
        while sim.n < end:
            c = min(end, (sim.n // e + 1) * e)
            u = self.advance(c - sim.n, energy, max_u)
            if c % e == 0:
                self._write_sample(rec, c, sim.x, u)
                rec.k = rec.k if rec.wraps else c // e + 1
        return u

    def _advance_batch(self, k: int, mask: Tensor, energy, max_u) -> tuple:
        """``k`` steps of the batch layout: compiled, the whole chunks of ``chunk`` steps
        (one graph) and the rest eagerly; else all eagerly."""
        sim, ctrl = self.sim, self.ctrl
        whole = k // self.chunk if self.compile else 0
        pieces = [(self._compiled_chunk(), self.chunk)] * whole if whole else []
        if k - whole * self.chunk:
            pieces.append((self._chunk(k - whole * self.chunk), k - whole * self.chunk))
        x = sim.x
        bufs = (
            sim.buffer.values,
            sim.buffer.rates,
            ctrl.psi_buf.values,
            ctrl.gamma_buf.values,
            ctrl.r_buf.values[..., 0],
            None if ctrl.q_buf is None else ctrl.q_buf.values,
            ctrl.critic.weight,
            ctrl.actor.weight,
        )
        for fn, size in pieces:
            args = (self._n_dev, x, *bufs, mask, energy, max_u)
            if fn is self._pending:  # the first call compiles: a failure falls back to eager
                try:
                    with _compiling():
                        out = fn(*args)
                except Exception as e:  # a compiler error is raised before the graph runs
                    self._fallback(e)
                    fn = self._chunk(size)
                    out = fn(*args)
                self._pending = None
            elif not self.compile and fn is self._compiled.get(self.chunk):
                out = self._chunk(size)(*args)  # (fallen back on an earlier piece)
            else:
                out = fn(*args)
            x = out[0]
            self._n_dev = self._n_dev + size
        return out
