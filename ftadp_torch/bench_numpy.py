"""The benchmark's peer: the same closed loop as ``ftadp-bench`` times (the WMR, the FT-ADP
controller on the whole Gamma, RK4, both laws at every step) for one robot, written
independently in plain NumPy, step by step (:class:`NumpyLoop`), and its timing.  It
shares no code with the torch paths on purpose: it is what they are checked and timed
against."""

from __future__ import annotations

import itertools
import math
import time

import numpy as np

from .bases import PolynomialBasis
from .networks import Actor, Critic
from .systems import WheeledMobileRobot


def _defaults() -> dict:
    """The workload's controller settings: those of ``ftadp-train``'s controller config
    (``conf/controller/ftadp.yaml``, shipped as ``ftadp_torch.conf``) and its step, read
    from the configs, not restated."""
    from importlib.resources import files

    import yaml

    conf = files("ftadp_torch.conf")
    ctrl = yaml.safe_load((conf / "controller" / "ftadp.yaml").read_text())
    trainer = yaml.safe_load((conf / "trainer" / "default.yaml").read_text())
    keys = ("eps", "b", "l1", "chi", "t0", "window", "alpha_c", "alpha_a", "eta")
    return {"dt": float(trainer["dt"]), **{k: ctrl[k] for k in keys}}


CFG = _defaults()


class NumpyLoop:
    """The same closed loop for one robot in plain NumPy (float64), step by step."""

    def __init__(self) -> None:
        p = WheeledMobileRobot()
        self.acc_const = p._acc_const.numpy()
        self.g_T = p._g_T.numpy()
        self.ripple_T = p._ripple_T.numpy()
        self.D_T = p._D_T.numpy()
        self.minv0, self.v_coeff, self.om2 = p._minv0, p.v_coeff, p.omega2_coeff
        self.lugs, self.rphase = p.ripple_lugs, p.ripple_phase.numpy()
        self.wheel = p.wheel_rate.numpy()
        self.Minv_B = p.Minv_B.numpy()
        self.dt, self.tau = CFG["dt"], p.delay
        self.K = round(self.tau / self.dt)
        cap = self.K + 3
        self.hx = np.zeros((cap, 2))
        self.hf = np.zeros((cap, 2))
        self.x = np.zeros(7)
        self.n = 0
        self.idx = np.array(list(itertools.combinations_with_replacement(range(8), 2)))
        self.sel_a = (self.idx[:, :1] == np.arange(2)).astype(float)  # [36, 2]
        self.sel_b = (self.idx[:, 1:] == np.arange(2)).astype(float)
        self.wc = Critic(PolynomialBasis(8, 2), 2, seed=0).weight[0].numpy().copy()
        self.wa = Actor(PolynomialBasis(8, 2), 2, seed=10_000).weight[0].numpy().copy()
        eps, kappa = CFG["eps"], 1 - math.exp(-CFG["chi"] * CFG["t0"])
        self.eps, self.kappa, self.b = eps, kappa, CFG["b"]
        self.l1 = np.array(CFG["l1"])
        self.Xi = self.Minv_B.T / (2 * eps * kappa)
        self.M = round(CFG["window"] / self.dt)
        c = self.dt * np.exp(-CFG["chi"] * self.dt * np.arange(self.M + 1))
        c[0] *= 0.5
        c[-1] *= 0.5
        self.c = c
        self.psi = np.zeros((self.K + 2, 4))
        self.G = np.zeros((self.M + 1, 8))
        self.r = np.zeros(self.M + 1)
        self.cnt = 0
        self.disc = math.exp(-CFG["chi"] * CFG["window"])

    def f(self, x, xd, u):
        v, om, phi = x[0], x[1], x[4]
        acc = self.acc_const + u @ self.g_T
        acc = acc + np.cos(x[5:7] * self.lugs - self.rphase) @ self.ripple_T
        acc = acc + np.tanh(xd) @ self.D_T
        acc[0] -= self.minv0 * (self.v_coeff * v + self.om2 * om * om)
        return np.concatenate((acc, [v * math.cos(phi), v * math.sin(phi), om], x[:2] @ self.wheel))

    def delayed(self, s):
        if s <= 0:
            return self.hx[0] if self.n else self.x[:2]
        pos = s / self.dt
        last = self.n - 1
        k = min(int(math.floor(pos)), last - 1)
        th = pos - k
        cap = self.hx.shape[0]
        i0, i1 = k % cap, (k + 1) % cap
        h00, h10 = 2 * th**3 - 3 * th**2 + 1, (th**3 - 2 * th**2 + th) * self.dt
        h01, h11 = -2 * th**3 + 3 * th**2, (th**3 - th**2) * self.dt
        return h00 * self.hx[i0] + h10 * self.hf[i0] + h01 * self.hx[i1] + h11 * self.hf[i1]

    def features(self, G):
        return G[self.idx[:, 0]] * G[self.idx[:, 1]]

    def jac_z(self, G):
        """d phi / d z, [36, 2]: d(G_a G_b)/dG_i = [a == i] G_b + [b == i] G_a."""
        a, b = self.idx[:, 0], self.idx[:, 1]
        return self.sel_a * G[b][:, None] + self.sel_b * G[a][:, None]

    def control(self, t):
        xd = np.array([1.2 + 0.5 * math.sin(0.05 * t), 0.5 * math.cos(0.05 * t)])
        z = self.x[:2] - xd
        psi = np.concatenate((z, xd))
        self.psi[self.cnt % self.psi.shape[0]] = psi
        lagged = (
            self.psi[(self.cnt - self.K) % self.psi.shape[0]] if self.cnt >= self.K else self.psi[0]
        )
        G = np.concatenate((psi, lagged))
        phi = self.features(G)
        Jz = self.jac_z(G)
        ft = self.l1 * np.sign(z) * np.abs(z) ** (2 * self.b - 1)
        Aa = self.Xi @ (Jz.T @ self.wa + ft)
        Ac = self.Xi @ (Jz.T @ self.wc + ft)
        u = -self.eps * np.tanh(Aa)
        xx = u / self.eps
        U = self.eps**2 * np.sum((1 + xx) * np.log1p(xx) + (1 - xx) * np.log1p(-xx))
        r = z @ z + U
        M = self.M
        self.G[self.cnt % (M + 1)] = G
        self.r[self.cnt % (M + 1)] = r
        if self.cnt >= M:
            order = [(self.cnt - M + j) % (M + 1) for j in range(M + 1)]
            integral = self.c @ self.r[order]
            dphi = self.disc * phi - self.features(self.G[(self.cnt - M) % (M + 1)])
            zB = self.kappa * integral + self.wc @ dphi
            self.wc += self.dt * (-CFG["alpha_c"] * dphi * zB / (1 + dphi @ dphi) ** 2)
        zu = u + self.eps * np.tanh(Ac)
        sech2 = 1 - np.tanh(Aa) ** 2
        grad = -self.eps * Jz @ (self.Xi.T @ (sech2 * zu))
        self.wa += self.dt * (-CFG["alpha_a"] * grad)
        self.cnt += 1
        return u

    def step(self):
        t = self.n * self.dt
        u = self.control(t)
        x = self.x
        k1 = self.f(x, self.delayed(t - self.tau), u)
        cap = self.hx.shape[0]
        self.hx[self.n % cap], self.hf[self.n % cap] = x[:2], k1[:2]
        self.n += 1
        h = self.dt / 2
        k2 = self.f(x + h * k1, self.delayed(t + h - self.tau), u)
        k3 = self.f(x + h * k2, self.delayed(t + h - self.tau), u)
        k4 = self.f(x + self.dt * k3, self.delayed(t + self.dt - self.tau), u)
        self.x = x + self.dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def time_numpy(steps: int, repeats: int = 1) -> dict:
    loop = NumpyLoop()
    for _ in range(50):
        loop.step()
    walls = []
    for _ in range(max(1, repeats)):  # the best of the repeats, as for the torch loops
        t0 = time.perf_counter()
        for _ in range(steps):
            loop.step()
        walls.append(time.perf_counter() - t0)
    wall = min(walls)
    return {
        "batch": 1,
        "steps": steps,
        "wall_s": wall,
        "walls_s": walls,
        "steps_per_s": steps / wall,
        "finite": bool(np.isfinite(loop.x).all()),
    }
