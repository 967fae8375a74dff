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

Its layout is the simulator's, ``[B, ...]``.  The robots-innermost layout of the CPU's
compiled loop (:meth:`RowsLayout._step_rows <ftadp_torch.rows.RowsLayout._step_rows>`)
calls the same law, reference, control, penalty and plant-half functions
(:meth:`PlantStep.integrate` with ``dim=0``) and writes the basis's products and the
quadratic forms row by row for the compiler, for the case it allows
(:data:`~ftadp_torch.rows.RowsLayout.ROWS_OPTIONS`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from .bases import MLPBasis, PolynomialBasis, RBFBasis
from .control import sig
from .controller import FTADPController
from .cost import quadratic, saturation_cost
from .excitation import ProbingNoise
from .metrics import add_step_cost, add_step_energy
from .optim import actor_gradient, actor_rate, apply_rate, critic_irl_rate
from .sim import Simulator
from .sim.history import hermite_weights
from .sim.integrators import RK4, Euler
from .systems import ConstantReference, SinusoidDisturbance, SinusoidReference
from .systems.base import DelaySystem

#: the allow-list: each controller option (:attr:`FTADPController.OPTIONS`) the step
#: implements, with the values it is shown (``tests/test_step.py``) to run; an option
#: missing here, or another value, is refused with its name
OPTIONS: dict[str, Callable] = {
    "mode": lambda v: v in ("sliding", "sampled"),
    "probing": lambda v: v is None or type(v) is ProbingNoise,
    "probing_correction": lambda v: True,
    "basis_opt": lambda v: v is None,
    "replay_size": lambda v: v == 0,
    "learn_critic": lambda v: True,
    "learn_actor": lambda v: True,
    "leak_to_critic": lambda v: True,
    "has_q2": lambda v: True,
    "share_basis": lambda v: True,
    "G_const": lambda v: True,
}
#: the bases whose closed-form products the step takes (exact types: a subclass may
#: change a formula); a trainable one only without a basis optimizer (then it is fixed)
BASES = (PolynomialBasis, RBFBasis, MLPBasis)
#: the references and disturbances it evaluates at a tensor time (exact types)
REFERENCES = (SinusoidReference, ConstantReference)
DISTURBANCES = (SinusoidDisturbance,)
INTEGRATORS = (RK4, Euler)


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


def steps_of(delay: float, dt: float) -> int | None:
    """``delay / dt`` if it is a whole number (to 1e-9 relative), else ``None``."""
    k = round(delay / dt)
    return k if abs(k * dt - delay) <= 1e-9 * max(1.0, delay) else None


def lag_of(pos: float) -> tuple[int, float]:
    """``(k, theta)`` with ``pos = k + theta``, ``0 <= theta < 1``, ``theta`` snapped to a
    whole step within 1e-9 (as the history buffer snaps a look-up)."""
    k = math.floor(pos)
    theta = pos - k
    if theta < 1e-9:
        return k, 0.0
    if theta > 1 - 1e-9:
        return k + 1, 0.0
    return k, theta


def _own_f(plant: DelaySystem) -> bool:
    """Whether the plant's ``f`` is written with the layout-agnostic helpers: it defines
    :meth:`~ftadp_torch.systems.base.DelaySystem.f_rows` (the robot, the linear plants,
    the Vamvoudakis-Lewis plant), so ``f`` is torch ops of ``t`` and the rows."""
    return type(plant).f_rows is not DelaySystem.f_rows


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


def plant_refusal(sim: Simulator) -> str:
    """``""`` if :class:`PlantStep` can integrate this simulator's plant and evaluate its
    controller's reference at a tensor time, else the reason it cannot."""
    ctrl = sim.controller
    plant = sim.system
    if not _own_f(plant):
        return f"the plant {type(plant).__name__} does not write f with the row helpers (f_rows)"
    dist = getattr(plant, "disturbance", None)
    if dist is not None and type(dist) not in DISTURBANCES:
        return "the disturbance is not a SinusoidDisturbance (evaluated at a tensor time)"
    if type(ctrl.reference) not in REFERENCES:
        return "the reference is not a SinusoidReference or ConstantReference"
    if type(sim.integrator) not in INTEGRATORS:
        return "the integrator is not rk4 or euler"
    if sim.buffer.history is None or callable(sim.buffer.history):
        return "the history is not a constant tensor"
    if 0 < sim.delay < sim.dt * (1 - 1e-9):
        return "the plant's delay is shorter than one step (its look-ups would extrapolate)"
    if sim.t_start != ctrl.t_start:
        return "the controller started at another time"
    return ""


def _axpy(x, h: float, k):
    """``x + h k`` for tensors, or row by row for lists of rows."""
    if isinstance(x, Tensor):
        return x + h * k
    return [a + h * b for a, b in zip(x, k)]


def _row(buf: Tensor, i: Tensor) -> Tensor:
    """``buf[i]`` for a 0-d index tensor, as a tensor op (no host read of ``i``)."""
    return buf.index_select(0, i.reshape(1)).squeeze(0)


class PlantStep:
    """The simulator's half of a step (:meth:`integrate`): RK4 or Euler over the plant's
    ``f`` with the delayed state from the history rings, for any controller; its
    constants made here from ``sim``."""

    def __init__(self, sim: Simulator) -> None:
        self.sim, self.ctrl, self.plant = sim, sim.controller, sim.system
        self.dt, self.t_start = sim.dt, sim.t_start
        self.K = steps_of(sim.delay, sim.dt)  # None off the grid
        self.delay = sim.delay
        #: per stage offset ``c`` (0, 1/2, 1 steps): the look-up's point ``k - n`` and
        #: fraction ``theta`` for the delayed state at ``t_n + c dt - delay``
        self.lags = {c: lag_of(c - sim.delay / sim.dt) for c in (0.0, 0.5, 1.0)}
        self.n = sim.system.state_dim
        self.rk4 = type(sim.integrator) is RK4
        self.hist0 = sim.buffer.history  # the constant history [B, n]

    def _delayed(self, n: Tensor, c: float, hx: Tensor, hf: Tensor, hist: Tensor) -> Tensor:
        """The controlled states at the stage time ``t_n + c dt - delay`` ``[B, n]`` (the
        rings' layout: ``[n, B]`` for the rows step's, with ``hist`` the same), as the
        simulator's :class:`~ftadp_torch.sim.history.HistoryBuffer` gives them: before
        ``t_start`` the history; else the cubic Hermite interpolant between the stored
        points ``k`` and ``k + 1`` (values and rates) at the fraction ``theta``, a stored
        point where ``theta = 0``.  A constant delay fixes ``k - n`` and ``theta`` per
        stage (:attr:`lags`), so the look-up is a few ring reads."""
        base, theta = self.lags[c]
        k = n + base
        cap = hx.shape[0]
        i0 = torch.clamp(k, min=0) % cap
        x0 = _row(hx, i0)
        if theta == 0.0:
            return torch.where(k < 0, hist, x0)
        i1 = torch.clamp(k + 1, min=0) % cap
        h00, h10, h01, h11 = hermite_weights(theta, self.dt)  # (constants of the graph)
        out = x0 * h00 + _row(hf, i0) * h10 + _row(hx, i1) * h01 + _row(hf, i1) * h11
        return torch.where(k < 0, hist, out)

    def integrate(self, n: Tensor, t: Tensor, x, u, hx, hf, hist=None, dim: int = -1) -> Tensor:
        """RK4 (or Euler) over ``f``, the stages at their own times, the delayed state of
        each from :meth:`_delayed` (without a delay, the stage's own state); the step's
        point and rate pushed into the rings after ``k1``, as the simulator does.
        ``dim=0``: the robots-innermost tensors of the rows step (``x [N, B]``, ``u [m,
        B]``, the rings ``[cap, n, B]``, ``hist [n, B]``), the stages then lists of rows
        ``[B]`` through the plant's ``f_rows`` (a stacked ``[N, B]`` stage would be stored
        and re-read: 5-7 % of a rows step at 256-4096 robots); the constant history is
        ``hist`` (default: the simulator's)."""
        dt, nz, lag = self.dt, self.n, self.delay > 0
        hist = self.hist0 if hist is None else hist
        rows = dim == 0
        if rows:
            fr, ur = self.plant.f_rows, u.unbind(0)
            f = lambda t, x, d, u: fr(t, x, d.unbind(0), ur)  # noqa: E731
            ctl = lambda v: torch.stack(list(v[:nz]))  # noqa: E731
            x = x.unbind(0)
        else:
            f, ctl = self.plant.f, lambda v: v[:, :nz]
        k1 = f(t, x, self._delayed(n, 0.0, hx, hf, hist) if lag else ctl(x), u)
        idx = (n % hx.shape[0]).reshape(1)
        hx.index_copy_(0, idx, ctl(x).unsqueeze(0))
        hf.index_copy_(0, idx, ctl(k1).unsqueeze(0))
        if not self.rk4:
            out = _axpy(x, dt, k1)
        else:
            h = 0.5 * dt
            dm = self._delayed(n, 0.5, hx, hf, hist) if lag else None
            x2 = _axpy(x, h, k1)
            k2 = f(t + h, x2, dm if lag else ctl(x2), u)
            x3 = _axpy(x, h, k2)
            k3 = f(t + h, x3, dm if lag else ctl(x3), u)
            x4 = _axpy(x, dt, k3)
            k4 = f(t + dt, x4, self._delayed(n, 1.0, hx, hf, hist) if lag else ctl(x4), u)
            if rows:
                acc = [(a + b) * 2.0 + c + d for a, b, c, d in zip(k2, k3, k1, k4)]
            else:
                acc = (k2 + k3) * 2.0 + k1 + k4
            out = _axpy(x, dt / 6.0, acc)
        return torch.stack(list(out)) if rows else out  # (the rows' new state [N, B])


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
        dtype, device = x.dtype, x.device
        self.nets = []
        for net in (ctrl.critic, ctrl.actor):
            cols = None if net.select_all else net.cols.to(device)
            self.nets.append((net.basis, cols, net.basis.plan(net.zpos.tolist(), dtype, device)))
        self.share = ctrl.share_basis
        probing = ctrl.probing
        self.probing = probing if probing is not None and probing.amplitude > 0 else None
        self.correct = ctrl.q_buf is not None  # the probing correction of the regressor
        self.Xi = ctrl.Xi_const  # [1, m, n], or None: from the nominal model at each step
        self.G_hat = ctrl.G_const
        self.zero = torch.zeros((), dtype=dtype, device=device)
        #: the sampled mode's residual of the last critic update, ``[B]``
        self.z_B_held = torch.zeros(x.shape[0], dtype=dtype, device=device)

    def phi(self, which: int, G: Tensor) -> Tensor:
        """The features alone (48), ``[B, l]``, at a Gamma ``[B, 4n]``."""
        basis, cols, _ = self.nets[which]
        return basis(G if cols is None else G.index_select(-1, cols))

    def features(self, which: int, G: Tensor) -> tuple:
        basis, cols, plan = self.nets[which]
        return basis.products(G if cols is None else G.index_select(-1, cols), plan)

    def __call__(
        self, n: Tensor, x, hx, hf, psi_b, gam_b, r_b, q_b, w_c, w_a, mask, energy, max_u, hyper
    ) -> tuple:
        """The step at grid index ``n``: ``x [B, N]`` the state, ``hx``/``hf [cap, B,
        n]`` the plant's history rings, ``psi_b``, ``gam_b``, ``r_b [M + 1, B]`` and
        ``q_b`` (the probing correction's, or ``None``) the controller's, ``w_c``,
        ``w_a [B, l]`` the weights, ``mask [B]`` the learning mask, ``energy`` / ``max_u``
        the accumulators (or ``None``), ``hyper`` the settings the step reads as a tensor
        (:data:`HYPER`: the rates, ``eps``, ``kappa``, the window's discount, ``chi``,
        ``2 b - 1``; a change of one needs no recompilation).  Returns the
        new ``x`` and the step's ``u [B, m]``, ``z [B, n]``, ``r [B]``, ``z_B [B]`` (or
        ``None``), ``z_u [B, m]``, ``value [B]`` and the applied input's utility ``[B]``."""
        ctrl, dt, nz = self.ctrl, self.dt, self.n
        M = self.M
        Mp = M + 1
        alpha_c, alpha_a, eta, eps, kappa, disc, chi, p = hyper.unbind(0)
        t = n.to(x.dtype) * dt + self.t_start
        # ---- the controller at t_n (FTADPController.__call__)
        y = x[:, :nz]
        xd = ctrl.reference(t)
        z = y - xd
        psi = torch.cat((z, xd.expand_as(z)), dim=-1)
        psi_b.index_copy_(0, (n % psi_b.shape[0]).reshape(1), psi.unsqueeze(0))
        psi_del = psi if self.no_estimate else self._psi_delayed(n, psi_b)
        G = torch.cat((psi, psi_del), dim=-1)  # Gamma (6)-(7), [B, 4n]
        phi, vjp_c, jvp_c = self.features(0, G)
        Xi = self.Xi if self.Xi is not None else ctrl._xi(ctrl.nominal.input_matrix(t, y))
        ft = (sig(z, p) if self.finite_time else z) * ctrl.l1
        if self.share:  # one pass for both weights: grad_z (w^T phi) of (62), [2, B, n]
            jvp_a = jvp_c
            grad = vjp_c(torch.stack((w_c, w_a)))
            A = ctrl.preactivation(Xi, grad, ft)
            A_c, A_a = A[0], A[1]
        else:
            _, vjp_a, jvp_a = self.features(1, G)
            A_c = ctrl.preactivation(Xi, vjp_c(w_c), ft)
            A_a = ctrl.preactivation(Xi, vjp_a(w_a), ft)
        tanh_a = torch.tanh(A_a)
        u_hat = tanh_a * (-eps)
        u = u_hat
        if self.probing is not None:  # zero where the noise is off: then u = u_hat exactly
            pre = (A_a - self.probing.at(t) / eps).clamp(-ctrl.a_max, ctrl.a_max)
            u = torch.tanh(pre) * (-eps)
        q = quadratic(z, ctrl.Q1)
        if ctrl.has_q2:
            q = q + quadratic(G[:, 2 * nz : 3 * nz], ctrl.Q2)
        r = q + saturation_cost(u_hat, eps, ctrl.R)
        r_applied = r if self.probing is None else q + saturation_cost(u, eps, ctrl.R)
        slot = (n % Mp).reshape(1)
        gam_b.index_copy_(0, slot, G.unsqueeze(0))
        r_b.index_copy_(0, slot, r.unsqueeze(0))
        if self.correct:  # dphi/dz G_hat (u - u_hat), [B, l]
            Gh = self.G_hat if self.G_hat is not None else ctrl.nominal.input_matrix(t, y)
            Ge = torch.matmul(Gh, (u - u_hat).unsqueeze(-1)).squeeze(-1)
            q_b.index_copy_(0, slot, jvp_c(Ge).unsqueeze(0))
        active = mask & (n >= M)
        if self.sampled:
            active = active & ((n - M) % M == 0)
        z_B = None
        if ctrl.learn_critic:  # the IRL residual (63) and the critic law (65)
            row = _row(ctrl.window_table, n % Mp).unsqueeze(0)
            integral = (row @ r_b)[0]
            phi_old = self.phi(0, _row(gam_b, (n + 1) % Mp))  # (47): phi one window back
            dphi = phi * disc - phi_old
            if self.correct:
                dphi = dphi - (row @ q_b.reshape(Mp, -1)).reshape_as(dphi)
            z_B = integral * kappa + (w_c * dphi).sum(-1)
            apply_rate(w_c, critic_irl_rate(dphi, z_B, alpha_c), active, self.dt_c)
            if self.sampled:  # the residual of the last update (the eager step's last)
                update = (n >= M) & ((n - M) % M == 0)
                z_B = torch.where(update, z_B, self.z_B_held)
                self.z_B_held.copy_(z_B)
        z_u = u_hat - torch.tanh(A_c) * (-eps)  # (66)
        if ctrl.learn_actor:
            sech2 = 1 - tanh_a * tanh_a
            g_w = actor_gradient(jvp_a, Xi, sech2, ctrl.R, z_u, eps)
            target = w_c if ctrl.leak_to_critic else None
            apply_rate(w_a, actor_rate(g_w, w_a, alpha_a, eta, target), mask, dt)
        value = (w_c * phi).sum(-1)
        # ---- the plant over [t_n, t_n + dt] (Simulator.step)
        x_new = self.integrate(n, t, x, u, hx, hf)
        if energy is not None:
            add_step_energy(energy if energy.ndim == 1 else energy[0], u, dt)
            if energy.ndim == 2:
                add_step_cost(energy[1], r_applied, t, chi, dt)
            torch.maximum(max_u, u.abs().amax(-1), out=max_u)
        return x_new, u, z, r, z_B, z_u, value, r_applied

    def _psi_delayed(self, n: Tensor, psi_b: Tensor) -> Tensor:
        """``psi(t_n - t1hat)`` from the controller's ring, as its buffer gives it: the
        first psi before ``t1hat`` has passed, else the stored point or the linear
        interpolant between two (a constant ``t1hat`` fixes which and the fraction)."""
        base, theta = self.psi_lag
        k = n + base
        cap = psi_b.shape[0]
        x0 = _row(psi_b, torch.clamp(k, min=0) % cap)
        if theta != 0.0:
            x0 = torch.lerp(x0, _row(psi_b, torch.clamp(k + 1, min=0) % cap), theta)
        return torch.where(k < 0, psi_b[0], x0)
