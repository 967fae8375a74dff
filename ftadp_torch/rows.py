r"""The robots-innermost layout of :class:`~ftadp_torch.fused.FusedLoop`: the CPU's
compiled loop of steps, for the case it is written for (:data:`RowsLayout.ROWS_OPTIONS`,
:meth:`RowsLayout.rows_supports`: the robot, the quadratic polynomial basis shared by
critic and actor, whole-step delays, no disturbance, no probing, the sliding mode).

The run's per-robot tensors are re-laid robots-innermost (:func:`robots_innermost`: the
same ``[B, ...]`` tensors to every reader, strided views of ``[..., B]`` stores) and
:meth:`RowsLayout._step_rows` runs on the stores, every per-monomial quantity a static
row ``[B]`` (the quadratic basis's two factors ``g_{a_j}``, ``g_{b_j}`` of ``phi_j``):
the compiler then emits loops over the robots with the robots in the vector lanes. It
takes from the one source of each what is layout-agnostic: the reference's own
``forward``, the plant half of the batch step (:meth:`PlantStep.integrate
<ftadp_torch.step.PlantStep.integrate>` with ``dim=0``: RK4 over the plant's
``f(dim=0)``, the delayed state from the history rings by the history's Hermite weights),
the saturation penalty (9) of :mod:`~ftadp_torch.cost`, the argument of the control
(62) (:func:`~ftadp_torch.control.preactivation`), the basis's products (``phi``,
``J_z^T w``, ``J_z v``: :meth:`PolynomialBasis.products
<ftadp_torch.bases.PolynomialBasis.products>` with ``robots=-1``, its rows form), the
quadratic forms of (8) (:func:`~ftadp_torch.cost.quadratic`, ``robots=-1``), the
critic law (65) and the actor law (67)-(68) by :mod:`~ftadp_torch.optim`'s
:func:`critic_irl_rate`, :func:`actor_gradient`, :func:`actor_rate` and
:func:`apply_rate`, the settings of ``hyper`` (:data:`~ftadp_torch.step.HYPER`).  What
is its own is the layout: the rows' stores, the sums of rows where the batch step sums
an axis (``w^T phi``, the residual, ``|Delta_phi|^2``), the buffers and the order (equal
to :class:`~ftadp_torch.step.Step` and to the generic step to rounding,
``tests/test_fused.py``).  On a CPU a call of :meth:`FusedLoop.advance
<ftadp_torch.fused.FusedLoop.advance>` runs its ``k`` steps as one ``torch.while_loop``
in one compiled graph (:meth:`~ftadp_torch.rows_loop.RowsLoop._loop_rows`, looped in the
C++ wrapper): the cost of a call (~300 us on a slow CPU) is paid once per ``k`` steps,
the graph compiles as fast as one step (an unrolled graph of ``k`` steps compiles for
minutes), and the loop carries the step index alone (the state and the step's outputs
are written in place: a carried value is a new tensor per step), so one robot's step
costs a few microseconds. On a GPU the loop's condition would be read on the host at
every step, so there each step is one graph (no host-device sync). A large batch runs in
shards (:mod:`ftadp_torch.shards`). The loop also writes the run's decimated samples
(:meth:`~ftadp_torch.rows_loop.RowsLoop._sample_rows`).

Tried on the rows loop, no faster (a 2-core AMD EPYC): glibc ``mallopt`` and a larger
thread cache, inductor's ``memory_planning`` (the compiled loop crashes),
``aggressive_fusion``, two steps per loop iteration (a 60 s compilation), a step with
every row stored by itself (the compiler then writes each row in a loop of its own),
torch's pointwise ``cat``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from .bases import PolynomialBasis
from .control import preactivation as control_preactivation
from .control import sig
from .cost import quadratic, saturation_cost
from .metrics import add_step_cost, add_step_energy
from .optim import actor_gradient, actor_rate, apply_rate, critic_irl_rate
from .sim import Simulator
from .sim.integrators import RK4
from .step import _row, refusal, steps_of
from .systems import SinusoidReference, WheeledMobileRobot
from .systems.base import rowsum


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


class RowsLayout:
    """The robots-innermost layout's part of :class:`~ftadp_torch.fused.FusedLoop` (a
    mixin: it reads the loop's run, constants and options)."""

    #: what the robots-innermost step narrows of the batch step's allow-list
    #: (:data:`ftadp_torch.step.OPTIONS`, checked first): each option with the values it
    #: has been shown (tests/test_fused.py) to run; another value runs the batch layout
    ROWS_OPTIONS: dict[str, Callable] = {
        "mode": lambda v: v == "sliding",
        "probing": lambda v: v is None,
        "share_basis": lambda v: v is True,
        "G_const": lambda v: v is not None,
    }

    @staticmethod
    def rows_supports(sim: Simulator) -> str:
        """``""`` if the robots-innermost step (:meth:`_step_rows`, the CPU's compiled loop)
        can also run it, else the reason (the run then takes the batch layout)."""
        why = refusal(sim)
        if why:
            return why
        ctrl = sim.controller
        for name, check in RowsLayout.ROWS_OPTIONS.items():
            if not check(getattr(ctrl, name)):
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
        indices (static rows of the graph) and the controller's matrices (:attr:`_c`)."""
        ctrl, device = self.ctrl, self.sim.x.device
        basis: PolynomialBasis = ctrl.critic.basis  # type: ignore[assignment]
        # the basis's own plan with the critic's Gamma columns folded in: its products
        # read the rows of Gamma directly (robots=-1)
        cols = ctrl.critic.cols.tolist()
        self.plan_rows = basis.plan(ctrl.critic.zpos.tolist(), self.sim.x.dtype, device, cols)
        self.plant = self.sim.system
        self.has_q2 = bool(ctrl.Q2.any())
        # the controller's matrices and gains as tensors (graph inputs: another loop of the
        # same shapes with other values runs the same graph), each its own copy (views of
        # one tensor would alias in the loop's inputs)
        own = lambda t: t.detach().clone().contiguous()  # noqa: E731
        self._c = {
            "Xi": own(ctrl.Xi_const[0]),
            "l1": own(ctrl.l1.reshape(-1, 1)),  # [n, 1]
            "XiT": own(ctrl.Xi_const[0].T),  # [n, m]
            "Q1": own(ctrl.Q1),
            "Q2": own(ctrl.Q2),
            "R": own(torch.diagonal(ctrl.R)),
            "Rm": own(ctrl.R),
        }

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
        plant half :meth:`PlantStep.integrate <ftadp_torch.step.PlantStep.integrate>`
        (``dim=0``: the robot's ``f`` evaluated row by row), and the entries of the
        controller's small matrices (``Xi``, ``Q``, ``R``, the gains: :attr:`_c`) and of
        ``hyp`` (:data:`~ftadp_torch.step.HYPER`) scalars in the expressions, so the step
        compiles to a few loops over the robots with the robots in the vector lanes and
        few stored temporaries.  Same equations, same order; returns the step's outputs
        with the robots last and the next step index.  ``live [B]`` is the learning mask
        as numbers (1 learns, 0 frozen): a compare of numbers vectorises where a mask of
        bools is read byte by byte in every ``[l, B]`` loop.  ``h0 [n, B]`` (or ``[n, 1]``)
        is the constant history before the run (an argument, so a shard gets its
        columns)."""
        ctrl, dt, nz, c = self.ctrl, self.dt, self.ctrl.n, self._c
        Kc, M = self.Kc, self.M
        capp, Mp = psi_b.shape[0], M + 1
        t = n.to(x.dtype) * dt + self.t_start
        alpha_c, alpha_a, eta, eps, kappa, disc, chi, p = hyp.unbind(0)  # (step.HYPER)
        # ---- the controller at t_n: Gamma (6)-(7), the features (48), the control (62)
        y = x[:nz].unbind(0)
        xd = ctrl.reference(t)[0].unbind(0)  # the reference's own forward, 0-d each
        zr = [y[i] - xd[i] for i in range(nz)]  # z, rows [B]
        psi = torch.stack([*zr, *(xd[i].expand_as(zr[i]) for i in range(nz))])  # [2n, B]
        psi_b.index_copy_(0, (n % capp).reshape(1), psi.unsqueeze(0))
        psi_del = psi if Kc == 0 else _row(psi_b, torch.clamp(n - Kc, min=0) % capp)
        G = torch.cat((psi, psi_del), dim=0)  # [4n, B]
        g = G.unbind(0)
        basis, plan = ctrl.critic.basis, self.plan_rows
        phi_t, vjp, jvp = basis.products(G, plan, robots=-1)  # (48), [l, B]: the basis's own
        phi = phi_t.unbind(0)
        z = torch.stack(zr)  # [n, B]
        ft = (sig(z, p) if self.step.finite_time else z) * c["l1"]  # [n, B]

        def preactivation(w: Tensor) -> Tensor:  # (62)'s argument, [m, B]
            return control_preactivation(c["XiT"], vjp(w), ft, ctrl.a_max, robots=-1)

        wc = w_c.unbind(0)
        tanh_c, tanh_a = torch.tanh(preactivation(w_c)), torch.tanh(preactivation(w_a))
        u = tanh_a * (-eps)  # [m, B]
        ur = u.unbind(0)
        U = [saturation_cost(ur[k].unsqueeze(-1), eps) * c["R"][k] for k in range(len(ur))]
        r = quadratic(zr, c["Q1"], robots=-1) + rowsum(U)  # (9) per input, R diagonal
        if self.has_q2:
            r = r + quadratic(g[2 * nz : 3 * nz], c["Q2"], robots=-1)
        slot = (n % Mp).reshape(1)
        gam_b.index_copy_(0, slot, G.unsqueeze(0))
        r_b.index_copy_(0, slot, r.unsqueeze(0))
        learns = live > 0
        active = live * (n >= M).to(live.dtype) > 0  # (compares of numbers only, see above)
        # ---- the IRL residual (63) and the critic law (65)
        value = rowsum([q * f for q, f in zip(wc, phi)])  # w_c^T phi (before the update)
        if ctrl.learn_critic:
            integral = (_row(ctrl.window_table, n % Mp).unsqueeze(-1) * r_b).sum(0)  # [B]
            phi_old = basis.products(_row(gam_b, (n + 1) % Mp), plan, robots=-1)[0]  # (47)
            dphi_t = phi_t * disc - phi_old
            dphi = dphi_t.unbind(0)
            z_B = integral * kappa + rowsum([wc[j] * dphi[j] for j in range(len(dphi))])
            # (65) by the optimizers' own functions, one [l, B] update (the rows only feed
            # the sums); a frozen robot keeps its weights exactly
            sq = rowsum([d * d for d in dphi])
            rate = critic_irl_rate(dphi_t, z_B, alpha_c, robots=-1, sq=sq)
            apply_rate(w_c, rate, active, dt, -1)
            # w_c^T phi with the updated weights, from the old ones (no re-read of w_c)
            dv = rowsum([q * f for q, f in zip(rate.unbind(0), phi)])
            value = value + torch.where(active, dv * dt, 0.0)
        else:
            z_B = None
        # ---- the input error (66) and the actor law (68), by the optimizers' functions
        z_u = u + tanh_c * eps
        if ctrl.learn_actor:
            sech2 = 1 - tanh_a * tanh_a
            g_w = actor_gradient(jvp, c["Xi"], sech2, c["Rm"], z_u, eps, robots=-1)  # (67)
            target = w_c if ctrl.leak_to_critic else None
            apply_rate(w_a, actor_rate(g_w, w_a, alpha_a, eta, target), learns, dt, -1)
        # ---- the plant over [t_n, t_n + dt]: the batch step's own (PlantStep.integrate)
        x_new = self.step.integrate(n, t, x, u, hx, hf, h0, dim=0)
        if energy is not None:
            _accumulate(energy, u, r, t, chi, dt, 0)
            torch.maximum(max_u, u.abs().amax(0), out=max_u)
        return x_new, u, z, r, z_B, z_u, value, n + 1
