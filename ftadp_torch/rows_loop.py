"""The robots-innermost step's loop of steps (:mod:`ftadp_torch.rows`): on a CPU a call
of :meth:`FusedLoop.advance <ftadp_torch.fused.FusedLoop.advance>` runs its ``k`` steps
as one ``torch.while_loop`` in one compiled graph (:meth:`RowsLoop._loop_rows`), writing
the recorder's samples inside it (:meth:`RowsLoop._sample_rows`); where the loop does
not compile (a GPU, or a torch before :data:`~ftadp_torch.graphs.LOOP_SINCE`), one graph
per step."""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable

import torch
from torch import Tensor

from . import graphs
from .compile_fixes import STACK_OPTIONS, stack_supported
from .graphs import _compiling, shared_code
from .samples import SERIES, Recorder
from .systems.base import rowsum


class RowsLoop:
    """The loop-of-steps part of :class:`~ftadp_torch.fused.FusedLoop` (a mixin)."""

    def _loop_rows(
        self, n, stop, flat, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, ph, live, energy, max_u,
        h0, hyp, smp,
    ):  # fmt: skip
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
            x1, u, z, r, z_B, z_u, value, i1, r_app = self._step_rows(
                i, flat[:N], hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, ph, live, energy, max_u,
                h0, hyp,
            )  # fmt: skip
            if smp is not None:
                self._sample_rows(i1, x1, u, w_c, w_a, *smp)
            row = lambda v: v.unsqueeze(0)  # noqa: E731
            z_B = torch.zeros_like(r) if z_B is None else z_B
            probed = () if self.step.probing is None else (row(r_app),)  # (_out_rows)
            flat.copy_(torch.cat((x1, u, z, row(r), row(z_B), z_u, row(value), *probed)))
            return (i1,)

        return graphs.while_loop(cond, body, (n,))[0]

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
        t = c.to(x.dtype) * self.dt + self.t_start
        xd = self.ctrl.reference(t)[0].unbind(0)  # 0-d each
        err = torch.sqrt(rowsum([(x[i] - xd[i]) * (x[i] - xd[i]) for i in range(nz)]))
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

    def _outs_of(self, flat: Tensor) -> tuple[Tensor, ...]:
        """The state and the last step's outputs of a call of the loop
        (:meth:`_loop_rows`) as rows of one tensor ``flat [N + 2 m + n + 3, B]``:
        ``(x [N, B], u [m, B], z [n, B], r [B], z_B [B], z_u [m, B], value [B],
        r_applied [B])``, each contiguous (one allocation, and one ``cat`` joins the
        shards' outputs); with probing noise ``flat`` has a last row, the applied input's
        utility, else that is ``r``."""
        x, u, z, r, z_B, z_u, value, *r_app = flat.split_with_sizes(self._out_rows)
        return x, u, z, r[0], z_B[0], z_u, value[0], (r_app or [r])[0][0]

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
                shared_code(fn, self._signature(key)), fullgraph=True, dynamic=False, options=opts
            )
        return self._rows_fns[key]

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
            n, x, u, z, r, z_B, z_u, value, r_app = out
        else:
            c = sim.n + 1  # the step count after the step just run
            for j in range(k):
                if j:
                    out = fn(out[7], out[0], *bufs, live, energy, max_u, h0, self.hyper)
                if rec is not None and (c + j) % rec.every == 0:
                    self._write_sample(rec, c + j, out[0].T, out[1].T)
            x, u, z, r, z_B, z_u, value, n, r_app = out
        self._n_dev = n
        if not self.ctrl.learn_critic:
            z_B = None
        t = lambda a: None if a is None else a.T  # noqa: E731
        return x.T, u.T, z.T, r, z_B, t(z_u), value, r_app
