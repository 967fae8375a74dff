"""The wheeled mobile robot of the paper's simulation, eqs. (102)-(104)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from .base import DelaySystem, as_matrix, math_of


class WheeledMobileRobot(DelaySystem):
    r"""A differential-drive wheeled mobile robot with a delayed velocity coupling.

    Dynamics (103), solved for the accelerations as in (104):

    .. math::
        M \dot v + V v + G = B(\tau - T_{De}) - F_R
        \;\Longrightarrow\;
        \dot v = M^{-1}\big(B\tau - V v - G - B T_{De} - F_R\big) + h(v(t - t_1)) + w_{ext}(t)

    with ``v = [v, omega]``, ``M = [[m cos b_w, 0], [0, I]]``,
    ``V = [[-m b_w' sin b_w, m d_w omega], [0, 0]]``, ``G = [m g0 sin(theta_s) cos(o), 0]``,
    ``B = (1/r_s) [[1, 1], [-d1, d2]]``, ``F_R = [f_DP, tau_R]`` and the rolling-resistance
    torques ``T_De,i = (RC0_i + k_i s_i + A_i cos(n_L vartheta_i - xi_i)) F_N,i``.

    Deviation from the paper (SPEC section 1): (104) prints the lumped resistance as
    ``M^-1 (B T_De + F_R - G)``; the signs here are the ones that follow from (103).
    The paper gives no delayed term for the robot: ``h(v) = D tanh(v)`` with a
    configurable matrix ``D`` (units 1/s^2 on the speed row, rad/s^2 on the yaw row; the
    argument of tanh is the numerical value of v in SI units).  The paper gives no
    parameter values either; the defaults are those of a small field robot.

    States (``N = 7``; the controller sees the first two)

    ====  ==========  =======  ==============================================
    idx   name        unit     meaning
    ====  ==========  =======  ==============================================
    0     v           m/s      forward speed
    1     omega       rad/s    yaw rate
    2     X           m        position, world frame (X' = v cos phi)
    3     Y           m        position, world frame (Y' = v sin phi)
    4     phi         rad      heading (phi' = omega)
    5     vartheta1   rad      rotation angle of the left wheel (at +d1)
    6     vartheta2   rad      rotation angle of the right wheel (at -d2)
    ====  ==========  =======  ==============================================

    Inputs: ``tau = [tau1, tau2]`` wheel torques in N m (left, right).

    Parameters (SI units)
    ----------
    mass: m, kg.          inertia: I, yaw inertia about the centre of motion, kg m^2.
    wheel_radius: r_s, m. half_track_left/right: d1, d2, m.
    com_offset: d_w, offset of the centre of mass ahead of the axle, m.
    slip_angle: b_w, rad (constant; its rate b_w' is ``slip_angle_rate``, rad/s).
    slope: theta_s, rad.  slope_direction: o, rad.   gravity: g0, m/s^2.
    drawbar_resistance: f_DP, N.  yaw_resistance: tau_R, N m.
    rolling_coeff: RC0_i, m (lever arm of the rolling resistance; torque = lever * load).
    slip_coeff: k_i, m per unit slip.  slip: s_i, dimensionless.
    ripple_amplitude: A_i, m.  ripple_lugs: n_L, lugs per wheel turn.  ripple_phase: xi_i, rad.
    normal_load: F_N,i, N (None = m g0 cos(theta_s) / 2 per wheel).
    delay: t1, s.   D: 2x2 delayed-coupling matrix of h (see above).
    disturbance: optional callable ``t -> [B, 2] or [2]``, extra acceleration w_ext in
    m/s^2 and rad/s^2.
    """

    state_names = ("v", "omega", "X", "Y", "phi", "vartheta1", "vartheta2")
    state_units = ("m/s", "rad/s", "m", "m", "rad", "rad", "rad")
    input_names = ("tau1", "tau2")
    input_units = ("N m", "N m")
    constant_input_matrix = True

    def __init__(
        self,
        mass: float = 20.0,
        inertia: float = 1.0,
        wheel_radius: float = 0.1,
        half_track_left: float = 0.25,
        half_track_right: float = 0.25,
        com_offset: float = 0.05,
        slip_angle: float = 0.0,
        slip_angle_rate: float = 0.0,
        slope: float = 0.05,
        slope_direction: float = 0.0,
        gravity: float = 9.81,
        drawbar_resistance: float = 2.0,
        yaw_resistance: float = 0.5,
        rolling_coeff: Sequence[float] = (0.005, 0.005),
        slip_coeff: Sequence[float] = (0.02, 0.02),
        slip: Sequence[float] = (0.02, 0.02),
        ripple_amplitude: Sequence[float] = (0.001, 0.001),
        ripple_lugs: float = 4.0,
        ripple_phase: Sequence[float] = (0.0, 0.0),
        normal_load: Sequence[float] | None = None,
        delay: float = 0.5,
        D: Sequence | float = ((-0.2, 0.0), (0.0, -0.2)),
        disturbance=None,
    ):
        super().__init__(state_dim=2, input_dim=2, delay=delay, aux_dim=5)
        positive = {
            "mass": mass,
            "inertia": inertia,
            "wheel_radius": wheel_radius,
            "half_track_left": half_track_left,
            "half_track_right": half_track_right,
            "gravity": gravity,
        }
        for key, val in positive.items():
            if not float(val) > 0:
                raise ValueError(f"{key} must be > 0, got {val}")
        signed = {
            "com_offset": com_offset,
            "slip_angle": slip_angle,
            "slip_angle_rate": slip_angle_rate,
            "slope": slope,
            "slope_direction": slope_direction,
            "drawbar_resistance": drawbar_resistance,
            "yaw_resistance": yaw_resistance,
            "ripple_lugs": ripple_lugs,
        }
        for key, val in signed.items():
            if not math.isfinite(float(val)):
                raise ValueError(f"{key} must be a finite number, got {val}")
        if abs(float(slip_angle)) >= torch.pi / 2:
            raise ValueError(f"slip_angle must be in (-pi/2, pi/2) rad, got {slip_angle}")
        if disturbance is not None and not callable(disturbance):
            raise ValueError(
                "disturbance must be null or a disturbance config (with _target_, e.g. "
                f"ftadp_torch.systems.SinusoidDisturbance), got {disturbance!r}"
            )
        self.params = dict(
            mass=float(mass),
            inertia=float(inertia),
            wheel_radius=float(wheel_radius),
            half_track_left=float(half_track_left),
            half_track_right=float(half_track_right),
            com_offset=float(com_offset),
            slip_angle=float(slip_angle),
            slip_angle_rate=float(slip_angle_rate),
            slope=float(slope),
            slope_direction=float(slope_direction),
            gravity=float(gravity),
            drawbar_resistance=float(drawbar_resistance),
            yaw_resistance=float(yaw_resistance),
        )
        m, inertia_, r = float(mass), float(inertia), float(wheel_radius)
        d1, d2 = float(half_track_left), float(half_track_right)
        bw, bw_rate = float(slip_angle), float(slip_angle_rate)
        f64 = torch.float64
        cos_bw = torch.cos(torch.tensor(bw, dtype=f64))
        sin_bw = torch.sin(torch.tensor(bw, dtype=f64))
        M = torch.tensor([[m * float(cos_bw), 0.0], [0.0, inertia_]], dtype=f64)
        Bmat = torch.tensor([[1.0, 1.0], [-d1, d2]], dtype=f64) / r
        Minv = torch.linalg.inv(M)
        self.register_buffer("M", M)
        self.register_buffer("B_in", Bmat)
        self.register_buffer("Minv_B", Minv @ Bmat)  # g of (104), [2, 2]
        self.register_buffer("Minv", Minv)
        # V v = [-m b_w' sin(b_w) v + m d_w omega^2, 0]: the two coefficients
        self.v_coeff = -m * bw_rate * float(sin_bw)
        self.omega2_coeff = m * float(com_offset)
        # (in double precision: a 0-d tensor would take the default dtype, float32)
        grav = m * float(gravity) * math.sin(float(slope))
        grav *= math.cos(float(slope_direction))
        self.register_buffer("G_vec", torch.tensor([grav, 0.0], dtype=f64))
        self.register_buffer(
            "F_R", torch.tensor([float(drawbar_resistance), float(yaw_resistance)], dtype=f64)
        )
        if normal_load is None:
            load = m * float(gravity) * math.cos(float(slope)) / 2.0
            normal_load = (load, load)
        pair = {
            "rolling_coeff": rolling_coeff,
            "slip_coeff": slip_coeff,
            "slip": slip,
            "ripple_amplitude": ripple_amplitude,
            "ripple_phase": ripple_phase,
            "normal_load": normal_load,
        }
        for key, val in pair.items():
            t = torch.as_tensor(val, dtype=f64).reshape(-1)
            if t.numel() != 2 or not bool(torch.isfinite(t).all()):
                raise ValueError(
                    f"{key} needs one value per wheel (2), each finite, got {list(val)}"
                )
            self.register_buffer(key, t)
        self.ripple_lugs = float(ripple_lugs)
        # constant part of T_De and its ripple amplitude, per wheel [2] (N m)
        self.register_buffer(
            "T_const", (self.rolling_coeff + self.slip_coeff * self.slip) * self.normal_load
        )
        self.register_buffer("T_ripple", self.ripple_amplitude * self.normal_load)
        self.register_buffer("D", as_matrix(D, 2, 2, "D"))
        self.register_buffer(
            "wheel_rate", torch.tensor([[1.0, 1.0], [-d1, d2]], dtype=f64) / r
        )  # [v, omega] @ wheel_rate = [vartheta1', vartheta2'] (rad/s)
        self.disturbance = disturbance
        self._fold()

    def _fold(self) -> None:
        """Fold (104) into ``acc = c + u g^T + cos(n_L theta - xi) P^T + tanh(v_del) D^T``
        minus the ``V v`` row; a pure re-arrangement, made from the buffers (at
        construction, after a move and after a loaded state, :class:`DelaySystem`)."""
        self._acc_const = -(self.G_vec + self.T_const @ self.B_in.T + self.F_R) @ self.Minv.T
        self._g_T = self.Minv_B.T.contiguous()
        self._ripple_T = (-(self.Minv_B * self.T_ripple)).T.contiguous()
        self._D_T = self.D.T.contiguous()
        self._minv0 = float(self.Minv[0, 0])
        # the whole of f that is linear in feats = [u, ripple, tanh(v_del), omega^2, x]
        # [B, 14]: one matrix K [14, 7] and an offset c7 [7], f = c7 + feats K plus
        # v (cos phi, sin phi) in the X', Y' columns (the rows of x carry the drag's v term,
        # phi' = omega and the wheel rates)
        dt, dev = self._g_T.dtype, self._g_T.device
        K = torch.zeros(14, 7, dtype=dt, device=dev)
        K[0:2, 0:2], K[2:4, 0:2], K[4:6, 0:2] = self._g_T, self._ripple_T, self._D_T
        K[6, 0] = -self.omega2_coeff * self._minv0
        K[7, 0] = -self.v_coeff * self._minv0
        K[8, 4] = 1.0
        K[7:9, 5:7] = self.wheel_rate
        self._lin = K
        self._lin_T = K.T.contiguous()
        self._neg_xi = -self.ripple_phase
        self._lin_c = torch.cat((self._acc_const, torch.zeros(5, dtype=dt, device=dev)))
        # the same constants as Python numbers, for the per-row form of f
        self._k = {
            "c": self._acc_const.tolist(),
            "g": self._g_T.T.tolist(),
            "P": self._ripple_T.T.tolist(),
            "D": self._D_T.T.tolist(),
            "W": self.wheel_rate.T.tolist(),
            "xi": self.ripple_phase.tolist(),
        }

    def rolling_torque(self, wheel_angles: Tensor) -> Tensor:
        """``T_De`` of (103) in N m, ``[B, 2]`` from the wheel angles ``[B, 2]`` (rad)."""
        return self.T_const + self.T_ripple * torch.cos(
            self.ripple_lugs * wheel_angles - self.ripple_phase
        )

    def resistance(self, x: Tensor) -> Tensor:
        """The lumped drift ``-M^-1 (V v + G + B T_De + F_R)`` in m/s^2, rad/s^2, ``[B, 2]``."""
        v, omega = x[:, 0], x[:, 1]
        vv = torch.stack(
            (self.v_coeff * v + self.omega2_coeff * omega * omega, torch.zeros_like(v)), dim=-1
        )
        forces = vv + self.G_vec + self.rolling_torque(x[:, 5:7]) @ self.B_in.T + self.F_R
        return -forces @ self.Minv.T

    def f(self, t: float, x: Tensor, x_delayed: Tensor, u: Tensor, dim: int = -1) -> Tensor:
        """(104) for ``v = x[:, :2]`` plus the kinematics; ``[B, 7]``.

        Evaluated in the folded form of :meth:`_fold` (M is diagonal, so the
        ``V v`` term acts on the speed row only): one product of the terms linear in
        ``[u, ripple, tanh(v_del), omega^2, x]`` with a constant ``[14, 7]`` matrix, then
        the kinematics' ``v cos(phi), v sin(phi)`` (15 tensor operations a call eagerly,
        27 with a product and a sum per term); :meth:`resistance` is the term-by-term
        form of the same drift.  ``dim=0`` evaluates the same expression on
        robots-innermost tensors (``x [7, B]``, ``x_delayed [2, B]``, ``u [2, B]`` ->
        ``[7, B]``), the layout of :class:`~ftadp_torch.fused.FusedLoop`'s compiled step."""
        if dim not in (-1, 0):
            raise ValueError(f"dim must be -1 ([B, 7]) or 0 ([7, B]), got {dim}")
        if torch.compiler.is_compiling():
            return self._f_rows(t, x, x_delayed, u, dim)

        def col(a: Tensor, i: int, k: int = 1) -> Tensor:
            return a.narrow(dim, i, k)

        ripple = torch.cos(
            torch.add(
                self._neg_xi if dim == -1 else self._neg_xi.unsqueeze(-1),
                col(x, 5, 2),
                alpha=self.ripple_lugs,
            )
        )
        omega = col(x, 1)
        feats = torch.cat((u, ripple, torch.tanh(x_delayed), omega * omega, x), dim=dim)
        if dim == -1:
            out = torch.addmm(self._lin_c, feats, self._lin)
        else:
            out = torch.addmm(self._lin_c.unsqueeze(-1), self._lin_T, feats)
        phi = col(x, 4)
        col(out, 2, 2).addcmul_(col(x, 0), torch.cat((torch.cos(phi), torch.sin(phi)), dim=dim))
        if self.disturbance is not None:
            w = self.disturbance(t)  # [B, 2] or [2]
            col(out, 0, 2).add_(w if dim == -1 else (w.T if w.ndim == 2 else w.unsqueeze(-1)))
        return out

    def _f_rows(self, t: float, x: Tensor, x_delayed: Tensor, u: Tensor, dim: int) -> Tensor:
        """:meth:`f` state by state, the constants as numbers: what ``f`` evaluates under
        :func:`torch.compile`, where it fuses into one pointwise loop (the matrix form
        launches the fewest kernels when eager)."""
        rows = self.f_rows(t, x.unbind(dim), x_delayed.unbind(dim), u.unbind(dim))
        return torch.stack(rows, dim=dim)

    def f_rows(
        self,
        t: float | Tensor,
        x: Sequence[Tensor],
        x_delayed: Sequence[Tensor],
        u: Sequence[Tensor],
    ) -> list[Tensor]:
        """(104) on rows: the 7 states, 2 delayed speeds and 2 inputs each a tensor of the
        robots' values (``[B]``), the 7 rates back as a list of rows, in the order and
        units of :meth:`f`'s columns (m/s^2, rad/s^2, m/s, m/s, rad/s, rad/s, rad/s).  The form that
        :class:`~ftadp_torch.fused.FusedLoop`'s compiled step integrates row by row (a
        stacked ``[7, B]`` tensor between the RK4 stages would be stored and re-read)."""
        k = self._k
        v, omega, _, _, phi, th1, th2 = x
        u1, u2 = u
        ops = math_of(v)
        d1, d2 = ops.tanh(x_delayed[0]), ops.tanh(x_delayed[1])
        r1 = ops.cos(th1 * self.ripple_lugs - k["xi"][0])
        r2 = ops.cos(th2 * self.ripple_lugs - k["xi"][1])
        drag = (v * self.v_coeff + omega * omega * self.omega2_coeff) * self._minv0
        acc = [
            k["c"][i]
            + k["g"][i][0] * u1
            + k["g"][i][1] * u2
            + k["P"][i][0] * r1
            + k["P"][i][1] * r2
            + k["D"][i][0] * d1
            + k["D"][i][1] * d2
            for i in range(2)
        ]
        acc[0] = acc[0] - drag
        if self.disturbance is not None:
            w = self.disturbance(t)  # [B, 2] or [2]
            acc = [acc[i] + w[..., i] for i in range(2)]
        W = k["W"]
        rows = [v * ops.cos(phi), v * ops.sin(phi), omega]
        rows += [W[0][0] * v + W[0][1] * omega, W[1][0] * v + W[1][1] * omega]
        return [*acc, *rows]

    def input_matrix(self, t: float, x: Tensor) -> Tensor:
        """``g = M^-1 B`` of (104), ``[B, 2, 2]`` (1/(kg m) and 1/(kg m^2) blocks)."""
        return self.Minv_B.expand(x.shape[0], 2, 2)
