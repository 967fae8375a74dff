r"""The finite-time ADP controller: Gamma from its own history, the control (62), the
residuals (63) and (66), and the two laws (65), (68) (SPEC sections 3-6)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .control import (  # noqa: F401 (re-exported)
    finite_time_value,
    max_preactivation,
    preactivation,
    sig,
)
from .controller_args import (
    check_ft_value,
    check_l1,
    check_options,
    check_scalars,
    check_weights,
)
from .controller_state import BuffersState, Diagnostics
from .cost import quadratic, resolve_kappa, saturation_cost, window_weights
from .excitation import ProbingNoise
from .extrapolation import ExtrapolationMixin
from .networks import Actor, Critic
from .optim import ActorLaw, CriticIRL, actor_gradient
from .replay import ReplayMixin
from .sim.history import HistoryBuffer
from .systems.base import DelaySystem
from .systems.references import Reference


class FTADPController(ReplayMixin, ExtrapolationMixin, BuffersState, Diagnostics, nn.Module):
    r"""The adaptive finite-time neural optimal tracking controller.

    At each grid time ``t_n`` (``__call__(t, y)``, ``y = x [B, n]`` measured):

    1. ``z = x - x_d``, ``psi = [z, x_d]`` (4), (7); ``Gamma = [psi(t), psi(t - t1hat)]``
       with ``t1hat`` the controller's delay estimate (its own buffer of psi, linear
       interpolation off the grid; before ``t1hat`` has passed, the first psi).
    2. The control (62), SPEC section 5:
       ``u_hat = -eps tanh(A(w_a))``, ``A(w) = Xi (grad_z L_w(Gamma) + l1 sig(z)^{2b-1})``,
       ``Xi = R^-1 G_hat^T / (2 eps kappa)``.  ``l1`` is a scalar as in the paper or one
       gain per state (a diagonal gain: the robot's speed and yaw channels differ in
       their input gain by the ratio of mass to inertia).  Deviation from the paper: the paper adds
       ``l1 psi^{2b-1}`` outside Xi; psi has 2n entries and the input m, so that does not
       type-check for the robot; passed through Xi it acts like the gradient of a
       ``|z|^{2b}`` value term and equals the paper's for scalar g.  The argument of tanh
       is clamped where tanh < 1 in the dtype, so ``|u| < eps`` always.
    3. The utility ``r = z^T Q1 z + z_del^T Q2 z_del + U(u)`` of the applied input (8), (9).
    4. The IRL residual (63) over the window ``[t - T, t]`` (``T = window_steps * dt``):
       ``z_B = kappa int e^{-chi(tau - t + T)} r dtau + w_c^T Delta_phi``,
       ``Delta_phi = e^{-chi T} phi_c(Gamma(t)) - phi_c(Gamma(t - T))`` (47); (63) in the
       paper has no kappa, but (43) and (46) do: it is kept here so that the critic learns
       the same L as (44).  The critic law (65) steps every dt (``mode="sliding"``) or
       once per window with span T (``"sampled"``), once the window has filled.
       With probing noise ``e = u - u_hat`` (an extension: the paper has none), the
       utility is that of ``u_hat`` as in (64), and the regressor gains the term that the
       noise adds to the flow of L along the trajectory:
       ``Delta_phi <- Delta_phi - int e^{-chi(tau - t + T)} (dphi_c/dz) G_hat e dtau``.
       Then ``z_B = 0`` holds exactly for the value of the actor's policy (the Lyapunov
       equation of u_hat), so the excitation biases nothing; with ``e = 0`` it is (63).
       ``ft_value=True`` (an extension beyond the paper): the critic's value is
       ``L_hat = w_c^T phi + V_ft(z)`` with ``V_ft`` the value whose gradient the
       finite-time term is (:func:`~ftadp_torch.control.finite_time_value`), and the
       residual gains ``e^{-chi T} V_ft(z(t)) - V_ft(z(t - T))``.  The control (62) is
       then the greedy input of the value the critic evaluates.  In the paper's form the
       critic learns the whole value of the policy and the control adds the finite-time
       term's gradient on top, so evaluation and improvement disagree by that term: for
       ``l1 > 0``, even with exact evaluation, their fixed point does not solve the
       optimality condition (13) of the cost.
    5. The input error (66) ``z_u = u_hat - u_1``, ``u_1 = -eps tanh(A(w_c))`` (61), and
       the actor law (68).
    6. Experience replay, off-policy (an extension beyond the paper, ``replay_size > 0``):
       a stack of recorded windows re-evaluated for the current actor, whose law (65)
       the critic adds (:class:`~ftadp_torch.replay.ReplayMixin`).
    7. Bellman-error extrapolation, model-based (an extension beyond the paper,
       ``extrapolation_points > 0``): the differential Bellman equation of the actor's
       policy on the nominal model at points about the measured state, whose
       least-squares solution the critic relaxes to from the first step on, before a
       window (63) has closed (:class:`~ftadp_torch.extrapolation.ExtrapolationMixin`).

    The paper's simulation lists ``lambda = 0.05`` and ``gamma = 0.10`` without defining
    them (SPEC section 8); they are read as the IRL window ``T`` and the discount ``chi``
    (the defaults of ``conf/controller/ftadp.yaml``).

    The controller never sees the plant's true delay or drift: only ``nominal``'s input
    matrix ``G_hat`` (SPEC section 5), which may differ from the plant's.
    Shapes: ``y [B, n]``, ``u [B, m]``, weights ``[B, l]``.  Units: those of the plant.
    """

    #: the attributes that select a variant of the step's maths: a fast execution of the
    #: step (:class:`~ftadp_torch.fused.FusedLoop`) runs a controller only if it has been
    #: shown to implement each of these at the controller's value (an allow-list)
    OPTIONS: tuple[str, ...] = (
        "mode",
        "probing",
        "probing_correction",
        "basis_opt",
        "replay_size",
        "learn_critic",
        "learn_actor",
        "leak_to_critic",
        "has_q2",
        "share_basis",
        "G_const",
        "ft_value",
        "ex_points",
    )

    def __init__(
        self,
        nominal: DelaySystem,
        reference: Reference,
        critic: Critic,
        actor: Actor,
        *,
        dt: float,
        eps: float,
        Q: float | Sequence = 1.0,
        Q_delay: float | Sequence = 0.0,
        R: float | Sequence = 1.0,
        chi: float = 0.1,
        t0: float = 10.0,
        kappa: float | None = None,
        b: float = 0.75,
        l1: float = 1.0,
        window: float = 0.05,
        delay_estimate: float | None = None,
        alpha_c: float = 0.13,
        alpha_a: float = 0.12,
        eta: float = 0.0,
        mode: str = "sliding",
        probing: ProbingNoise | None = None,
        n_lkf: int = 10,
        Q3: float = 1.0,
        learn_critic: bool = True,
        learn_actor: bool = True,
        actor_leak_target: str = "zero",
        probing_correction: bool = True,
        replay_size: int = 0,
        replay_every: int = 10,
        replay_keep: str = "recent",
        replay_solver: str = "gradient",
        replay_gain: float = 10.0,
        replay_actor_waits: bool = False,
        replay_rcond: float = 1e-6,
        ft_value: bool = False,
        extrapolation_points: int = 0,
        extrapolation_spread: float | Sequence = 0.1,
        extrapolation_gain: float = 100.0,
        extrapolation_rcond: float = 1e-6,
        extrapolation_seed: int = 0,
        extrapolation_times: int = 1,
        extrapolation_horizon: float = 0.0,
        extrapolation_follow: bool = False,
        extrapolation_floor: float = 1e-3,
    ):
        super().__init__()
        n, m = nominal.state_dim, nominal.input_dim
        steps = check_scalars(n, reference.dim, eps, b, mode, dt, window)
        self.nominal, self.reference, self.critic, self.actor = nominal, reference, critic, actor
        self.n, self.m, self.dt = n, m, float(dt)
        self.eps, self.b, self.chi = float(eps), float(b), float(chi)
        self.register_buffer("l1", check_l1(l1, n))
        self.kappa = resolve_kappa(float(chi), float(t0), kappa)
        self.window_steps, self.window = steps, steps * float(dt)
        self.delay_estimate = float(nominal.delay if delay_estimate is None else delay_estimate)
        check_options(self.delay_estimate, n_lkf, Q3, actor_leak_target)
        self.mode, self.probing, self.n_lkf, self.Q3 = mode, probing, int(n_lkf), float(Q3)
        self.learn_critic, self.learn_actor = bool(learn_critic), bool(learn_actor)
        self.leak_to_critic = actor_leak_target == "critic"
        self.probing_correction = bool(probing_correction)
        check_ft_value(bool(ft_value), replay_size, probing, self.probing_correction)
        self.ft_value = bool(ft_value)
        self._init_replay(
            replay_size,
            replay_every,
            replay_keep,
            replay_solver,
            replay_gain,
            replay_actor_waits,
            replay_rcond,
            dt,
        )
        self._init_extrapolation(
            extrapolation_points,
            extrapolation_spread,
            extrapolation_gain,
            extrapolation_rcond,
            extrapolation_seed,
            extrapolation_times,
            extrapolation_horizon,
            dt,
            extrapolation_follow,
            extrapolation_floor,
        )
        Q1, Q2, R_m = check_weights(Q, Q_delay, R, n, m)
        self.register_buffer("R", R_m)
        self.register_buffer("Rinv", torch.linalg.inv(R_m))
        self.register_buffer("Q1", Q1)
        self.register_buffer("Q2", Q2)
        self.has_q2 = bool(Q2.any())  # decided once: a test of a device tensor would sync
        self.register_buffer("window_c", window_weights(steps, self.dt, self.chi))
        self.discount_T = math.exp(-self.chi * self.window)
        self.share_basis = actor.basis is critic.basis and actor.inputs == critic.inputs
        self.critic_opt = CriticIRL(
            [critic.weight], lr=alpha_c, dt=self.dt if mode == "sliding" else self.window
        )
        self.actor_opt = ActorLaw([actor.weight], lr=alpha_a, dt=self.dt, eta=eta)
        self.alpha_a = float(alpha_a)
        self.basis_opt: torch.optim.Optimizer | None = None
        self.batch = 0
        self.diverged_mask: Tensor | None = None

    # ----------------------------------------------------------------- set-up
    def set_basis_optimizer(self, opt: torch.optim.Optimizer) -> None:
        """Train a trainable basis (e.g. ``MLPBasis(trainable=True)``) on ``mean(Z_B)``."""
        self.basis_opt = opt

    def reset(self, batch: int, t_start: float = 0.0) -> None:
        """Allocate the buffers for ``batch`` robots, starting at ``t_start``."""
        if self.critic.weight.shape[0] != batch or self.actor.weight.shape[0] != batch:
            raise ValueError(
                f"the critic/actor hold {self.critic.weight.shape[0]}/"
                f"{self.actor.weight.shape[0]} learners, the plant batch is {batch}"
            )
        ref = self.R
        dtype, device = ref.dtype, ref.device
        self.batch, self.t_start, self.count = batch, float(t_start), 0
        self.a_max = max_preactivation(dtype)
        lag = max(self.delay_estimate, 0.0)

        def ring(dim: int, capacity: int) -> HistoryBuffer:
            return HistoryBuffer(
                batch,
                dim,
                self.dt,
                capacity,
                derivatives=False,
                t_start=t_start,
                dtype=dtype,
                device=device,
            )

        M = self.window_steps
        self.psi_buf = ring(2 * self.n, HistoryBuffer.capacity_for(lag, self.dt))
        self.gamma_buf = ring(4 * self.n, M + 1)
        self.r_buf = ring(1, M + 1)
        # W[s] weights the ring slots when the newest sample sits in slot s
        idx = torch.arange(M + 1)
        table = torch.empty(M + 1, M + 1, dtype=dtype, device=device)
        for s in range(M + 1):
            lagj = (s - idx) % (M + 1)  # lag of each slot behind the newest
            table[s] = self.window_c.flip(0)[lagj]
        self.window_table = table
        if self.nominal.constant_input_matrix:
            G = self.nominal.input_matrix(
                t_start, torch.zeros(1, self.n, dtype=dtype, device=device)
            )
            self.G_const, self.Xi_const = G, self._xi(G)
        else:
            self.G_const = self.Xi_const = None
        self.q_buf = None
        if (
            self.probing is not None
            and self.probing.amplitude > 0
            and self.learn_critic
            and self.probing_correction
        ):
            self.q_buf = ring(self.critic.n_features, M + 1)
        if self.probing is not None:
            self.probing.reset(batch, self.m)
        self.diverged_mask = None
        self.last: dict[str, Tensor] = {}
        self._reset_replay(batch, ring, dtype, device)
        self._reset_extrapolation(batch, dtype, device)

    def _xi(self, G: Tensor) -> Tensor:
        """``Xi = R^-1 G_hat^T / (2 eps kappa)``, ``[B, m, n]`` from ``G_hat [B, n, m]``."""
        return torch.matmul(self.Rinv, G.transpose(1, 2)) / (2 * self.eps * self.kappa)

    # ----------------------------------------------------------------- the step
    def preactivation(self, Xi: Tensor, grad_z: Tensor, ft_term: Tensor) -> Tensor:
        """``A = Xi (grad_z L + l1 sig(z)^{2b-1})``, ``[B, m]``, clamped (see the class doc;
        :func:`preactivation`)."""
        return preactivation(Xi, grad_z, ft_term, self.a_max)

    def state_cost(self, z: Tensor, z_del: Tensor) -> Tensor:
        """The state part of the utility (8), ``z^T Q1 z + z_del^T Q2 z_del`` ``[B]``
        (``z``, ``z_del`` ``[B, n]``; the Q2 term only where Q2 is not zero), to which
        :func:`~ftadp_torch.cost.saturation_cost` (9) of the input adds; the eager paths'
        one form of it (the step, the replay's and the extrapolation's equations)."""
        q = quadratic(z, self.Q1)
        if self.has_q2:
            q = q + quadratic(z_del, self.Q2)
        return q

    def gamma(self, t: float, y: Tensor) -> tuple[Tensor, Tensor]:
        """Push psi(t) and return ``(Gamma [B, 4n], z [B, n])``."""
        xd = self.reference(t)
        z = y - xd
        psi = torch.cat((z, xd.expand_as(z)), dim=-1)
        self.psi_buf.push(psi)
        psi_del = psi if self.delay_estimate == 0 else self.psi_buf(t - self.delay_estimate)
        return torch.cat((psi, psi_del), dim=-1), z

    def __call__(self, t: float, y: Tensor) -> Tensor:  # type: ignore[override]
        G, z = self.gamma(t, y)
        n = self.n
        z_del = G[:, 2 * n : 3 * n]
        Xi = (
            self.Xi_const
            if self.Xi_const is not None
            else self._xi(self.nominal.input_matrix(t, y))
        )
        phi_c, J_c = self.critic.features_and_jacobian(G)
        Jz_c = self.critic.z_jacobian(J_c)
        if self.share_basis:
            Jz_a = Jz_c
        else:
            Jz_a = self.actor.z_jacobian(self.actor.features_and_jacobian(G)[1])
        w_c, w_a = self.critic.weight, self.actor.weight
        grad_c = torch.bmm(w_c.unsqueeze(1), Jz_c).squeeze(1)
        grad_a = torch.bmm(w_a.unsqueeze(1), Jz_a).squeeze(1)
        ft = sig(z, 2 * self.b - 1) * self.l1
        v_ft = finite_time_value(z, ft, 2 * self.b - 1) if self.ft_value else None
        A_a = self.preactivation(Xi, grad_a, ft)
        A_c = self.preactivation(Xi, grad_c, ft)
        tanh_a = torch.tanh(A_a)
        u_hat = tanh_a * (-self.eps)
        if self.probing is not None and self.probing.active(t):
            pre = (A_a - self.probing(t) / self.eps).clamp_(-self.a_max, self.a_max)
            u = torch.tanh(pre) * (-self.eps)
        else:
            u = u_hat
        # the utility of the actor's input u_hat, as (64) has it (not of the probed u)
        q = self.state_cost(z, z_del)
        r = q + saturation_cost(u_hat, self.eps, self.R)
        # the realised cost of (8) is that of the applied input
        self.last["r_applied"] = r if u is u_hat else q + saturation_cost(u, self.eps, self.R)
        self.gamma_buf.push(G)
        self.r_buf.push(r.unsqueeze(-1))
        if self.u_buf is not None:
            self.u_buf.push(u)
        if self.q_buf is not None:  # probing correction: dphi/dz G_hat (u - u_hat), [B, l]
            Gh = self.G_const if self.G_const is not None else self.nominal.input_matrix(t, y)
            Ge = torch.matmul(Gh, (u - u_hat).unsqueeze(-1))  # [B, n, 1]
            self.q_buf.push(torch.bmm(Jz_c, Ge).squeeze(-1))
        mask = self.diverged_mask
        M = self.window_steps
        extrapolated = None
        if self.ex_points and self.learn_critic:  # from the first step (7.)
            self.extrapolate(t, G)
            extrapolated = self._extrapolation_term
        if (
            self.learn_critic
            and self.count >= M
            and (self.mode == "sliding" or (self.count - M) % M == 0)
        ):
            slot = (self.r_buf.count - 1) % (M + 1)
            integral = torch.matmul(self.window_table[slot], self.r_buf.values[..., 0])
            phi_old = self.critic.features(self.gamma_buf.lag(M))
            delta_phi = phi_c * self.discount_T - phi_old
            if self.q_buf is not None:
                delta_phi = delta_phi - torch.matmul(
                    self.window_table[slot], self.q_buf.values.reshape(M + 1, -1)
                ).reshape_as(delta_phi)
            z_B = integral * self.kappa + (w_c * delta_phi).sum(-1)
            dV_ft = None
            if self.ft_value:  # the finite-time value's share of the window (see 4.)
                dV_ft = v_ft * self.discount_T - self.ft_value_at(self.gamma_buf.lag(M))
                z_B = z_B + dV_ft
            if self.basis_opt is not None:
                self._train_basis(G, self.gamma_buf.lag(M), integral, dV_ft)
            replay = None
            if self.replay_size:
                if self.replay_records(self.count):
                    self.replay_update(delta_phi, mask, self.gamma_buf.count, self.psi_buf.t_newest)
                replay = self._replay_term
            if extrapolated is not None:
                replay = extrapolated if replay is None else _summed(replay, extrapolated)
            self.critic_opt.step(delta_phi=delta_phi, residual=z_B, mask=mask, replay=replay)
            self.last["z_B"] = z_B
        elif extrapolated is not None:  # no window yet (or none this step): the term alone
            zero = torch.zeros_like(w_c)
            self.critic_opt.step(
                delta_phi=zero, residual=zero[:, 0], mask=mask, replay=extrapolated
            )
        if self.learn_actor:
            z_u = u_hat - torch.tanh(A_c) * (-self.eps)
            sech2 = 1 - tanh_a * tanh_a
            grad = actor_gradient(Jz_a, Xi, sech2, self.R, z_u, self.eps)
            a_mask = mask
            if self.replay_size and self.replay_actor_waits:  # policy evaluation first
                a_mask = self.rp_spans if mask is None else mask & self.rp_spans
            self.actor_opt.step(grad=grad, mask=a_mask, target=w_c if self.leak_to_critic else None)
            self.last["z_u"] = z_u
        self.last["u"], self.last["r"], self.last["z"] = u, r, z
        self.last["value"] = (w_c * phi_c).sum(-1)
        if v_ft is not None:
            self.last["value"] = self.last["value"] + v_ft
        self.count += 1
        return u

    def ft_value_at(self, G: Tensor) -> Tensor:
        """``V_ft(z)`` at the ``z`` block of Gamma ``[B, 4n]``, ``[B]``
        (:func:`~ftadp_torch.control.finite_time_value`)."""
        z, p = G[:, : self.n], 2 * self.b - 1
        return finite_time_value(z, sig(z, p) * self.l1, p)

    def _train_basis(
        self, G_now: Tensor, G_old: Tensor, integral: Tensor, dV_ft: Tensor | None = None
    ) -> None:
        """One step of the basis optimizer on the batch mean of ``Z_B = z_B^2 / 2`` (51)."""
        with torch.enable_grad():
            dphi = self.critic.features(G_now) * self.discount_T - self.critic.features(G_old)
            z_B = integral * self.kappa + (self.critic.weight.detach() * dphi).sum(-1)
            if dV_ft is not None:
                z_B = z_B + dV_ft
            loss = 0.5 * (z_B * z_B).mean()
            self.basis_opt.zero_grad()
            loss.backward()
        self.basis_opt.step()


def _summed(a, b):
    """The sum of two replay-term rates (``rate(w, group)``) as one."""
    return lambda w, group: a(w, group) + b(w, group)
