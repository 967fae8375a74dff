"""The delayed wheeled mobile robot as a Gymnasium environment, ``ftadp/DelayedWMR-v0``."""

from __future__ import annotations

import math

import numpy as np
import torch

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as e:  # pragma: no cover - exercised only without the extra
    raise ImportError("ftadp_torch.envs needs gymnasium: pip install 'ftadp_torch[rl]'") from e

from ..cost import saturation_cost
from ..sim import Simulator
from ..systems import SinusoidReference, WheeledMobileRobot


class DelayedWMREnv(gym.Env):
    r"""Track the paper's speed references with the delayed robot of eqs. (102)-(104).

    Observation (float32, 6): ``[z_v, z_omega, v_d, omega_d, z_v(t - t1), z_omega(t - t1)]``
    (m/s, rad/s) - the tracking error, the reference and the delayed error, i.e. the
    Gamma of SPEC section 3 less the delayed reference.  Action (float32, 2): wheel torques
    scaled to ``[-1, 1]``, applied as ``eps * a`` N m (held over ``control_dt``).

    Reward: ``-(z^T z + U(u)) * control_dt`` with U the saturation cost (9) (the running
    cost of (8)).  Episodes end after ``t_final`` seconds (truncation); never terminated
    early.  The plant integrates with RK4 at ``dt`` inside each control step.

    ======  =======================  =====
    index   observation              unit
    ======  =======================  =====
    0, 1    z = [v, omega] - x_d     m/s, rad/s
    2, 3    x_d                      m/s, rad/s
    4, 5    z(t - t1)                m/s, rad/s
    ======  =======================  =====
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        delay: float = 0.5,
        eps: float = 10.0,
        dt: float = 1e-3,
        control_dt: float = 0.01,
        t_final: float = 15.0,
        x0_spread: float = 0.2,
    ):
        super().__init__()
        if not control_dt >= dt > 0:
            raise ValueError(f"need control_dt >= dt > 0, got {control_dt}, {dt}")
        self.substeps = round(control_dt / dt)
        if abs(self.substeps * dt - control_dt) > 1e-12:
            raise ValueError("control_dt must be a multiple of dt")
        self.plant = WheeledMobileRobot(delay=delay)
        self.reference = SinusoidReference()
        self.eps, self.dt, self.control_dt = float(eps), float(dt), float(control_dt)
        self.max_steps = round(t_final / control_dt)
        self.x0_spread = float(x0_spread)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float32)
        self._u = torch.zeros(1, 2, dtype=torch.float64)

    def _obs(self) -> np.ndarray:
        t = self.sim.t
        xd = self.reference(t)
        z = self.sim.x[:, :2] - xd
        delay = self.plant.delay
        zd = (
            self.sim.buffer(t - delay) if delay > 0 and self.sim.buffer.count else self.sim.x[:, :2]
        ) - self.reference(t - delay)
        return torch.cat((z, xd, zd), dim=-1)[0].numpy().astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        x0 = self.np_random.uniform(-self.x0_spread, self.x0_spread, size=(1, 2))
        self.sim = Simulator(self.plant, self.dt, history=torch.tensor(x0), input=lambda t: self._u)
        self.steps = 0
        return self._obs(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._u = torch.tensor(a.reshape(1, 2) * self.eps * (1 - 1e-12))
        cost = 0.0
        for _ in range(self.substeps):
            self.sim.step()
            z = self.sim.x[:, :2] - self.reference(self.sim.t)
            cost += float((z * z).sum() + saturation_cost(self._u, self.eps)) * self.dt
        self.steps += 1
        obs = self._obs()
        truncated = self.steps >= self.max_steps
        if not np.isfinite(obs).all():
            return obs, -math.inf, True, False, {"diverged": True}
        return obs, -cost, False, truncated, {}


def register() -> None:
    """Register ``ftadp/DelayedWMR-v0`` (and so its vector form ``gym.make_vec``)."""
    if "ftadp/DelayedWMR-v0" not in gym.registry:
        gym.register(id="ftadp/DelayedWMR-v0", entry_point=DelayedWMREnv, max_episode_steps=None)
