"""Shards of the robots-innermost loop (:mod:`ftadp_torch.rows`) on a CPU: a large batch
runs in blocks of robots, each block's ``k`` steps one call of the same compiled graph on
one thread, the workers' calls at the same time in a pool's threads (the compiled call
releases the GIL), a worker's blocks one after another (a block's arrays stay in the
core's cache for its ``k`` steps).  One batch on a team of threads meets at a barrier
after each of a step's ~20 loops, which costs more than the work of a few hundred
robots; shards never meet inside a call, only at its end."""

from __future__ import annotations

import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait

import torch
from torch import Tensor


def _own_copy(cols: Tensor, own: list[tuple[Tensor, Tensor]]) -> Tensor:
    """A contiguous tensor shaped as ``cols`` (a shard's columns), paired with them in
    ``own``: the shard steps on the copy (see :meth:`Shards._views_of_shards`)."""
    own.append((torch.empty_like(cols, memory_format=torch.contiguous_format), cols))
    return own[-1][0]


def _call_in_mode(mode: Callable, fn: Callable, *args):
    """``fn(*args)`` in the autograd mode ``mode()`` of the loop's own thread
    (:meth:`~ftadp_torch.fused.FusedLoop.mode`: the mode is per thread, a pool's thread
    starts with autograd on, and the compiled graph is guarded on it)."""
    with mode():
        return fn(*args)


class Shards:
    """The sharding part of :class:`~ftadp_torch.fused.FusedLoop` (a mixin)."""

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
            futures = [self._pool.submit(_call_in_mode, self.mode, calls, j) for j in range(1, W)]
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
        rewards, the probing correction's window, the accumulators: ``(2 l + M + 3) B``
        numbers, ``(M + 1) l B`` more with the correction) are the shard's own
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
            hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, ph = bufs
            self._shard_views = []
            for i in range(self.shards):
                s = slice(i * b, (i + 1) * b)
                own: list[tuple[Tensor, Tensor]] = []
                args = (
                    *(t[..., s] for t in (hx, hf, psi_b, gam_b)),
                    _own_copy(r_b[..., s], own),
                    None if q_b is None else _own_copy(q_b[..., s], own),
                    *(_own_copy(t[..., s], own) for t in (w_c, w_a)),
                    None if ph is None else ph[s],  # (the probing phases [B, m, K])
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
