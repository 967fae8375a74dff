r"""The numerical optimum of a run: the yardstick of the learning (extra ``[opt]``: CasADi).

The optimal control problem of (8)-(9) on the plant itself (its true delay and
parameters, not the controller's model), over the run's horizon from its initial state:

.. math::
    J^* = \min_{|u| < \varepsilon} \int_0^{T} e^{-\chi t}
          \big(z^T Q_1 z + z(t - \hat t_1)^T Q_2 z(t - \hat t_1) + U(u)\big)\,dt,
    \qquad z = x - x_d,

solved by direct multiple shooting with IPOPT: the input piecewise constant on intervals
of ``h`` (default 0.01 s), one RK4 step of the plant's own :meth:`DelaySystem.f_rows` per
interval (the same expression the simulator integrates, evaluated on CasADi symbols) with
the running cost as an extra quadrature state, the delay a lag of a whole number of
intervals (the delayed state at the RK4 mid-stage is the mean of the two node values; the
history before 0 is the initial state, as in the simulator).  ``J*`` is *not* scaled by
``kappa``: it is the discounted cost of (8) itself, the same quantity as a run's ``cost``.
The critic learns ``kappa`` times a value (43), so its values are compared after dividing
by kappa.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .cost import saturation_terms
from .systems.base import DelaySystem
from .systems.references import Reference


class MissingExtra(ImportError):
    """An optional package is missing; the message names the extra that installs it."""


def _casadi():
    try:
        import casadi
    except ImportError:
        raise MissingExtra(
            "the numerical optimum needs CasADi: pip install 'ftadp_torch[opt]'"
        ) from None
    return casadi


@dataclass
class Optimum:
    """An optimal open-loop solution: ``cost`` ``J*`` (the discounted cost of (8)),
    ``t [K+1]`` (s), ``x [K+1, N]`` (the integrated state at the nodes), ``u [K, m]`` (held
    over each interval), the solver's ``status``, and on the node samples the tail RMS and
    max of ``|z|`` over the last ``tail_fraction`` and ``max |u|``."""

    cost: float
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    status: str
    success: bool
    rms_error_tail: float
    max_error_tail: float
    max_abs_u: float
    wall_s: float
    h: float
    info: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {
            "optimal_cost": self.cost,
            "status": self.status,
            "success": self.success,
            "rms_error_tail": self.rms_error_tail,
            "max_error_tail": self.max_error_tail,
            "max_abs_u": self.max_abs_u,
            "h": self.h,
            "intervals": int(self.u.shape[0]),
            "wall_time_s": self.wall_s,
            **self.info,
        }


def _whole(value: float, h: float, name: str) -> int:
    k = round(value / h)
    if abs(k * h - value) > 1e-9 * max(1.0, abs(value)):
        raise ValueError(f"{name} must be a whole number of intervals of {h} s, got {value}")
    return int(k)


def stage_function(plant: DelaySystem, *, Q1, R, eps: float, chi: float, h: float, Q2=None):
    r"""One interval of the optimal control problem as a CasADi function: RK4 over ``h``
    of the plant's :meth:`~DelaySystem.f_rows` with the input ``u`` held, and of the
    discounted running cost ``e^{-chi t} (z^T Q1 z + z_d^T Q2 z_d + U(u))`` as a
    quadrature state (``U`` from :func:`~ftadp_torch.cost.saturation_terms`).
    ``F(x [N], u [m], t, d0, dm, d1, r0, rm, r1, zd0, zdm, zd1) -> (x_next [N], q)``:
    ``d*`` the delayed controlled state and ``r*`` the reference at the interval's
    start, middle and end, ``zd*`` the delayed error of the ``Q2`` term.  A plant
    without a delay takes its own state as the delayed one.  The one source of the
    problem for :func:`solve` and :class:`~ftadp_torch.nmpc.NMPCController`."""
    ca = _casadi()
    n, m, N = plant.state_dim, plant.input_dim, plant.integrated_dim
    Q1 = np.asarray(Q1, dtype=float).reshape(n, n)
    Rd = np.diag(np.asarray(R, dtype=float).reshape(m, m))
    x = ca.SX.sym("x", N)
    u = ca.SX.sym("u", m)
    d = [ca.SX.sym(f"d{i}", n) for i in range(3)]  # delayed controlled state at 0, h/2, h
    r = [ca.SX.sym(f"r{i}", n) for i in range(3)]  # reference at the three stage times
    zd = [ca.SX.sym(f"zd{i}", n) for i in range(3)]  # delayed error (Q2 term)
    tk = ca.SX.sym("t")
    ul = [u[i] for i in range(m)]
    U_u = sum(eps * eps * Rd[i] * saturation_terms(u[i] / eps) for i in range(m))
    undelayed = plant.delay == 0

    def rhs(xs, j, s):
        xr = [xs[i] for i in range(N)]
        dl = xr[:n] if undelayed else [d[j][i] for i in range(n)]
        dx = ca.vertcat(*plant.f_rows(tk + s, xr, dl, ul))
        z = xs[:n] - r[j]
        run = ca.mtimes([z.T, Q1, z]) + U_u
        if Q2 is not None:
            run = run + ca.mtimes([zd[j].T, np.asarray(Q2, dtype=float), zd[j]])
        return dx, ca.exp(-chi * (tk + s)) * run

    k1, q1 = rhs(x, 0, 0.0)
    k2, q2 = rhs(x + h / 2 * k1, 1, h / 2)
    k3, q3 = rhs(x + h / 2 * k2, 1, h / 2)
    k4, q4 = rhs(x + h * k3, 2, h)
    x_next = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    q = h / 6 * (q1 + 2 * q2 + 2 * q3 + q4)
    return ca.Function("F", [x, u, tk, *d, *r, *zd], [x_next, q])


def solve(
    plant: DelaySystem,
    reference: Reference,
    *,
    x0,
    horizon: float,
    eps: float,
    Q1,
    R,
    Q2=None,
    delay_estimate: float = 0.0,
    chi: float = 0.0,
    h: float = 0.01,
    tail_fraction: float = 0.5,
    max_iter: int = 3000,
    tol: float = 1e-9,
    guess_gain: float = 5.0,
    verbose: bool = False,
    t0: float = 0.0,
    history=None,
) -> Optimum:
    r"""``J*`` of the problem in the module docstring, for one initial state.

    ``x0``: the controlled state ``[n]`` at ``t = t0`` (the auxiliary states start at the
    plant's :meth:`initial_aux`), or the whole integrated state ``[N]``; ``horizon`` ``T``
    and ``h`` in seconds (T a multiple of h); ``Q1, Q2 [n, n]``, diagonal ``R [m, m]`` and
    ``eps`` as the controller's cost; ``chi`` the discount (1/s).

    ``t0`` (s, default 0) starts the problem later on the same clock: the reference and
    the discount ``e^{-chi t}`` are read at ``t0 + s``, so the result is the optimal
    cost-to-go *in the units of the whole run's cost* (discounted to ``t = 0``), and
    ``history [L, n]`` (``L >= D``, the plant's delay in intervals) is the controlled
    state at the ``L`` nodes before ``t0`` on the grid of ``h``, oldest first (its last
    ``D`` rows are read; default: ``x0`` held, the simulator's history before ``t = 0``).
    With them the problem is the tail of a longer one from a given state and past: by
    the principle of optimality, a run's cost up to ``t0`` plus this ``J*`` is the least
    cost of any input that agrees with the run's up to ``t0``.  A ``Q2`` term with
    ``t0 > 0`` is refused (it would need the error's own history).

    The initial guess is the plant under a saturated proportional law
    ``u = -eps tanh(guess_gain G^+ z / eps)`` (``G`` the plant's input matrix), simulated
    on the same intervals.  A plant with a disturbance is refused (the
    optimum would need the disturbance known in advance).
    """
    ca = _casadi()
    t_start = time.perf_counter()
    if getattr(plant, "disturbance", None) is not None:
        raise ValueError("the optimum is computed without a disturbance (it is not known ahead)")
    if not (h > 0 and horizon > 0 and eps > 0):
        raise ValueError(f"h, horizon and eps must be > 0, got {h}, {horizon}, {eps}")
    n, m, N = plant.state_dim, plant.input_dim, plant.integrated_dim
    K = _whole(horizon, h, "horizon")
    D = _whole(plant.delay, h, "the plant's delay")
    f64 = torch.float64
    plant = plant.to(f64)
    Q1 = np.asarray(torch.as_tensor(Q1, dtype=f64), dtype=float).reshape(n, n)
    Rm = np.asarray(torch.as_tensor(R, dtype=f64), dtype=float).reshape(m, m)
    Q2 = np.zeros((n, n)) if Q2 is None else np.asarray(Q2, dtype=float).reshape(n, n)
    has_q2 = bool(np.any(Q2))
    Dh = _whole(delay_estimate, h, "delay_estimate") if has_q2 else 0
    if not (np.isfinite(t0) and t0 >= 0):
        raise ValueError(f"t0 must be finite and >= 0 (s), got {t0}")
    if has_q2 and (t0 > 0 or history is not None):
        raise ValueError("a Q2 term is solved from t = 0 only (no error history is taken)")
    x0a = np.asarray(torch.as_tensor(x0, dtype=f64).reshape(-1), dtype=float)
    if x0a.size == N:
        xi0 = x0a
    elif x0a.size == n:
        aux0 = plant.initial_aux(1, f64, torch.device("cpu"))[0].numpy()
        xi0 = np.concatenate((x0a, aux0))
    else:
        raise ValueError(
            f"x0 must have {n} (controlled) or {N} (integrated) entries, got {x0a.size}"
        )
    x0c = xi0[:n]
    if history is None:
        hist = np.repeat(x0c[None], D, 0)
    else:
        hist = np.asarray(torch.as_tensor(history, dtype=f64), dtype=float)
        if hist.ndim != 2 or hist.shape[1] != n or hist.shape[0] < D:
            raise ValueError(
                f"history must be [L >= {D}, {n}] (the delay's nodes before t0), "
                f"got {list(hist.shape)}"
            )
        hist = hist[hist.shape[0] - D :]
    # the reference at every stage time t0 + k h / 2 (closed form, numbers), [2K + 1, n]
    ts = t0 + torch.arange(2 * K + 1, dtype=f64) * (h / 2)
    xd = np.stack([reference(float(s)).detach().to(f64).reshape(n).numpy() for s in ts])

    F = stage_function(plant, Q1=Q1, R=Rm, eps=eps, chi=chi, h=h, Q2=Q2 if has_q2 else None)

    # ---- the stage data of every interval, in the layout of F.map: [dim, K]
    times = t0 + np.arange(K) * h
    r0, rm, r1 = xd[0:-1:2].T, xd[1::2].T, xd[2::2].T
    X = ca.MX.sym("X", N, K)  # nodes 1..K
    Uv = ca.MX.sym("U", m, K)
    Xall = ca.horzcat(ca.DM(xi0), X)
    Y = Xall[:n, :]  # [n, K + 1]

    def lagged(lag: int):
        """The controlled state ``lag`` intervals back at each node 0..K, [n, K + 1]."""
        if lag == 0:
            return Y
        past = hist if lag == D else np.repeat(x0c[None], lag, 0)  # [lag, n], oldest first
        head = ca.DM(past[: min(lag, K + 1)].T)
        return head if lag >= K + 1 else ca.horzcat(head, Y[:, : K + 1 - lag])

    Ld = lagged(D)
    d0, d1 = Ld[:, :K], Ld[:, 1:]
    if has_q2:
        # z(t - t1hat): before t1hat the first error, as the controller's buffer has it
        xdl = np.concatenate((np.repeat(xd[:1], 2 * Dh, 0), xd[: 2 * K + 1 - 2 * Dh]), 0)
        Lz = lagged(Dh)
        z0 = Lz[:, :K] - ca.DM(xdl[0:-1:2].T)
        z1 = Lz[:, 1:] - ca.DM(xdl[2::2].T)
        zds = [z0, (z0 + z1) / 2, z1]
    else:
        zds = [ca.DM.zeros(n, K)] * 3
    FM = F.map(K)
    Xn, Qk = FM(
        Xall[:, :K], Uv, ca.DM(times).T, d0, (d0 + d1) / 2, d1,
        ca.DM(r0), ca.DM(rm), ca.DM(r1), *zds,
    )  # fmt: skip
    J = ca.sum2(Qk)
    g = ca.vec(Xn - X)
    w = ca.vertcat(ca.vec(X), ca.vec(Uv))
    ub = eps * (1 - 1e-7)  # U(u) is finite at the bound, its logarithms are not
    lbw = np.concatenate((np.full(N * K, -np.inf), np.full(m * K, -ub)))
    ubw = -lbw

    # ---- the initial guess: the plant under a saturated proportional law
    G = plant.input_matrix(0.0, torch.as_tensor(x0c, dtype=f64).reshape(1, n))[0].numpy()
    Gp = np.linalg.pinv(G)
    xs_g = np.zeros((K + 1, N))
    us_g = np.zeros((K, m))
    xs_g[0] = xi0
    zero = np.zeros(n)
    for k in range(K):
        zk = xs_g[k, :n] - xd[2 * k]
        us_g[k] = -eps * np.tanh(guess_gain * (Gp @ zk) / eps) * (1 - 1e-6)
        dk0 = hist[k] if k - D < 0 else xs_g[k - D, :n]
        dk1 = hist[k + 1] if k + 1 - D < 0 else xs_g[k + 1 - D, :n]
        out = F(xs_g[k], us_g[k], t0 + k * h, dk0, (dk0 + dk1) / 2, dk1,
                xd[2 * k], xd[2 * k + 1], xd[2 * k + 2], zero, zero, zero)  # fmt: skip
        xs_g[k + 1] = np.asarray(out[0]).reshape(-1)
    w0 = np.concatenate((xs_g[1:].T.reshape(-1, order="F"), us_g.T.reshape(-1, order="F")))
    opts = {
        "expand": True,
        "print_time": False,
        "ipopt.print_level": 5 if verbose else 0,
        "ipopt.max_iter": int(max_iter),
        "ipopt.tol": float(tol),
        "ipopt.sb": "yes",
        "ipopt.bound_relax_factor": 0.0,  # IPOPT would otherwise step past |u| = eps
    }
    solver = ca.nlpsol("optimum", "ipopt", {"x": w, "f": J, "g": g}, opts)
    sol = solver(x0=w0, lbx=lbw, ubx=ubw, lbg=0.0, ubg=0.0)
    stats = solver.stats()
    wv = np.asarray(sol["x"]).reshape(-1)
    Xs = wv[: N * K].reshape(K, N)
    Us = wv[N * K :].reshape(K, m)
    x_all = np.concatenate((xi0[None], Xs), 0)
    t = t0 + np.arange(K + 1) * h
    err = np.linalg.norm(x_all[:, :n] - xd[0::2], axis=-1)
    k0 = int((K + 1) * (1 - tail_fraction))
    return Optimum(
        cost=float(sol["f"]),
        t=t,
        x=x_all,
        u=Us,
        status=str(stats.get("return_status")),
        success=bool(stats.get("success")),
        rms_error_tail=float(np.sqrt(np.mean(err[k0:] ** 2))),
        max_error_tail=float(err[k0:].max()),
        max_abs_u=float(np.abs(Us).max()),
        wall_s=time.perf_counter() - t_start,
        h=float(h),
        info={"iterations": int(stats.get("iter_count", -1))},
    )
