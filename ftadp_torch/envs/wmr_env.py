"""The delayed wheeled mobile robot as a Gymnasium environment, ``ftadp/DelayedWMR-v0``,
single (:class:`DelayedWMREnv`) and natively vectorised (:class:`DelayedWMRVectorEnv`:
B robots in one tensor of the batched simulator)."""

from __future__ import annotations

import numpy as np
import torch

try:
    import gymnasium as gym
    from gymnasium import spaces
    from gymnasium.utils import seeding
    from gymnasium.vector import AutoresetMode, VectorEnv
    from gymnasium.vector.utils import batch_space
except ImportError as e:  # pragma: no cover - exercised only without the extra
    raise ImportError("ftadp_torch.envs needs gymnasium: pip install 'ftadp_torch[rl]'") from e

from ..cost import saturation_cost
from ..sim import Simulator
from ..systems import SinusoidReference, WheeledMobileRobot
from .render import draw_frame

RENDER_FPS = 25


class RobotBatch:
    r"""``B`` delayed robots of eqs. (102)-(104) in one batched :class:`Simulator`, each
    with its own episode: its step counter, its constant pre-history, its generator.

    The simulator's clock is shared; robot ``b``'s episode time is
    ``(n - n0_b) dt`` with ``n0_b`` the step it was reset at (exact in integers), so the
    reference and the cost of a robot reset mid-run are those of a fresh episode (the
    plant is time-invariant: no disturbance).  A reset writes the robot's initial state
    into its row of the state, of the history buffer (values, rates 0) and of the
    constant history, so its delayed state is ``x0`` until ``t1`` into the episode.
    """

    def __init__(self, batch: int, delay: float, eps: float, dt: float, control_dt: float):
        self.B, self.eps, self.dt = int(batch), float(eps), float(dt)
        self.substeps = round(control_dt / dt)
        self.plant = WheeledMobileRobot(delay=delay)
        self.reference = SinusoidReference()
        self.hist = torch.zeros(self.B, 2, dtype=torch.float64)
        self.u = torch.zeros(self.B, 2, dtype=torch.float64)
        self.sim = Simulator(self.plant, self.dt, history=self.hist, input=lambda t: self.u)
        self.hist = self.sim.buffer.history  # the tensor the buffer reads before t = 0
        self.aux0 = self.plant.initial_aux(self.B, torch.float64, torch.device("cpu"))
        self.n0 = torch.zeros(self.B, 1, dtype=torch.float64)  # reset step per robot
        self.path: list[list[np.ndarray]] = [[] for _ in range(self.B)]

    def episode_time(self, n: int | None = None) -> torch.Tensor:
        """``[B, 1]`` seconds since each robot's reset."""
        n = self.sim.n if n is None else n
        return (n - self.n0) * self.dt

    def reset_rows(self, rows: np.ndarray, x0: np.ndarray) -> None:
        """Start the episodes of robots ``rows`` from the speeds ``x0 [k, 2]``."""
        idx = torch.as_tensor(rows, dtype=torch.long)
        x0 = torch.as_tensor(x0, dtype=torch.float64).reshape(-1, 2)
        self.sim.x[idx] = torch.cat((x0, self.aux0[idx]), dim=-1)
        self.hist[idx] = x0
        self.sim.buffer.values[:, idx] = x0
        self.sim.buffer.rates[:, idx] = 0.0
        self.n0[idx] = float(self.sim.n)
        self.u[idx] = 0.0
        for r in rows:
            self.path[int(r)] = [self.sim.x[int(r), 2:4].numpy().copy()]

    def step(self, action: np.ndarray) -> np.ndarray:
        """Hold ``eps * action`` over ``control_dt``; returns each robot's running cost
        ``int (z'z + U(u)) dt`` over it ``[B]`` (the left rule at the simulation steps)."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(self.B, 2), -1.0, 1.0)
        self.u.copy_(torch.from_numpy(a) * (self.eps * (1 - 1e-12)))
        u_cost = saturation_cost(self.u, self.eps)  # [B]: the input is held
        cost = torch.zeros(self.B, dtype=torch.float64)
        for _ in range(self.substeps):
            self.sim.step()
            z = self.sim.x[:, :2] - self.reference(self.episode_time())
            cost += ((z * z).sum(-1) + u_cost) * self.dt
        for b in range(self.B):
            self.path[b].append(self.sim.x[b, 2:4].numpy().copy())
        return cost.numpy()

    def observe(self) -> np.ndarray:
        """``[B, 6]`` float64: ``[z, x_d, z(t - t1)]`` in each robot's episode time."""
        te = self.episode_time()
        xd = self.reference(te)
        z = self.sim.x[:, :2] - xd
        d = self.plant.delay
        x_del = self.sim.buffer(self.sim.t - d) if d > 0 and self.sim.buffer.count else None
        if x_del is None:
            x_del = self.sim.x[:, :2]
        zd = x_del - self.reference(te - d)
        return torch.cat((z, xd, zd), dim=-1).numpy()

    def frame(self, b: int) -> np.ndarray:
        te = float(self.episode_time()[b, 0])
        return draw_frame(
            np.asarray(self.path[b]),
            float(self.sim.x[b, 4]),
            self.sim.x[b, :2].numpy(),
            self.reference(te)[0].numpy(),
            self.u[b].numpy() / self.eps,
        )


class _Spec:
    """The settings the single and the vector environment share, checked once."""

    def __init__(self, delay, eps, dt, control_dt, t_final, x0_spread, z_limit, render_mode):
        if not control_dt >= dt > 0:
            raise ValueError(f"need control_dt >= dt > 0, got {control_dt}, {dt}")
        substeps = round(control_dt / dt)
        if abs(substeps * dt - control_dt) > 1e-12:
            raise ValueError("control_dt must be a multiple of dt")
        if not z_limit > 2.0:  # above the reference's largest speed, 1.7 m/s
            raise ValueError(f"z_limit must be > 2 (m/s, rad/s), got {z_limit}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.delay, self.eps, self.dt, self.control_dt = delay, eps, dt, control_dt
        self.max_steps = round(t_final / control_dt)
        self.t_final, self.x0_spread, self.z_limit = float(t_final), float(x0_spread), z_limit
        self.render_mode = render_mode
        bound = np.float32(z_limit)
        self.observation_space = spaces.Box(-bound, bound, shape=(6,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def outcome(self, obs: np.ndarray, cost: np.ndarray, steps: np.ndarray):
        """``(obs float32 [B, 6], reward [B], terminated [B], truncated [B])`` of a step.

        A robot diverges when an observation is not finite or beyond ``z_limit``: its
        episode ends (terminated), its observation is clipped into the space (NaN to 0)
        and its reward is the finite ``-z_limit^2 * (t_final - t)``, the cost of staying
        at the limit for the rest of the episode (so diverging never pays)."""
        lim = self.z_limit
        bad = ~(np.isfinite(obs).all(-1) & (np.abs(obs) <= lim).all(-1))
        bad |= ~np.isfinite(cost)
        clean = np.clip(np.nan_to_num(obs, nan=0.0, posinf=lim, neginf=-lim), -lim, lim)
        left = np.maximum(self.t_final - steps * self.control_dt, self.control_dt)
        reward = np.where(bad, -(lim * lim) * left, -np.nan_to_num(cost, nan=0.0))
        truncated = (steps >= self.max_steps) & ~bad
        return clean.astype(np.float32), reward, bad, truncated


class DelayedWMREnv(gym.Env):
    r"""Track the paper's speed references with the delayed robot of eqs. (102)-(104).

    Observation (float32, 6): ``[z_v, z_omega, v_d, omega_d, z_v(t - t1), z_omega(t - t1)]``
    (m/s, rad/s) - the tracking error, the reference and the delayed error, i.e. the
    Gamma of SPEC section 3 less the delayed reference; each within ``+-z_limit``.
    Action (float32, 2): wheel torques scaled to ``[-1, 1]``, applied as ``eps * a`` N m
    (held over ``control_dt``).

    Reward: ``-int (z^T z + U(u)) dt`` over the control step, U the saturation cost (9)
    (the running cost of (8), undiscounted).  Episodes end after ``t_final`` seconds
    (truncated), or when the robot diverges (``|obs| > z_limit`` or not finite):
    terminated, with the observation clipped into the space and the finite reward
    ``-z_limit^2 (t_final - t)``.  The plant integrates with RK4 at ``dt`` inside each
    control step.  ``render_mode="rgb_array"``: a frame of the robot's path, its heading
    and its speeds against the reference (``metadata["render_fps"]``), for
    ``gymnasium.wrappers.RecordVideo``.

    ======  =======================  =====
    index   observation              unit
    ======  =======================  =====
    0, 1    z = [v, omega] - x_d     m/s, rad/s
    2, 3    x_d                      m/s, rad/s
    4, 5    z(t - t1)                m/s, rad/s
    ======  =======================  =====
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(
        self,
        delay: float = 0.5,
        eps: float = 10.0,
        dt: float = 1e-3,
        control_dt: float = 0.01,
        t_final: float = 15.0,
        x0_spread: float = 0.2,
        z_limit: float = 20.0,
        render_mode: str | None = None,
    ):
        super().__init__()
        self.spec_ = _Spec(delay, eps, dt, control_dt, t_final, x0_spread, z_limit, render_mode)
        self.render_mode = render_mode
        self.observation_space = self.spec_.observation_space
        self.action_space = self.spec_.action_space
        self.robot: RobotBatch | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        s = self.spec_
        x0 = self.np_random.uniform(-s.x0_spread, s.x0_spread, size=(1, 2))
        self.robot = RobotBatch(1, s.delay, s.eps, s.dt, s.control_dt)
        self.robot.reset_rows(np.array([0]), x0)
        self.steps = 0
        obs, *_ = s.outcome(self.robot.observe(), np.zeros(1), np.zeros(1))
        return obs[0], {}

    def step(self, action):
        if self.robot is None:
            raise RuntimeError("call reset() before step()")
        cost = self.robot.step(action)
        self.steps += 1
        obs, reward, term, trunc = self.spec_.outcome(
            self.robot.observe(), cost, np.array([self.steps])
        )
        info = {"diverged": True} if term[0] else {}
        return obs[0], float(reward[0]), bool(term[0]), bool(trunc[0]), info

    def render(self):
        if self.render_mode is None or self.robot is None:
            return None
        return self.robot.frame(0)


class DelayedWMRVectorEnv(VectorEnv):
    """``num_envs`` robots of :class:`DelayedWMREnv` in one batched simulator (one tensor
    ``[B, 7]``, no loop over copies), for ``gym.make_vec("ftadp/DelayedWMR-v0",
    num_envs=B, vectorization_mode="vector_entry_point")``.

    Robot ``i`` behaves as a :class:`DelayedWMREnv` reset with seed ``seed + i`` (the
    seeds ``SyncVectorEnv`` gives its copies).  Autoreset is Gymnasium's default
    ``next_step``: the step after a robot's episode ends resets it (its action is
    ignored; reward 0, neither terminated nor truncated)."""

    metadata = {
        "render_modes": ["rgb_array"],
        "render_fps": RENDER_FPS,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(self, num_envs: int = 1, render_mode: str | None = None, **kwargs):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        kwargs.pop("max_episode_steps", None)  # the episode length is t_final's
        defaults = dict(
            delay=0.5, eps=10.0, dt=1e-3, control_dt=0.01, t_final=15.0, x0_spread=0.2,
            z_limit=20.0,
        )  # fmt: skip
        unknown = set(kwargs) - set(defaults)
        if unknown:
            raise TypeError(f"unknown arguments {sorted(unknown)}; valid: {sorted(defaults)}")
        defaults.update(kwargs)
        self.spec_ = _Spec(render_mode=render_mode, **defaults)
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self.single_observation_space = self.spec_.observation_space
        self.single_action_space = self.spec_.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.robots: RobotBatch | None = None
        self._rngs = [seeding.np_random(None)[0] for _ in range(self.num_envs)]

    def _draw(self, rows) -> np.ndarray:
        s = self.spec_.x0_spread
        return np.stack([self._rngs[r].uniform(-s, s, size=(2,)) for r in rows])

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        super().reset(seed=seed)
        B = self.num_envs
        if seed is not None:
            seeds = [seed + i for i in range(B)] if isinstance(seed, int) else list(seed)
            if len(seeds) != B:
                raise ValueError(f"need {B} seeds, got {len(seeds)}")
            self._rngs = [seeding.np_random(s)[0] for s in seeds]
        sp = self.spec_
        self.robots = RobotBatch(B, sp.delay, sp.eps, sp.dt, sp.control_dt)
        rows = np.arange(B)
        self.robots.reset_rows(rows, self._draw(rows))
        self.steps = np.zeros(B, dtype=np.int64)
        self._autoreset = np.zeros(B, dtype=bool)
        obs, *_ = sp.outcome(self.robots.observe(), np.zeros(B), self.steps)
        return obs, {}

    def step(self, actions):
        if self.robots is None:
            raise RuntimeError("call reset() before step()")
        sp, B = self.spec_, self.num_envs
        actions = np.asarray(actions, dtype=np.float64).reshape(B, 2)
        actions = np.where(self._autoreset[:, None], 0.0, actions)
        cost = self.robots.step(actions)
        self.steps += 1
        again = np.flatnonzero(self._autoreset)
        if again.size:
            self.robots.reset_rows(again, self._draw(again))
            self.steps[again] = 0
        obs, reward, term, trunc = sp.outcome(self.robots.observe(), cost, self.steps)
        reward[again], term[again], trunc[again] = 0.0, False, False
        self._autoreset = term | trunc
        info = {"diverged": term.copy(), "_diverged": term.copy()} if term.any() else {}
        return obs, reward, term, trunc, info

    def render(self):
        if self.render_mode is None or self.robots is None:
            return None
        return tuple(self.robots.frame(b) for b in range(self.num_envs))


def register() -> None:
    """Register ``ftadp/DelayedWMR-v0`` with its single and its native vector form."""
    if "ftadp/DelayedWMR-v0" not in gym.registry:
        gym.register(
            id="ftadp/DelayedWMR-v0",
            entry_point=DelayedWMREnv,
            vector_entry_point=DelayedWMRVectorEnv,
            max_episode_steps=None,
        )
