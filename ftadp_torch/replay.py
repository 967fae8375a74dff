"""The critic's experience replay (concurrent learning, beyond the paper): a stack of
recorded windows (Gamma and the applied inputs) kept by :class:`ReplayMixin` for
:class:`~ftadp_torch.controller.FTADPController`, re-evaluated as off-policy IRL equations
for the current actor (:meth:`ReplayMixin.replay_equations`), and the replay term of the
critic's law (the gradient form or the least-squares form of :mod:`ftadp_torch.optim`)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .cost import saturation_cost
from .optim import critic_replay_ls_rate, critic_replay_rate, replay_least_squares
from .sim.history import HistoryBuffer


class ReplayMixin:
    """The replay stack's methods; the options (``replay_*``) are checked and kept by
    :meth:`_init_replay`, the state (``rp_*``) is set up by
    :meth:`FTADPController.reset` and read here.

    Experience replay, off-policy (``replay_size > 0``):
    every ``replay_every`` critic steps the window's Gamma and applied inputs
    (``[M + 1]`` points each) are recorded into a stack of ``replay_size`` slots; at
    each recording the stack's IRL equations are re-evaluated for the *current* actor
    :meth:`replay_equations` (the utility of its input ``mu`` at the recorded points
    and the correction ``-int e^{-chi(tau - t + T)} (dphi_c/dz) G_hat (u - mu) dtau``
    of the probing case of :class:`~ftadp_torch.controller.FTADPController`, with ``u``
    the input that was applied), and the critic
    law adds the law (65) averaged over them with the current weights
    (:func:`~ftadp_torch.optim.critic_replay_rate`; concurrent learning after Modares,
    Lewis and Naghibi-Sistani, Automatica 2014, in the off-policy form of Jiang and
    Jiang, Automatica 2012).  So recorded data keep evaluating the policy the actor has
    now, and once the stack spans the features (:meth:`replay_rank`) the critic
    converges without persistent excitation.
    """

    def _init_replay(
        self, size, every, keep: str, solver: str, gain, actor_waits, rcond, dt: float
    ) -> None:
        """Check and keep the replay options (the controller's ``replay_*`` arguments)."""
        if int(size) < 0:
            raise ValueError(f"replay_size must be an integer >= 0, got {size}")
        if int(every) < 1:
            raise ValueError(f"replay_every must be an integer >= 1 (critic steps), got {every}")
        if keep not in ("recent", "largest"):
            raise ValueError(f"replay_keep must be 'recent' or 'largest', got {keep!r}")
        if solver not in ("gradient", "least_squares"):
            raise ValueError(f"replay_solver must be 'gradient' or 'least_squares', got {solver!r}")
        if not 0 < float(gain) * float(dt) < 2:
            raise ValueError(f"replay_gain must be in (0, 2/dt) = (0, {2 / dt:g}) 1/s, got {gain}")
        if not 0 < float(rcond) < 1:
            raise ValueError(f"replay_rcond must be in (0, 1), got {rcond}")
        self.replay_size, self.replay_every = int(size), int(every)
        self.replay_keep, self.replay_solver = keep, solver
        self.replay_gain, self.replay_rcond = float(gain), float(rcond)
        self.replay_actor_waits = bool(actor_waits)

    def _reset_replay(self, batch: int, ring, dtype, device) -> None:
        """Allocate the (empty) stack for ``batch`` robots (``ring(dim, capacity)`` makes
        one of the controller's rings), by :meth:`FTADPController.reset`."""
        P, lc, M = self.replay_size, self.critic.n_features, self.window_steps
        # the replay stack: each slot a window of Gamma [M + 1, B, 4n] and of the applied
        # inputs [M + 1, B, m], oldest first; its IRL equations for the current actor,
        # Delta_phi [P, B, l] and kappa I [P, B] (zeros where a slot is empty)
        self.rp_gamma = torch.zeros(P, M + 1, batch, 4 * self.n, dtype=dtype, device=device)
        self.rp_u = torch.zeros(P, M + 1, batch, self.m, dtype=dtype, device=device)
        self.rp_norm = torch.zeros(P, batch, dtype=dtype, device=device)  # |Delta_phi|^2 then
        self.rp_phi = torch.zeros(P, batch, lc, dtype=dtype, device=device)
        self.rp_target = torch.zeros(P, batch, dtype=dtype, device=device)
        self.rp_count = 0
        self.rp_ls = (
            torch.zeros(batch, lc, lc, dtype=dtype, device=device),
            torch.zeros(batch, lc, dtype=dtype, device=device),
        )
        self.u_buf = ring(self.m, M + 1) if P else None
        # whether each robot's stack spans the critic's features (replay_actor_waits)
        self.rp_spans = torch.zeros(batch, dtype=torch.bool, device=device)
        self.rp_rank = torch.zeros(batch, dtype=torch.long, device=device)

    def _replay_term(self, w: Tensor, group: dict) -> Tensor:
        """The replay term's rate at the critic's weights ``w [B, l]`` (for
        :meth:`CriticIRL.step`): :meth:`replay_rate` with the law's ``alpha_c`` and the
        stack's tensors."""
        return self.replay_rate(w, group["lr"], self.replay_tensors())

    def replay_tensors(self) -> tuple[Tensor, ...]:
        """The run's replay tensors a step reads, in the order of :meth:`replay_rate`'s
        ``rp``: the applied inputs' ring ``[M + 1, B, m]``, the stack's equations
        ``Delta_phi [P, B, l]`` and ``kappa I [P, B]``, their least-squares form ``A [B,
        l, l]``, ``c [B, l]``, and whether each robot's stack spans the features ``[B]``
        (the fused step takes them as inputs: a recording replaces them)."""
        return (self.u_buf.values, self.rp_phi, self.rp_target, *self.rp_ls, self.rp_spans)

    def replay_rate(self, w: Tensor, alpha_c, rp: tuple[Tensor, ...]) -> Tensor:
        """The replay term's rate (the law (65) over the stack, beyond the paper) at the
        critic's weights ``w [B, l]``, ``[B, l]`` (1/s times the weights' units), from the
        tensors ``rp`` of :meth:`replay_tensors`: the gradient form
        (:func:`~ftadp_torch.optim.critic_replay_rate`) with the law's rate ``alpha_c``
        (a float, or a compiled step's 0-d tensor), or the least-squares form
        (:func:`~ftadp_torch.optim.critic_replay_ls_rate`) with ``replay_gain``; the one
        form of the generic step and the fused one."""
        _, phi, target, A, c, _ = rp
        if self.replay_solver == "least_squares":
            return critic_replay_ls_rate(A, c, w, self.replay_gain)
        return critic_replay_rate(phi, target, w, alpha_c)

    def _window(self, buf: HistoryBuffer, pushed: int | None = None) -> Tensor:
        """The ring ``buf`` of ``M + 1`` points, oldest first, ``[M + 1, B, dim]``, after
        ``pushed`` points (default its own count; the fused loop gives its step's, as its
        rings' counts are set after a call)."""
        pushed = buf.count if pushed is None else pushed
        return torch.roll(buf.values, shifts=-(pushed % buf.capacity), dims=0)

    def replay_records(self, count: int) -> bool:
        """Whether the controller's step ``count`` (its calls before it; the grid index
        of a run from ``t_start``) records into the stack: a critic update (a window
        closed, every step in the sliding mode, every ``M``-th in the sampled one)
        ``count - M`` a multiple of ``replay_every``.  The schedule is the step count's
        alone, so the fused loop knows it on the host."""
        M = self.window_steps
        if not (self.replay_size and self.learn_critic and count >= M):
            return False
        if self.mode != "sliding" and (count - M) % M:
            return False
        return (count - M) % self.replay_every == 0

    def replay_interval(self) -> int:
        """The steps from one recording to the next (:meth:`replay_records`): every
        ``replay_every`` steps in the sliding mode, ``lcm(M, replay_every)`` in the
        sampled one."""
        if self.mode == "sliding":
            return self.replay_every
        return math.lcm(self.window_steps, self.replay_every)

    def replay_update(self, delta_phi: Tensor, mask: Tensor | None, pushed: int, t: float) -> None:
        """A recording of the stack (every ``replay_every`` critic steps, at the step that
        closes a window, before its critic update): the window just closed into the stack
        (:meth:`_record`), the stack's IRL equations for the current actor
        (:meth:`replay_equations`) and their least-squares form, rank and spanning flags
        (:func:`~ftadp_torch.optim.replay_least_squares`), which every critic update up
        to the next recording reads (:meth:`_replay_term`).  ``delta_phi [B, l]`` the
        closed window's regressor, ``mask [B]`` (or None) the robots that learn,
        ``pushed`` the points the rings hold so far (this step's included), ``t`` (s) the
        step's time.  The one form of the generic step and the fused one
        (:mod:`ftadp_torch.step`)."""
        self._record(delta_phi, mask, pushed)
        self.rp_phi, self.rp_target = self.replay_equations(t)
        A, c, rank = replay_least_squares(self.rp_phi, self.rp_target, self.replay_rcond)
        self.rp_ls, self.rp_rank = (A, c), rank
        self.rp_spans = rank == self.critic.n_features  # [B]

    def _record(self, delta_phi: Tensor, mask: Tensor | None, pushed: int | None = None) -> None:
        """Put the window just closed (Gamma and the applied inputs) into the stack: into
        the oldest slot (``replay_keep="recent"``), or, once the stack is full, into the
        slot whose window had the smallest ``|Delta_phi|`` where this one's is larger
        (``"largest"``: the stack keeps the most exciting windows, also after the
        excitation has gone).  A frozen (diverged) robot records nothing."""
        P, B = self.replay_size, self.batch
        norm = (delta_phi * delta_phi).sum(-1)  # [B]
        if self.replay_keep == "recent" or self.rp_count < P:
            pick = torch.zeros(P, B, dtype=torch.bool, device=norm.device)
            pick[self.rp_count % P] = True
        else:
            low, k = self.rp_norm.min(0)  # [B]
            pick = torch.nn.functional.one_hot(k, P).T.bool() & (norm > low)
        if mask is not None:
            pick = pick & mask
        self.rp_count += 1
        g, u = self._window(self.gamma_buf, pushed), self._window(self.u_buf, pushed)
        self.rp_gamma = torch.where(pick[:, None, :, None], g[None], self.rp_gamma)
        self.rp_u = torch.where(pick[:, None, :, None], u[None], self.rp_u)
        self.rp_norm = torch.where(pick, norm, self.rp_norm)

    def replay_equations(self, t: float | None = None) -> tuple[Tensor, Tensor]:
        r"""The IRL equations (63) of the recorded windows for the current actor ``mu``
        (:func:`point_terms` and :func:`window_sums` of the stack's windows, the actor's
        weights):
        ``kappa I_j + w^T Delta_phi_j = 0`` for the weights ``w`` of ``mu``'s value,
        ``Delta_phi_j = e^{-chi T} phi_c(Gamma_{j,M}) - phi_c(Gamma_{j,0}) - Q_j`` (the
        probing correction's input term folded in).  ``([P, B, l], [P, B])``, zeros for
        empty slots.  ``t`` (s): the time at which a state-dependent input matrix is
        taken (default the newest recorded, :func:`point_terms`)."""
        P, M1, B, d = self.rp_gamma.shape
        terms = point_terms(
            self, self.rp_gamma.reshape(P * M1, B, d), self.rp_u.reshape(P * M1, B, -1),
            self.actor.weight, t=t,
        )  # fmt: skip
        dphi, q, target = window_sums(self, *(v.reshape(P, M1, *v.shape[1:]) for v in terms))
        dphi = dphi - q
        filled = (self.rp_norm > 0).to(target.dtype)  # [P, B]
        return dphi * filled.unsqueeze(-1), target * filled

    def replay_rank(self) -> Tensor | None:
        """How many directions of the critic's weights the replay stack excites, per robot
        (``[B]``, float; None without replay): the eigenvalues of its Gram matrix above
        ``replay_rcond`` times the largest (:func:`~ftadp_torch.optim.replay_least_squares`).  The
        weights are identified where it equals the number of features."""
        if not self.replay_size:
            return None
        return self.rp_rank.to(self.rp_phi.dtype)


def point_terms(
    ctrl, G: Tensor, u: Tensor, w_a: Tensor, extra=None, grad=None, t: float | None = None
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    r"""The pointwise terms of the IRL equations (63) along a series of Gamma ``G [K, B,
    4n]`` with the inputs ``u [K, B, m]`` held over each step (``u_k`` over ``[t_k,
    t_{k+1}]``), for the actor ``mu`` of weights ``w_a [B, l]`` (:meth:`actor_input`):
    ``phi_c`` ``[K, B, l]``, the utility ``r(Gamma_k, mu_k)`` of (8)-(9) ``[K, B]``, and
    the input term ``(dphi_c/dz) G_hat (u - mu)`` at each point with the input of the step
    it starts, ``a_k`` (``u_k``), and of the step it ends, ``e_k`` (``u_{k-1}``; ``e_0``
    with ``u_0``, never read), ``[K, B, l]``.  ``grad``: the network in whose features'
    gradient the input term is (default the critic, as above; the off-policy step gives
    the actor's when its basis is not the critic's: the value's gradient parametrised
    in the actor's basis), then ``a`` and ``e`` are ``[K, B, l_grad]``.  ``extra(G,
    z)`` (optional, ``[KB, n]``): one more gradient ``dL/dz`` whose input term is
    appended as the last column of ``a`` and ``e``.  A non-constant ``G_hat`` is taken
    at the points' states and the time ``t`` (s; default the controller's newest
    recorded; no shipped plant's input matrix depends on ``t``)."""
    K, B, _ = G.shape
    n = ctrl.n
    t = ctrl.psi_buf.t_newest if t is None else t
    G = G.reshape(K * B, 4 * n)
    if grad is None or grad is ctrl.critic:
        grad = ctrl.critic
        phi, J = ctrl.critic.features_and_jacobian(G)
    else:  # the critic's features, the Jacobian of the other network's
        phi, J = ctrl.critic.features(G), grad.features_and_jacobian(G)[1]
    Jz = grad.z_jacobian(J)  # [KB, l_grad, n]
    # the actor on the critic's basis: its Jacobian is the one just formed
    shared = ctrl.share_basis and grad is ctrl.critic
    mu = ctrl.actor_input(G, w_a.repeat(K, 1), t, Jz if shared else None)
    z = G[:, :n]
    r = ctrl.state_cost(z, G[:, 2 * n : 3 * n]) + saturation_cost(mu, ctrl.eps, ctrl.R)
    if extra is not None:
        Jz = torch.cat((Jz, extra(G, z).unsqueeze(1)), 1)  # [KB, l_grad + 1, n]
    if ctrl.G_const is not None:
        JG = torch.matmul(Jz, ctrl.G_const)  # [KB, l_grad, m]
    else:
        Gh = ctrl.nominal.input_matrix(t, z + G[:, n : 2 * n])
        JG = torch.bmm(Jz, Gh)
    uf = u.reshape(K * B, -1)
    prev = torch.cat((u[:1], u[:-1])).reshape(K * B, -1)
    a = (JG @ (uf - mu).unsqueeze(-1)).squeeze(-1)
    e = (JG @ (prev - mu).unsqueeze(-1)).squeeze(-1)
    return phi.reshape(K, B, -1), r.reshape(K, B), a.reshape(K, B, -1), e.reshape(K, B, -1)


def window_sums(
    ctrl, phi: Tensor, r: Tensor, a: Tensor, e: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    r"""The IRL equations (63) of windows of ``M + 1`` points of :func:`point_terms`
    (``phi [P, M + 1, B, l]``, ``r [P, M + 1, B]``, ``a``, ``e [P, M + 1, B, l]``): along
    any trajectory the value ``L`` of ``mu`` obeys ``e^{-chi T} L(t) - L(t - T) = int
    e^{-chi(tau - t + T)} (-kappa r(Gamma, mu) + (dL/dz) G_hat (u - mu)) dtau``.  Returns
    the value's regressor ``e^{-chi T} phi_c(Gamma_M) - phi_c(Gamma_0)`` ``[P, B, l]``,
    the input term ``Q`` ``[P, B, l]`` (``L = w^T phi_c``: ``kappa I + w^T (Delta_phi -
    Q) = 0``) and the target ``kappa I = kappa sum_k c_k r(Gamma_k, mu_k)`` ``[P, B]``
    (``c`` the window's trapezoid weights).  ``Q`` is integrated with the input held
    over each step as it was applied: on ``[t_k, t_{k+1}]`` the trapezoid of ``a_k`` and
    ``e_{k+1}`` (both with ``u_k``; a trapezoid of the point values would charge the
    step with ``u_{k+1}``, an ``O(dt)`` bias where the applied input is not the
    actor's)."""
    M = phi.shape[1] - 1
    disc = torch.exp(-ctrl.chi * ctrl.dt * torch.arange(M + 1, dtype=r.dtype, device=r.device))
    q = 0.5 * ctrl.dt * (torch.einsum("k,pkbl->pbl", disc[:M], a[:, :M])
                         + torch.einsum("k,pkbl->pbl", disc[1:], e[:, 1:]))  # fmt: skip
    target = torch.einsum("k,pkb->pb", ctrl.window_c.to(r), r) * ctrl.kappa
    return phi[:, M] * ctrl.discount_T - phi[:, 0], q, target
