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
* the critic and actor share their gathers and matrix products (stacked ``[2, B, ...]``).

Because the step is one function of fixed-shape tensors (it updates the buffers and
weights in place), ``compile=True`` hands a chunk of ``chunk`` steps to
:func:`torch.compile` (one graph, cached on disk across runs; the first call pays the
compilation, which ``ftadp-bench`` and ``metrics.json`` report apart); other lengths run
the same step eagerly.  :meth:`FusedLoop.supports` says whether a (simulator, controller) pair
has the structure; anything else runs on the generic eager loop.

Every step equals the generic loop's to rounding (``tests/test_fused.py``).  With
``b < 1`` the sampled loop chatters in a small band around ``z = 0``, where
``sig(z)^(2b-1)`` has an infinite slope: there rounding decides signs, so two correct
runs (fused and eager, or eager on two machines) agree to the width of that band, not
to rounding; the metrics agree (the default run: tail RMS equal to 4e-7 relative).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch
from torch import Tensor

from .bases import PolynomialBasis
from .controller import FTADPController, sig
from .cost import saturation_cost
from .optim import critic_irl_rate
from .sim import Simulator
from .sim.integrators import RK4
from .systems import SinusoidReference, WheeledMobileRobot
from .systems.base import small_matmul


def _row(buf: Tensor, i: Tensor) -> Tensor:
    """``buf[i]`` for a 0-d index tensor, as a tensor op (no host read of ``i``)."""
    return buf.index_select(0, i.reshape(1)).squeeze(0)


def _steps_of(delay: float, dt: float) -> int | None:
    k = round(delay / dt)
    return k if abs(k * dt - delay) <= 1e-9 * max(1.0, delay) else None


class FusedLoop:
    """Advance a (simulator, FT-ADP controller) pair ``k`` steps at a time, in place.

    After :meth:`advance` the simulator and controller are exactly as if ``k`` calls of
    ``sim.step()`` had run (counters, buffers, weights, ``sim.u`` and ``ctrl.last``), so
    logging, checkpoints and metrics read them as usual.  ``energy [B]`` and ``max_u [B]``
    accumulate ``int |u|^2 dt`` and ``max |u|`` over the steps when given.
    """

    def __init__(self, sim: Simulator, *, compile: bool = False, chunk: int = 10) -> None:
        why = self.supports(sim)
        if why:
            raise ValueError(f"the fused loop does not support this run: {why}")
        ctrl: FTADPController = sim.controller  # type: ignore[assignment]
        plant: WheeledMobileRobot = sim.system  # type: ignore[assignment]
        self.sim, self.ctrl = sim, ctrl
        x = sim.x
        dtype, device = x.dtype, x.device
        self.dt = sim.dt
        self.K = _steps_of(sim.delay, sim.dt)
        self.Kc = _steps_of(ctrl.delay_estimate, sim.dt)
        self.M = ctrl.window_steps
        basis: PolynomialBasis = ctrl.critic.basis  # type: ignore[assignment]
        ia = torch.tensor([a for a, _ in basis.monomials], device=device)
        ib = torch.tensor([b for _, b in basis.monomials], device=device)
        zpos = ctrl.critic.zpos.tolist()
        Sa = (ia.unsqueeze(1) == torch.tensor(zpos, device=device)).to(dtype)  # [l, n]
        Sb = (ib.unsqueeze(1) == torch.tensor(zpos, device=device)).to(dtype)
        self.ia, self.ib, self.Sa, self.Sb = ia, ib, Sa, Sb
        # column gathers Gamma[:, cols[a_j]] as products with one-hot [4n, l] matrices
        # (exact; a gather across the columns of a [B, d] tensor is slow for large B)
        cols = ctrl.critic.cols.to(device)
        width = 4 * ctrl.n
        self.ca, self.cb = cols[ia], cols[ib]
        self.Ea = torch.nn.functional.one_hot(self.ca, width).T.to(dtype).contiguous()
        self.Eb = torch.nn.functional.one_hot(self.cb, width).T.to(dtype).contiguous()
        # for each z_i, the monomials whose first (second) factor is z_i
        self.ja = [torch.nonzero(Sa[:, i]).flatten() for i in range(ctrl.n)]
        self.jb = [torch.nonzero(Sb[:, i]).flatten() for i in range(ctrl.n)]
        self.SaT, self.SbT = Sa.T.contiguous(), Sb.T.contiguous()
        self.XiT = ctrl.Xi_const[0].T.contiguous()  # [n, m]
        self.Xi = ctrl.Xi_const[0]  # [m, n]
        self.RT = ctrl.R.T.contiguous()
        self.has_q2 = bool(ctrl.Q2.any())
        self.plant = plant
        self.ref = ctrl.reference
        self.hist0 = sim.buffer.history  # the constant history [B, n] (= x0)
        self.t_start = sim.t_start
        self.mask_ones = torch.ones(x.shape[0], dtype=torch.bool, device=device)
        self.zero = torch.zeros((), dtype=dtype, device=device)
        self._compiled: dict[int, Callable] = {}
        self._pending: Callable | None = None  # compiled, not yet called
        self._n_host, self._n_dev = -1, torch.zeros((), dtype=torch.long, device=device)
        self.compile = bool(compile)
        if int(chunk) < 1:
            raise ValueError(f"chunk must be >= 1 steps, got {chunk}")
        self.chunk = int(chunk)
        # a C++ wrapper around the kernels: the Python one costs more than a small step
        self.options = {"cpp_wrapper": True} if x.device.type == "cpu" else {}

    # ----------------------------------------------------------------- support
    @staticmethod
    def supports(sim: Simulator) -> str:
        """``""`` if the fused loop can run this simulator, else the reason it cannot."""
        ctrl = sim.controller
        if not isinstance(ctrl, FTADPController):
            return "the controller is not an FTADPController"
        if type(sim.system) is not WheeledMobileRobot or sim.system.disturbance is not None:
            return "the plant is not the undisturbed WheeledMobileRobot"
        if not ctrl.nominal.constant_input_matrix or ctrl.Xi_const is None:
            return "the nominal input matrix is not constant"
        if type(ctrl.reference) is not SinusoidReference:
            return "the reference is not a SinusoidReference"
        if type(sim.integrator) is not RK4:
            return "the integrator is not rk4"
        if sim.buffer.history is None or callable(sim.buffer.history):
            return "the history is not a constant tensor"
        if _steps_of(sim.delay, sim.dt) in (None, 0):
            return "the plant's delay is not a positive whole number of steps"
        if _steps_of(ctrl.delay_estimate, sim.dt) is None:
            return "the delay estimate is not a whole number of steps"
        b = ctrl.critic.basis
        if not (isinstance(b, PolynomialBasis) and b.degree == b.min_degree == 2):
            return "the basis is not the quadratic polynomial one"
        if not ctrl.share_basis:
            return "the actor has its own basis"
        if ctrl.mode != "sliding":
            return "the critic is in the sampled mode"
        if ctrl.probing is not None or ctrl.basis_opt is not None:
            return "probing noise or a trainable basis"
        if sim.t_start != ctrl.t_start:
            return "the controller started at another time"
        return ""

    # ----------------------------------------------------------------- the step
    # Two forms of the same sums: eager, products with constant 0/1 matrices (a gather
    # across the columns of a large [B, d] tensor is slow); compiled, gathers (which the
    # compiler fuses into their consumers, where a matmul stays an external kernel).
    @staticmethod
    def _columns(G: Tensor, idx: Tensor, E: Tensor) -> Tensor:
        """``G[:, idx]`` (= ``G @ E``, ``E`` one-hot ``[d, l]``)."""
        return G.index_select(-1, idx) if torch.compiler.is_compiling() else G @ E

    @staticmethod
    def _select_sum(V: Tensor, S: Tensor, groups: list[Tensor]) -> Tensor:
        """``V @ S`` for a one-hot ``S [l, n]``: column ``i`` sums ``V[..., groups[i]]``."""
        if not torch.compiler.is_compiling():
            return V @ S
        return torch.stack([V.index_select(-1, g).sum(-1) for g in groups], dim=-1)

    def _step(self, n: Tensor, x, hx, hf, psi_b, gam_b, r_b, w_c, w_a, mask, energy, max_u):
        """One step at grid index ``n`` (a 0-d int64 tensor): the control (62) with the
        finite-time term, the utility (8)-(9) of ``u_hat``, the IRL residual (63) and the
        critic law (65) once the window has filled, the input error (66) and the actor law
        (68), then RK4 over the plant (104) with the delayed state from the history.
        Mutates the buffers and weights in place; returns the new ``x [B, N]`` and the
        step's ``u [B, m]``, ``z [B, n]``, ``r [B]``, ``z_B [B]``, ``z_u [B, m]``, ``L_hat [B]``."""
        ctrl, dt = self.ctrl, self.dt
        K, Kc, M = self.K, self.Kc, self.M
        cap, capp, Mp = hx.shape[0], psi_b.shape[0], M + 1
        t = n.to(x.dtype) * dt + self.t_start
        # ---- the controller at t_n (FTADPController.__call__)
        ref = self.ref
        xd = ref.offset + ref.amplitude * torch.sin(ref.phase + ref.frequency * t)
        y = x[:, :2]
        z = y - xd
        psi = torch.cat((z, xd.expand_as(z)), dim=-1)
        psi_b.index_copy_(0, (n % capp).reshape(1), psi.unsqueeze(0))
        if Kc == 0:
            psi_del = psi
        else:
            j = n - Kc
            psi_del = _row(psi_b, torch.clamp(j, min=0) % capp)  # before t1hat: the first psi
        G = torch.cat((psi, psi_del), dim=-1)
        mm = small_matmul
        # the basis inputs g = Gamma[:, cols]; Pa = g[:, b_j], Pb = g[:, a_j] (so that
        # d phi_j / d g_a = Pa_j and d phi_j / d g_b = Pb_j), straight from Gamma
        Pa, Pb = self._columns(G, self.cb, self.Eb), self._columns(G, self.ca, self.Ea)
        phi = Pb * Pa
        W = torch.stack((w_c, w_a))  # [2, B, l]
        grad = self._select_sum(W * Pa, self.Sa, self.ja) + self._select_sum(
            W * Pb, self.Sb, self.jb
        )  # [2, B, n]
        ft = sig(z, 2 * ctrl.b - 1) * ctrl.l1
        A = mm(grad + ft, self.XiT).clamp(-ctrl.a_max, ctrl.a_max)  # [2, B, m]
        T = torch.tanh(A)
        tanh_c, tanh_a = T[0], T[1]
        u = tanh_a * (-ctrl.eps)
        r = (mm(z, ctrl.Q1) * z).sum(-1) + saturation_cost(u, ctrl.eps, ctrl.R)
        if self.has_q2:
            z_del = G[:, 4:6]
            r = r + (mm(z_del, ctrl.Q2) * z_del).sum(-1)
        slot = (n % Mp).reshape(1)
        gam_b.index_copy_(0, slot, G.unsqueeze(0))
        r_b.index_copy_(0, slot, r.unsqueeze(0))
        active = mask & (n >= M)
        if ctrl.learn_critic:
            integral = mm(_row(ctrl.window_table, n % Mp).unsqueeze(0), r_b)[0]  # [B]
            G_old = _row(gam_b, (n + 1) % Mp)
            dphi = phi * ctrl.discount_T - self._columns(G_old, self.ca, self.Ea) * self._columns(
                G_old, self.cb, self.Eb
            )
            z_B = integral * ctrl.kappa + (w_c * dphi).sum(-1)
            rate = critic_irl_rate(dphi, z_B, ctrl.critic_opt.param_groups[0]["lr"])
            w_c.add_(torch.where(active.unsqueeze(-1), rate, self.zero), alpha=dt)
        else:
            z_B = None
        z_u = u + tanh_c * ctrl.eps
        if ctrl.learn_actor:
            v = (1 - tanh_a * tanh_a) * mm(z_u, self.RT)
            xtv = mm(v, self.Xi)  # [B, n]
            g_w = (Pa * mm(xtv, self.SaT) + Pb * mm(xtv, self.SbT)) * (-ctrl.eps)
            grp = ctrl.actor_opt.param_groups[0]
            rate_a = g_w
            if grp["eta"]:
                rate_a = g_w + grp["eta"] * (w_a - w_c if ctrl.leak_to_critic else w_a)
            rate_a = rate_a * (-grp["lr"])
            w_a.add_(torch.where(mask.unsqueeze(-1), rate_a, self.zero), alpha=dt)
        value = (w_c * phi).sum(-1)
        # ---- the plant over [t_n, t_n + dt] (Simulator.step with RK4)
        h0 = self.hist0
        pre = n < K  # the look-ups of k1 and k2/k3 fall before t_start
        j1 = n - K
        d1 = torch.where(pre, h0, _row(hx, torch.clamp(j1, min=0) % cap))
        k1 = self.plant.f(t, x, d1, u)
        idx = (n % cap).reshape(1)
        hx.index_copy_(0, idx, y.unsqueeze(0))
        hf.index_copy_(0, idx, k1[:, :2].unsqueeze(0))
        i0, i1 = torch.clamp(j1, min=0) % cap, torch.clamp(j1 + 1, min=0) % cap
        herm = (_row(hx, i0) + _row(hx, i1)) * 0.5 + (_row(hf, i0) - _row(hf, i1)) * (0.125 * dt)
        dm = torch.where(pre, h0, herm)
        d4 = torch.where(n + 1 < K, h0, _row(hx, torch.clamp(j1 + 1, min=0) % cap))
        hstep = 0.5 * dt
        k2 = self.plant.f(t, x + hstep * k1, dm, u)
        k3 = self.plant.f(t, x + hstep * k2, dm, u)
        k4 = self.plant.f(t, x + dt * k3, d4, u)
        x_new = x + (dt / 6.0) * ((k2 + k3) * 2.0 + k1 + k4)
        if energy is not None:
            energy.add_((u * u).sum(-1), alpha=dt)
            torch.maximum(max_u, u.abs().amax(-1), out=max_u)
        return x_new, u, z, r, z_B, z_u, value

    def _chunk(self, k: int) -> Callable:
        def run(n, x, hx, hf, psi_b, gam_b, r_b, w_c, w_a, mask, energy, max_u):
            out = None
            for i in range(k):
                out = self._step(n + i, x, hx, hf, psi_b, gam_b, r_b, w_c, w_a, mask, energy, max_u)
                x = out[0]
            return out

        return run

    def _compiled_chunk(self) -> Callable:
        if self.chunk not in self._compiled:
            self._compiled[self.chunk] = self._pending = torch.compile(
                self._chunk(self.chunk), fullgraph=True, dynamic=False, options=self.options
            )
        return self._compiled[self.chunk]

    @torch.no_grad()
    def advance(self, k: int, energy: Tensor | None = None, max_u: Tensor | None = None):
        """Run ``k >= 1`` steps; returns the input of the last one ``[B, m]``.  With
        ``compile=True`` a multiple of ``chunk`` steps runs as compiled chunks; any other
        ``k`` runs the same step eagerly."""
        sim, ctrl = self.sim, self.ctrl
        k = int(k)
        if k < 1:
            raise ValueError(f"k must be >= 1 steps, got {k}")
        mask = self.mask_ones if ctrl.diverged_mask is None else ctrl.diverged_mask
        if self.compile and k % self.chunk == 0:
            fn, size = self._compiled_chunk(), self.chunk
        else:
            fn, size = self._chunk(k), k
        x = sim.x
        bufs = (
            sim.buffer.values,
            sim.buffer.rates,
            ctrl.psi_buf.values,
            ctrl.gamma_buf.values,
            ctrl.r_buf.values[..., 0],
            ctrl.critic.weight,
            ctrl.actor.weight,
        )
        if self._n_host != sim.n:  # the step counter lives on the device (no copy per chunk)
            self._n_dev = torch.tensor(sim.n, device=x.device)
        for _ in range(k // size):
            args = (self._n_dev, x, *bufs, mask, energy, max_u)
            if fn is self._pending:  # the first call compiles: a failure falls back to eager
                try:
                    out = fn(*args)
                except Exception as e:  # a compiler error is raised before the graph runs
                    warnings.warn(
                        f"torch.compile failed ({type(e).__name__}: {str(e)[:200]}); "
                        "running the fused loop eagerly",
                        stacklevel=2,
                    )
                    self.compile = False
                    fn = self._chunk(size)
                    out = fn(*args)
                self._pending = None
            else:
                out = fn(*args)
            x, u, z, r, z_B, z_u, value = out
            self._n_dev = self._n_dev + size
        self._n_host = sim.n + k
        sim.x, sim.u = x, u
        sim.n += k
        sim.buffer.count += k
        for buf in (ctrl.psi_buf, ctrl.gamma_buf, ctrl.r_buf):
            buf.count += k
        ctrl.count += k
        last = {"u": u, "r": r, "z": z, "value": value}
        if z_B is not None and ctrl.count > ctrl.window_steps:
            last["z_B"] = z_B
        if ctrl.learn_actor:
            last["z_u"] = z_u
        ctrl.last.update(last)
        return u
