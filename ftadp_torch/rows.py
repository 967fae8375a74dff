r"""The robots-innermost layout of :class:`~ftadp_torch.fused.FusedLoop`: the CPU's
compiled loop of steps, for the runs whose sums it writes as rows
(:data:`RowsLayout.ROWS_OPTIONS`, :meth:`RowsLayout.rows_supports`: the quadratic
polynomial, RBF and MLP bases, shared by critic and actor or not, a constant input
matrix; any probing noise, plant, delay, disturbance, reference, integrator and mode the
fused step takes).

The run's per-robot tensors are re-laid robots-innermost (:func:`robots_innermost`: the
same ``[B, ...]`` tensors to every reader, strided views of ``[..., B]`` stores) and the
step runs on the stores: :class:`~ftadp_torch.step.Step` itself, in its robots-innermost
form (:meth:`RowsLayout._step_rows` calls it with the constant history ``hist``). Every
per-monomial quantity there is a static row ``[B]`` (the quadratic basis's two factors
``g_{a_j}``, ``g_{b_j}`` of ``phi_j``, :meth:`PolynomialBasis.products
<ftadp_torch.bases.PolynomialBasis.products>` with ``robots=-1``; the RBF and MLP bases'
closed forms with the robots as the columns of each centre's or layer's product) and
every sum over the features a sum of rows, so the compiler emits loops over the robots
with the robots in the vector lanes; equal to the batch layout and to the generic step
to rounding (``tests/test_fused.py``, ``tests/test_step.py``). On a CPU a call of
:meth:`FusedLoop.advance <ftadp_torch.fused.FusedLoop.advance>` runs its ``k`` steps as
one ``torch.while_loop`` in one compiled graph
(:meth:`~ftadp_torch.rows_loop.RowsLoop._loop_rows`, looped in the C++ wrapper): the
cost of a call (~300 us on a slow CPU) is paid once per ``k`` steps, the graph compiles
as fast as one step (an unrolled graph of ``k`` steps compiles for minutes), and the
loop carries the step index alone (the state and the step's outputs are written in
place: a carried value is a new tensor per step), so one robot's step costs a few
microseconds. On a GPU the loop's condition would be read on the host at every step, so
there each step is one graph (no host-device sync). A large batch runs in shards
(:mod:`ftadp_torch.shards`). The loop also writes the run's decimated samples
(:meth:`~ftadp_torch.rows_loop.RowsLoop._sample_rows`).

Tried on the rows loop, no faster (a 2-core AMD EPYC): glibc ``mallopt`` and a larger
thread cache, inductor's ``memory_planning`` (the compiled loop crashes),
``aggressive_fusion``, two steps per loop iteration (a 60 s compilation), a step with
every row stored by itself (the compiler then writes each row in a loop of its own),
torch's pointwise ``cat``.
"""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor

from .bases import PolynomialBasis
from .sim import Simulator
from .step import refusal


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


class RowsLayout:
    """The robots-innermost layout's part of :class:`~ftadp_torch.fused.FusedLoop` (a
    mixin: it reads the loop's run, constants and options)."""

    #: what the robots-innermost form narrows of the step's allow-list
    #: (:data:`ftadp_torch.step.OPTIONS`, checked first): each option with the values it
    #: has been shown (tests/test_fused.py, tests/test_step.py) to run; another value
    #: runs the batch layout (a state-dependent input matrix: its ``[B, m, n]`` Xi per
    #: step)
    ROWS_OPTIONS: dict[str, Callable] = {
        "mode": lambda v: v in ("sliding", "sampled"),
        "G_const": lambda v: v is not None,
        "replay_size": lambda v: v == 0,  # the batch layout's (its recordings between calls)
    }

    @staticmethod
    def rows_supports(sim: Simulator) -> str:
        """``""`` if the robots-innermost step (:meth:`_step_rows`, the CPU's compiled loop)
        can also run it, else the reason (the run then takes the batch layout)."""
        why = refusal(sim)
        if why:
            return why
        ctrl = sim.controller
        if ctrl.reference.robots > 1:
            return "the robots track references of their own (its reference is one row)"
        for name, check in RowsLayout.ROWS_OPTIONS.items():
            if not check(getattr(ctrl, name)):
                value = getattr(ctrl, name)
                return f"the robots-innermost step does not implement {name}={value!r}"
        for b in (ctrl.critic.basis, ctrl.actor.basis):
            if type(b) is PolynomialBasis and not b.quadratic:
                return (
                    "a polynomial basis of another degree than 2 or with a level "
                    "(its Jacobian is [B, l, d])"
                )
        return ""

    def _rows_constants(self) -> None:
        """The robots-innermost form's constants, made by the step
        (:meth:`Step.rows_constants <ftadp_torch.step.Step.rows_constants>`)."""
        self.step.rows_constants()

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
        if ctrl.q_buf is not None:
            ctrl.q_buf.values = robots_innermost(ctrl.q_buf.values, 1)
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
            *(() if ctrl.q_buf is None else (ctrl.q_buf.values,)),
            *(() if self.step.probing is None else (self.step.probing.phases,)),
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
                None if ctrl.q_buf is None else T(ctrl.q_buf.values),
                ctrl.critic.weight.T,
                ctrl.actor.weight.T,
                # the probing noise's phases [B, m, K], per robot as they are
                None if self.step.probing is None else self.step.probing.phases,
            )
            run = self._run_tensors()
            self._rows_key = tuple((id(t), t.data_ptr(), t.stride()) for t in run)
        return self._rows_bufs

    def _step_rows(
        self, n: Tensor, x, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, ph, live, energy, max_u,
        h0, hyp,
    ):  # fmt: skip
        """The step on the robots-innermost stores (``x [N, B]``, ``hx [cap, n, B]``,
        ``w_c [l, B]``, the probing correction's ring ``q_b [M + 1, l, B]`` or ``None``,
        ...): :class:`~ftadp_torch.step.Step` itself in its rows form (``hist=h0``, the
        constant history ``[n, B]`` or ``[n, 1]``, and ``ph``, the probing noise's phases
        ``[B, m, K]`` or ``None``, arguments so that a shard gets its robots'; ``live
        [B]`` the learning mask as numbers).  Returns the step's outputs with the robots
        last, the next step index and the applied input's utility."""
        out = self.step(
            n, x, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, live, energy, max_u, hyp, h0, ph
        )
        return (*out[:7], n + 1, out[7])
