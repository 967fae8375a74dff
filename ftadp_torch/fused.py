r"""The closed loop of a simulator and an FT-ADP controller, advanced ``k`` steps at a time.

:class:`FusedLoop` runs exactly the steps of :class:`~ftadp_torch.sim.Simulator` with an
:class:`~ftadp_torch.controller.FTADPController` (same equations, same order, same
buffers: it works in place on the simulator's and controller's tensors), as one function
of fixed-shape tensors: the step of :mod:`ftadp_torch.step`, for every basis, plant and
option that its allow-list takes (:meth:`FusedLoop.supports` names what it refuses;
that runs on the generic eager loop).  Every ring index comes from a step-counter
tensor: no Python branch on data and no host sync.

``compile=True`` hands the step to :func:`torch.compile` (cached on disk across runs;
the first call pays the compilation, which ``ftadp-bench`` and ``metrics.json`` report
apart), in one of two layouts:

* ``layout="batch"``: the tensors as the simulator holds them, ``[B, ...]``; a chunk of
  ``chunk`` steps is one graph, the rest of a call runs eagerly (with a replay stack the
  steps between two of its recordings so, each recording step eagerly: its
  eigendecomposition and its new tensors, :meth:`~ftadp_torch.replay.ReplayMixin.
  replay_update`, between two graphs);
* ``layout="rows"`` (the default on a CPU, from one robot, and from
  :attr:`FusedLoop.ROWS_MIN_BATCH` robots on a GPU, where the run is one the
  robots-innermost step takes, :meth:`~ftadp_torch.rows.RowsLayout.rows_supports`):
  :mod:`ftadp_torch.rows`, the robots in the vector lanes, a call's ``k`` steps one
  ``torch.while_loop`` in one graph on a CPU, large batches in shards
  (:mod:`ftadp_torch.shards`).

``advance(k, rec=recorder)`` also writes the run's decimated samples
(:class:`~ftadp_torch.samples.Recorder`) of the ``k`` steps: the CPU loop inside its
compiled graph, every other form in pieces that end on the samples.  So the trainer
calls the loop once per logging interval (100 steps by default), not once per sample.
:meth:`FusedLoop.restart` starts the run again from new initial states in the same
tensors (the value check steps a run's compiled graph so).

Every step equals the generic loop's to rounding (``tests/test_step.py``,
``tests/test_fused.py``).  With ``b < 1`` the sampled loop chatters in a small band
around ``z = 0``, where ``sig(z)^(2b-1)`` has an infinite slope: there rounding decides
signs, so two correct runs (fused and eager, or eager on two machines) agree to the
width of that band, not to rounding; the metrics agree (the default run: tail RMS equal
to 4e-7 relative).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import Tensor

from . import graphs
from .controller import FTADPController
from .graphs import (  # noqa: F401 (re-exported)
    LOOP_SINCE,
    Chunks,
    _compiling,
    own_code,
    signature,
    while_loop,
)
from .rows import RowsLayout, robots_innermost  # noqa: F401 (re-exported)
from .rows_loop import RowsLoop
from .samples import LoopSamples, Recorder
from .shards import Shards
from .sim import Simulator
from .step import HYPER, Step, hyper_values, refusal
from .toolchain import compiler_missing, warn_once


def _sync_rates(loop) -> None:
    """Copy the controller's :data:`~ftadp_torch.step.HYPER` values (the optimizers'
    ``lr``/``eta``, ``eps``, ``kappa``, ...) into ``loop.hyper`` where they changed (a copy
    to the device only then)."""
    now = hyper_values(loop.ctrl)
    if now != loop._hyper_host:
        loop.hyper.copy_(torch.tensor(now, dtype=loop.hyper.dtype))
        loop._hyper_host = now


class FusedLoop(RowsLayout, RowsLoop, Shards, LoopSamples):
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
        self._pending: Callable | None = None  # compiled, not yet called
        self._n_host, self._n_dev = -1, torch.zeros((), dtype=torch.long, device=device)
        #: the settings :data:`~ftadp_torch.step.HYPER` (the laws' rates and leakage,
        #: ``eps``, ``kappa``, ``chi``, ``b``) as a tensor the steps read (a graph input,
        #: not a constant; the rows layout's as an operand): a scheduler that changes the
        #: optimizers' param_groups between calls, or another loop of the same shapes in
        #: the process (:meth:`_signature`), runs without a recompilation
        #: (:func:`_sync_rates` at each call)
        self.hyper = torch.zeros(len(HYPER), dtype=dtype, device=device)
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
        if self.step.replay_learns and self.compile:  # graphs that tile the steps between
            # two recordings (each recording step runs eagerly), not leaving eager steps
            self.chunk = math.gcd(self.chunk, ctrl.replay_interval() - 1)
        if layout not in ("auto", "batch", "rows"):
            raise ValueError(f"layout must be auto, batch or rows, got {layout!r}")
        if layout == "rows" and not self.compile:
            raise ValueError("layout='rows' is the compiled step's: it needs compile=True")
        #: the rows layout runs ``k`` steps as one compiled loop, else one graph per step:
        #: on a CPU the loop runs in the C++ wrapper; on a GPU its condition would be read
        #: on the host at every step (a sync), so there the step graph runs (no sync)
        self._rows_loop = graphs.while_loop is not None and device.type == "cpu"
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
        # (and, with probing noise, the applied input's utility: else it is r)
        self._out_rows = (N, m, nz, 1, 1, m, 1) + ((1,) if self.step.probing else ())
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

        #: the batch layout's calls: whole chunks of ``chunk`` steps compiled, the rest
        #: eagerly (:class:`~ftadp_torch.graphs.Chunks`)
        self._batch = Chunks(
            self._chunk,
            self.chunk,
            compile=self.compile,
            key=lambda: self._signature("chunk"),
            options=self.options,
            what="running the fused loop eagerly",
            on_fallback=lambda e: self._eager_from_now(),
        )

    # ----------------------------------------------------------------- support
    @staticmethod
    def supports(sim: Simulator) -> str:
        """``""`` if the fused loop can run this simulator (its batch-layout step,
        :func:`ftadp_torch.step.refusal`), else the reason it cannot."""
        return refusal(sim)

    def _step(
        self, n: Tensor, x, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, mask, energy, max_u,
        rp=None, record=None,
    ):  # fmt: skip
        """One step of the batch layout: :class:`~ftadp_torch.step.Step` with the laws'
        rates from :attr:`hyper` (``rp``, ``record``: a replay stack's, see there)."""
        return self.step(
            n, x, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, mask, energy, max_u, self.hyper,
            rp=rp, record=record,
        )  # fmt: skip

    def _signature(self, kind: str) -> tuple:
        """The key of a compiled graph's shared code object (:func:`~ftadp_torch.graphs.
        shared_code`): the run's tensors' shapes and strides, the layout and its options;
        loops with the same key (a sweep's jobs in one process) run the same graphs."""
        sim, ctrl = self.sim, self.ctrl
        opts = tuple(sorted(self.options.items()))
        bufs = (ctrl.psi_buf, ctrl.gamma_buf, ctrl.r_buf, ctrl.q_buf)
        return signature(
            kind, self.layout, self.chunk, self.shards, opts, sim.x, sim.buffer.values,
            sim.buffer.rates, ctrl.critic.weight, ctrl.actor.weight,
            *(None if b is None else b.values for b in bufs),
        )  # fmt: skip

    # ------------------------------------------------------ robots innermost
    def _chunk(self, k: int) -> Callable:
        if self.step.replay:  # the stack's tensors one more input (no recording inside)

            def run_rp(n, x, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, mask, energy, max_u, rp):
                out = None
                for i in range(k):
                    out = self._step(
                        n + i, x, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, mask, energy,
                        max_u, rp,
                    )  # fmt: skip
                    x = out[0]
                return out

            return run_rp

        def run(n, x, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, mask, energy, max_u):
            out = None
            for i in range(k):
                out = self._step(
                    n + i, x, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, mask, energy, max_u
                )
                x = out[0]
            return out

        return run

    def _fallback(self, e: Exception) -> None:
        warnings.warn(
            f"torch.compile failed ({type(e).__name__}: {str(e)[:200]}); "
            "running the fused loop eagerly",
            stacklevel=3,
        )
        self._eager_from_now()

    def _eager_from_now(self) -> None:
        """After a compiler error: every later step runs the eager fused step."""
        self.compile, self.layout, self._pending = False, "batch", None
        self._batch.compile = False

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
        steps compiled and the rest eagerly; in the mode of
        :func:`~ftadp_torch.graphs.loop_mode` (inference mode where no graph runs).

        ``rec``: a :class:`~ftadp_torch.samples.Recorder` of this run whose slots up to
        the current step are written (``rec.k == n // rec.every + 1`` after ``n`` steps);
        every step of the ``k`` that ends on a multiple of ``rec.every`` is recorded as
        :meth:`Recorder.record` would after it, so a caller runs a whole logging interval
        in one call.  The CPU loop of the rows layout writes the samples inside its
        compiled loop (if ``rec.R`` robots fit in one shard); elsewhere the steps run
        in pieces that end on the samples."""
        with self.mode():
            return self._advance(k, energy, max_u, rec)

    def mode(self):
        """The autograd mode of this loop's calls (:func:`~ftadp_torch.graphs.loop_mode`;
        eager after a compiler error)."""
        return graphs.loop_mode(self.compile)

    def _advance(self, k: int, energy, max_u, rec) -> Tensor:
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
        for buf in (ctrl.psi_buf, ctrl.gamma_buf, ctrl.r_buf, ctrl.q_buf, ctrl.u_buf):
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

    def restart(self, x0: Tensor) -> None:
        """Start the run again at ``t_start`` from the constant history ``x0 [B, n]`` (the
        controlled states; the plant's initial auxiliary states and a zero input), the
        weights and the learning mask as they are: the simulator and controller are then
        what a new run of the same configuration would be, in the same tensors, so the
        compiled graphs go on without a recompilation.  The rings are zeroed in place, as
        a new run's are (a replay stack's inputs' ring too; the stack itself is kept, as
        the weights are: its windows' equations hold on any trajectory and each recording
        re-evaluates them for the actor of the time)."""
        with self.mode():
            self._restart(x0)

    def _restart(self, x0: Tensor) -> None:
        sim, ctrl = self.sim, self.ctrl
        x, n = sim.x, ctrl.n
        if tuple(x0.shape) != (x.shape[0], n):
            raise ValueError(f"x0 must be [{x.shape[0]}, {n}], got {list(x0.shape)}")
        x0 = x0.to(dtype=x.dtype, device=x.device)
        aux = sim.system.initial_aux(x.shape[0], x.dtype, x.device)
        sim.x = torch.cat((x0, aux), dim=-1)
        sim.u = sim.system.zero_input(x.shape[0], x.dtype, x.device)
        for buf in (sim.buffer, ctrl.psi_buf, ctrl.gamma_buf, ctrl.r_buf, ctrl.q_buf, ctrl.u_buf):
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
    def _samples_in_loop(self, rec: Recorder) -> bool:
        """Whether the compiled CPU loop writes ``rec``'s samples (shard 0 holds the
        first ``R`` robots)."""
        B = self.sim.x.shape[0]
        return self.layout == "rows" and self._rows_loop and rec.R <= B // self.shards

    def _advance_batch(self, k: int, mask: Tensor, energy, max_u) -> tuple:
        """``k`` steps of the batch layout: compiled, the whole chunks of ``chunk`` steps
        (one graph) and the rest eagerly; else all eagerly."""
        sim, ctrl = self.sim, self.ctrl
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
        if not self.step.replay:
            out, self._n_dev = self._batch.run(k, self._n_dev, sim.x, *bufs, mask, energy, max_u)
            return out
        # a replay stack: the steps between its recordings with its tensors as inputs
        # (whole chunks compiled, the rest eagerly), each recording step eagerly, as the
        # host's schedule gives them (ReplayMixin.replay_records)
        j, end, x, out = sim.n, sim.n + k, sim.x, None
        while j < end:
            r = j
            while r < end and not (self.step.replay_learns and ctrl.replay_records(r)):
                r += 1
            if r > j:
                args = (*bufs, mask, energy, max_u, ctrl.replay_tensors())
                out, self._n_dev = self._batch.run(r - j, self._n_dev, x, *args)
                x, j = out[0], r
            if j < end:  # step j records
                out = self._step(
                    self._n_dev, x, *bufs, mask, energy, max_u, ctrl.replay_tensors(),
                    (j + 1, self.t_start + j * self.dt),
                )  # fmt: skip
                x, j, self._n_dev = out[0], j + 1, self._n_dev + 1
        return out
