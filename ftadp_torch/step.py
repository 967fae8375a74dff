r"""The closed-loop step of a simulator and an FT-ADP controller as one function of
fixed-shape tensors, for any basis, plant and option it allows (:data:`OPTIONS`).

:class:`Step` holds a run's constants (made once from the simulator and controller) and
``Step.__call__`` is one step at grid index ``n`` (a 0-d tensor): the controller's part,
:meth:`FTADPController.__call__ <ftadp_torch.controller.FTADPController.__call__>` (Gamma
(6)-(7), the control (62) through the controller's own :meth:`preactivation`, the utility
(8)-(9) with :func:`~ftadp_torch.cost.saturation_cost`, the IRL residual (63) and the
critic law (65) by :func:`~ftadp_torch.optim.critic_irl_rate`, the input error (66) and
the actor law (68) by :func:`~ftadp_torch.optim.actor_gradient` and
:func:`~ftadp_torch.optim.actor_rate`, each law applied by
:func:`~ftadp_torch.optim.apply_rate` as the optimizers apply it), then the simulator's
(RK4 or Euler over the plant's own ``f``, the stages at their own times, the delayed
state from the history rings).  The basis enters only through its closed-form products
(:meth:`~ftadp_torch.bases.Basis.products`: ``phi``, ``J_z^T w`` and ``J_z v``), so the
step never forms a ``[B, l, d]`` Jacobian.  Every ring index comes from the step-counter
tensor: no Python branch on data, no host read, so the same function runs eagerly and
compiled (:class:`~ftadp_torch.fused.FusedLoop`'s batch layout).

It runs in two layouts, the same function: the simulator's ``[B, ...]`` (the eager fused
loop, the compiled batch layout, ``ftadp-bench``, the value check) and, given ``hist``,
robots-innermost (``[..., B]``: the CPU's compiled loop of steps,
:class:`~ftadp_torch.rows.RowsLayout`, for the case it allows,
:data:`~ftadp_torch.rows.RowsLayout.ROWS_OPTIONS`), where every law, product and penalty
takes the robots' axis (``robots=-1``; :meth:`PlantStep.integrate
<ftadp_torch.plant_step.PlantStep.integrate>` with ``dim=0``) and the sums over the
features are sums of rows.  The simulator's half is :mod:`ftadp_torch.plant_step`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from .bases import MLPBasis, PolynomialBasis, RBFBasis
from .control import finite_time_value, preactivation, sig
from .controller import FTADPController
from .cost import quadratic, saturation_cost
from .excitation import ProbingNoise
from .metrics import add_step_cost, add_step_energy
from .optim import actor_gradient, actor_rate, apply_rate, critic_irl_rate
from .plant_step import PlantStep, _row, lag_of, plant_refusal, steps_of
from .sim import Simulator
from .systems.base import rowsum, small_matmul

#: the allow-list: each controller option (:attr:`FTADPController.OPTIONS`) the step
#: implements, with the values it is shown (``tests/test_step.py``) to run; an option
#: missing here, or another value, is refused with its name
OPTIONS: dict[str, Callable] = {
    "mode": lambda v: v in ("sliding", "sampled"),
    "probing": lambda v: v is None or type(v) is ProbingNoise,
    "probing_correction": lambda v: True,
    "basis_opt": lambda v: v is None,
    "replay_size": lambda v: True,  # the batch layout (RowsLayout.ROWS_OPTIONS)
    "learn_critic": lambda v: True,
    "learn_actor": lambda v: True,
    "leak_to_critic": lambda v: True,
    "has_q2": lambda v: True,
    "share_basis": lambda v: True,
    "G_const": lambda v: True,
    "ft_value": lambda v: True,
    "ex_points": lambda v: v == 0,  # the extrapolation: the generic step only
}
#: the bases whose closed-form products the step takes (exact types: a subclass may
#: change a formula); a trainable one only without a basis optimizer (then it is fixed)
BASES = (PolynomialBasis, RBFBasis, MLPBasis)


#: what the steps read from their ``hyper`` tensor (:func:`hyper_values`), in order: the
#: laws' rates and leakage, the saturation bound, kappa, the window's discount
#: ``e^{-chi T}``, the discount rate, the finite-time exponent ``2 b - 1``.  A graph
#: input, not a constant: another value (a scheduler, a job of a sweep in the same
#: process) runs the same compiled graph.  (``b = 1``, no finite-time term, is another
#: law: the step leaves out ``sig`` there.)
HYPER = ("alpha_c", "alpha_a", "eta", "eps", "kappa", "discount_T", "chi", "p")


def hyper_values(ctrl: FTADPController) -> tuple[float, ...]:
    """The controller's values of :data:`HYPER` (the rates from its optimizers'
    ``param_groups``, where a scheduler changes them)."""
    return (
        float(ctrl.critic_opt.param_groups[0]["lr"]),
        float(ctrl.actor_opt.param_groups[0]["lr"]),
        float(ctrl.actor_opt.param_groups[0]["eta"]),
        ctrl.eps,
        ctrl.kappa,
        ctrl.discount_T,
        ctrl.chi,
        2 * ctrl.b - 1,
    )


def refusal(sim: Simulator) -> str:
    """``""`` if :class:`Step` can run this simulator, else the reason it cannot."""
    ctrl = sim.controller
    if type(ctrl) is not FTADPController:
        return "the controller is not an FTADPController (a subclass may change a law)"
    for name in ctrl.OPTIONS:
        check = OPTIONS.get(name)
        if check is None:
            return f"the controller option {name!r} is not implemented in the fused step"
        if not check(getattr(ctrl, name)):
            return f"the fused step does not implement {name}={getattr(ctrl, name)!r}"
    why = plant_refusal(sim)
    if why:
        return why
    for who, net in (("critic", ctrl.critic), ("actor", ctrl.actor)):
        if type(net.basis) not in BASES:
            return f"the {who}'s basis is not one of {', '.join(b.__name__ for b in BASES)}"
    return ""


def _dot(a: Tensor, b: Tensor, rows: bool) -> Tensor:
    """``sum_j a_j b_j`` over the features: the last axis of ``[B, l]``, or the rows of
    ``[l, B]`` one by one (``rows``: one pointwise loop over the robots where compiled)."""
    if rows:
        return rowsum([p * q for p, q in zip(a.unbind(0), b.unbind(0))])  # type: ignore[return-value]
    return (a * b).sum(-1)


class Step(PlantStep):
    """One closed-loop step of ``sim`` (see the module docstring), its constants made
    here; :meth:`__call__` works in place on the run's rings and weights."""

    def __init__(self, sim: Simulator) -> None:
        why = refusal(sim)
        if why:
            raise ValueError(f"the fused step does not support this run: {why}")
        super().__init__(sim)
        ctrl: FTADPController = sim.controller  # type: ignore[assignment]
        x = sim.x
        self.Kc = steps_of(ctrl.delay_estimate, sim.dt)  # None off the grid
        self.no_estimate = ctrl.delay_estimate == 0
        self.psi_lag = lag_of(-ctrl.delay_estimate / sim.dt)
        self.M = ctrl.window_steps
        self.dt_c = sim.dt if ctrl.mode == "sliding" else ctrl.window  # CriticIRL's dt
        self.sampled = ctrl.mode == "sampled"
        #: b < 1: the finite-time term sig(z)^(2b-1) (its exponent from ``hyper``); b = 1
        #: leaves out sig (a bool the graph is specialised on, not b's value)
        self.finite_time = ctrl.b != 1.0
        self.ft_value = ctrl.ft_value  # the finite-time value in L_hat (FTADPController)
        dtype, device = x.dtype, x.device
        self.nets = []
        for net in (ctrl.critic, ctrl.actor):
            cols = None if net.select_all else net.cols.to(device)
            self.nets.append((net.basis, cols, net.basis.plan(net.zpos.tolist(), dtype, device)))
        self.share = ctrl.share_basis
        probing = ctrl.probing
        self.probing = probing if probing is not None and probing.amplitude > 0 else None
        self.correct = ctrl.q_buf is not None  # the probing correction of the regressor
        #: the replay stack (``rp``, :meth:`~ftadp_torch.replay.ReplayMixin.replay_tensors`):
        #: the applied inputs' ring written at every step, and where the critic learns
        #: its term in each critic update and its recordings at the steps the host's
        #: schedule gives (``record``, eagerly)
        self.replay = ctrl.u_buf is not None
        self.replay_learns = self.replay and ctrl.learn_critic
        self.Xi = ctrl.Xi_const  # [1, m, n], or None: from the nominal model at each step
        self.G_hat = ctrl.G_const
        self.zero = torch.zeros((), dtype=dtype, device=device)
        #: the sampled mode's residual of the last critic update, ``[B]``
        self.z_B_held = torch.zeros(x.shape[0], dtype=dtype, device=device)
        #: the robots-innermost form's constants (:meth:`rows_constants`), or ``None``
        self.rows_c: dict | None = None

    def rows_constants(self) -> None:
        """The constants of the robots-innermost form (:meth:`__call__` with ``hist``):
        the critic basis's plan with its Gamma columns folded in (its products then read
        the rows of Gamma directly) and the controller's matrices and gains as tensors,
        each its own copy (graph inputs: another loop of the same shapes with other
        values runs the same graph; views of one tensor would alias in a loop's inputs)."""
        ctrl, x = self.ctrl, self.sim.x
        own = lambda t: t.detach().clone().contiguous()  # noqa: E731
        plans = []
        for net, (basis, cols, plan) in zip((ctrl.critic, ctrl.actor), self.nets):
            if isinstance(basis, PolynomialBasis):  # the columns in the factors' indices
                plan = basis.plan(net.zpos.tolist(), x.dtype, x.device, net.cols.tolist())
                cols = None
            plans.append((cols, plan))
        self.rows_c = {
            "plans": plans,
            "Xi": own(ctrl.Xi_const[0]),  # [m, n]
            "XiT": own(ctrl.Xi_const[0].T),  # [n, m]
            "l1": own(ctrl.l1.reshape(-1, 1)),  # [n, 1]
            "Q1": own(ctrl.Q1),
            "Q2": own(ctrl.Q2),
            "R": own(torch.diagonal(ctrl.R)),
            "Rm": own(ctrl.R),
        }
        if self.correct:  # G_hat^T [m, n] (the constant input matrix; rows_supports)
            self.rows_c["GhT"] = own(ctrl.G_const.reshape(ctrl.G_const.shape[-2:]).T)

    def phi(self, which: int, G: Tensor) -> Tensor:
        """The features alone (48), ``[B, l]``, at a Gamma ``[B, 4n]``."""
        basis, cols, _ = self.nets[which]
        return basis(G if cols is None else G.index_select(-1, cols))

    def features(self, which: int, G: Tensor, rows: bool = False) -> tuple:
        """``(phi, J_z^T w, J_z v)`` of net ``which`` at Gamma ``G``: the basis's closed
        forms (:meth:`~ftadp_torch.bases.Basis.products`); ``rows``: the robots-innermost
        ``G [4n, B]`` through the plan of :attr:`rows_c` (the Gamma columns folded in)."""
        basis, cols, plan = self.nets[which]
        if rows:
            cols, plan = self.rows_c["plans"][which]
        ax = 0 if rows else -1
        g = G if cols is None else G.index_select(ax, cols)
        return basis.products(g, plan, robots=-1) if rows else basis.products(g, plan)

    def __call__(
        self,
        n: Tensor,
        x,
        hx,
        hf,
        psi_b,
        gam_b,
        r_b,
        q_b,
        w_c,
        w_a,
        mask,
        energy,
        max_u,
        hyper,
        hist: Tensor | None = None,
        phases: Tensor | None = None,
        rp: tuple[Tensor, ...] | None = None,
        record: tuple[int, float] | None = None,
    ) -> tuple:
        """The step at grid index ``n``: ``x [B, N]`` the state, ``hx``/``hf [cap, B,
        n]`` the plant's history rings, ``psi_b``, ``gam_b``, ``r_b [M + 1, B]`` and
        ``q_b`` (the probing correction's, or ``None``) the controller's, ``w_c``,
        ``w_a [B, l]`` the weights, ``mask [B]`` the learning mask, ``energy`` / ``max_u``
        the accumulators (or ``None``), ``hyper`` the settings the step reads as a tensor
        (:data:`HYPER`: the rates, ``eps``, ``kappa``, the window's discount, ``chi``,
        ``2 b - 1``; a change of one needs no recompilation).  Returns the
        new ``x`` and the step's ``u [B, m]``, ``z [B, n]``, ``r [B]``, ``z_B [B]`` (or
        ``None``), ``z_u [B, m]``, ``value [B]`` and the applied input's utility ``[B]``.

        ``hist`` given (``[n, B]``, the constant history of the robots): the same step on
        robots-innermost tensors, the CPU's compiled loop's layout
        (:class:`~ftadp_torch.rows.RowsLayout`, for the case it allows): every tensor
        with the robots last (``x [N, B]``, the rings ``[cap, n, B]``, the weights ``[l,
        B]``, the outputs likewise), ``mask`` as numbers (1 learns, 0 frozen: a compare
        of numbers vectorises where bools are read byte by byte), the matrices from
        :attr:`rows_c`, the probing noise of the robots whose ``phases [B, m, K]`` are
        given (a shard's); the sums over the features and states are sums of rows
        (:func:`~ftadp_torch.systems.base.rowsum`), so the step compiles to a few loops
        over the robots with the robots in the vector lanes.

        With a replay stack (``controller.replay_size > 0``; the batch layout): ``rp``
        its tensors (:meth:`~ftadp_torch.replay.ReplayMixin.replay_tensors`), the
        applied input into its inputs' ring, the replay term
        (:meth:`~ftadp_torch.replay.ReplayMixin.replay_rate`) in the critic's law, the
        actor waiting for a spanning stack where asked; ``record = (pushed, t)`` (eager
        only) at the steps that record (:meth:`~ftadp_torch.replay.ReplayMixin.
        replay_records`, which the loop reads on the host): the stack's recording
        (:meth:`~ftadp_torch.replay.ReplayMixin.replay_update`) before this step's critic
        update, as the generic step records, and the new stack's term."""
        ctrl, dt, nz = self.ctrl, self.dt, self.n
        M, rows = self.M, hist is not None
        Mp, ax = M + 1, -1 if rows else 0  # the robots' axis of the laws
        alpha_c, alpha_a, eta, eps, kappa, disc, chi, p = hyper.unbind(0)
        t = n.to(x.dtype) * dt + self.t_start
        c = self.rows_c if rows else None
        # ---- the controller at t_n (FTADPController.__call__): Gamma (6)-(7)
        xd = ctrl.reference(t)
        if rows:
            y, xr = x[:nz].unbind(0), xd[0].unbind(0)  # 0-d rows of the reference
            zr = [y[i] - xr[i] for i in range(nz)]
            z = torch.stack(zr)  # [n, B]
            psi = torch.stack([*zr, *(xr[i].expand_as(zr[i]) for i in range(nz))])
        else:
            z = x[:, :nz] - xd
            psi = torch.cat((z, xd.expand_as(z)), dim=-1)
        psi_b.index_copy_(0, (n % psi_b.shape[0]).reshape(1), psi.unsqueeze(0))
        psi_del = psi if self.no_estimate else self._psi_delayed(n, psi_b)
        G = torch.cat((psi, psi_del), dim=0 if rows else -1)  # [B, 4n] ([4n, B])
        # ---- the features (48) and the control (62)
        phi, vjp_c, jvp_c = self.features(0, G, rows)
        ft = sig(z, p) if self.finite_time else z
        if rows:
            Xi = c["Xi"]
            ft = ft * c["l1"]
            pre = lambda vjp, w: preactivation(c["XiT"], vjp(w), ft, ctrl.a_max, robots=-1)  # noqa: E731
            _, vjp_a, jvp_a = (phi, vjp_c, jvp_c) if self.share else self.features(1, G, True)
            A_c, A_a = pre(vjp_c, w_c), pre(vjp_a, w_a)
        else:
            Xi = (
                self.Xi
                if self.Xi is not None
                else ctrl._xi(ctrl.nominal.input_matrix(t, x[:, :nz]))
            )
            ft = ft * ctrl.l1
            if self.share:  # one pass for both weights: grad_z (w^T phi) of (62), [2, B, n]
                jvp_a = jvp_c
                A = ctrl.preactivation(Xi, vjp_c(torch.stack((w_c, w_a))), ft)
                A_c, A_a = A[0], A[1]
            else:
                _, vjp_a, jvp_a = self.features(1, G)
                A_c = ctrl.preactivation(Xi, vjp_c(w_c), ft)
                A_a = ctrl.preactivation(Xi, vjp_a(w_a), ft)
        v_ft = finite_time_value(z, ft, p, robots=ax) if self.ft_value else None
        tanh_c, tanh_a = torch.tanh(A_c), torch.tanh(A_a)
        u_hat = tanh_a * (-eps)
        u = u_hat
        if self.probing is not None:  # zero where the noise is off: then u = u_hat exactly
            e = self.probing.at(t, phases)  # [B, m]
            pre = (A_a - (e.T if rows else e) / eps).clamp(-ctrl.a_max, ctrl.a_max)
            u = torch.tanh(pre) * (-eps)
        # ---- the utility (8)-(9)
        if rows:  # (9) per input, R diagonal
            U = lambda v: rowsum(  # noqa: E731
                [saturation_cost(vk.unsqueeze(-1), eps) * c["R"][k] for k, vk in enumerate(v)]
            )
            q = quadratic(zr, c["Q1"], robots=-1)
            if ctrl.has_q2:
                q = q + quadratic(G.unbind(0)[2 * nz : 3 * nz], c["Q2"], robots=-1)
        else:
            U = lambda v: saturation_cost(v, eps, ctrl.R)  # noqa: E731
            q = quadratic(z, ctrl.Q1)
            if ctrl.has_q2:
                q = q + quadratic(G[:, 2 * nz : 3 * nz], ctrl.Q2)
        r = q + U(u_hat)
        r_applied = r if self.probing is None else q + U(u)
        slot = (n % Mp).reshape(1)
        gam_b.index_copy_(0, slot, G.unsqueeze(0))
        r_b.index_copy_(0, slot, r.unsqueeze(0))
        if self.replay:  # the applied input, for the stack's windows
            rp[0].index_copy_(0, slot, u.unsqueeze(0))
        if self.correct:  # dphi/dz G_hat (u - u_hat), [B, l] ([l, B])
            if rows:
                Ge = small_matmul(u - u_hat, c["GhT"], 0)  # [n, B]
            else:
                Gh = self.G_hat
                if Gh is None:
                    Gh = ctrl.nominal.input_matrix(t, x[:, :nz])
                Ge = torch.matmul(Gh, (u - u_hat).unsqueeze(-1)).squeeze(-1)
            q_b.index_copy_(0, slot, jvp_c(Ge).unsqueeze(0))
        if rows:  # (compares of numbers only, see above)
            learns, active = mask > 0, mask * (n >= M).to(mask.dtype) > 0
        else:
            learns, active = mask, mask & (n >= M)
        if self.sampled:
            active = active & ((n - M) % M == 0)
        # ---- the IRL residual (63) and the critic law (65)
        z_B = None
        value = _dot(w_c, phi, True) if rows else None  # w_c^T phi before the update (rows)
        if ctrl.learn_critic:
            row = _row(ctrl.window_table, n % Mp)
            integral = (row.unsqueeze(-1) * r_b).sum(0) if rows else (row.unsqueeze(0) @ r_b)[0]
            G_old = _row(gam_b, (n + 1) % Mp)  # Gamma one window back
            phi_old = self.features(0, G_old, True)[0] if rows else self.phi(0, G_old)  # (47)
            dphi = phi * disc - phi_old
            if self.correct and rows:  # (a shard's ring is columns: summed, not reshaped)
                dphi = dphi - (row.reshape(-1, 1, 1) * q_b).sum(0)
            elif self.correct:
                dphi = dphi - (row.unsqueeze(0) @ q_b.reshape(Mp, -1)).reshape_as(dphi)
            z_B = integral * kappa + _dot(w_c, dphi, rows)
            if v_ft is not None:  # the finite-time value's share of the window
                z_old = G_old[:nz] if rows else G_old[:, :nz]
                ft_old = sig(z_old, p) if self.finite_time else z_old
                ft_old = ft_old * (c["l1"] if rows else ctrl.l1)
                z_B = z_B + v_ft * disc - finite_time_value(z_old, ft_old, p, robots=ax)
            sq = _dot(dphi, dphi, rows) if rows else None  # (rows: summed row by row)
            rate = critic_irl_rate(dphi, z_B, alpha_c, robots=ax, sq=sq)
            if self.replay_learns:  # the stack: recorded here, its term in every update
                if record is not None:
                    ctrl.replay_update(dphi, mask, *record)
                    rp = ctrl.replay_tensors()
                rate = rate + ctrl.replay_rate(w_c, alpha_c, rp)
            apply_rate(w_c, rate, active, self.dt_c, ax)
            if rows:  # w_c^T phi with the updated weights from the old ones (no re-read)
                value = value + torch.where(active, _dot(rate, phi, True) * self.dt_c, 0.0)
            if self.sampled:  # the residual of the last update (the eager step's last)
                update = (n >= M) & ((n - M) % M == 0)
                z_B = torch.where(update, z_B, self.z_B_held)
                self.z_B_held.copy_(z_B)
        # ---- the input error (66) and the actor law (68)
        z_u = u_hat + tanh_c * eps
        if ctrl.learn_actor:
            sech2 = 1 - tanh_a * tanh_a
            R = c["Rm"] if rows else ctrl.R
            g_w = actor_gradient(jvp_a, Xi, sech2, R, z_u, eps, robots=ax)  # (67)
            target = w_c if ctrl.leak_to_critic else None
            if self.replay_learns and ctrl.replay_actor_waits:  # policy evaluation first
                learns = learns & rp[-1]
            apply_rate(w_a, actor_rate(g_w, w_a, alpha_a, eta, target), learns, dt, ax)
        if not rows:
            value = (w_c * phi).sum(-1)  # with the updated weights
        if v_ft is not None:
            value = value + v_ft
        # ---- the plant over [t_n, t_n + dt] (Simulator.step)
        x_new = self.integrate(n, t, x, u, hx, hf, hist, dim=0 if rows else -1)
        if energy is not None:
            inputs = 0 if rows else -1
            add_step_energy(energy if energy.ndim == 1 else energy[0], u, dt, inputs)
            if energy.ndim == 2:
                add_step_cost(energy[1], r_applied, t, chi, dt)
            torch.maximum(max_u, u.abs().amax(inputs), out=max_u)
        return x_new, u, z, r, z_B, z_u, value, r_applied

    def _psi_delayed(self, n: Tensor, psi_b: Tensor) -> Tensor:
        """``psi(t_n - t1hat)`` from the controller's ring, as its buffer gives it: the
        first psi before ``t1hat`` has passed, else the stored point or the linear
        interpolant between two (a constant ``t1hat`` fixes which and the fraction)."""
        base, theta = self.psi_lag
        k = n + base
        cap = psi_b.shape[0]
        x0 = _row(psi_b, torch.clamp(k, min=0) % cap)
        if theta == 0.0:  # before t1hat the clamped index reads the first psi itself
            return x0
        x0 = torch.lerp(x0, _row(psi_b, torch.clamp(k + 1, min=0) % cap), theta)
        return torch.where(k < 0, psi_b[0], x0)
